//! Closed, outward-oriented primitive solids from which the catalogue builds its parts.

use std::f64::consts::TAU;

use crate::mesh::{Mesh, Vec3};

fn oriented(mut mesh: Mesh) -> Mesh {
    if mesh.signed_volume() < 0.0 {
        mesh.flip();
    }
    mesh
}

/// Revolves a profile of (radius, z) points about the z axis. An open profile must start
/// and end on the axis (radius 0) and bounds a solid such as a shaft or knob; a `closed`
/// profile (all radii positive) bounds a ring such as a torus.
pub fn revolve(profile: &[[f64; 2]], closed: bool, segments: usize) -> Mesh {
    let segments = segments.max(3);
    let mut mesh = Mesh::default();
    // Per profile point: the index of its first vertex, and whether it is on the axis.
    let mut rings = Vec::with_capacity(profile.len());
    for &[r, z] in profile {
        let first = mesh.vertices.len() as u32;
        if r <= 0.0 {
            mesh.vertices.push([0.0, 0.0, z]);
            rings.push((first, true));
        } else {
            for j in 0..segments {
                let a = TAU * j as f64 / segments as f64;
                mesh.vertices.push([r * a.cos(), r * a.sin(), z]);
            }
            rings.push((first, false));
        }
    }
    let n = profile.len();
    let pairs = if closed { n } else { n - 1 };
    for i in 0..pairs {
        let (a, a_pole) = rings[i];
        let (b, b_pole) = rings[(i + 1) % n];
        for j in 0..segments as u32 {
            let k = (j + 1) % segments as u32;
            match (a_pole, b_pole) {
                (true, true) => {}
                (true, false) => mesh.triangles.push([a, b + j, b + k]),
                (false, true) => mesh.triangles.push([a + j, b, a + k]),
                (false, false) => {
                    mesh.triangles.push([a + j, b + j, b + k]);
                    mesh.triangles.push([a + j, b + k, a + k]);
                }
            }
        }
    }
    oriented(mesh)
}

/// A solid cylinder of radius `r` about the z axis from `z0` to `z1`.
pub fn cylinder(r: f64, z0: f64, z1: f64, segments: usize) -> Mesh {
    revolve(&[[0.0, z0], [r, z0], [r, z1], [0.0, z1]], false, segments)
}

/// A tube (cylinder with a coaxial hole).
pub fn tube(r_inner: f64, r_outer: f64, z0: f64, z1: f64, segments: usize) -> Mesh {
    revolve(
        &[[r_inner, z0], [r_outer, z0], [r_outer, z1], [r_inner, z1]],
        true,
        segments,
    )
}

/// A torus about the z axis: ring radius `major`, tube radius `minor`.
pub fn torus(major: f64, minor: f64, segments: usize, tube_segments: usize) -> Mesh {
    let profile: Vec<[f64; 2]> = (0..tube_segments.max(3))
        .map(|i| {
            let a = TAU * i as f64 / tube_segments.max(3) as f64;
            [major + minor * a.cos(), minor * a.sin()]
        })
        .collect();
    revolve(&profile, true, segments)
}

/// An axis-aligned box.
pub fn cuboid(min: Vec3, max: Vec3) -> Mesh {
    let v = |i: usize| {
        [
            if i & 1 == 0 { min[0] } else { max[0] },
            if i & 2 == 0 { min[1] } else { max[1] },
            if i & 4 == 0 { min[2] } else { max[2] },
        ]
    };
    let vertices = (0..8).map(v).collect();
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let triangles = quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .collect();
    oriented(Mesh::new(vertices, triangles))
}

/// A prism from `z0` to `z1` whose cross-section is the polygon `radius(angle)` sampled at
/// `segments` angles (star-shaped about the axis: gears, hexagons, sprockets), with an
/// optional round hole of radius `hole`.
pub fn star_prism(
    radius: impl Fn(f64) -> f64,
    hole: Option<f64>,
    z0: f64,
    z1: f64,
    segments: usize,
) -> Mesh {
    let s = segments.max(3) as u32;
    let mut mesh = Mesh::default();
    let angle = |j: u32| TAU * j as f64 / s as f64;
    for z in [z0, z1] {
        for j in 0..s {
            let (a, r) = (angle(j), radius(angle(j)));
            mesh.vertices.push([r * a.cos(), r * a.sin(), z]);
        }
    }
    let (outer_bottom, outer_top) = (0, s);
    for j in 0..s {
        let k = (j + 1) % s;
        mesh.triangles
            .push([outer_bottom + j, outer_bottom + k, outer_top + k]);
        mesh.triangles
            .push([outer_bottom + j, outer_top + k, outer_top + j]);
    }
    match hole {
        Some(rh) => {
            let inner = mesh.vertices.len() as u32;
            for z in [z0, z1] {
                for j in 0..s {
                    let a = angle(j);
                    mesh.vertices.push([rh * a.cos(), rh * a.sin(), z]);
                }
            }
            let (inner_bottom, inner_top) = (inner, inner + s);
            for j in 0..s {
                let k = (j + 1) % s;
                mesh.triangles
                    .push([inner_bottom + j, inner_top + k, inner_bottom + k]);
                mesh.triangles
                    .push([inner_bottom + j, inner_top + j, inner_top + k]);
                // Annular caps between the hole and the outline.
                mesh.triangles
                    .push([outer_bottom + j, inner_bottom + k, outer_bottom + k]);
                mesh.triangles
                    .push([outer_bottom + j, inner_bottom + j, inner_bottom + k]);
                mesh.triangles
                    .push([outer_top + j, outer_top + k, inner_top + k]);
                mesh.triangles
                    .push([outer_top + j, inner_top + k, inner_top + j]);
            }
        }
        None => {
            let centre = mesh.vertices.len() as u32;
            mesh.vertices.push([0.0, 0.0, z0]);
            mesh.vertices.push([0.0, 0.0, z1]);
            for j in 0..s {
                let k = (j + 1) % s;
                mesh.triangles
                    .push([centre, outer_bottom + k, outer_bottom + j]);
                mesh.triangles
                    .push([centre + 1, outer_top + j, outer_top + k]);
            }
        }
    }
    oriented(mesh)
}

/// Rotates a mesh so that its z axis points along +x (`axis = 0`), +y (`1`) or stays (`2`).
pub fn along_axis(mut mesh: Mesh, axis: usize) -> Mesh {
    match axis {
        0 => mesh.map_vertices(|[x, y, z]| [z, x, y]),
        1 => mesh.map_vertices(|[x, y, z]| [y, z, x]),
        _ => {}
    }
    mesh
}

/// Moves a mesh by `offset`.
pub fn placed(mut mesh: Mesh, offset: Vec3) -> Mesh {
    mesh.translate(offset);
    mesh
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_are_closed_and_outward() {
        let shapes = [
            cylinder(0.1, 0.0, 0.2, 32),
            tube(0.05, 0.1, 0.0, 0.2, 32),
            torus(0.1, 0.03, 32, 16),
            cuboid([0.0; 3], [1.0, 2.0, 3.0]),
            star_prism(|a| 0.1 + 0.01 * (8.0 * a).cos(), Some(0.03), 0.0, 0.02, 64),
            star_prism(|_| 0.1, None, 0.0, 0.02, 6),
            revolve(
                &[[0.0, 0.0], [0.1, 0.0], [0.05, 0.1], [0.0, 0.1]],
                false,
                24,
            ),
        ];
        for (i, s) in shapes.iter().enumerate() {
            assert_eq!(s.boundary_edges(), 0, "shape {i} is open");
            assert!(s.signed_volume() > 0.0, "shape {i} is inside out");
        }
        assert!((cuboid([0.0; 3], [1.0, 2.0, 3.0]).signed_volume() - 6.0).abs() < 1e-12);
    }
}
