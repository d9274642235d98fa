//! The `voxels` stage (solid ground truth) and the `partials` stage (each view's points
//! as the network's input X_i), on one metric grid per object.
//!
//! The grid box: with `box = "fixed"` (the default) every object gets the same cube of
//! edge `extent_m` centred on the object frame's origin (the `objects` stage centres each
//! mesh), so a voxel is always `(extent_m / size)³` — at the defaults 32³ and 0.32 m,
//! exactly 1 cm³ — and volumes compare across objects. With `box = "fit"` each object
//! gets the cube around its bounding box grown by `margin`: finer voxels for small
//! parts, but the box then carries ground-truth size into the partial inputs. With
//! `box = "observed"` the cube is fitted to the points the object's scans saw instead,
//! so the box tells no method more than the views do.

use std::collections::BTreeMap;

use arrow_array::types::Float32Type;
use arrow_array::{BinaryArray, Float64Array, ListArray, RecordBatch, StringArray, UInt32Array};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volgrasp_api::{
    Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, column,
    list_values,
};
use volgrasp_geometry::{GridSpec, Vec3, VoxelGrid, voxelize};

mod depth;
pub use depth::{DepthView, free_voxels};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GridBox {
    Fixed,
    Fit,
    Observed,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VoxelsParams {
    /// Voxels per edge, m (default 32).
    pub size: usize,
    /// `"fixed"` (default): one metric cube for all objects; `"fit"`: each object's own,
    /// the cube around its true mesh (every method is then told the object's true centre
    /// and size); `"observed"`: the cube around the points its scans saw (the `scans`
    /// input), which is all a method could know. The observed cube can miss what no view
    /// saw: such objects are reported as clipped.
    #[serde(rename = "box")]
    pub grid_box: GridBox,
    /// Edge of the fixed cube in metres (default 0.32).
    pub extent_m: f64,
    /// With `box = "fit"` or `"observed"`: grow the bounding cube by this fraction
    /// (default 0.05).
    pub margin: f64,
}

impl Default for VoxelsParams {
    fn default() -> Self {
        VoxelsParams {
            size: 32,
            grid_box: GridBox::Fixed,
            extent_m: 0.32,
            margin: 0.05,
        }
    }
}

/// A ground truth with fewer occupied voxels than this is a data error, not an object:
/// IoU against it is undefined (empty against empty) or decided by a voxel or two.
pub const MIN_TRUTH_VOXELS: usize = 8;

pub struct Voxels;

impl Stage for Voxels {
    type Params = VoxelsParams;
    const KIND: &'static str = "voxels";
    // 2: open meshes are filled by the generalized winding number instead of leaking.
    const VERSION: u32 = 2;
    const DOC: &'static str = "Exact solid voxelization of each mesh (interior filled, nonzero winding rule, so overlapping parts count once): a voxel is occupied when its centre is inside. Also each object's solid volume in cm3.";
    const INPUTS: &'static [Slot] = &[
        Slot::new("objects", "the `meshes` table of an `objects` stage")
            .with_columns(volgrasp_api::columns::MESHES),
        Slot::many(
            "scans",
            "with box = \"observed\": the `views` table of a `scans` stage of these objects",
        )
        .with_columns(volgrasp_api::columns::VIEWS),
    ];
    const OUTPUTS: &'static [Slot] = &[Slot::new(
        "grids",
        "object_id, category, size, origin_x/y/z and voxel_m (the grid box), grid (bit-packed), occupied, volume_cm3, clipped",
    ).with_columns(volgrasp_api::columns::GRIDS)];

    fn validate(&self, p: &VoxelsParams) -> Result<(), ParamError> {
        if !(4..=512).contains(&p.size) {
            return Err(ParamError::new(
                "size",
                format!("{} is not a grid size in 4..=512", p.size),
            ));
        }
        if !(p.extent_m > 0.0 && p.extent_m.is_finite()) {
            return Err(ParamError::new(
                "extent_m",
                format!("{} is not a positive length", p.extent_m),
            ));
        }
        if !(0.0..=1.0).contains(&p.margin) {
            return Err(ParamError::new(
                "margin",
                format!("{} is not a fraction in [0, 1]", p.margin),
            ));
        }
        Ok(())
    }

    fn run(&self, p: &VoxelsParams, inputs: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let objects = volgrasp_objects::read_meshes(inputs.get("objects")?)?;
        let observed = match (p.grid_box, inputs.optional("scans")?) {
            (GridBox::Observed, Some(scans)) => observed_bounds(scans)?,
            (GridBox::Observed, None) => {
                return Err(StageError::msg(
                    "box = \"observed\" needs the scans it is observed from: add `scans = \"<your scans stage>\"` to this stage's `in`",
                ));
            }
            _ => BTreeMap::new(),
        };
        let progress = ctx.progress("objects", objects.len() as u64);
        let results: Vec<(GridSpec, VoxelGrid, bool)> = objects
            .par_iter()
            .map(|(id, _, mesh)| {
                ctx.check_cancelled()?;
                let (lo, hi) = mesh.bounds().unwrap_or(([0.0; 3], [0.0; 3]));
                let spec = match p.grid_box {
                    GridBox::Fixed => GridSpec::centred(p.size, p.extent_m),
                    GridBox::Fit => cube_around(lo, hi, p),
                    GridBox::Observed => {
                        let (lo, hi) = observed.get(id.as_str()).copied().ok_or_else(|| {
                            StageError::msg(format!(
                                "object `{id}` has no scanned points to observe its box from"
                            ))
                        })?;
                        cube_around(lo, hi, p)
                    }
                };
                let box_hi = spec.origin.map(|o| o + spec.voxel * p.size as f64);
                let clipped = (0..3).any(|k| lo[k] < spec.origin[k] || hi[k] > box_hi[k]);
                let grid = voxelize::solid(mesh, &spec);
                progress.advance(1);
                Ok((spec, grid, clipped))
            })
            .collect::<Result<_, StageError>>()?;
        let clipped: Vec<&str> = objects
            .iter()
            .zip(&results)
            .filter(|(_, r)| r.2)
            .map(|(o, _)| o.0.as_str())
            .collect();
        ctx.warn_objects(
            &clipped,
            "extend beyond the grid box and are cut off (raise extent_m or use box = \"fit\")",
        );
        let open: Vec<String> = objects
            .iter()
            .filter_map(|(id, _, mesh)| {
                let edges = mesh.boundary_edges();
                (edges > 0).then(|| format!("{id} ({edges} open edges)"))
            })
            .collect();
        ctx.warn_objects(
            &open,
            "have open surfaces, so their inside is estimated (generalized winding number) where a column passes a hole",
        );
        let empty: Vec<String> = objects
            .iter()
            .zip(&results)
            .filter(|(_, r)| r.1.count() < MIN_TRUTH_VOXELS)
            .map(|(o, r)| format!("{} ({} voxels)", o.0, r.1.count()))
            .collect();
        ctx.warn_objects(
            &empty,
            &format!(
                "have almost no solid at this resolution (fewer than {MIN_TRUTH_VOXELS} voxels), so no score on them means anything and `metrics` leaves them out; raise `size`, use box = \"fit\", or check the mesh's units"
            ),
        );
        let volumes: Vec<f64> = results
            .iter()
            .map(|(s, g, _)| g.count() as f64 * s.voxel_cm3())
            .collect();
        let specs: Vec<GridSpec> = results.iter().map(|r| r.0).collect();
        let table = TableBuilder::new()
            .column(
                "object_id",
                StringArray::from_iter_values(objects.iter().map(|o| &o.0)),
            )
            .column(
                "category",
                StringArray::from_iter_values(objects.iter().map(|o| &o.1)),
            )
            .grid_boxes(&specs)
            .column(
                "grid",
                BinaryArray::from_iter_values(results.iter().map(|r| r.1.to_bytes())),
            )
            .column(
                "occupied",
                UInt32Array::from_iter_values(results.iter().map(|r| r.1.count() as u32)),
            )
            .column("volume_cm3", Float64Array::from(volumes.clone()))
            .column(
                "clipped",
                arrow_array::BooleanArray::from(results.iter().map(|r| r.2).collect::<Vec<_>>()),
            )
            .build()?;
        let mean = volumes.iter().sum::<f64>() / volumes.len().max(1) as f64;
        let summary = format!(
            "{} solid grids at {}³, mean volume {mean:.1} cm³",
            objects.len(),
            p.size
        );
        Ok(Outputs::new().with("grids", table).summary(summary))
    }
}

/// The cube around the box `lo`..`hi`, grown by the margin.
fn cube_around(lo: Vec3, hi: Vec3, p: &VoxelsParams) -> GridSpec {
    let edge = (0..3).map(|k| hi[k] - lo[k]).fold(1e-6, f64::max) * (1.0 + p.margin);
    let centre = [0, 1, 2].map(|k| (lo[k] + hi[k]) / 2.0);
    GridSpec {
        size: p.size,
        origin: centre.map(|c| c - edge / 2.0),
        voxel: edge / p.size as f64,
    }
}

/// The bounding box of all the points each object's views saw (object frame).
fn observed_bounds(scans: &RecordBatch) -> Result<BTreeMap<&str, (Vec3, Vec3)>, StageError> {
    let ids = column::<StringArray>(scans, "object_id")?;
    let points = column::<ListArray>(scans, "points")?;
    let mut bounds: BTreeMap<&str, (Vec3, Vec3)> = BTreeMap::new();
    for row in 0..scans.num_rows() {
        for p in list_values::<Float32Type>(points, row)?.chunks_exact(3) {
            let p = [p[0] as f64, p[1] as f64, p[2] as f64];
            let (lo, hi) = bounds
                .entry(ids.value(row))
                .or_insert(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]));
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    }
    Ok(bounds)
}

/// The columns that say where each row's grid sits: `size`, `origin_x/y/z`, `voxel_m`.
pub trait GridBoxColumns {
    fn grid_boxes(self, specs: &[GridSpec]) -> Self;
}

impl GridBoxColumns for TableBuilder {
    fn grid_boxes(self, specs: &[GridSpec]) -> Self {
        let each = |f: fn(&GridSpec) -> f64| Float64Array::from_iter_values(specs.iter().map(f));
        self.column(
            "size",
            UInt32Array::from_iter_values(specs.iter().map(|s| s.size as u32)),
        )
        .column("origin_x", each(|s| s.origin[0]))
        .column("origin_y", each(|s| s.origin[1]))
        .column("origin_z", each(|s| s.origin[2]))
        .column("voxel_m", each(|s| s.voxel))
    }
}

/// The grid box of each object in a `grids` table, by object id.
pub fn grid_specs(
    table: &RecordBatch,
) -> Result<std::collections::HashMap<String, GridSpec>, StageError> {
    let ids = column::<StringArray>(table, "object_id")?;
    let size = column::<UInt32Array>(table, "size")?;
    let [x, y, z, voxel] =
        ["origin_x", "origin_y", "origin_z", "voxel_m"].map(|c| column::<Float64Array>(table, c));
    let (x, y, z, voxel) = (x?, y?, z?, voxel?);
    Ok((0..table.num_rows())
        .map(|r| {
            let spec = GridSpec {
                size: size.value(r) as usize,
                origin: [x.value(r), y.value(r), z.value(r)],
                voxel: voxel.value(r),
            };
            (ids.value(r).to_string(), spec)
        })
        .collect())
}

/// Row `row`'s grid from a table with `size` and `grid` columns.
pub fn read_grid(table: &RecordBatch, row: usize) -> Result<VoxelGrid, StageError> {
    read_grid_column(table, "grid", row)
}

/// Row `row`'s grid from the bit-packed column `name` of a table with a `size` column
/// (`partials` also has `free`).
pub fn read_grid_column(
    table: &RecordBatch,
    name: &str,
    row: usize,
) -> Result<VoxelGrid, StageError> {
    let size = column::<UInt32Array>(table, "size")?.value(row) as usize;
    VoxelGrid::from_bytes(size, column::<BinaryArray>(table, name)?.value(row))
        .map_err(StageError::msg)
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PartialsParams {}

pub struct Partials;

impl Stage for Partials {
    type Params = PartialsParams;
    const KIND: &'static str = "partials";
    // 3: the `free` column.
    const VERSION: u32 = 3;
    const DOC: &'static str = "Each view's back-projected points as an occupancy grid (a voxel is occupied when a point falls in it) on the same box as the object's solid grid: the network's input X_i; beside it the voxels the view sees to be empty (more than a voxel in front of the observed surface, or background).";
    const INPUTS: &'static [Slot] = &[
        Slot::new("scans", "the `views` table of a `scans` stage")
            .with_columns(volgrasp_api::columns::VIEWS),
        Slot::new(
            "voxels",
            "the `grids` table of a `voxels` stage (for each object's grid box)",
        )
        .with_columns(volgrasp_api::columns::GRIDS),
    ];
    const OUTPUTS: &'static [Slot] = &[Slot::new(
        "grids",
        "object_id, category, view, size, origin_x/y/z and voxel_m (the grid box), grid (bit-packed), occupied, free (bit-packed: voxels seen empty)",
    ).with_columns(volgrasp_api::columns::PARTIALS)];

    fn run(
        &self,
        _: &PartialsParams,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError> {
        let scans = inputs.get("scans")?;
        let specs = grid_specs(inputs.get("voxels")?)?;
        let ids = column::<StringArray>(scans, "object_id")?;
        let points = column::<ListArray>(scans, "points")?;
        let progress = ctx.progress("views", scans.num_rows() as u64);
        let grids: Vec<(GridSpec, (VoxelGrid, VoxelGrid))> = (0..scans.num_rows())
            .into_par_iter()
            .map(|row| {
                ctx.check_cancelled()?;
                let spec = specs.get(ids.value(row)).ok_or_else(|| {
                    StageError::msg(format!("object `{}` was scanned but has no solid grid: are both stages fed by the same objects?", ids.value(row)))
                })?;
                let xyz = list_values::<Float32Type>(points, row)?;
                let grid = voxelize::points(xyz.chunks_exact(3).map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]), spec);
                let free = free_voxels(spec, &DepthView::from_scan(scans, row)?, spec.voxel);
                progress.advance(1);
                Ok((*spec, (grid, free)))
            })
            .collect::<Result<_, StageError>>()?;
        let (specs, (grids, free)): (Vec<GridSpec>, (Vec<VoxelGrid>, Vec<VoxelGrid>)) =
            grids.into_iter().unzip();
        let mean =
            grids.iter().map(|g| g.count()).sum::<usize>() as f64 / grids.len().max(1) as f64;
        let table = TableBuilder::new()
            .column("object_id", ids.clone())
            .column(
                "category",
                column::<StringArray>(scans, "category")?.clone(),
            )
            .column("view", column::<UInt32Array>(scans, "view")?.clone())
            .grid_boxes(&specs)
            .column(
                "grid",
                BinaryArray::from_iter_values(grids.iter().map(|g| g.to_bytes())),
            )
            .column(
                "occupied",
                UInt32Array::from_iter_values(grids.iter().map(|g| g.count() as u32)),
            )
            .column(
                "free",
                BinaryArray::from_iter_values(free.iter().map(|g| g.to_bytes())),
            )
            .build()?;
        Ok(Outputs::new().with("grids", table).summary(format!(
            "{} partial grids, {mean:.0} occupied voxels on average",
            grids.len()
        )))
    }
}

/// The grids of a `voxels` or `partials` table united per object (so the partial views of
/// an object form one grid): object id → (category, grid box, grid), sorted by id.
pub fn grids_by_object(
    table: &RecordBatch,
) -> Result<std::collections::BTreeMap<String, (String, GridSpec, VoxelGrid)>, StageError> {
    grids_by_object_where(table, |_| true)
}

/// [`grids_by_object`] over the rows `keep` accepts.
pub fn grids_by_object_where(
    table: &RecordBatch,
    keep: impl Fn(usize) -> bool,
) -> Result<std::collections::BTreeMap<String, (String, GridSpec, VoxelGrid)>, StageError> {
    let ids = column::<StringArray>(table, "object_id")?;
    let categories = column::<StringArray>(table, "category")?;
    let specs = grid_specs(table)?;
    let mut out: std::collections::BTreeMap<String, (String, GridSpec, VoxelGrid)> =
        std::collections::BTreeMap::new();
    for row in (0..table.num_rows()).filter(|&r| keep(r)) {
        let grid = read_grid(table, row)?;
        match out.get_mut(ids.value(row)) {
            Some((_, _, union)) => union.union_with(&grid),
            None => {
                let id = ids.value(row).to_string();
                out.insert(
                    id.clone(),
                    (categories.value(row).to_string(), specs[&id], grid),
                );
            }
        }
    }
    Ok(out)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GridChamferParams {
    /// Points sampled from each grid's surface voxels (default 2048).
    pub points: usize,
}

impl Default for GridChamferParams {
    fn default() -> Self {
        GridChamferParams { points: 2048 }
    }
}

/// A reconstruction metric beside IoU: the Chamfer distance between predicted and true
/// grids, from points on their surface voxels.
pub struct GridChamfer;

impl Stage for GridChamfer {
    type Params = GridChamferParams;
    const KIND: &'static str = "grid_chamfer";
    // 2: Chamfer sums add the nearest distances in tree order.
    const VERSION: u32 = 2;
    const DOC: &'static str = "Chamfer distance (eq. 6: sums of squared nearest-neighbour distances both ways) between each object's predicted and true grids, from `points` samples inside their surface voxels (occupied voxels with an empty face neighbour). Rows of one object in `predicted` (partial views) are united.";
    const INPUTS: &'static [Slot] = &[
        Slot::new("predicted", "a grids table: partials, a reconstruction"),
        Slot::new("truth", "the `grids` table of a `voxels` stage")
            .with_columns(volgrasp_api::columns::GRIDS),
    ];
    const OUTPUTS: &'static [Slot] = &[Slot::new(
        "distances",
        "object_id, category, chamfer (m², sum over both directions), rms_mm (root mean squared nearest-neighbour distance)",
    )];

    fn validate(&self, p: &GridChamferParams) -> Result<(), ParamError> {
        if p.points < 16 {
            return Err(ParamError::new("points", "needs at least 16 points"));
        }
        volgrasp_api::limits::at_most("points", p.points, 1_000_000, "points")?;
        Ok(())
    }

    fn run(
        &self,
        p: &GridChamferParams,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError> {
        use volgrasp_geometry::cloud::{Indexed, chamfer, sample_grid_surface};
        let predicted = grids_by_object(inputs.get("predicted")?)?;
        let truth = grids_by_object(inputs.get("truth")?)?;
        let mut rows = Vec::new();
        for (id, (category, spec, grid)) in &predicted {
            let Some((_, true_spec, true_grid)) = truth.get(id) else {
                return Err(StageError::msg(format!(
                    "object `{id}` has a prediction but no true grid"
                )));
            };
            let cloud = |g: &VoxelGrid, s: &GridSpec, tag: &[u8]| {
                sample_grid_surface(g, s, p.points, &mut ctx.rng(&[id.as_bytes(), tag]))
            };
            let (a, b) = (
                cloud(grid, spec, b"predicted"),
                cloud(true_grid, true_spec, b"truth"),
            );
            if a.is_empty() || b.is_empty() {
                ctx.warn(&format!(
                    "`{id}`: an empty grid has no Chamfer distance; left out"
                ));
                continue;
            }
            let d = chamfer(&Indexed::new(a), &Indexed::new(b));
            rows.push((
                id.clone(),
                category.clone(),
                d,
                (d / (2 * p.points) as f64).sqrt() * 1e3,
            ));
        }
        let mean = rows.iter().map(|r| r.3).sum::<f64>() / rows.len().max(1) as f64;
        let table = TableBuilder::new()
            .column(
                "object_id",
                StringArray::from_iter_values(rows.iter().map(|r| &r.0)),
            )
            .column(
                "category",
                StringArray::from_iter_values(rows.iter().map(|r| &r.1)),
            )
            .column(
                "chamfer",
                Float64Array::from_iter_values(rows.iter().map(|r| r.2)),
            )
            .column(
                "rms_mm",
                Float64Array::from_iter_values(rows.iter().map(|r| r.3)),
            )
            .build()?;
        Ok(Outputs::new().with("distances", table).summary(format!(
            "{} objects, mean RMS surface distance {mean:.1} mm",
            rows.len()
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_observed_box_is_the_cube_around_every_view_s_points() {
        let points = vec![
            vec![0.0f32, 0.0, 0.0, 0.1, 0.02, 0.0],
            vec![0.05, -0.04, 0.03],
            vec![9.0, 9.0, 9.0],
        ];
        let scans = TableBuilder::new()
            .column("object_id", StringArray::from(vec!["a", "a", "b"]))
            .column("points", volgrasp_api::list_column::<Float32Type>(&points))
            .build()
            .unwrap();
        let bounds = observed_bounds(&scans).unwrap();
        let (lo, hi) = bounds["a"];
        let close = |a: Vec3, b: Vec3| (0..3).all(|k| (a[k] - b[k]).abs() < 1e-6);
        assert!(
            close(lo, [0.0, -0.04, 0.0]) && close(hi, [0.1, 0.02, 0.03]),
            "{lo:?} {hi:?}"
        );
        let p = VoxelsParams {
            size: 10,
            margin: 0.0,
            ..VoxelsParams::default()
        };
        // The cube's edge is the box's longest side, centred on the box.
        let spec = cube_around(lo, hi, &p);
        assert!((spec.voxel - 0.01).abs() < 1e-9);
        assert!(
            close(spec.origin, [0.0, -0.06, -0.035]),
            "{:?}",
            spec.origin
        );
    }
}
