//! Pictures of voxel grids: an orthographic view from above one corner, each voxel face
//! shaded by its direction, so that a person can tell a reconstruction from its truth at
//! a glance.

use crate::VoxelGrid;

/// Where the picture looks from: azimuth and elevation of the eye, in degrees, z up.
const AZIMUTH_DEG: f64 = -55.0;
const ELEVATION_DEG: f64 = 30.0;
const BACKGROUND: [u8; 3] = [255, 255, 255];

/// An RGB image, `pixels` × `pixels`, row-major from the top left, of the occupied voxels
/// of `grid` in `colour`. The whole grid box fits the image whatever is occupied, so
/// pictures of one object's grids line up.
pub fn voxel_picture(grid: &VoxelGrid, colour: [u8; 3], pixels: usize) -> Vec<u8> {
    let n = grid.size() as f64;
    let (az, el) = (AZIMUTH_DEG.to_radians(), ELEVATION_DEG.to_radians());
    let eye = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
    let forward = eye.map(|e| -e);
    let right = normalize(cross(forward, [0.0, 0.0, 1.0]));
    let up = cross(right, forward);
    // The grid's bounding sphere fills the image.
    let radius = n * 3f64.sqrt() / 2.0;
    let centre = [n / 2.0; 3];
    let mut image = Vec::with_capacity(pixels * pixels * 3);
    for row in 0..pixels {
        for col in 0..pixels {
            let sx = ((col as f64 + 0.5) / pixels as f64 * 2.0 - 1.0) * radius;
            let sy = (1.0 - (row as f64 + 0.5) / pixels as f64 * 2.0) * radius;
            let origin: [f64; 3] = std::array::from_fn(|i| {
                centre[i] + sx * right[i] + sy * up[i] + 2.0 * radius * eye[i]
            });
            let pixel = match first_hit(grid, origin, forward) {
                Some(axis) => shade(colour, axis, forward),
                None => BACKGROUND,
            };
            image.extend_from_slice(&pixel);
        }
    }
    image
}

/// The axis (0, 1, 2) of the face through which the ray first enters an occupied voxel.
/// Walks the voxels the ray crosses in order (Amanatides and Woo's traversal).
fn first_hit(grid: &VoxelGrid, origin: [f64; 3], dir: [f64; 3]) -> Option<usize> {
    let n = grid.size() as f64;
    // Where the ray enters the grid box [0, n]³.
    let (mut t_enter, mut t_exit, mut enter_axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
    for i in 0..3 {
        if dir[i].abs() < 1e-12 {
            if origin[i] < 0.0 || origin[i] > n {
                return None;
            }
            continue;
        }
        let (a, b) = ((0.0 - origin[i]) / dir[i], (n - origin[i]) / dir[i]);
        let (near, far) = if a < b { (a, b) } else { (b, a) };
        if near > t_enter {
            t_enter = near;
            enter_axis = i;
        }
        t_exit = t_exit.min(far);
    }
    if t_enter > t_exit {
        return None;
    }
    let size = grid.size() as i64;
    let start: [f64; 3] = std::array::from_fn(|i| origin[i] + (t_enter + 1e-9) * dir[i]);
    let mut cell: [i64; 3] = std::array::from_fn(|i| (start[i].floor() as i64).clamp(0, size - 1));
    let step: [i64; 3] = std::array::from_fn(|i| if dir[i] > 0.0 { 1 } else { -1 });
    let mut t_max: [f64; 3] = std::array::from_fn(|i| {
        if dir[i].abs() < 1e-12 {
            f64::INFINITY
        } else {
            let boundary = cell[i] as f64 + if dir[i] > 0.0 { 1.0 } else { 0.0 };
            t_enter + (boundary - start[i]) / dir[i]
        }
    });
    let t_delta: [f64; 3] = std::array::from_fn(|i| (1.0 / dir[i]).abs());
    let mut axis = enter_axis;
    loop {
        if grid.get(cell[0] as usize, cell[1] as usize, cell[2] as usize) {
            return Some(axis);
        }
        axis = (0..3)
            .min_by(|&a, &b| t_max[a].total_cmp(&t_max[b]))
            .expect("three axes");
        cell[axis] += step[axis];
        if !(0..size).contains(&cell[axis]) {
            return None;
        }
        t_max[axis] += t_delta[axis];
    }
}

/// `colour` lit by a light over the viewer's shoulder, as seen on a face across `axis`.
fn shade(colour: [u8; 3], axis: usize, forward: [f64; 3]) -> [u8; 3] {
    let light = normalize([-0.4, -0.6, 1.0]);
    // The face looks back at the viewer.
    let normal_sign = -forward[axis].signum();
    let lambert = (light[axis] * normal_sign).max(0.0);
    let brightness = 0.45 + 0.55 * lambert;
    colour.map(|c| (c as f64 * brightness).round().clamp(0.0, 255.0) as u8)
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(v: [f64; 3]) -> [f64; 3] {
    let length = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|c| c / length)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn painted(image: &[u8]) -> usize {
        image.chunks(3).filter(|p| *p != BACKGROUND).count()
    }

    #[test]
    fn an_empty_grid_is_blank_and_a_full_one_shows_three_shades() {
        let pixels = 64;
        let empty = VoxelGrid::new(8);
        assert_eq!(painted(&voxel_picture(&empty, [200, 80, 40], pixels)), 0);

        let mut full = VoxelGrid::new(8);
        for z in 0..8 {
            for y in 0..8 {
                for x in 0..8 {
                    full.set(x, y, z);
                }
            }
        }
        let image = voxel_picture(&full, [200, 80, 40], pixels);
        assert_eq!(image.len(), pixels * pixels * 3);
        let mut shades: Vec<&[u8]> = image.chunks(3).filter(|p| *p != BACKGROUND).collect();
        // A cube seen from above a corner shows its top and two sides.
        assert!(shades.len() > pixels * pixels / 4);
        shades.sort();
        shades.dedup();
        assert_eq!(shades.len(), 3, "{shades:?}");
    }

    #[test]
    fn a_bigger_solid_covers_more_of_the_picture() {
        let mut small = VoxelGrid::new(16);
        let mut big = VoxelGrid::new(16);
        for z in 6..10 {
            for y in 6..10 {
                for x in 6..10 {
                    small.set(x, y, z);
                }
            }
        }
        for z in 2..14 {
            for y in 2..14 {
                for x in 2..14 {
                    big.set(x, y, z);
                }
            }
        }
        let (s, b) = (
            painted(&voxel_picture(&small, [0, 0, 255], 48)),
            painted(&voxel_picture(&big, [0, 0, 255], 48)),
        );
        assert!(s > 0 && b > 4 * s, "{s} {b}");
    }
}
