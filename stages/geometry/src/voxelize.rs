//! Solid voxelization of closed meshes, and occupancy of point clouds.

use crate::grid::{GridSpec, VoxelGrid};
use crate::mesh::{Mesh, Vec3, cross, sub};

/// Twice the signed area of (a, b, p), evaluated with the endpoints in a canonical order
/// so that two triangles sharing an edge get exactly opposite values: no column that
/// passes through a shared edge is counted twice or missed.
fn edge_function(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    let value =
        |a: [f64; 2], b: [f64; 2]| (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
    if (a[0], a[1]) <= (b[0], b[1]) {
        value(a, b)
    } else {
        -value(b, a)
    }
}

/// The top-left rule: a point exactly on an edge of a counter-clockwise triangle belongs
/// to the triangle only if the edge is a left edge (going down) or a top edge.
fn owns_edge(a: [f64; 2], b: [f64; 2]) -> bool {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    dy < 0.0 || (dy == 0.0 && dx < 0.0)
}

/// Above this many triangle evaluations the leaking columns of an open mesh are not given
/// the generalized winding number (about a second of work) but cut at their last crossing.
const WINDING_NUMBER_BUDGET: usize = 400_000_000;

/// The exact solid voxelization of `mesh` on `spec`: a voxel is occupied when its centre
/// is inside the surface by the nonzero winding rule. For each column of voxel centres
/// along z, every triangle the column pierces adds +1 (entering, facing −z) or −1
/// (leaving) at its height; centres with a nonzero running sum are inside. Overlapping
/// closed parts (a bolt's head and shank) are therefore filled once, not cancelled.
///
/// A column whose crossings do not sum to zero went through a hole of an open mesh; run
/// to the end, its sum would fill it to the edge of the grid. Those columns alone are
/// decided by the generalized winding number (Jacobson et al. 2013: the solid angle the
/// surface subtends, over 4π, inside when at least one half), which is the winding rule
/// on a closed mesh and degrades gracefully across holes.
pub fn solid(mesh: &Mesh, spec: &GridSpec) -> VoxelGrid {
    let m = spec.size;
    let mut crossings: Vec<Vec<(f64, i32)>> = vec![Vec::new(); m * m];
    let g: Vec<Vec3> = mesh.vertices.iter().map(|&v| spec.to_grid(v)).collect();
    for tri in &mesh.triangles {
        let [a, mut b, mut c] = tri.map(|i| g[i as usize]);
        let area = edge_function([a[0], a[1]], [b[0], b[1]], [c[0], c[1]]);
        if area == 0.0 {
            continue; // seen edge-on from the column direction: pierced by no column
        }
        // Facing −z (area < 0) means a column going up enters the solid here.
        let winding = if area < 0.0 { 1 } else { -1 };
        if area < 0.0 {
            std::mem::swap(&mut b, &mut c);
        }
        let (a2, b2, c2) = ([a[0], a[1]], [b[0], b[1]], [c[0], c[1]]);
        let lo_x = (a[0].min(b[0]).min(c[0]) - 0.5).ceil().max(0.0) as usize;
        let hi_x = (a[0].max(b[0]).max(c[0]) - 0.5).floor().min(m as f64 - 1.0);
        let lo_y = (a[1].min(b[1]).min(c[1]) - 0.5).ceil().max(0.0) as usize;
        let hi_y = (a[1].max(b[1]).max(c[1]) - 0.5).floor().min(m as f64 - 1.0);
        if hi_x < 0.0 || hi_y < 0.0 {
            continue;
        }
        let (own_bc, own_ca, own_ab) = (owns_edge(b2, c2), owns_edge(c2, a2), owns_edge(a2, b2));
        for y in lo_y..=hi_y as usize {
            for x in lo_x..=hi_x as usize {
                let p = [x as f64 + 0.5, y as f64 + 0.5];
                let w0 = edge_function(b2, c2, p);
                let w1 = edge_function(c2, a2, p);
                let w2 = edge_function(a2, b2, p);
                let inside = |w: f64, own: bool| w > 0.0 || (w == 0.0 && own);
                if inside(w0, own_bc) && inside(w1, own_ca) && inside(w2, own_ab) {
                    let z = (w0 * a[2] + w1 * b[2] + w2 * c[2]) / (w0 + w1 + w2);
                    crossings[x + m * y].push((z, winding));
                }
            }
        }
    }
    let mut grid = VoxelGrid::new(m);
    let leaking: Vec<usize> = (0..m * m)
        .filter(|&c| crossings[c].iter().map(|c| c.1).sum::<i32>() != 0)
        .collect();
    let exact_leaks = leaking.len() * m * mesh.triangles.len() <= WINDING_NUMBER_BUDGET;
    for (column, list) in crossings.iter_mut().enumerate() {
        if list.is_empty() || (exact_leaks && leaking.binary_search(&column).is_ok()) {
            continue;
        }
        list.sort_by(|p, q| p.0.total_cmp(&q.0));
        let (x, y) = (column % m, column / m);
        let top = list.last().map_or(0.0, |c| c.0);
        let mut next = 0;
        let mut winding = 0;
        for z in 0..m {
            let centre = z as f64 + 0.5;
            if centre > top {
                break; // past the last crossing only a leak can be "inside"
            }
            while next < list.len() && list[next].0 < centre {
                winding += list[next].1;
                next += 1;
            }
            if winding != 0 {
                grid.set(x, y, z);
            }
        }
    }
    if exact_leaks {
        use rayon::prelude::*;
        let triangles: Vec<[Vec3; 3]> = mesh
            .triangles
            .iter()
            .map(|t| t.map(|i| g[i as usize]))
            .collect();
        let inside: Vec<(usize, usize)> = leaking
            .par_iter()
            .flat_map_iter(|&column| {
                let (x, y) = (column % m, column / m);
                let triangles = &triangles;
                (0..m).filter_map(move |z| {
                    let centre = [x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5];
                    (winding_number(triangles, centre).abs() >= 0.5).then_some((column, z))
                })
            })
            .collect();
        for (column, z) in inside {
            grid.set(column % m, column / m, z);
        }
    }
    grid
}

/// The generalized winding number of `triangles` at `p`: the signed solid angle they
/// subtend (Van Oosterom and Strackee's formula), over 4π. ±1 inside a closed surface,
/// 0 outside, and in between near a hole.
fn winding_number(triangles: &[[Vec3; 3]], p: Vec3) -> f64 {
    let norm = |v: Vec3| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let dot = |a: Vec3, b: Vec3| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let mut total = 0.0;
    for [a, b, c] in triangles {
        let (a, b, c) = (sub(*a, p), sub(*b, p), sub(*c, p));
        let (la, lb, lc) = (norm(a), norm(b), norm(c));
        let numerator = dot(a, cross(b, c));
        let denominator = la * lb * lc + dot(a, b) * lc + dot(b, c) * la + dot(c, a) * lb;
        total += 2.0 * numerator.atan2(denominator);
    }
    total / (4.0 * std::f64::consts::PI)
}

/// The voxels that contain at least one of `points` (points outside the box are ignored).
pub fn points(points: impl IntoIterator<Item = Vec3>, spec: &GridSpec) -> VoxelGrid {
    let mut grid = VoxelGrid::new(spec.size);
    let m = spec.size as f64;
    for p in points {
        let [x, y, z] = spec.to_grid(p);
        if x >= 0.0 && y >= 0.0 && z >= 0.0 && x < m && y < m && z < m {
            grid.set(x as usize, y as usize, z as usize);
        }
    }
    grid
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{cuboid, cylinder, placed, torus};

    fn volume(mesh: &Mesh, size: usize, extent: f64) -> f64 {
        let spec = GridSpec::centred(size, extent);
        solid(mesh, &spec).count() as f64 * spec.voxel.powi(3)
    }

    #[test]
    fn aligned_box_is_exact() {
        // A box whose faces lie between voxel centres fills exactly its voxels.
        let b = cuboid([-0.25, -0.25, -0.125], [0.25, 0.25, 0.125]);
        let spec = GridSpec::centred(16, 1.0);
        assert_eq!(solid(&b, &spec).count(), 8 * 8 * 4);
    }

    #[test]
    fn volumes_converge_to_analytic() {
        let r: f64 = 0.3;
        let cyl = cylinder(r, -0.3, 0.3, 256);
        let analytic_cyl = std::f64::consts::PI * r * r * 0.6;
        let tor = torus(0.3, 0.1, 256, 128);
        let analytic_torus = 2.0 * std::f64::consts::PI.powi(2) * 0.3 * 0.01;
        let mut errors = Vec::new();
        for size in [32, 64, 128] {
            let e_cyl = (volume(&cyl, size, 1.0) / analytic_cyl - 1.0).abs();
            let e_tor = (volume(&tor, size, 1.0) / analytic_torus - 1.0).abs();
            errors.push((e_cyl, e_tor));
        }
        // The error is O(1/m): at most about half a voxel layer over each cap or wall.
        for ((e_cyl, e_tor), bound) in errors.iter().zip([0.06, 0.03, 0.015]) {
            assert!(*e_cyl < bound && *e_tor < bound, "{errors:?}");
        }
    }

    #[test]
    fn overlapping_union_is_filled_once() {
        // Two boxes on voxel boundaries, overlapping by half: the union is exactly
        // 48 × 32 × 32 voxels, where parity filling would leave the overlap empty.
        let u = 1.0 / 64.0;
        let mut union = cuboid(
            [-16.0 * u, -16.0 * u, -16.0 * u],
            [16.0 * u, 16.0 * u, 16.0 * u],
        );
        union.append(&placed(union.clone(), [16.0 * u, 0.0, 0.0]));
        let spec = GridSpec::centred(64, 1.0);
        assert_eq!(solid(&union, &spec).count(), 48 * 32 * 32);
    }

    /// The box without the two triangles of one face (all three corners at `z`).
    fn open_box(z: f64) -> Mesh {
        let mut b = cuboid([-0.25, -0.25, -0.125], [0.25, 0.25, 0.125]);
        let vertices = b.vertices.clone();
        b.triangles
            .retain(|t| !t.iter().all(|&i| vertices[i as usize][2] == z));
        b
    }

    #[test]
    fn an_open_mesh_does_not_leak_to_the_edge_of_the_grid() {
        let spec = GridSpec::centred(16, 1.0);
        for z in [0.125, -0.125] {
            let open = open_box(z);
            assert_eq!(open.triangles.len(), 10);
            let grid = solid(&open, &spec);
            // The winding number is one half on the missing face and more inside: the
            // box's own voxels, none of the 8 layers of columns above or below it.
            assert_eq!(grid.count(), 8 * 8 * 4, "missing face at z = {z}");
            assert!((0..16).all(|k| !grid.get(k, k, 0) && !grid.get(k, k, 15)));
        }
    }

    #[test]
    fn the_winding_number_is_one_inside_and_zero_outside() {
        let b = cuboid([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]);
        let triangles: Vec<[Vec3; 3]> = b
            .triangles
            .iter()
            .map(|t| t.map(|i| b.vertices[i as usize]))
            .collect();
        let inside = winding_number(&triangles, [0.1, 0.2, 0.3]);
        let outside = winding_number(&triangles, [3.0, 0.2, 0.3]);
        assert!((inside.abs() - 1.0).abs() < 1e-9, "{inside}");
        assert!(outside.abs() < 1e-9, "{outside}");
    }

    #[test]
    fn points_outside_are_ignored() {
        let spec = GridSpec::centred(4, 1.0);
        let g = points(
            [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [-0.49, -0.49, -0.49]],
            &spec,
        );
        assert_eq!(g.count(), 2);
        assert!(g.get(2, 2, 2) && g.get(0, 0, 0));
    }
}
