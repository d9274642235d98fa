//! Depth views as seen from their cameras: which points of space a view sees to be empty.
//! Space carving intersects this over views; `partials` records it per view.

use arrow_array::types::{Float32Type, Float64Type};
use arrow_array::{Float64Array, ListArray, RecordBatch, UInt32Array};
use nalgebra::{Matrix4, Point3};
use volgrasp_api::{StageError, column, list_values};
use volgrasp_geometry::{GridSpec, VoxelGrid};

/// One depth view rebuilt from its back-projected points.
pub struct DepthView {
    object_to_camera: Matrix4<f64>,
    width: usize,
    height: usize,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// Nearest observed depth per pixel, 0 where nothing returned.
    depth: Vec<f64>,
}

impl DepthView {
    /// Whether nothing returned at (u, v) or around it: a pixel of background, not a lone
    /// dropout, so its ray is free all the way.
    fn background(&self, u: usize, v: usize) -> bool {
        let (u0, v0) = (u.saturating_sub(1), v.saturating_sub(1));
        (v0..=(v + 1).min(self.height - 1)).all(|y| {
            (u0..=(u + 1).min(self.width - 1)).all(|x| self.depth[y * self.width + x] == 0.0)
        })
    }

    /// Whether the point `p` (object frame) is seen to be empty.
    pub fn free(&self, p: Point3<f64>, tolerance: f64) -> bool {
        let c = self.object_to_camera.transform_point(&p);
        if c.z <= 1e-6 {
            return false;
        }
        let Some((u, v)) = self.pixel(&c) else {
            return false; // outside the image: not seen
        };
        let d = self.depth[v * self.width + u];
        if d == 0.0 {
            self.background(u, v)
        } else {
            c.z < d - tolerance
        }
    }

    /// The pixel a point in front of the camera (camera frame) projects to, if it is in
    /// the image.
    fn pixel(&self, c: &Point3<f64>) -> Option<(usize, usize)> {
        let (u, v) = (self.fx * c.x / c.z + self.cx, self.fy * c.y / c.z + self.cy);
        let inside = u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64;
        inside.then_some((u as usize, v as usize))
    }

    /// The view in row `row` of a `scans` `views` table, its depth image rebuilt by
    /// projecting each point back to its pixel.
    pub fn from_scan(scans: &RecordBatch, row: usize) -> Result<DepthView, StageError> {
        let f = |name: &str| column::<Float64Array>(scans, name).map(|c| c.value(row));
        let (width, height) = (
            column::<UInt32Array>(scans, "width")?.value(row) as usize,
            column::<UInt32Array>(scans, "height")?.value(row) as usize,
        );
        let pose = Matrix4::from_row_slice(list_values::<Float64Type>(
            column::<ListArray>(scans, "pose")?,
            row,
        )?);
        let object_to_camera = pose
            .try_inverse()
            .ok_or_else(|| StageError::msg("a camera pose is not invertible"))?;
        let mut v = DepthView {
            object_to_camera,
            width,
            height,
            fx: f("fx")?,
            fy: f("fy")?,
            cx: f("cx")?,
            cy: f("cy")?,
            depth: vec![0.0; width * height],
        };
        // Each point came from one pixel: project it back to rebuild the depth image.
        for p in
            list_values::<Float32Type>(column::<ListArray>(scans, "points")?, row)?.chunks_exact(3)
        {
            let c = v.object_to_camera.transform_point(&Point3::new(
                p[0] as f64,
                p[1] as f64,
                p[2] as f64,
            ));
            if c.z > 0.0
                && let Some((u, w)) = v.pixel(&c)
            {
                let d = &mut v.depth[w * width + u];
                if *d == 0.0 || c.z < *d {
                    *d = c.z;
                }
            }
        }
        Ok(v)
    }
}

/// The voxels of `spec` whose centres `view` sees to be empty (by more than `tolerance`
/// metres in front of the observed surface, or background).
pub fn free_voxels(spec: &GridSpec, view: &DepthView, tolerance: f64) -> VoxelGrid {
    spec.grid_where(|c| view.free(Point3::from(c), tolerance))
}
