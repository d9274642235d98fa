//! The `scans` stage: synthetic depth scans of each object from views on an arc.

use arrow_array::types::{Float32Type, Float64Type};
use arrow_array::{Float64Array, RecordBatch, StringArray, UInt32Array};
use rand::RngExt;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volgrasp_api::{
    Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, limits,
    list_column,
};
use volgrasp_geometry::camera::{arc_azimuths, arc_pose, pose_matrix};
use volgrasp_geometry::raster::{back_project, depth_image};
use volgrasp_geometry::{Camera, Mesh};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScansParams {
    /// Views per object, evenly spread over azimuth 0°..180° (default 8; the paper: 125).
    pub views: usize,
    /// Image width and height in pixels (default [128, 128]; the paper: [512, 512]).
    pub resolution: [usize; 2],
    /// Horizontal field of view in degrees (default 12: at 1.6 m the frame spans 0.34 m,
    /// the default grid box).
    pub fov_deg: f64,
    /// Camera distance from the object's centre in metres (default 1.6, as in the paper).
    pub distance_m: f64,
    /// Camera elevation above the x-y plane in degrees (default 0: the paper's arc).
    pub elevation_deg: f64,
    /// Standard deviation of depth noise at 1 m, growing with depth² (default 0: none).
    pub depth_noise_m: f64,
    /// Probability that a pixel returns nothing (default 0).
    pub dropout: f64,
    /// Keep each view's depth image as a column (default false: images are large).
    pub keep_depth: bool,
    /// Near clipping distance in metres (default 0.05).
    pub near_m: f64,
}

impl Default for ScansParams {
    fn default() -> Self {
        ScansParams {
            views: 8,
            resolution: [128, 128],
            fov_deg: 12.0,
            distance_m: 1.6,
            elevation_deg: 0.0,
            depth_noise_m: 0.0,
            dropout: 0.0,
            keep_depth: false,
            near_m: 0.05,
        }
    }
}

pub struct Scans;

struct View {
    object: usize,
    index: usize,
    azimuth: f64,
    pose: [f64; 16],
    points: Vec<f32>,
    depth: Option<Vec<f32>>,
}

impl Stage for Scans {
    type Params = ScansParams;
    const KIND: &'static str = "scans";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Synthetic depth scans: a pinhole depth camera at `distance_m` on an arc over azimuth 0..180 degrees (optionally raised by `elevation_deg`), depth by z-buffer rasterization, optional seeded noise and dropout. Each view's points are back-projected into the object frame.";
    const INPUTS: &'static [Slot] =
        &[
            Slot::new("objects", "the `meshes` table of an `objects` stage")
                .with_columns(volgrasp_api::columns::MESHES),
        ];
    const OUTPUTS: &'static [Slot] = &[Slot::new(
        "views",
        "object_id, category, view, azimuth_deg, elevation_deg, pose (camera-to-object 4x4, row-major), intrinsics, points (flat xyz, object frame), depth (if keep_depth)",
    ).with_columns(volgrasp_api::columns::VIEWS)];

    fn validate(&self, p: &ScansParams) -> Result<(), ParamError> {
        if p.views == 0 {
            return Err(ParamError::new("views", "needs at least one view"));
        }
        limits::at_most("views", p.views, 100_000, "views")?;
        if p.resolution.iter().any(|&r| r == 0 || r > 8192) {
            return Err(ParamError::new(
                "resolution",
                format!("{:?} is not a resolution in 1..8192", p.resolution),
            ));
        }
        // One object's views are in memory at once: its points (three f64 per pixel at
        // most) and, with keep_depth, its depth images.
        let pixels = p.views as f64 * p.resolution[0] as f64 * p.resolution[1] as f64;
        let per_pixel = 24.0 + if p.keep_depth { 4.0 } else { 0.0 };
        limits::fits_in_memory(
            if p.keep_depth {
                "keep_depth"
            } else {
                "resolution"
            },
            pixels * per_pixel,
            &format!(
                "one object's {} views of {}×{}{}",
                p.views,
                p.resolution[0],
                p.resolution[1],
                if p.keep_depth {
                    " with their depth images"
                } else {
                    ""
                }
            ),
        )?;
        if !(p.fov_deg > 0.0 && p.fov_deg < 170.0) {
            return Err(ParamError::new(
                "fov_deg",
                format!("{} is not a field of view in (0, 170)", p.fov_deg),
            ));
        }
        if !(p.distance_m > p.near_m && p.near_m > 0.0) {
            return Err(ParamError::new(
                "distance_m",
                format!(
                    "the distance ({}) must exceed near_m ({}) > 0",
                    p.distance_m, p.near_m
                ),
            ));
        }
        if !(p.elevation_deg.abs() < 89.0) {
            return Err(ParamError::new(
                "elevation_deg",
                format!("{} is not an elevation in (-89, 89)", p.elevation_deg),
            ));
        }
        if !(0.0..1.0).contains(&p.dropout) {
            return Err(ParamError::new(
                "dropout",
                format!("{} is not a probability in [0, 1)", p.dropout),
            ));
        }
        if !(p.depth_noise_m >= 0.0 && p.depth_noise_m.is_finite()) {
            return Err(ParamError::new(
                "depth_noise_m",
                format!("{} is not a standard deviation", p.depth_noise_m),
            ));
        }
        Ok(())
    }

    fn run(&self, p: &ScansParams, inputs: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let objects = volgrasp_objects::read_meshes(inputs.get("objects")?)?;
        warn_of_wrong_scale(&objects, p, ctx);
        let camera = Camera::from_fov(p.resolution[0], p.resolution[1], p.fov_deg);
        let azimuths = arc_azimuths(p.views);
        let jobs: Vec<(usize, usize)> = (0..objects.len())
            .flat_map(|o| (0..p.views).map(move |v| (o, v)))
            .collect();
        let progress = ctx.progress("views", jobs.len() as u64);
        let views = jobs
            .par_iter()
            .map(|&(object, index)| {
                ctx.check_cancelled()?;
                let (id, _, mesh) = &objects[object];
                let view = scan(mesh, &camera, p, azimuths[index], ctx, (id, object), index);
                progress.advance(1);
                Ok(view)
            })
            .collect::<Result<Vec<_>, StageError>>()?;
        let points: usize = views.iter().map(|v| v.points.len() / 3).sum();
        let summary = format!(
            "{} views of {} objects at {}x{}, {:.0} points per view on average",
            views.len(),
            objects.len(),
            p.resolution[0],
            p.resolution[1],
            points as f64 / views.len().max(1) as f64
        );
        Ok(Outputs::new()
            .with("views", table(&views, &objects, &camera, p)?)
            .summary(summary))
    }
}

/// Names the objects that do not fit the camera's frame or would cover a few pixels of
/// it: almost always a mesh in other units than metres (a 1 m part, a part in millimetres
/// read as metres), which a fitted grid box would otherwise hide.
fn warn_of_wrong_scale(objects: &[(String, String, Mesh)], p: &ScansParams, ctx: &Context) {
    let frame = 2.0 * p.distance_m * (p.fov_deg.to_radians() / 2.0).tan();
    let pixel = frame / p.resolution[0] as f64;
    let size = |mesh: &Mesh| {
        let (lo, hi) = mesh.bounds().unwrap_or(([0.0; 3], [0.0; 3]));
        (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max)
    };
    let (mut large, mut small) = (Vec::new(), Vec::new());
    for (id, _, mesh) in objects {
        let s = size(mesh);
        if s > frame {
            large.push(format!("{id} ({s:.3} m)"));
        } else if s < 4.0 * pixel {
            small.push(format!("{id} ({s:.4} m)"));
        }
    }
    ctx.warn_objects(
        &large,
        &format!(
            "are larger than the camera's frame ({frame:.2} m at {} m): are they in metres? Use `scale` on `objects`, or move the camera (`distance_m`, `fov_deg`)",
            p.distance_m
        ),
    );
    ctx.warn_objects(
        &small,
        &format!(
            "span fewer than 4 pixels ({pixel:.4} m each): are they in metres (a part in millimetres needs `scale = 0.001`)?"
        ),
    );
}

fn scan(
    mesh: &Mesh,
    camera: &Camera,
    p: &ScansParams,
    azimuth: f64,
    ctx: &Context,
    (id, object): (&str, usize),
    index: usize,
) -> View {
    let pose = arc_pose(p.distance_m, azimuth, p.elevation_deg);
    let mut depth = depth_image(mesh, camera, &pose, p.near_m);
    if p.depth_noise_m > 0.0 || p.dropout > 0.0 {
        let mut rng = ctx.rng(&[id.as_bytes(), &(index as u64).to_le_bytes()]);
        let unit = Normal::new(0.0f64, 1.0).expect("unit normal");
        for d in depth.iter_mut().filter(|d| **d > 0.0) {
            if p.dropout > 0.0 && rng.random_bool(p.dropout) {
                *d = 0.0;
            } else if p.depth_noise_m > 0.0 {
                let z = *d as f64;
                *d = (z + unit.sample(&mut rng) * p.depth_noise_m * z * z).max(p.near_m) as f32;
            }
        }
    }
    let points = back_project(&depth, camera, &pose)
        .into_iter()
        .flatten()
        .collect();
    View {
        object,
        index,
        azimuth,
        pose: pose_matrix(&pose),
        points,
        depth: p.keep_depth.then_some(depth),
    }
}

fn table(
    views: &[View],
    objects: &[(String, String, Mesh)],
    camera: &Camera,
    p: &ScansParams,
) -> Result<RecordBatch, StageError> {
    let n = views.len();
    let constant = |x: f64| Float64Array::from(vec![x; n]);
    let mut builder = TableBuilder::new()
        .column(
            "object_id",
            StringArray::from_iter_values(views.iter().map(|v| &objects[v.object].0)),
        )
        .column(
            "category",
            StringArray::from_iter_values(views.iter().map(|v| &objects[v.object].1)),
        )
        .column(
            "view",
            UInt32Array::from_iter_values(views.iter().map(|v| v.index as u32)),
        )
        .column(
            "azimuth_deg",
            Float64Array::from_iter_values(views.iter().map(|v| v.azimuth)),
        )
        .column("elevation_deg", constant(p.elevation_deg))
        .column(
            "pose",
            list_column::<Float64Type>(&views.iter().map(|v| v.pose.to_vec()).collect::<Vec<_>>()),
        )
        .column("width", UInt32Array::from(vec![camera.width as u32; n]))
        .column("height", UInt32Array::from(vec![camera.height as u32; n]))
        .column("fx", constant(camera.fx))
        .column("fy", constant(camera.fy))
        .column("cx", constant(camera.cx))
        .column("cy", constant(camera.cy))
        .column(
            "point_count",
            UInt32Array::from_iter_values(views.iter().map(|v| (v.points.len() / 3) as u32)),
        )
        .column(
            "points",
            list_column::<Float32Type>(&views.iter().map(|v| v.points.clone()).collect::<Vec<_>>()),
        );
    if p.keep_depth {
        let depths: Vec<Vec<f32>> = views
            .iter()
            .map(|v| v.depth.clone().unwrap_or_default())
            .collect();
        builder = builder.column("depth", list_column::<Float32Type>(&depths));
    }
    builder.build()
}
