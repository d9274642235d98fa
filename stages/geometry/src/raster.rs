//! Depth images by z-buffer rasterization: exact pinhole depth at pixel centres, ~10×
//! faster than BVH ray casting for an object that fills the frame.

use nalgebra::{Isometry3, Point3};

use crate::camera::Camera;
use crate::mesh::Mesh;

/// Depth along the optical axis (metres) at each pixel centre, row-major, 0 where no
/// surface is seen. Triangles with a vertex closer than `near` are skipped.
pub fn depth_image(
    mesh: &Mesh,
    camera: &Camera,
    camera_to_object: &Isometry3<f64>,
    near: f64,
) -> Vec<f32> {
    let (w, h) = (camera.width, camera.height);
    let mut depth = vec![f32::INFINITY; w * h];
    let object_to_camera = camera_to_object.inverse();
    // Each vertex once: screen position (pixels) and depth.
    let projected: Vec<[f64; 3]> = mesh
        .vertices
        .iter()
        .map(|v| {
            let p = object_to_camera.transform_point(&Point3::new(v[0], v[1], v[2]));
            [
                camera.fx * p.x / p.z + camera.cx,
                camera.fy * p.y / p.z + camera.cy,
                p.z,
            ]
        })
        .collect();
    for tri in &mesh.triangles {
        let [a, b, c] = tri.map(|i| projected[i as usize]);
        if a[2] < near || b[2] < near || c[2] < near {
            continue;
        }
        let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        if area == 0.0 || !area.is_finite() {
            continue;
        }
        let lo_x = (a[0].min(b[0]).min(c[0]) - 0.5).ceil().max(0.0);
        let hi_x = (a[0].max(b[0]).max(c[0]) - 0.5).floor().min(w as f64 - 1.0);
        let lo_y = (a[1].min(b[1]).min(c[1]) - 0.5).ceil().max(0.0);
        let hi_y = (a[1].max(b[1]).max(c[1]) - 0.5).floor().min(h as f64 - 1.0);
        if lo_x > hi_x || lo_y > hi_y {
            continue;
        }
        // Barycentric weights are affine in screen space; so is 1/z (perspective-correct).
        let inv_area = 1.0 / area;
        let (iza, izb, izc) = (1.0 / a[2], 1.0 / b[2], 1.0 / c[2]);
        // Edge function increments per pixel step in x and y.
        let (e0x, e0y) = (b[1] - c[1], c[0] - b[0]);
        let (e1x, e1y) = (c[1] - a[1], a[0] - c[0]);
        let (e2x, e2y) = (a[1] - b[1], b[0] - a[0]);
        let (x0, y0) = (lo_x + 0.5, lo_y + 0.5);
        let mut r0 = ((b[0] - x0) * (c[1] - y0) - (b[1] - y0) * (c[0] - x0)) * inv_area;
        let mut r1 = ((c[0] - x0) * (a[1] - y0) - (c[1] - y0) * (a[0] - x0)) * inv_area;
        let mut r2 = ((a[0] - x0) * (b[1] - y0) - (a[1] - y0) * (b[0] - x0)) * inv_area;
        let (s0x, s1x, s2x) = (e0x * inv_area, e1x * inv_area, e2x * inv_area);
        let (s0y, s1y, s2y) = (e0y * inv_area, e1y * inv_area, e2y * inv_area);
        for y in lo_y as usize..=hi_y as usize {
            let (mut w0, mut w1, mut w2) = (r0, r1, r2);
            let row = &mut depth[y * w..(y + 1) * w];
            for x in lo_x as usize..=hi_x as usize {
                // Both windings are drawn (meshes from files may be open or inconsistent),
                // so the sign test is on the normalized weights.
                if w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0 {
                    let z = (1.0 / (w0 * iza + w1 * izb + w2 * izc)) as f32;
                    if z < row[x] {
                        row[x] = z;
                    }
                }
                w0 += s0x;
                w1 += s1x;
                w2 += s2x;
            }
            r0 += s0y;
            r1 += s1y;
            r2 += s2y;
        }
    }
    for d in &mut depth {
        if d.is_infinite() {
            *d = 0.0;
        }
    }
    depth
}

/// The object-frame points seen in a depth image (pixels with depth > 0).
pub fn back_project(
    depth: &[f32],
    camera: &Camera,
    camera_to_object: &Isometry3<f64>,
) -> Vec<[f32; 3]> {
    let mut points = Vec::new();
    for v in 0..camera.height {
        for u in 0..camera.width {
            let z = depth[v * camera.width + u];
            if z > 0.0 {
                let p = camera_to_object.transform_point(&camera.unproject(u, v, z as f64));
                points.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::arc_pose;
    use crate::shapes::cuboid;

    #[test]
    fn box_face_depth_is_exact() {
        // A 0.2 m cube seen head-on from +y at 1.6 m: its near face is at depth 1.5 m.
        let cube = cuboid([-0.1; 3], [0.1; 3]);
        let camera = Camera::from_fov(64, 64, 20.0);
        let pose = arc_pose(1.6, 90.0, 0.0);
        let depth = depth_image(&cube, &camera, &pose, 0.05);
        let centre = depth[32 * 64 + 32];
        assert!((centre - 1.5).abs() < 1e-5, "{centre}");
        assert_eq!(depth[0], 0.0);
        let points = back_project(&depth, &camera, &pose);
        assert!(!points.is_empty());
        for p in points {
            assert!(
                (p[1] - 0.1).abs() < 1e-4,
                "{p:?} is not on the face y = 0.1"
            );
        }
    }
}
