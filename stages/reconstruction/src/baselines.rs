//! Reconstructions without learning: the partial input itself (the floor every method must
//! beat) and space carving (the visual hull of the depth scans).

use std::collections::BTreeMap;

use arrow_array::{StringArray, UInt32Array};
use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volgrasp_api::{Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, column};
use volgrasp_geometry::{GridSpec, VoxelGrid};
use volgrasp_voxels::DepthView;

use crate::{Reconstruction, ViewProtocol, check_views_and_subset, selected, table, view_subset};

/// Which objects and view counts a reconstruction stage produces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViewsParams {
    /// Numbers of views to reconstruct from (default [1, 2, 3, 5, 8]); counts beyond the
    /// views scanned are left out.
    pub views: Vec<usize>,
    /// Splits to reconstruct (default ["validation", "test", "unseen"]: validation is
    /// where `metrics` chooses thresholds).
    pub subset: Vec<String>,
    /// Which of the scanned views a k-view reconstruction uses: `"spread"` (default)
    /// over the arc or `"sequential"` neighbours.
    pub protocol: ViewProtocol,
}

impl Default for ViewsParams {
    fn default() -> Self {
        ViewsParams {
            views: vec![1, 2, 3, 5, 8],
            subset: vec!["validation".into(), "test".into(), "unseen".into()],
            protocol: ViewProtocol::default(),
        }
    }
}

fn validate_views(p: &ViewsParams) -> Result<(), ParamError> {
    check_views_and_subset(&p.views, &p.subset)
}

const SPLIT: Slot = Slot::new("split", "the `split` table of a `split` stage")
    .with_columns(volgrasp_api::columns::SPLIT);
const OUT: &[Slot] = &[Slot::new(
    "reconstructions",
    "object_id, category, split, method, views, grid box, grid (bit-packed), occupied",
)
.with_columns(volgrasp_api::columns::RECONSTRUCTIONS)];

pub struct PartialInput;

impl Stage for PartialInput {
    type Params = ViewsParams;
    const KIND: &'static str = "partial_input";
    const VERSION: u32 = 2;
    const DOC: &'static str = "The floor: the union of an object's partial input grids for 1..n views, as a reconstruction (method `partial_input`).";
    const INPUTS: &'static [Slot] = &[
        Slot::new("partials", "the `grids` table of a `partials` stage")
            .with_columns(volgrasp_api::columns::PARTIALS),
        SPLIT,
    ];
    const OUTPUTS: &'static [Slot] = OUT;

    fn validate(&self, p: &ViewsParams) -> Result<(), ParamError> {
        validate_views(p)
    }

    fn run(&self, p: &ViewsParams, inputs: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let wanted = selected(inputs, &p.subset)?;
        let partials = inputs.get("partials")?;
        let ids = column::<StringArray>(partials, "object_id")?;
        let views = column::<UInt32Array>(partials, "view")?;
        let specs = volgrasp_voxels::grid_specs(partials)?;
        let mut rows_of: BTreeMap<&str, Vec<(u32, usize)>> = BTreeMap::new();
        for r in 0..partials.num_rows() {
            if wanted.contains_key(ids.value(r)) {
                rows_of
                    .entry(ids.value(r))
                    .or_default()
                    .push((views.value(r), r));
            }
        }
        let mut out = Vec::new();
        for (id, mut rows) in rows_of {
            ctx.check_cancelled()?;
            rows.sort();
            for &k in p.views.iter().filter(|&&k| k <= rows.len()) {
                let mut grid = VoxelGrid::new(specs[id].size);
                for i in view_subset(rows.len(), k, p.protocol) {
                    grid.union_with(&volgrasp_voxels::read_grid(partials, rows[i].1)?);
                }
                out.push(Reconstruction {
                    object_id: id.into(),
                    category: wanted[id].category.clone(),
                    split: wanted[id].split.clone(),
                    method: p.protocol.label("partial_input"),
                    views: k,
                    spec: specs[id],
                    grid,
                    probabilities: None,
                });
            }
        }
        Ok(Outputs::new()
            .with("reconstructions", table(&out)?)
            .summary(format!("{} reconstructions", out.len())))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpaceCarvingParams {
    /// Numbers of views to carve with (default [1, 2, 3, 5, 8]).
    pub views: Vec<usize>,
    /// Splits to reconstruct (default ["validation", "test", "unseen"]: validation is
    /// where `metrics` chooses thresholds).
    pub subset: Vec<String>,
    /// `"spread"` (default) or `"sequential"` views, as for `partial_input`.
    pub protocol: ViewProtocol,
    /// A voxel is free when it lies this many voxel edges in front of the observed surface
    /// (default 1.0), so surface voxels are not carved by depth noise.
    pub tolerance_voxels: f64,
}

impl Default for SpaceCarvingParams {
    fn default() -> Self {
        let v = ViewsParams::default();
        SpaceCarvingParams {
            views: v.views,
            subset: v.subset,
            protocol: v.protocol,
            tolerance_voxels: 1.0,
        }
    }
}

pub struct SpaceCarving;

impl Stage for SpaceCarving {
    type Params = SpaceCarvingParams;
    const KIND: &'static str = "space_carving";
    const VERSION: u32 = 2;
    const DOC: &'static str = "The classical baseline, no learning: the visual hull of 1..n depth scans. A voxel is removed when some view sees its centre in front of the observed surface (by more than `tolerance_voxels`) or sees background there; what no view sees stays solid (method `space_carving`).";
    const INPUTS: &'static [Slot] = &[
        Slot::new(
            "scans",
            "the `views` table of a `scans` stage (poses, intrinsics and points)",
        )
        .with_columns(volgrasp_api::columns::VIEWS),
        Slot::new(
            "voxels",
            "the `grids` table of a `voxels` stage (for each object's grid box)",
        )
        .with_columns(volgrasp_api::columns::GRIDS),
        SPLIT,
    ];
    const OUTPUTS: &'static [Slot] = OUT;

    fn validate(&self, p: &SpaceCarvingParams) -> Result<(), ParamError> {
        check_views_and_subset(&p.views, &p.subset)?;
        if !(p.tolerance_voxels >= 0.0) {
            return Err(ParamError::new("tolerance_voxels", "must be zero or more"));
        }
        Ok(())
    }

    fn run(
        &self,
        p: &SpaceCarvingParams,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError> {
        let wanted = selected(inputs, &p.subset)?;
        let scans = inputs.get("scans")?;
        let specs = volgrasp_voxels::grid_specs(inputs.get("voxels")?)?;
        let ids = column::<StringArray>(scans, "object_id")?;
        let view_index = column::<UInt32Array>(scans, "view")?;
        let mut rows_of: BTreeMap<&str, Vec<(u32, usize)>> = BTreeMap::new();
        for r in 0..scans.num_rows() {
            if wanted.contains_key(ids.value(r)) {
                rows_of
                    .entry(ids.value(r))
                    .or_default()
                    .push((view_index.value(r), r));
            }
        }
        let objects: Vec<(&str, Vec<(u32, usize)>)> = rows_of
            .into_iter()
            .map(|(id, mut rows)| {
                rows.sort();
                (id, rows)
            })
            .collect();
        let progress = ctx.progress("objects", objects.len() as u64);
        let per_object: Vec<Vec<Reconstruction>> = objects
            .par_iter()
            .map(|(id, rows)| {
                ctx.check_cancelled()?;
                let spec = specs.get(*id).ok_or_else(|| {
                    StageError::msg(format!("object `{id}` was scanned but has no grid box"))
                })?;
                let views: Vec<DepthView> = rows
                    .iter()
                    .map(|&(_, r)| DepthView::from_scan(scans, r))
                    .collect::<Result<_, _>>()?;
                let out = p
                    .views
                    .iter()
                    .filter(|&&k| k <= views.len())
                    .map(|&k| {
                        let subset: Vec<&DepthView> = view_subset(views.len(), k, p.protocol)
                            .into_iter()
                            .map(|i| &views[i])
                            .collect();
                        Reconstruction {
                            object_id: id.to_string(),
                            category: wanted[*id].category.clone(),
                            split: wanted[*id].split.clone(),
                            method: p.protocol.label("space_carving"),
                            views: k,
                            spec: *spec,
                            grid: carve(spec, &subset, p.tolerance_voxels * spec.voxel),
                            probabilities: None,
                        }
                    })
                    .collect();
                progress.advance(1);
                Ok(out)
            })
            .collect::<Result<_, StageError>>()?;
        let out: Vec<Reconstruction> = per_object.into_iter().flatten().collect();
        Ok(Outputs::new()
            .with("reconstructions", table(&out)?)
            .summary(format!("{} reconstructions", out.len())))
    }
}

fn carve(spec: &GridSpec, views: &[&DepthView], tolerance: f64) -> VoxelGrid {
    spec.grid_where(|c| !views.iter().any(|v| v.free(Point3::from(c), tolerance)))
}
