//! Point clouds: uniform surface sampling, KD-tree indexing, and the Chamfer distance of
//! the paper's eq. 6 — the SUM (not the mean) of squared nearest-neighbour distances in
//! both directions.

use crate::mesh::{cross, dot, sub};
use crate::nearest::Index;
use crate::{GridSpec, Mesh, Vec3, VoxelGrid};
use nalgebra::{Isometry3, Point3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// `n` points uniformly distributed over the surface of `mesh` (by area).
pub fn sample_surface(mesh: &Mesh, n: usize, rng: &mut ChaCha8Rng) -> Vec<Vec3> {
    let mut cumulative = Vec::with_capacity(mesh.triangles.len());
    let mut total = 0.0;
    for t in 0..mesh.triangles.len() {
        let [a, b, c] = mesh.triangle(t);
        let normal = cross(sub(b, a), sub(c, a));
        total += 0.5 * dot(normal, normal).sqrt();
        cumulative.push(total);
    }
    if total <= 0.0 {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let pick = rng.random_range(0.0..total);
            let t = cumulative
                .partition_point(|&c| c <= pick)
                .min(cumulative.len() - 1);
            let [a, b, c] = mesh.triangle(t);
            // Uniform on the triangle: reflect the unit square's upper half.
            let (mut u, mut v) = (rng.random_range(0.0..1.0f64), rng.random_range(0.0..1.0f64));
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            [0, 1, 2].map(|k| a[k] + u * (b[k] - a[k]) + v * (c[k] - a[k]))
        })
        .collect()
}

/// `n` points on the surface of a voxel grid: the occupied voxels with an empty (or
/// out-of-grid) face neighbour, taken in a seeded random order, each point uniform inside
/// its voxel — so a grid and the mesh it came from give clouds a voxel apart at most.
pub fn sample_grid_surface(
    grid: &VoxelGrid,
    spec: &GridSpec,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec3> {
    let m = grid.size() as i64;
    let occupied = |x: i64, y: i64, z: i64| {
        x >= 0
            && y >= 0
            && z >= 0
            && x < m
            && y < m
            && z < m
            && grid.get(x as usize, y as usize, z as usize)
    };
    let surface: Vec<[usize; 3]> = grid
        .occupied()
        .filter(|&[x, y, z]| {
            let (x, y, z) = (x as i64, y as i64, z as i64);
            [
                (1, 0, 0),
                (-1, 0, 0),
                (0, 1, 0),
                (0, -1, 0),
                (0, 0, 1),
                (0, 0, -1),
            ]
            .iter()
            .any(|(dx, dy, dz)| !occupied(x + dx, y + dy, z + dz))
        })
        .collect();
    if surface.is_empty() {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let [x, y, z] = surface[rng.random_range(0..surface.len())];
            let offset = [0; 3].map(|_| rng.random_range(0.0..1.0f64));
            [
                spec.origin[0] + (x as f64 + offset[0]) * spec.voxel,
                spec.origin[1] + (y as f64 + offset[1]) * spec.voxel,
                spec.origin[2] + (z as f64 + offset[2]) * spec.voxel,
            ]
        })
        .collect()
}

/// A cloud with its nearest-neighbour index.
pub struct Indexed {
    /// The points in the order they were given.
    pub points: Vec<Vec3>,
    index: Index,
}

impl Indexed {
    pub fn new(points: Vec<Vec3>) -> Self {
        let index = Index::new(&points);
        Indexed { points, index }
    }

    /// Squared distance from `p` to the nearest point of the cloud.
    pub fn nearest(&self, p: &Vec3) -> f64 {
        self.index.nearest(p).1
    }

    /// Index (into `points`) of and squared distance to the nearest point.
    pub fn nearest_index(&self, p: &Vec3) -> (usize, f64) {
        self.index.nearest(p)
    }

    /// The nearest point of each of `points` (see [`Index::nearest_each`]): much faster
    /// than one at a time, above all when consecutive points are close.
    pub fn nearest_each(&self, points: &[Vec3], nearest: &mut [(usize, f64)]) {
        self.index.nearest_each(points, nearest)
    }

    /// The points in an order where neighbours are close in space.
    pub fn ordered(&self) -> &[Vec3] {
        self.index.ordered()
    }
}

fn apply(t: &Isometry3<f64>, p: &Vec3) -> Vec3 {
    let q = t * Point3::new(p[0], p[1], p[2]);
    [q.x, q.y, q.z]
}

/// Chamfer distance (eq. 6) between `a` and `b` after moving `b` by `b_to_a`. Stops and
/// returns `None` as soon as the sum exceeds `bound`: the exact best match among many
/// candidates needs the full sum only for those that could win.
pub fn chamfer_bounded(
    a: &Indexed,
    b: &Indexed,
    b_to_a: &Isometry3<f64>,
    bound: f64,
) -> Option<f64> {
    const CHUNK: usize = 64;
    let (mut moved, mut nearest) = ([[0.0; 3]; CHUNK], [(0, 0.0); CHUNK]);
    let mut sum = 0.0;
    for (from, to, transform) in [(a, b, &b_to_a.inverse()), (b, a, b_to_a)] {
        // In tree order, consecutive queries are close: the fast case of `nearest_each`.
        for chunk in from.ordered().chunks(CHUNK) {
            let n = chunk.len();
            for (m, p) in moved.iter_mut().zip(chunk) {
                *m = apply(transform, p);
            }
            to.nearest_each(&moved[..n], &mut nearest[..n]);
            sum += nearest[..n].iter().map(|(_, d)| d).sum::<f64>();
            if sum > bound {
                return None;
            }
        }
    }
    Some(sum)
}

/// Chamfer distance (eq. 6) between `a` and `b` as they are.
pub fn chamfer(a: &Indexed, b: &Indexed) -> f64 {
    chamfer_bounded(a, b, &Isometry3::identity(), f64::INFINITY).expect("no bound")
}

/// The same sum by brute force, O(|a|·|b|): the reference for tests.
pub fn chamfer_brute(a: &[Vec3], b: &[Vec3]) -> f64 {
    let d2 = |p: &Vec3, q: &Vec3| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
    let one_way = |x: &[Vec3], y: &[Vec3]| {
        x.iter()
            .map(|p| y.iter().map(|q| d2(p, q)).fold(f64::INFINITY, f64::min))
            .sum::<f64>()
    };
    one_way(a, b) + one_way(b, a)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn random_cloud(n: usize, seed: u64) -> Vec<Vec3> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| [0; 3].map(|_| rng.random_range(-0.1..0.1)))
            .collect()
    }

    #[test]
    fn matches_brute_force_and_is_symmetric_zero_and_order_free() {
        for seed in 0..5 {
            let (a, b) = (random_cloud(300, seed), random_cloud(200, seed + 100));
            let (ia, ib) = (Indexed::new(a.clone()), Indexed::new(b.clone()));
            let fast = chamfer(&ia, &ib);
            let brute = chamfer_brute(&a, &b);
            assert!(((fast - brute) / brute).abs() < 1e-9, "{fast} vs {brute}");
            assert!(((chamfer(&ib, &ia) - fast) / fast).abs() < 1e-12);
            assert_eq!(chamfer(&ia, &Indexed::new(a.clone())), 0.0);
            let mut shuffled = b.clone();
            shuffled.reverse();
            shuffled.rotate_left(17);
            assert!(((chamfer(&ia, &Indexed::new(shuffled)) - fast) / fast).abs() < 1e-12);
        }
    }

    #[test]
    fn bound_stops_early_but_never_changes_the_winner() {
        let (a, b) = (
            Indexed::new(random_cloud(500, 1)),
            Indexed::new(random_cloud(500, 2)),
        );
        let full = chamfer(&a, &b);
        assert_eq!(
            chamfer_bounded(&a, &b, &Isometry3::identity(), full * 0.5),
            None
        );
        assert_eq!(
            chamfer_bounded(&a, &b, &Isometry3::identity(), full * 2.0),
            Some(full)
        );
    }

    #[test]
    fn surface_samples_lie_on_the_surface() {
        let cube = crate::shapes::cuboid([-0.05; 3], [0.05; 3]);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let points = sample_surface(&cube, 1000, &mut rng);
        assert_eq!(points.len(), 1000);
        for p in &points {
            let on_face = p.iter().any(|c| (c.abs() - 0.05).abs() < 1e-12);
            assert!(
                on_face && p.iter().all(|c| c.abs() <= 0.05 + 1e-12),
                "{p:?}"
            );
        }
        // Faces are equal in area, so each gets about a sixth.
        let top = points
            .iter()
            .filter(|p| (p[2] - 0.05).abs() < 1e-12)
            .count();
        assert!((120..220).contains(&top), "{top}");
    }
}
