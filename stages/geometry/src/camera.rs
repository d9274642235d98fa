//! A pinhole depth camera and the poses it is placed at.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Pinhole intrinsics in pixels. Camera axes follow OpenCV: x right, y down, z forward;
/// pixel (u, v) covers [u, u+1) × [v, v+1), so its centre is at u + 0.5.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Camera {
    /// Square pixels, principal point at the image centre, `fov_deg` across the width.
    pub fn from_fov(width: usize, height: usize, fov_deg: f64) -> Self {
        let fx = width as f64 / 2.0 / (fov_deg.to_radians() / 2.0).tan();
        Camera {
            width,
            height,
            fx,
            fy: fx,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        }
    }

    /// The point in the camera frame seen at the centre of pixel (u, v) at depth `z`.
    pub fn unproject(&self, u: usize, v: usize, z: f64) -> Point3<f64> {
        Point3::new(
            (u as f64 + 0.5 - self.cx) / self.fx * z,
            (v as f64 + 0.5 - self.cy) / self.fy * z,
            z,
        )
    }
}

/// The camera-to-object transform of a camera at `eye` looking at the origin, with the
/// object's +z up in the image.
pub fn look_at_origin(eye: Vector3<f64>) -> Isometry3<f64> {
    let forward = (-eye).normalize();
    let up = Vector3::z();
    let right = forward.cross(&up).normalize();
    let down = forward.cross(&right);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]));
    Isometry3::from_parts(
        Translation3::from(eye),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

/// The azimuths (degrees) of `views` cameras spread evenly over the arc from 0° to 180°
/// (the first and second quadrants of the x-y plane), both ends included; one view looks
/// from 90°.
pub fn arc_azimuths(views: usize) -> Vec<f64> {
    match views {
        0 => Vec::new(),
        1 => vec![90.0],
        n => (0..n).map(|i| 180.0 * i as f64 / (n - 1) as f64).collect(),
    }
}

/// Camera pose at `distance` from the origin, at `azimuth_deg` in the x-y plane and
/// `elevation_deg` above it.
pub fn arc_pose(distance: f64, azimuth_deg: f64, elevation_deg: f64) -> Isometry3<f64> {
    let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    look_at_origin(Vector3::new(az.cos() * el.cos(), az.sin() * el.cos(), el.sin()) * distance)
}

/// A pose as a row-major 4×4 matrix, for Arrow and for other tools.
pub fn pose_matrix(pose: &Isometry3<f64>) -> [f64; 16] {
    let h = pose.to_homogeneous();
    std::array::from_fn(|i| h[(i / 4, i % 4)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_looks_at_origin_with_z_up() {
        let pose = arc_pose(1.6, 90.0, 0.0);
        // The origin is straight ahead at depth 1.6.
        let origin_in_camera = pose.inverse_transform_point(&Point3::origin());
        assert!((origin_in_camera - Point3::new(0.0, 0.0, 1.6)).norm() < 1e-12);
        // Object +z appears upward in the image (negative camera y).
        let up = pose.inverse_transform_point(&Point3::new(0.0, 0.0, 0.1));
        assert!(up.y < 0.0);
        assert_eq!(arc_azimuths(3), vec![0.0, 90.0, 180.0]);
    }
}
