//! The built-in catalogue: procedural CAD-like parts in the paper's six TraceParts
//! categories. Each object is a union of closed, outward-oriented solids in metres, its
//! shape parameters drawn from the object's own random stream, so categories differ in
//! shape and objects within one category vary.

use std::f64::consts::{PI, TAU};

use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use volgrasp_geometry::Mesh;
use volgrasp_geometry::shapes::{
    along_axis, cuboid, cylinder, placed, revolve, star_prism, torus, tube,
};

/// A category and the part types it draws from, in order.
pub struct Category {
    pub name: &'static str,
    pub parts: &'static [&'static str],
}

pub const CATEGORIES: &[Category] = &[
    Category {
        name: "brake_clutch_coupling",
        parts: &["brake_disc", "flanged_coupling", "jaw_coupling"],
    },
    Category {
        name: "linear_rotary_motion",
        parts: &["stepped_shaft", "ball_bearing", "linear_rail"],
    },
    Category {
        name: "power_transmission",
        parts: &["spur_gear", "v_pulley", "sprocket"],
    },
    Category {
        name: "sealing",
        parts: &["o_ring", "gasket", "lip_seal"],
    },
    Category {
        name: "handles",
        parts: &["d_handle", "knob", "lever"],
    },
    Category {
        name: "fasteners",
        parts: &["hex_bolt", "hex_nut", "cap_screw", "washer"],
    },
];

/// Builds part type `part` with parameters drawn from `rng`; `segments` sets the
/// tessellation of round features.
pub fn build(part: &str, rng: &mut ChaCha8Rng, segments: usize) -> Mesh {
    let s = segments;
    let mut u = |lo: f64, hi: f64| rng.random_range(lo..hi);
    let mut mesh = match part {
        "brake_disc" => {
            let (r_out, t) = (u(0.08, 0.12), u(0.008, 0.014));
            let bore = u(0.015, 0.025);
            let mut m = tube(u(0.045, 0.06), r_out, 0.0, t, s * 2);
            m.append(&tube(bore, bore + u(0.02, 0.03), -t, 2.0 * t, s));
            m
        }
        "flanged_coupling" => {
            let (bore, hub, flange) = (u(0.01, 0.018), u(0.028, 0.036), u(0.05, 0.07));
            let (t, length) = (u(0.01, 0.016), u(0.05, 0.08));
            revolve(
                &[
                    [bore, 0.0],
                    [flange, 0.0],
                    [flange, t],
                    [hub, t + 0.004],
                    [hub, length],
                    [bore, length],
                ],
                true,
                s,
            )
        }
        "jaw_coupling" => {
            let (bore, r, h, gap) = (
                u(0.008, 0.012),
                u(0.025, 0.035),
                u(0.025, 0.035),
                u(0.012, 0.018),
            );
            let mut m = tube(bore, r, 0.0, h, s);
            m.append(&tube(bore, r, h + gap, 2.0 * h + gap, s));
            // The spider between the hubs: a lobed star, overlapping both.
            let lobes = 6.0;
            m.append(&star_prism(
                |a| r * (0.8 + 0.2 * (lobes * a).cos()),
                Some(bore),
                h - 0.004,
                h + gap + 0.004,
                s * 2,
            ));
            m
        }
        "stepped_shaft" => {
            let (r1, r2, length) = (u(0.008, 0.012), u(0.013, 0.02), u(0.14, 0.24));
            let (a, b) = (length * u(0.25, 0.35), length * u(0.6, 0.75));
            let profile = [
                [0.0, 0.0],
                [r1, 0.0],
                [r1, a],
                [r2, a],
                [r2, b],
                [r1 * 0.9, b],
                [r1 * 0.9, length],
                [0.0, length],
            ];
            along_axis(revolve(&profile, false, s), 0)
        }
        "ball_bearing" => {
            let (bore, r_out, width) = (u(0.015, 0.03), u(0.045, 0.065), u(0.014, 0.022));
            let ring = (r_out - bore) / 3.0;
            let mut m = tube(bore, bore + ring, 0.0, width, s);
            m.append(&tube(r_out - ring, r_out, 0.0, width, s));
            // Balls between the rings, overlapping both.
            let balls = 8;
            let r_ball = ring * 0.75;
            for k in 0..balls {
                let a = TAU * k as f64 / balls as f64;
                let c = (bore + r_out) / 2.0;
                m.append(&placed(
                    sphere(r_ball, s / 2),
                    [c * a.cos(), c * a.sin(), width / 2.0],
                ));
            }
            m
        }
        "linear_rail" => {
            let (length, w, h) = (u(0.16, 0.26), u(0.02, 0.03), u(0.018, 0.026));
            let mut m = cuboid([-length / 2.0, -w / 2.0, 0.0], [length / 2.0, w / 2.0, h]);
            // A carriage riding on the rail, wider than it.
            let (cl, cw) = (u(0.04, 0.06), w * u(1.8, 2.4));
            let x = u(-0.3, 0.3) * length / 2.0;
            m.append(&cuboid(
                [x - cl / 2.0, -cw / 2.0, h * 0.5],
                [x + cl / 2.0, cw / 2.0, h * 1.6],
            ));
            m
        }
        "spur_gear" => {
            let teeth = rng.random_range(14..28) as f64;
            let mut u = |lo: f64, hi: f64| rng.random_range(lo..hi);
            let (r_root, t, bore) = (u(0.04, 0.07), u(0.012, 0.025), u(0.01, 0.016));
            let depth = r_root * 0.12;
            let profile = move |a: f64| {
                let phase = (a * teeth / TAU).fract();
                // A trapezoid tooth: flank, land, flank, gap.
                let lift =
                    ((phase * 4.0).min(1.0)).min(((1.0 - phase) * 4.0 - 1.0).clamp(0.0, 1.0));
                r_root + depth * lift.max(0.0)
            };
            let mut m = star_prism(profile, Some(bore), 0.0, t, teeth as usize * 8);
            m.append(&tube(bore, bore + u(0.01, 0.018), -0.008, t + 0.008, s));
            m
        }
        "v_pulley" => {
            let (bore, r, w) = (u(0.01, 0.016), u(0.045, 0.075), u(0.025, 0.04));
            let groove = u(0.008, 0.014);
            revolve(
                &[
                    [bore, 0.0],
                    [r, 0.0],
                    [r, w * 0.2],
                    [r - groove, w * 0.5],
                    [r, w * 0.8],
                    [r, w],
                    [bore, w],
                ],
                true,
                s * 2,
            )
        }
        "sprocket" => {
            let teeth = rng.random_range(16..32) as f64;
            let mut u = |lo: f64, hi: f64| rng.random_range(lo..hi);
            let (r, t, bore) = (u(0.05, 0.08), u(0.006, 0.01), u(0.01, 0.016));
            let depth = r * 0.1;
            let profile = move |a: f64| {
                let phase = (a * teeth / TAU).fract();
                r - depth * (1.0 - (2.0 * phase - 1.0).abs()).powf(0.6)
            };
            let mut m = star_prism(profile, Some(bore), 0.0, t, teeth as usize * 6);
            m.append(&tube(bore, bore + 0.015, -0.01, t + 0.01, s));
            m
        }
        "o_ring" => torus(u(0.035, 0.07), u(0.005, 0.009), s * 2, s / 2),
        "gasket" => {
            // At least 1.5 voxels thick at 32³ in a fitted box: a thinner gasket has
            // no voxel centre inside it, hence an empty ground truth.
            let (r, hole, t) = (u(0.04, 0.06), u(0.02, 0.03), u(0.008, 0.012));
            let bolt_lobes = rng.random_range(3..7) as f64;
            let lobe = r * 0.35;
            star_prism(
                move |a| r + lobe * (bolt_lobes * a / 2.0).cos().abs().powi(8),
                Some(hole),
                0.0,
                t,
                s * 4,
            )
        }
        "lip_seal" => {
            let (r_in, r_out, w) = (u(0.025, 0.045), 0.0, u(0.01, 0.016));
            let r_out = r_in + r_out + u(0.012, 0.02);
            revolve(
                &[
                    [r_in, 0.0],
                    [r_out, 0.0],
                    [r_out, w],
                    [r_out - 0.004, w],
                    [r_in + 0.004, w * 0.55],
                    [r_in - 0.003, w * 0.7],
                ],
                true,
                s * 2,
            )
        }
        "d_handle" => {
            let (span, height, r) = (u(0.09, 0.14), u(0.035, 0.05), u(0.006, 0.01));
            let mut m = cylinder(r, 0.0, height, s);
            m.translate([-span / 2.0, 0.0, 0.0]);
            m.append(&placed(cylinder(r, 0.0, height, s), [span / 2.0, 0.0, 0.0]));
            let mut bar = along_axis(cylinder(r * 1.2, -span / 2.0 - r, span / 2.0 + r, s), 0);
            bar.translate([0.0, 0.0, height]);
            m.append(&bar);
            // Mounting feet.
            for x in [-span / 2.0, span / 2.0] {
                m.append(&placed(cylinder(r * 1.8, 0.0, 0.004, s), [x, 0.0, 0.0]));
            }
            m
        }
        "knob" => {
            let (stem, r, h) = (u(0.008, 0.012), u(0.02, 0.035), u(0.03, 0.05));
            let profile = [
                [0.0, 0.0],
                [stem, 0.0],
                [stem, h * 0.35],
                [r, h * 0.5],
                [r, h * 0.8],
                [r * 0.7, h],
                [0.0, h],
            ];
            revolve(&profile, false, s)
        }
        "lever" => {
            let (hub_r, hub_h, arm, w) = (
                u(0.012, 0.018),
                u(0.02, 0.03),
                u(0.08, 0.13),
                u(0.01, 0.016),
            );
            let mut m = tube(hub_r * 0.4, hub_r, 0.0, hub_h, s);
            m.append(&cuboid(
                [0.0, -w / 2.0, hub_h * 0.3],
                [arm, w / 2.0, hub_h * 0.3 + w * 0.8],
            ));
            m.append(&placed(
                sphere(w * 1.2, s / 2),
                [arm, 0.0, hub_h * 0.3 + w * 0.4],
            ));
            m
        }
        "hex_bolt" => {
            let (d, length) = (u(0.012, 0.02), u(0.05, 0.1));
            // Six outline samples at a constant radius: a regular hexagon.
            let mut m = star_prism(|_| d * 0.85, None, 0.0, d * 0.65, 6);
            m.append(&cylinder(d / 2.0, -length, d * 0.2, s));
            along_axis(m, 0)
        }
        "hex_nut" => {
            let d = u(0.014, 0.03);
            star_prism(|_| d * 0.85, Some(d / 2.0), 0.0, d * 0.8, 6)
        }
        "cap_screw" => {
            let (d, length) = (u(0.01, 0.016), u(0.04, 0.08));
            let mut m = revolve(
                &[
                    [0.0, 0.0],
                    [d * 0.8, 0.0],
                    [d * 0.8, d * 0.8],
                    [d * 0.6, d],
                    [0.0, d],
                ],
                false,
                s,
            );
            m.append(&cylinder(d / 2.0, -length, d * 0.1, s));
            along_axis(m, 1)
        }
        "washer" => {
            let d = u(0.014, 0.03);
            tube(d / 2.0 + 0.001, d * 1.1, 0.0, u(0.003, 0.005), s)
        }
        other => panic!("no part type `{other}` in the catalogue"),
    };
    // A random turn about the vertical, so poses vary within a category.
    let yaw = rng.random_range(0.0..PI);
    let (sin, cos) = yaw.sin_cos();
    mesh.map_vertices(|[x, y, z]| [cos * x - sin * y, sin * x + cos * y, z]);
    mesh.center();
    mesh
}

fn sphere(r: f64, segments: usize) -> Mesh {
    let rings = segments.max(4);
    let profile: Vec<[f64; 2]> = (0..=rings)
        .map(|i| {
            let a = PI * i as f64 / rings as f64;
            // Exact zeros at the poles, which `revolve` closes with a single vertex.
            let radius = if i == 0 || i == rings {
                0.0
            } else {
                r * a.sin()
            };
            [radius, -r * a.cos()]
        })
        .collect();
    revolve(&profile, false, segments.max(6) * 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_part_is_a_closed_outward_solid_of_plausible_size() {
        for category in CATEGORIES {
            for part in category.parts {
                let mut rng = ChaCha8Rng::seed_from_u64(1);
                let mesh = build(part, &mut rng, 24);
                assert_eq!(mesh.boundary_edges(), 0, "{part} is open");
                assert!(mesh.signed_volume() > 0.0, "{part} is inside out");
                let (lo, hi) = mesh.bounds().unwrap();
                let extent = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
                assert!((0.02..0.3).contains(&extent), "{part} spans {extent} m");
            }
        }
    }
}
