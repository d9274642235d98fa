//! IoU, hit rate and accuracy per object exactly as the paper defines them, with volumes.
//!
//! For a prediction y and ground truth ŷ, with U = |y ∪ ŷ|:
//! IoU = |y ∩ ŷ| / U, hit rate = 1 − FN / U, accuracy = 1 − FP / U; so IoU = HR + acc − 1.

use std::collections::BTreeMap;

use arrow_array::types::Float32Type;
use arrow_array::{Float64Array, ListArray, StringArray, UInt32Array};
use serde::{Deserialize, Serialize};
use volgrasp_api::{
    Context, Headline, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, column,
    list_values,
};
use volgrasp_geometry::VoxelGrid;

/// The paper's three scores for one object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scores {
    pub iou: f64,
    pub hit_rate: f64,
    pub accuracy: f64,
}

impl Scores {
    pub const UNDEFINED: Scores = Scores {
        iou: f64::NAN,
        hit_rate: f64::NAN,
        accuracy: f64::NAN,
    };
}

/// Whether an object can be scored at all: a ground truth of a few voxels (a thin part
/// at a coarse grid, a mesh in the wrong units) is a data error, and a mean that counts
/// it is carried by whichever method predicts nothing.
pub fn scorable(truth: &VoxelGrid) -> bool {
    truth.count() >= volgrasp_voxels::MIN_TRUTH_VOXELS
}

/// The scores of `predicted` against `truth`; NaN when both are empty (IoU of nothing
/// against nothing is undefined, not perfect).
pub fn scores(predicted: &VoxelGrid, truth: &VoxelGrid) -> Scores {
    let union = predicted.union_count(truth);
    if union == 0 {
        return Scores::UNDEFINED;
    }
    let both = predicted.intersection_count(truth);
    let false_negatives = truth.count() - both;
    let false_positives = predicted.count() - both;
    let u = union as f64;
    Scores {
        iou: both as f64 / u,
        hit_rate: 1.0 - false_negatives as f64 / u,
        accuracy: 1.0 - false_positives as f64 / u,
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsParams {
    /// Occupancy threshold for methods that output probabilities: a voxel is occupied
    /// when its probability exceeds it.
    pub threshold: f32,
    /// Candidate thresholds for the separately labelled `iou_best_threshold` column: per
    /// method and view count, the one with the highest mean IoU over the validation
    /// objects, applied to every split.
    pub best_of: Vec<f32>,
    /// The view count of the summary's table in the shape of the paper's Table I (mean IoU
    /// per category and method); the largest reconstructed count when none has it.
    pub table_views: u32,
}

impl Default for MetricsParams {
    fn default() -> Self {
        MetricsParams {
            threshold: 0.5,
            best_of: vec![0.2, 0.3, 0.4, 0.5],
            table_views: 5,
        }
    }
}

pub struct Metrics;

struct Row {
    method: String,
    object_id: String,
    category: String,
    split: String,
    views: u32,
    scores: Scores,
    volume: f64,
    true_volume: f64,
    /// IoU at each of the `best_of` thresholds (empty without probabilities).
    candidate_ious: Vec<f64>,
    best_threshold: f64,
    best_iou: f64,
}

impl Stage for Metrics {
    type Params = MetricsParams;
    const KIND: &'static str = "metrics";
    // 4: leaves out objects too small to score; best thresholds chosen on validation.
    const VERSION: u32 = 4;
    const DOC: &'static str = "IoU, hit rate and accuracy (the paper's definitions) and the volume in cm3 with its relative error, per method, object and view count, against the solid ground truth; and their means per method, category and view count. Methods with probabilities are thresholded at `threshold`, and also scored at the threshold that is best on the validation objects (labelled separately). Objects whose ground truth has fewer than 8 voxels are left out of every mean, and counted.";
    const INPUTS: &'static [Slot] = &[
        Slot::many(
            "reconstructions",
            "reconstructions tables, one or more methods each",
        )
        .with_columns(volgrasp_api::columns::RECONSTRUCTIONS),
        Slot::new("truth", "the `grids` table of a `voxels` stage")
            .with_columns(volgrasp_api::columns::GRIDS),
    ];
    const HEADLINES: &'static [Headline] = &[Headline {
        output: "by_category",
        only: &[("category", "all")],
        by: &["method", "split", "views"],
        value: "iou",
    }];
    const OUTPUTS: &'static [Slot] = &[
        Slot::new(
            "per_object",
            "method, object_id, category, split, views, iou, hit_rate, accuracy, volume_cm3, true_volume_cm3, volume_error, best_threshold, iou_best_threshold (NaN without probabilities)",
        ),
        Slot::new(
            "by_category",
            "method, split, category (`all` pools a split's), views, objects (scored), left_out (ground truth too small to score), and the means of iou, hit_rate, accuracy, volume_error, iou_best_threshold",
        ),
    ];

    fn validate(&self, p: &MetricsParams) -> Result<(), ParamError> {
        let in_range = |t: f32| t > 0.0 && t < 1.0;
        if !in_range(p.threshold) {
            return Err(ParamError::new(
                "threshold",
                "must lie strictly between 0 and 1",
            ));
        }
        if p.best_of.is_empty() || !p.best_of.iter().all(|&t| in_range(t)) {
            return Err(ParamError::new(
                "best_of",
                "list one or more thresholds strictly between 0 and 1",
            ));
        }
        Ok(())
    }

    fn report(
        &self,
        p: &MetricsParams,
        results: &volgrasp_api::report::Results,
    ) -> Result<volgrasp_api::report::Exhibits, StageError> {
        crate::figures::exhibits(p, results)
    }

    fn run(
        &self,
        p: &MetricsParams,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError> {
        let truth_table = inputs.get("truth")?;
        let truth_ids = column::<StringArray>(truth_table, "object_id")?;
        let truth: BTreeMap<&str, usize> = (0..truth_table.num_rows())
            .map(|r| (truth_ids.value(r), r))
            .collect();
        let specs = volgrasp_voxels::grid_specs(truth_table)?;
        let mut rows = Vec::new();
        let mut left_out = std::collections::BTreeSet::new();
        for table in inputs.get_all("reconstructions") {
            ctx.check_cancelled()?;
            let ids = column::<StringArray>(table, "object_id")?;
            let categories = column::<StringArray>(table, "category")?;
            let splits = column::<StringArray>(table, "split")?;
            let methods = column::<StringArray>(table, "method")?;
            let views = column::<UInt32Array>(table, "views")?;
            let probabilities = match table.column_by_name("probabilities") {
                Some(_) => Some(column::<ListArray>(table, "probabilities")?),
                None => None,
            };
            for r in 0..table.num_rows() {
                let id = ids.value(r);
                let t = *truth.get(id).ok_or_else(|| {
                    StageError::msg(format!(
                        "object `{id}` was reconstructed but has no ground truth"
                    ))
                })?;
                let true_grid = volgrasp_voxels::read_grid(truth_table, t)?;
                if !scorable(&true_grid) {
                    left_out.insert(id.to_string());
                }
                let (predicted, candidate_ious) = match probabilities {
                    Some(list) => {
                        let values = list_values::<Float32Type>(list, r)?;
                        let size = true_grid.size();
                        if values.len() != size * size * size {
                            return Err(StageError::msg(format!(
                                "object `{id}`: {} probabilities for a {size}³ grid",
                                values.len()
                            )));
                        }
                        let at = |t: f32| crate::threshold_grid(values, size, t);
                        let ious = p
                            .best_of
                            .iter()
                            .map(|&t| scores(&at(t), &true_grid).iou)
                            .collect();
                        (at(p.threshold), ious)
                    }
                    None => (volgrasp_voxels::read_grid(table, r)?, Vec::new()),
                };
                if predicted.size() != true_grid.size() {
                    return Err(StageError::msg(format!(
                        "object `{id}`: a {}³ reconstruction against a {}³ ground truth",
                        predicted.size(),
                        true_grid.size()
                    )));
                }
                let voxel_cm3 = specs[id].voxel_cm3();
                let (scores, candidate_ious) = if scorable(&true_grid) {
                    (scores(&predicted, &true_grid), candidate_ious)
                } else {
                    (Scores::UNDEFINED, vec![f64::NAN; candidate_ious.len()])
                };
                rows.push(Row {
                    method: methods.value(r).into(),
                    object_id: id.into(),
                    category: categories.value(r).into(),
                    split: splits.value(r).into(),
                    views: views.value(r),
                    scores,
                    volume: predicted.count() as f64 * voxel_cm3,
                    true_volume: true_grid.count() as f64 * voxel_cm3,
                    candidate_ious,
                    best_threshold: f64::NAN,
                    best_iou: f64::NAN,
                });
            }
        }
        choose_best_thresholds(&mut rows, &p.best_of);
        let error = |r: &Row| {
            if r.true_volume > 0.0 {
                (r.volume - r.true_volume) / r.true_volume
            } else {
                f64::NAN
            }
        };
        let per_object = TableBuilder::new()
            .column(
                "method",
                StringArray::from_iter_values(rows.iter().map(|r| &r.method)),
            )
            .column(
                "object_id",
                StringArray::from_iter_values(rows.iter().map(|r| &r.object_id)),
            )
            .column(
                "category",
                StringArray::from_iter_values(rows.iter().map(|r| &r.category)),
            )
            .column(
                "split",
                StringArray::from_iter_values(rows.iter().map(|r| &r.split)),
            )
            .column(
                "views",
                UInt32Array::from_iter_values(rows.iter().map(|r| r.views)),
            )
            .column(
                "iou",
                Float64Array::from_iter_values(rows.iter().map(|r| r.scores.iou)),
            )
            .column(
                "hit_rate",
                Float64Array::from_iter_values(rows.iter().map(|r| r.scores.hit_rate)),
            )
            .column(
                "accuracy",
                Float64Array::from_iter_values(rows.iter().map(|r| r.scores.accuracy)),
            )
            .column(
                "volume_cm3",
                Float64Array::from_iter_values(rows.iter().map(|r| r.volume)),
            )
            .column(
                "true_volume_cm3",
                Float64Array::from_iter_values(rows.iter().map(|r| r.true_volume)),
            )
            .column(
                "volume_error",
                Float64Array::from_iter_values(rows.iter().map(error)),
            )
            .column(
                "best_threshold",
                Float64Array::from_iter_values(rows.iter().map(|r| r.best_threshold)),
            )
            .column(
                "iou_best_threshold",
                Float64Array::from_iter_values(rows.iter().map(|r| r.best_iou)),
            )
            .build()?;

        // Means per (method, split, category, views), and pooled over a split's categories
        // as `all`.
        let mut groups: BTreeMap<GroupKey, Vec<&Row>> = BTreeMap::new();
        for r in &rows {
            for category in [r.category.as_str(), "all"] {
                groups
                    .entry((r.method.clone(), r.split.clone(), category.into(), r.views))
                    .or_default()
                    .push(r);
            }
        }
        let keys: Vec<&GroupKey> = groups.keys().collect();
        let column_of = |f: &dyn Fn(&Row) -> f64| {
            Float64Array::from_iter_values(groups.values().map(|g| mean(g, f)))
        };
        let by_category = TableBuilder::new()
            .column(
                "method",
                StringArray::from_iter_values(keys.iter().map(|k| &k.0)),
            )
            .column(
                "split",
                StringArray::from_iter_values(keys.iter().map(|k| &k.1)),
            )
            .column(
                "category",
                StringArray::from_iter_values(keys.iter().map(|k| &k.2)),
            )
            .column(
                "views",
                UInt32Array::from_iter_values(keys.iter().map(|k| k.3)),
            )
            .column(
                "objects",
                UInt32Array::from_iter_values(
                    groups
                        .values()
                        .map(|g| g.iter().filter(|r| !r.scores.iou.is_nan()).count() as u32),
                ),
            )
            .column(
                "left_out",
                UInt32Array::from_iter_values(
                    groups
                        .values()
                        .map(|g| g.iter().filter(|r| r.scores.iou.is_nan()).count() as u32),
                ),
            )
            .column("iou", column_of(&|r| r.scores.iou))
            .column("hit_rate", column_of(&|r| r.scores.hit_rate))
            .column("accuracy", column_of(&|r| r.scores.accuracy))
            .column("volume_error", column_of(&error))
            .column("iou_best_threshold", column_of(&|r| r.best_iou))
            .build()?;

        let mut outputs = Outputs::new()
            .with("per_object", per_object)
            .with("by_category", by_category);
        if !left_out.is_empty() {
            let ids: Vec<&str> = left_out.iter().map(String::as_str).collect();
            let line = format!(
                "left out of every mean: {} objects whose ground truth has fewer than {} voxels (IoU undefined): {}",
                ids.len(),
                volgrasp_voxels::MIN_TRUTH_VOXELS,
                ids.join(", ")
            );
            ctx.warn(&line);
            outputs = outputs.summary(line);
        }
        for line in summary(&rows, &groups, p.table_views) {
            outputs = outputs.summary(line);
        }
        Ok(outputs)
    }
}

/// (method, split, category or `all`, views)
type GroupKey = (String, String, String, u32);

/// The mean of `f` over the rows where it is finite.
fn mean(rows: &[&Row], f: &dyn Fn(&Row) -> f64) -> f64 {
    let values: Vec<f64> = rows
        .iter()
        .map(|r| f(r))
        .filter(|v| v.is_finite())
        .collect();
    if values.is_empty() {
        return f64::NAN;
    }
    values.iter().sum::<f64>() / values.len() as f64
}

/// The run's report: per method and split, IoU / hit rate / accuracy by view count; then
/// mean IoU per category and method at `table_views` views, as the paper's Table I.
fn summary(rows: &[Row], groups: &BTreeMap<GroupKey, Vec<&Row>>, table_views: u32) -> Vec<String> {
    // Methods and splits in the order they come (the pipeline's), test before unseen.
    let mut methods: Vec<&str> = Vec::new();
    let mut splits: Vec<&str> = Vec::new();
    for r in rows {
        if !methods.contains(&r.method.as_str()) {
            methods.push(&r.method);
        }
        if !splits.contains(&r.split.as_str()) {
            splits.push(&r.split);
        }
    }
    splits.sort_by_key(|s| {
        (
            *s != "test",
            *s != "unseen",
            *s != VALIDATION,
            s.to_string(),
        )
    });
    let label = |method: &str, split: &str| format!("{method} ({split})");
    let width = (methods.iter())
        .flat_map(|m| splits.iter().map(|s| label(m, s).len()))
        .max()
        .unwrap_or(0);
    let mut lines = Vec::new();
    for &split in &splits {
        for &method in &methods {
            let cells: Vec<String> = groups
                .iter()
                .filter(|((m, s, c, _), _)| m == method && s == split && c == "all")
                .map(|((.., views), g)| {
                    format!(
                        "{views}v {:.1}/{:.1}/{:.1}",
                        100.0 * mean(g, &|r| r.scores.iou),
                        100.0 * mean(g, &|r| r.scores.hit_rate),
                        100.0 * mean(g, &|r| r.scores.accuracy)
                    )
                })
                .collect();
            if !cells.is_empty() {
                lines.push(format!(
                    "{:width$} IoU/HR/acc % by views: {}",
                    label(method, split),
                    cells.join(", ")
                ));
            }
        }
    }

    let views = if rows.iter().any(|r| r.views == table_views) {
        table_views
    } else {
        match rows.iter().map(|r| r.views).max() {
            Some(v) => v,
            None => return lines,
        }
    };
    let mut table = vec![vec![format!("IoU % at {views} views")]];
    table[0].extend(methods.iter().map(|m| m.to_string()));
    let iou_of = |split: &str, category: &str, method: &str| {
        let key = (method.into(), split.into(), category.into(), views);
        groups.get(&key).map_or("—".to_string(), |g| {
            format!("{:.1}", 100.0 * mean(g, &|r| r.scores.iou))
        })
    };
    for &split in &splits {
        let mut categories: Vec<&str> = rows
            .iter()
            .filter(|r| r.split == split)
            .map(|r| r.category.as_str())
            .collect();
        categories.sort();
        categories.dedup();
        let mut add = |label: String, category: &str| {
            let mut line = vec![label];
            line.extend(methods.iter().map(|m| iou_of(split, category, m)));
            table.push(line);
        };
        for &category in &categories {
            add(format!("{category} ({split})"), category);
        }
        if categories.len() > 1 {
            add(format!("mean ({split})"), "all");
        }
    }
    lines.extend(volgrasp_api::aligned(&table));
    lines
}

/// For each (method, views) with probabilities, the threshold of `candidates` with the
/// highest mean IoU over the validation objects, and each row's IoU there. Chosen on
/// validation alone, so that the test and unseen scores at it stay honest; without
/// validation objects there is no best threshold (NaN).
fn choose_best_thresholds(rows: &mut [Row], candidates: &[f32]) {
    let mut groups: BTreeMap<(String, u32), Vec<usize>> = BTreeMap::new();
    for (i, r) in rows.iter().enumerate() {
        if !r.candidate_ious.is_empty() {
            groups
                .entry((r.method.clone(), r.views))
                .or_default()
                .push(i);
        }
    }
    for members in groups.values() {
        let validation: Vec<usize> = members
            .iter()
            .copied()
            .filter(|&i| rows[i].split == VALIDATION && !rows[i].scores.iou.is_nan())
            .collect();
        if validation.is_empty() {
            continue;
        }
        let total = |c: usize| {
            validation
                .iter()
                .map(|&i| rows[i].candidate_ious[c])
                .sum::<f64>()
        };
        let best = (0..candidates.len())
            .max_by(|&a, &b| total(a).total_cmp(&total(b)))
            .expect("at least one candidate threshold");
        // The threshold as written (0.2), not its f32 rounding widened (0.2000000029…).
        let threshold: f64 = candidates[best].to_string().parse().expect("a float");
        for &i in members {
            rows[i].best_threshold = threshold;
            rows[i].best_iou = rows[i].candidate_ious[best];
        }
    }
}

/// The split that thresholds are chosen on.
const VALIDATION: &str = "validation";

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(cells: &[[usize; 3]]) -> VoxelGrid {
        let mut g = VoxelGrid::new(4);
        for &[x, y, z] in cells {
            g.set(x, y, z);
        }
        g
    }

    #[test]
    fn hand_computed_scores() {
        // truth: 4 voxels; prediction: 3 of them plus 2 wrong. ∩ = 3, ∪ = 6, FN = 1, FP = 2.
        let truth = grid(&[[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]);
        let predicted = grid(&[[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [0, 2, 0]]);
        let s = scores(&predicted, &truth);
        assert!((s.iou - 0.5).abs() < 1e-12);
        assert!((s.hit_rate - (1.0 - 1.0 / 6.0)).abs() < 1e-12);
        assert!((s.accuracy - (1.0 - 2.0 / 6.0)).abs() < 1e-12);
        assert_eq!(
            scores(&truth, &truth),
            Scores {
                iou: 1.0,
                hit_rate: 1.0,
                accuracy: 1.0
            }
        );
        let empty = VoxelGrid::new(4);
        assert_eq!(
            scores(&empty, &truth),
            Scores {
                iou: 0.0,
                hit_rate: 0.0,
                accuracy: 1.0
            }
        );
    }

    #[test]
    fn nothing_against_nothing_is_undefined_not_perfect() {
        let empty = VoxelGrid::new(4);
        assert!(scores(&empty, &empty).iou.is_nan());
        assert!(!scorable(&empty));
        assert!(!scorable(&grid(&[[0, 0, 0], [1, 0, 0]])));
    }

    fn row(split: &str, candidate_ious: Vec<f64>) -> Row {
        Row {
            method: "rgan".into(),
            object_id: format!("{split}_{}", candidate_ious[0]),
            category: "c".into(),
            split: split.into(),
            views: 2,
            scores: Scores {
                iou: 0.5,
                hit_rate: 0.5,
                accuracy: 1.0,
            },
            volume: 1.0,
            true_volume: 1.0,
            candidate_ious,
            best_threshold: f64::NAN,
            best_iou: f64::NAN,
        }
    }

    #[test]
    fn the_best_threshold_is_chosen_on_validation_objects_only() {
        // Validation prefers the first threshold, test (were it asked) the second.
        let mut rows = vec![
            row("validation", vec![0.6, 0.4]),
            row("test", vec![0.1, 0.9]),
            row("test", vec![0.2, 0.8]),
        ];
        choose_best_thresholds(&mut rows, &[0.3, 0.5]);
        assert!(rows.iter().all(|r| r.best_threshold == 0.3));
        assert_eq!(rows[1].best_iou, 0.1);

        // Without validation objects there is nothing to choose on.
        let mut rows = vec![row("test", vec![0.1, 0.9])];
        choose_best_thresholds(&mut rows, &[0.3, 0.5]);
        assert!(rows[0].best_threshold.is_nan() && rows[0].best_iou.is_nan());
    }

    #[test]
    fn iou_is_hit_rate_plus_accuracy_minus_one() {
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as usize
        };
        for _ in 0..200 {
            let (mut a, mut b) = (VoxelGrid::new(4), VoxelGrid::new(4));
            for _ in 0..next() % 40 {
                a.set(next() % 4, next() % 4, next() % 4);
            }
            for _ in 0..next() % 40 {
                b.set(next() % 4, next() % 4, next() % 4);
            }
            let s = scores(&a, &b);
            assert!(
                s.iou.is_nan() || (s.iou - (s.hit_rate + s.accuracy - 1.0)).abs() < 1e-12,
                "{s:?}"
            );
        }
    }
}
