//! What `metrics` shows in the report: IoU against the number of views per method (mean
//! and 95 % interval over objects), IoU per category in the shape of the paper's Table I
//! beside the paper's numbers, and pictures of a few test objects' (and an unseen one's)
//! reconstructions next to their ground truth.

use std::collections::BTreeMap;

use arrow_array::types::Float32Type;
use arrow_array::{Float64Array, ListArray, RecordBatch, StringArray, UInt32Array};
use volgrasp_api::report::{
    Chart, ChartStyle, Exhibits, Picture, PictureRow, Point, Results, Series, mean_interval,
};
use volgrasp_api::{StageError, column, list_values};
use volgrasp_geometry::VoxelGrid;
use volgrasp_geometry::render::voxel_picture;

use crate::metrics::MetricsParams;

/// The R-GAN's IoU % per category at 5 views in the paper's Table I.
const PAPER_TABLE_I: &[(&str, f64)] = &[
    ("brake_clutch_coupling", 79.9),
    ("linear_rotary_motion", 81.87),
    ("power_transmission", 76.31),
    ("sealing", 83.77),
    ("handles", 73.37),
    ("fasteners", 71.06),
];

/// Objects pictured, from different categories where there are enough.
const PICTURED: usize = 3;
const PICTURE_PIXELS: usize = 160;
const TRUTH_COLOUR: [u8; 3] = [110, 140, 170];
const PREDICTION_COLOUR: [u8; 3] = [214, 130, 50];

struct Scored<'a> {
    method: &'a str,
    object: &'a str,
    category: &'a str,
    split: &'a str,
    views: u32,
    iou: f64,
}

fn scored(table: &RecordBatch) -> Result<Vec<Scored<'_>>, StageError> {
    let method = column::<StringArray>(table, "method")?;
    let object = column::<StringArray>(table, "object_id")?;
    let category = column::<StringArray>(table, "category")?;
    let split = column::<StringArray>(table, "split")?;
    let views = column::<UInt32Array>(table, "views")?;
    let iou = column::<Float64Array>(table, "iou")?;
    Ok((0..table.num_rows())
        .map(|r| Scored {
            method: method.value(r),
            object: object.value(r),
            category: category.value(r),
            split: split.value(r),
            views: views.value(r),
            iou: 100.0 * iou.value(r),
        })
        .collect())
}

/// Methods in the order the pipeline lists them.
fn methods<'a>(rows: &[Scored<'a>]) -> Vec<&'a str> {
    let mut out = Vec::new();
    for r in rows {
        if !out.contains(&r.method) {
            out.push(r.method);
        }
    }
    out
}

pub fn exhibits(p: &MetricsParams, results: &Results) -> Result<Exhibits, StageError> {
    let per_object = results.output("per_object")?;
    let rows = scored(&per_object)?;
    let methods = methods(&rows);
    let mut charts = Vec::new();
    for split in ["test", "unseen", "validation"] {
        let series: Vec<Series> = methods
            .iter()
            .filter_map(|&m| {
                let mut by_views: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
                for r in rows.iter().filter(|r| r.method == m && r.split == split) {
                    by_views.entry(r.views).or_default().push(r.iou);
                }
                let points: Vec<Point> = by_views
                    .into_iter()
                    .filter_map(|(v, ious)| {
                        let (mean, low, high) = mean_interval(ious)?;
                        Some(Point::at(v as f64, mean).within(low, high))
                    })
                    .collect();
                (!points.is_empty()).then(|| Series::new(m, points))
            })
            .collect();
        if !series.is_empty() {
            charts.push(Chart {
                title: format!("IoU by number of views, {split} objects (mean, 95 % interval)"),
                x_label: "views".into(),
                y_label: "IoU %".into(),
                style: ChartStyle::Lines,
                series,
                y_range: None,
            });
        }
    }

    let views = table_views(&rows, p.table_views);
    let held_out = |r: &&Scored| r.views == views && r.split != "validation" && r.split != "train";
    let mut categories: Vec<&str> = rows.iter().filter(held_out).map(|r| r.category).collect();
    categories.sort();
    categories.dedup();
    let mut series: Vec<Series> = methods
        .iter()
        .map(|&m| {
            let points = categories
                .iter()
                .filter_map(|&c| {
                    let ious = rows
                        .iter()
                        .filter(held_out)
                        .filter(|r| r.method == m && r.category == c)
                        .map(|r| r.iou);
                    let (mean, low, high) = mean_interval(ious)?;
                    Some(Point::bar(c, mean).within(low, high))
                })
                .collect();
            Series::new(m, points)
        })
        .collect();
    let paper: Vec<Point> = categories
        .iter()
        .filter_map(|c| {
            let (_, iou) = PAPER_TABLE_I.iter().find(|(name, _)| name == c)?;
            Some(Point::bar(c, *iou))
        })
        .collect();
    if !paper.is_empty() && views == 5 {
        series.push(Series::reference("paper, R-GAN (Table I)", paper));
    }
    if !categories.is_empty() {
        charts.push(Chart {
            title: format!("IoU per category at {views} views, test and unseen objects"),
            x_label: "category".into(),
            y_label: "IoU %".into(),
            style: ChartStyle::Bars,
            series,
            y_range: Some((0.0, 100.0)),
        });
    }

    let pictures = pictures(p, results, &rows, views)?;
    Ok(Exhibits { charts, pictures })
}

/// The view count of the Table I shape: `wanted` if reconstructed, else the largest.
fn table_views(rows: &[Scored], wanted: u32) -> u32 {
    if rows.iter().any(|r| r.views == wanted) {
        wanted
    } else {
        rows.iter().map(|r| r.views).max().unwrap_or(wanted)
    }
}

/// A few test objects, one per category first, and one unseen object: the truth, then
/// each method at `views`.
fn pictures(
    p: &MetricsParams,
    results: &Results,
    rows: &[Scored],
    views: u32,
) -> Result<Vec<PictureRow>, StageError> {
    // (object, category, split)
    let mut chosen: Vec<(&str, &str, &str)> = Vec::new();
    let mut test: Vec<&Scored> = rows
        .iter()
        .filter(|r| r.split == "test" && r.views == views && !r.iou.is_nan())
        .collect();
    test.sort_by_key(|r| (r.category, r.object));
    for r in &test {
        if chosen.len() < PICTURED && !chosen.iter().any(|(_, c, _)| *c == r.category) {
            chosen.push((r.object, r.category, r.split));
        }
    }
    for r in &test {
        if chosen.len() < PICTURED && !chosen.iter().any(|(o, ..)| *o == r.object) {
            chosen.push((r.object, r.category, r.split));
        }
    }
    // And one object of a category never trained on, where there is one.
    let unseen = rows
        .iter()
        .filter(|r| r.split == "unseen" && r.views == views && !r.iou.is_nan())
        .min_by_key(|r| (r.category, r.object));
    if let Some(r) = unseen {
        chosen.push((r.object, r.category, r.split));
    }
    if chosen.is_empty() {
        return Ok(Vec::new());
    }
    let inputs = results.inputs()?;
    let truth = inputs.get("truth")?;
    let truth_ids = column::<StringArray>(truth, "object_id")?;
    let mut out = Vec::new();
    for (object, category, split) in chosen {
        let mut pictures = Vec::new();
        if let Some(t) = (0..truth.num_rows()).find(|&r| truth_ids.value(r) == object) {
            let grid = volgrasp_voxels::read_grid(truth, t)?;
            pictures.push(picture(
                &grid,
                TRUTH_COLOUR,
                format!("ground truth, {} voxels", grid.count()),
            ));
        }
        for table in inputs.get_all("reconstructions") {
            let ids = column::<StringArray>(table, "object_id")?;
            let methods = column::<StringArray>(table, "method")?;
            let table_views = column::<UInt32Array>(table, "views")?;
            for r in (0..table.num_rows())
                .filter(|&r| ids.value(r) == object && table_views.value(r) == views)
            {
                let method = methods.value(r);
                let grid = scored_grid(table, r, p.threshold)?;
                let iou = rows
                    .iter()
                    .find(|s| s.method == method && s.object == object && s.views == views)
                    .map_or(f64::NAN, |s| s.iou);
                pictures.push(picture(
                    &grid,
                    PREDICTION_COLOUR,
                    format!("{method}, {views} views: IoU {iou:.1} %"),
                ));
            }
        }
        out.push(PictureRow {
            title: format!("{object} ({category}, {split})"),
            pictures,
        });
    }
    Ok(out)
}

/// The grid `metrics` scored: probabilities at the stage's threshold where there are any.
fn scored_grid(table: &RecordBatch, row: usize, threshold: f32) -> Result<VoxelGrid, StageError> {
    match table.column_by_name("probabilities") {
        Some(_) => {
            let list = column::<ListArray>(table, "probabilities")?;
            let values = list_values::<Float32Type>(list, row)?;
            let size = column::<UInt32Array>(table, "size")?.value(row) as usize;
            Ok(crate::threshold_grid(values, size, threshold))
        }
        None => volgrasp_voxels::read_grid(table, row),
    }
}

fn picture(grid: &VoxelGrid, colour: [u8; 3], caption: String) -> Picture {
    Picture {
        caption,
        width: PICTURE_PIXELS,
        height: PICTURE_PIXELS,
        rgb: voxel_picture(grid, colour, PICTURE_PIXELS),
    }
}
