//! Writing grids and depth images in formats other tools open: meshes (via surface nets)
//! for MeshLab/Blender/trimesh, `.binvox` for voxel viewers, 16-bit PNG for depth.

use std::io::Write;

use fast_surface_nets::ndshape::{RuntimeShape, Shape};
use fast_surface_nets::{SurfaceNetsBuffer, surface_nets};

use crate::grid::{GridSpec, VoxelGrid};
use crate::mesh::Mesh;

/// The boundary of the occupied voxels as a smooth, closed, manifold triangle mesh in metres
/// (naive surface nets on the occupancy, padded by one empty voxel so the surface closes).
/// Two voxels that touch only along an edge would give four faces on one mesh edge, so
/// such contacts are first joined by occupying one voxel beside them (see [`joined`]).
pub fn grid_to_mesh(grid: &VoxelGrid, spec: &GridSpec) -> Mesh {
    let grid = &joined(grid);
    let m = grid.size() as u32;
    // One empty layer before the grid and two after: surface nets makes no faces on the
    // far boundary of its region (so that chunks can be stitched), and a surface there
    // would stay open.
    let padded = m + 3;
    let shape = RuntimeShape::<u32, 3>::new([padded, padded, padded]);
    let mut field = vec![1.0f32; shape.size() as usize];
    for [x, y, z] in grid.occupied() {
        field[shape.linearize([x as u32 + 1, y as u32 + 1, z as u32 + 1]) as usize] = -1.0;
    }
    let mut buffer = SurfaceNetsBuffer::default();
    surface_nets(&field, &shape, [0; 3], [padded - 1; 3], &mut buffer);
    // Array point a is the centre of voxel a − 1.
    let to_metres = |p: [f32; 3], k: usize| spec.origin[k] + (p[k] as f64 - 0.5) * spec.voxel;
    let mut mesh = Mesh {
        vertices: buffer
            .positions
            .iter()
            .map(|&p| [to_metres(p, 0), to_metres(p, 1), to_metres(p, 2)])
            .collect(),
        triangles: buffer
            .indices
            .chunks_exact(3)
            .map(|t| [t[0], t[1], t[2]])
            .collect(),
    };
    if mesh.signed_volume() < 0.0 {
        mesh.flip();
    }
    mesh
}

/// `grid` with every edge-only contact joined: wherever a 2×2 square of voxels (in any
/// axis plane) holds two occupied voxels on one diagonal and two empty ones on the other,
/// the first empty one becomes occupied. Repeated until none is left, since a filled voxel
/// can make a new such square; each pass only adds voxels, so it ends.
fn joined(grid: &VoxelGrid) -> VoxelGrid {
    let m = grid.size();
    let mut out = grid.clone();
    // The two in-plane axes of each square's plane, and the axis across it.
    let planes = [(0, 1, 2), (1, 2, 0), (2, 0, 1)];
    let mut changed = true;
    while changed {
        changed = false;
        for &(u, v, w) in &planes {
            for a in 0..m.saturating_sub(1) {
                for b in 0..m.saturating_sub(1) {
                    for c in 0..m {
                        let at = |du: usize, dv: usize| {
                            let mut p = [0; 3];
                            (p[u], p[v], p[w]) = (a + du, b + dv, c);
                            p
                        };
                        let corners = [at(0, 0), at(1, 1), at(1, 0), at(0, 1)];
                        let full = corners.map(|[x, y, z]| out.get(x, y, z));
                        let diagonal = (full[0] && full[1] && !full[2] && !full[3])
                            || (!full[0] && !full[1] && full[2] && full[3]);
                        if diagonal {
                            let [x, y, z] = if full[0] { corners[2] } else { corners[0] };
                            out.set(x, y, z);
                            changed = true;
                        }
                    }
                }
            }
        }
    }
    out
}

/// Writes a grid as `.binvox` (run-length encoded; x slowest, then z, then y fastest).
pub fn write_binvox(
    grid: &VoxelGrid,
    spec: &GridSpec,
    out: &mut impl Write,
) -> std::io::Result<()> {
    let m = grid.size();
    writeln!(out, "#binvox 1\ndim {m} {m} {m}")?;
    writeln!(
        out,
        "translate {} {} {}\nscale {}\ndata",
        spec.origin[0],
        spec.origin[1],
        spec.origin[2],
        spec.voxel * m as f64
    )?;
    let mut runs = Vec::new();
    let mut current = (grid.get(0, 0, 0), 0u8);
    for x in 0..m {
        for z in 0..m {
            for y in 0..m {
                let value = grid.get(x, y, z);
                if value != current.0 || current.1 == 255 {
                    runs.extend([current.0 as u8, current.1]);
                    current = (value, 0);
                }
                current.1 += 1;
            }
        }
    }
    runs.extend([current.0 as u8, current.1]);
    out.write_all(&runs)
}

/// Writes a depth image (metres, 0 = no return) as a 16-bit grey PNG in millimetres, the
/// convention of Open3D's `depth_scale = 1000`.
pub fn write_depth_png(
    depth: &[f32],
    width: usize,
    height: usize,
    out: impl Write,
) -> Result<(), png::EncodingError> {
    let mut encoder = png::Encoder::new(out, width as u32, height as u32);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Sixteen);
    let mut writer = encoder.write_header()?;
    let bytes: Vec<u8> = depth
        .iter()
        .flat_map(|&d| ((d as f64 * 1000.0).round().clamp(0.0, 65535.0) as u16).to_be_bytes())
        .collect();
    writer.write_image_data(&bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn any_grid_exports_a_closed_manifold_mesh() {
        // Random grids are full of voxels that touch only along an edge or at a corner.
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 33) as usize
        };
        let spec = GridSpec::centred(8, 0.8);
        for density in [10, 30, 50] {
            let mut grid = VoxelGrid::new(8);
            for _ in 0..density * 5 {
                grid.set(next() % 8, next() % 8, next() % 8);
            }
            let mesh = grid_to_mesh(&grid, &spec);
            assert!(!mesh.triangles.is_empty());
            // Every edge in exactly two triangles: closed, and no edge shared by four.
            assert_eq!(mesh.boundary_edges(), 0, "density {density}");
            // Joining only adds voxels, next to the ones there were.
            let joined = joined(&grid);
            assert!(grid.occupied().all(|[x, y, z]| joined.get(x, y, z)));
        }
    }

    #[test]
    fn cube_of_voxels_exports_closed_mesh_and_binvox() {
        let mut grid = VoxelGrid::new(8);
        for x in 2..6 {
            for y in 2..6 {
                for z in 2..6 {
                    grid.set(x, y, z);
                }
            }
        }
        let spec = GridSpec::centred(8, 0.8);
        let mesh = grid_to_mesh(&grid, &spec);
        assert_eq!(mesh.boundary_edges(), 0);
        let (lo, hi) = mesh.bounds().unwrap();
        assert!(lo[0] > -0.2 - 1e-9 && hi[0] < 0.2 + 1e-9, "{lo:?} {hi:?}");
        let mut binvox = Vec::new();
        write_binvox(&grid, &spec, &mut binvox).unwrap();
        let data = &binvox[binvox.windows(5).position(|w| w == b"data\n").unwrap() + 5..];
        let filled: usize = data
            .chunks(2)
            .filter(|r| r[0] == 1)
            .map(|r| r[1] as usize)
            .sum();
        let total: usize = data.chunks(2).map(|r| r[1] as usize).sum();
        assert_eq!((filled, total), (64, 512));
    }
}
