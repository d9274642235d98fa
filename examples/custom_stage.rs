//! A stage kind of your own: per-category volume statistics of the solid grids.
//!
//! ```sh
//! cargo run --example custom_stage -- run examples/custom_stage.toml
//! cargo run --example custom_stage -- show examples/custom_stage.toml stats
//! ```
//! The program is the full `volgrasp` command line with one more kind in its registry.

use std::collections::BTreeMap;
use std::process::ExitCode;

use serde::{Deserialize, Serialize};
use volgrasp::Registry;
use volgrasp::api::arrow_array::{Float64Array, StringArray, UInt32Array};
use volgrasp::api::{
    Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, column,
};

/// Typed params with defaults; unknown keys in the pipeline file are errors.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct VolumeStatsParams {
    /// Objects smaller than this (cm³) are left out (default 0).
    min_volume_cm3: f64,
}

impl Default for VolumeStatsParams {
    fn default() -> Self {
        VolumeStatsParams {
            min_volume_cm3: 0.0,
        }
    }
}

struct VolumeStats;

impl Stage for VolumeStats {
    type Params = VolumeStatsParams;
    const KIND: &'static str = "volume_stats";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Mean and largest solid volume per category.";
    const INPUTS: &'static [Slot] = &[Slot::new("voxels", "the `grids` table of a `voxels` stage")];
    const OUTPUTS: &'static [Slot] = &[Slot::new("stats", "category, objects, mean_cm3, max_cm3")];

    fn validate(&self, p: &VolumeStatsParams) -> Result<(), ParamError> {
        if p.min_volume_cm3 < 0.0 {
            return Err(ParamError::new("min_volume_cm3", "must not be negative"));
        }
        Ok(())
    }

    fn run(
        &self,
        p: &VolumeStatsParams,
        inputs: &Inputs,
        _ctx: &Context,
    ) -> Result<Outputs, StageError> {
        let grids = inputs.get("voxels")?;
        let categories = column::<StringArray>(grids, "category")?;
        let volumes = column::<Float64Array>(grids, "volume_cm3")?;
        let mut by_category: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        for row in 0..grids.num_rows() {
            if volumes.value(row) >= p.min_volume_cm3 {
                by_category
                    .entry(categories.value(row))
                    .or_default()
                    .push(volumes.value(row));
            }
        }
        let table = TableBuilder::new()
            .column(
                "category",
                StringArray::from_iter_values(by_category.keys()),
            )
            .column(
                "objects",
                UInt32Array::from_iter_values(by_category.values().map(|v| v.len() as u32)),
            )
            .column(
                "mean_cm3",
                Float64Array::from_iter_values(
                    by_category
                        .values()
                        .map(|v| v.iter().sum::<f64>() / v.len() as f64),
                ),
            )
            .column(
                "max_cm3",
                Float64Array::from_iter_values(
                    by_category
                        .values()
                        .map(|v| v.iter().cloned().fold(0.0, f64::max)),
                ),
            )
            .build()?;
        Ok(Outputs::new().with("stats", table).summary(format!(
            "volume statistics of {} categories",
            by_category.len()
        )))
    }
}

fn main() -> ExitCode {
    volgrasp::cli::main_with(Registry::builtin().with(VolumeStats))
}
