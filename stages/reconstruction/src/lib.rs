//! Reconstructions of solid volumes from 1..n views, the classical baselines, and the
//! metrics of the paper.
//!
//! Every reconstruction method outputs the same `reconstructions` table — object_id,
//! category, method, views, the grid box (size, origin_x/y/z, voxel_m), grid (bit-packed)
//! and occupied — so `metrics` compares any set of methods side by side. Learned methods
//! add `probabilities` (list<f32> of m³ per row, indexed [z][y][x]), from which `metrics`
//! finds the best threshold.

pub mod baselines;
mod figures;
pub mod metrics;

use std::collections::BTreeMap;

use arrow_array::types::Float32Type;
use arrow_array::{BinaryArray, RecordBatch, StringArray, UInt32Array};
use serde::{Deserialize, Serialize};
use volgrasp_api::{Inputs, ParamError, StageError, TableBuilder, column, list_column};
use volgrasp_geometry::{GridSpec, VoxelGrid};
use volgrasp_voxels::GridBoxColumns;

pub use baselines::{PartialInput, SpaceCarving};
pub use metrics::Metrics;

/// Which `k` of an object's scanned views a k-view reconstruction uses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViewProtocol {
    /// Evenly spread over the scan's arc: each view adds a new side (favours carving).
    #[default]
    Spread,
    /// `k` neighbouring views in the middle of the arc, as a camera moving along it
    /// records them (the paper's "sequential" views): later views add less.
    Sequential,
}

impl ViewProtocol {
    /// The `method` label of a reconstruction made under this protocol: sequential rows
    /// are told apart from spread ones in every table that pools methods.
    pub fn label(self, method: &str) -> String {
        match self {
            ViewProtocol::Spread => method.to_string(),
            ViewProtocol::Sequential => format!("{method}+sequential"),
        }
    }
}

/// `k` of `n` views under `protocol`: the view indices a k-view reconstruction uses.
pub fn view_subset(n: usize, k: usize, protocol: ViewProtocol) -> Vec<usize> {
    let k = k.min(n);
    match protocol {
        ViewProtocol::Spread => (0..k).map(|i| (2 * i + 1) * n / (2 * k)).collect(),
        ViewProtocol::Sequential => {
            let start = (n - k).div_ceil(2);
            (start..start + k).collect()
        }
    }
}

/// One reconstructed grid.
pub struct Reconstruction {
    pub object_id: String,
    pub category: String,
    /// `test` or `unseen`: the split the object was held out in.
    pub split: String,
    pub method: String,
    pub views: usize,
    pub spec: GridSpec,
    pub grid: VoxelGrid,
    /// Occupancy probabilities, m³ indexed [z][y][x], for methods that have them.
    pub probabilities: Option<Vec<f32>>,
}

/// The grid of voxels whose probability exceeds `threshold`.
pub fn threshold_grid(probabilities: &[f32], size: usize, threshold: f32) -> VoxelGrid {
    let mut grid = VoxelGrid::new(size);
    for (i, _) in probabilities
        .iter()
        .enumerate()
        .filter(|(_, p)| **p > threshold)
    {
        grid.set(i % size, i / size % size, i / (size * size));
    }
    grid
}

/// The `reconstructions` table of `rows`; with a `probabilities` column when every row
/// has them.
pub fn table(rows: &[Reconstruction]) -> Result<RecordBatch, StageError> {
    let specs: Vec<GridSpec> = rows.iter().map(|r| r.spec).collect();
    let builder = TableBuilder::new()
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
            "method",
            StringArray::from_iter_values(rows.iter().map(|r| &r.method)),
        )
        .column(
            "views",
            UInt32Array::from_iter_values(rows.iter().map(|r| r.views as u32)),
        )
        .grid_boxes(&specs)
        .column(
            "grid",
            BinaryArray::from_iter_values(rows.iter().map(|r| r.grid.to_bytes())),
        )
        .column(
            "occupied",
            UInt32Array::from_iter_values(rows.iter().map(|r| r.grid.count() as u32)),
        );
    let probabilities: Option<Vec<Vec<f32>>> =
        rows.iter().map(|r| r.probabilities.clone()).collect();
    match probabilities {
        Some(p) if !rows.is_empty() => builder
            .column("probabilities", list_column::<Float32Type>(&p))
            .build(),
        _ => builder.build(),
    }
}

/// The splits a `split` stage assigns.
pub const SPLITS: &[&str] = &["train", "validation", "test", "unseen"];

/// Refuses a `param` that names anything but the splits of a `split` stage.
pub fn check_splits(param: &str, splits: &[String]) -> Result<(), ParamError> {
    match splits.iter().find(|s| !SPLITS.contains(&s.as_str())) {
        Some(s) => Err(ParamError::new(
            param,
            format!("`{s}` is not a split ({})", SPLITS.join(", ")),
        )),
        None => Ok(()),
    }
}

/// The `views` and `subset` params that every reconstruction stage has.
pub fn check_views_and_subset(views: &[usize], subset: &[String]) -> Result<(), ParamError> {
    if views.is_empty() || views.contains(&0) {
        return Err(ParamError::new(
            "views",
            "list at least one view count, each at least 1",
        ));
    }
    check_splits("subset", subset)
}

/// An object of the `split` input: its category and split.
#[derive(Debug, Clone)]
pub struct Member {
    pub category: String,
    pub split: String,
}

/// The objects to reconstruct: those whose split (the `split` input) is in `subsets`,
/// by object id.
pub fn selected(
    inputs: &Inputs,
    subsets: &[String],
) -> Result<BTreeMap<String, Member>, StageError> {
    let split = inputs.get("split")?;
    let ids = column::<StringArray>(split, "object_id")?;
    let categories = column::<StringArray>(split, "category")?;
    let which = column::<StringArray>(split, "split")?;
    Ok((0..split.num_rows())
        .filter(|&r| subsets.iter().any(|s| s == which.value(r)))
        .map(|r| {
            let member = Member {
                category: categories.value(r).to_string(),
                split: which.value(r).to_string(),
            };
            (ids.value(r).to_string(), member)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_subsets_spread_evenly() {
        let spread = |n, k| view_subset(n, k, ViewProtocol::Spread);
        assert_eq!(spread(8, 1), vec![4]);
        assert_eq!(spread(8, 2), vec![2, 6]);
        assert_eq!(spread(8, 8), (0..8).collect::<Vec<_>>());
        assert_eq!(spread(3, 5), vec![0, 1, 2]);
        assert_eq!(spread(125, 5), vec![12, 37, 62, 87, 112]);
    }

    #[test]
    fn sequential_views_are_neighbours_in_the_middle_of_the_arc() {
        let sequential = |n, k| view_subset(n, k, ViewProtocol::Sequential);
        // One view is the same under both protocols.
        assert_eq!(sequential(8, 1), view_subset(8, 1, ViewProtocol::Spread));
        assert_eq!(sequential(8, 2), vec![3, 4]);
        assert_eq!(sequential(8, 5), vec![2, 3, 4, 5, 6]);
        assert_eq!(sequential(8, 8), (0..8).collect::<Vec<_>>());
        assert_eq!(sequential(3, 5), vec![0, 1, 2]);
    }
}
