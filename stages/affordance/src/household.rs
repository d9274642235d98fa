//! The built-in knowledge base: procedural household objects and tools whose parts carry
//! AffordPose affordance labels, with one annotated grasp per affordance. It is written to
//! disk in the AffordPose layout and read back by the same loader a real download goes
//! through.

use std::path::Path;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use volgrasp_geometry::Mesh;
use volgrasp_geometry::shapes::{along_axis, cuboid, cylinder, placed, revolve, torus};

use crate::affordpose::{Interaction, label_name, to_json};

/// The classes of the built-in knowledge base. Some are near misses of one another, so that
/// retrieval has to tell them apart: cups, mugs and small pots of overlapping sizes (a cup is
/// a mug without its handle), bottles and spray bottles, knives and spatulas.
pub const CLASSES: &[&str] = &[
    "mug", "cup", "pot", "bottle", "knife", "spatula", "hammer", "scissors", "spray", "drill",
    "box", "lid",
];

const NONE: u8 = 0;
const HANDLE: u8 = 1;
const PRESS: u8 = 3;
const LIFT: u8 = 4;
const WRAP: u8 = 5;
const TWIST: u8 = 6;

/// A cup-shaped solid: outer radius `r`, wall `wall`, height `h`, open at the top.
fn cup(r: f64, wall: f64, h: f64, s: usize) -> Mesh {
    revolve(
        &[
            [0.0, 0.0],
            [r, 0.0],
            [r, h],
            [r - wall, h],
            [r - wall, wall],
            [0.0, wall],
        ],
        false,
        s,
    )
}

/// Labelled parts of object `k` of `class`, centred as a whole.
pub fn build(class: &str, rng: &mut ChaCha8Rng, s: usize) -> Vec<(u8, Mesh)> {
    let mut u = |lo: f64, hi: f64| rng.random_range(lo..hi);
    let mut parts = match class {
        "mug" => {
            let (r, h) = (u(0.035, 0.05), u(0.08, 0.11));
            let handle = placed(
                along_axis(torus(u(0.022, 0.03), 0.006, s, s / 3), 1),
                [r + 0.01, 0.0, h * 0.5],
            );
            vec![(WRAP, cup(r, 0.005, h, s)), (HANDLE, handle)]
        }
        "cup" => {
            let (r, h) = (u(0.035, 0.05), u(0.08, 0.11));
            vec![(WRAP, cup(r, 0.005, h, s))]
        }
        "pot" => {
            let (r, h) = (u(0.05, 0.09), u(0.07, 0.11));
            let (l, w) = (u(0.04, 0.06), u(0.015, 0.025));
            vec![
                (WRAP, cup(r, 0.004, h, s)),
                (
                    HANDLE,
                    cuboid([r - 0.01, -w, h * 0.75], [r + l, w, h * 0.75 + 0.012]),
                ),
                (
                    HANDLE,
                    cuboid([-r - l, -w, h * 0.75], [-r + 0.01, w, h * 0.75 + 0.012]),
                ),
            ]
        }
        "bottle" => {
            let (r, h, neck) = (u(0.03, 0.045), u(0.16, 0.26), u(0.012, 0.016));
            let body = revolve(
                &[
                    [0.0, 0.0],
                    [r, 0.0],
                    [r, h * 0.68],
                    [neck, h * 0.85],
                    [neck, h],
                    [0.0, h],
                ],
                false,
                s,
            );
            vec![
                (WRAP, body),
                (
                    TWIST,
                    cylinder(neck * 1.2, h - 0.004, h + u(0.015, 0.025), s),
                ),
            ]
        }
        "knife" => {
            let (hl, bl) = (u(0.09, 0.12), u(0.1, 0.18));
            vec![
                (HANDLE, cuboid([-hl, -0.01, -0.007], [0.0, 0.01, 0.007])),
                (
                    NONE,
                    cuboid(
                        [-0.005, -0.012, -0.0015],
                        [bl, 0.012 + u(0.0, 0.01), 0.0015],
                    ),
                ),
            ]
        }
        "spatula" => {
            let (hl, bl, bw) = (u(0.09, 0.12), u(0.06, 0.09), u(0.025, 0.04));
            vec![
                (HANDLE, cuboid([-hl, -0.01, -0.007], [0.0, 0.01, 0.007])),
                (NONE, cuboid([-0.005, -0.006, -0.002], [0.03, 0.006, 0.002])),
                (NONE, cuboid([0.03, -bw, -0.0015], [0.03 + bl, bw, 0.0015])),
            ]
        }
        "hammer" => {
            let (l, head) = (u(0.22, 0.32), u(0.08, 0.12));
            vec![
                (HANDLE, cylinder(0.012, 0.0, l, s)),
                (
                    NONE,
                    cuboid(
                        [-head / 2.0, -0.015, l - 0.01],
                        [head / 2.0, 0.015, l + 0.025],
                    ),
                ),
            ]
        }
        "scissors" => {
            let (ring, blade) = (u(0.014, 0.02), u(0.07, 0.1));
            vec![
                (
                    PRESS,
                    placed(
                        torus(ring, 0.004, s, s / 3),
                        [-ring * 1.6, ring * 1.05, 0.0],
                    ),
                ),
                (
                    PRESS,
                    placed(
                        torus(ring, 0.004, s, s / 3),
                        [-ring * 1.6, -ring * 1.05, 0.0],
                    ),
                ),
                (NONE, cuboid([-0.01, 0.0, -0.002], [blade, 0.008, 0.002])),
                (NONE, cuboid([-0.01, -0.008, -0.002], [blade, 0.0, 0.002])),
            ]
        }
        "spray" => {
            let (r, h) = (u(0.03, 0.04), u(0.14, 0.2));
            vec![
                (WRAP, cylinder(r, 0.0, h, s)),
                (
                    NONE,
                    cuboid([-0.015, -0.015, h - 0.005], [0.05, 0.015, h + 0.035]),
                ),
                (
                    PRESS,
                    cuboid([0.05, -0.008, h - 0.002], [0.06, 0.008, h + 0.025]),
                ),
            ]
        }
        "drill" => {
            let (l, grip) = (u(0.15, 0.2), u(0.1, 0.14));
            vec![
                (NONE, cuboid([-0.04, -0.03, 0.0], [l, 0.03, 0.06])),
                (
                    HANDLE,
                    cuboid([-0.035, -0.022, -grip], [0.01, 0.022, 0.005]),
                ),
                (PRESS, cuboid([0.01, -0.008, -0.03], [0.022, 0.008, -0.005])),
            ]
        }
        "box" => {
            let (x, y, z) = (u(0.08, 0.2), u(0.06, 0.15), u(0.05, 0.12));
            vec![(
                LIFT,
                cuboid([-x / 2.0, -y / 2.0, 0.0], [x / 2.0, y / 2.0, z]),
            )]
        }
        "lid" => {
            let r = u(0.06, 0.1);
            // Lifted by its knob: the disc is wider than any hand opens.
            vec![
                (NONE, cylinder(r, 0.0, 0.008, s)),
                (LIFT, cylinder(0.012, 0.0, 0.03, s)),
            ]
        }
        other => panic!("no class `{other}` in the built-in knowledge base"),
    };
    let mut whole = Mesh::default();
    for (_, p) in &parts {
        whole.append(p);
    }
    let (lo, hi) = whole.bounds().expect("objects have vertices");
    let shift = [0, 1, 2].map(|k| -(lo[k] + hi[k]) / 2.0);
    for (_, p) in &mut parts {
        p.translate(shift);
    }
    parts
}

fn centre(mesh: &Mesh) -> Vector3<f64> {
    mesh.vertices
        .iter()
        .fold(Vector3::zeros(), |s, v| s + Vector3::from(*v))
        / mesh.vertices.len() as f64
}

/// Where a press pushes `part`: along its thinnest axis, from the side that nothing else of
/// `object` covers (a trigger is pushed from the front, not from the handle behind it), onto
/// the point of the part's surface on that side nearest its centre line (a ring is pressed
/// on its rim, not through its hole). Returns the outward direction and the point.
fn press_side(
    part: &Mesh,
    object: &Mesh,
    extent: &Vector3<f64>,
    from_centre: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    use rand::SeedableRng;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let to_vector = |p: &[f64; 3]| Vector3::new(p[0], p[1], p[2]);
    let on_part: Vec<Vector3<f64>> = volgrasp_geometry::cloud::sample_surface(part, 1024, &mut rng)
        .iter()
        .map(to_vector)
        .collect();
    let elsewhere: Vec<Vector3<f64>> =
        volgrasp_geometry::cloud::sample_surface(object, 4096, &mut rng)
            .iter()
            .map(to_vector)
            .collect();
    let pc = centre(part);
    let thin = extent.imin();
    let covered = |sign: f64| {
        let mut out = Vector3::zeros();
        out[thin] = sign;
        let face = extent[thin] / 2.0 + 0.002;
        elsewhere
            .iter()
            .filter(|p| {
                let d = *p - pc;
                d.dot(&out) > face
                    && (0..3)
                        .filter(|&k| k != thin)
                        .all(|k| d[k].abs() <= extent[k] / 2.0 + 0.01)
            })
            .count()
    };
    // Ties (nothing covers either side) go away from the object's centre, then up.
    let toward = if from_centre[thin].abs() > 1e-3 {
        from_centre[thin].signum()
    } else {
        1.0
    };
    let sign = if covered(-toward) < covered(toward) {
        -toward
    } else {
        toward
    };
    let mut out = Vector3::zeros();
    out[thin] = sign;
    let top = on_part
        .iter()
        .map(|p| (p - pc).dot(&out))
        .fold(f64::NEG_INFINITY, f64::max);
    let point = on_part
        .iter()
        .filter(|p| (*p - pc).dot(&out) >= top - 0.001)
        .min_by(|a, b| {
            let lateral = |p: &Vector3<f64>| {
                let d = p - pc;
                (d - out * d.dot(&out)).norm()
            };
            lateral(a).total_cmp(&lateral(b))
        })
        .copied()
        .unwrap_or(pc + out * top);
    (out, point)
}

/// A grasp on `part` of `object`: the palm faces the part from outside, along the line from
/// the object's centre through the part's (square to a long handle's axis), fingers along
/// the part's longest axis.
/// Returns (palm translation, palm rotation wxyz, 16 joint values, posed proxy hand).
pub fn grasp_on(part: &Mesh, object: &Mesh, label: u8) -> ([f64; 3], [f64; 4], Vec<f64>, Mesh) {
    let (pc, oc) = (centre(part), centre(object));
    let (lo, hi) = part.bounds().unwrap();
    let extent = Vector3::new(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
    let mut out = pc - oc;
    // A long handle is held from its side, not its end: the approach turns square to the
    // handle's axis (from above when the handle points at the object's centre).
    let mut sorted = [extent.x, extent.y, extent.z];
    sorted.sort_by(f64::total_cmp);
    if label == HANDLE && sorted[2] > 2.0 * sorted[1] {
        let mut long = Vector3::zeros();
        long[extent.imax()] = 1.0;
        out -= long * out.dot(&long);
        if out.norm() < 0.01 {
            out = Vector3::z() - long * long.z;
        }
    }
    // Objects stand on a table (z up), so nothing is grasped from below. A wrap goes
    // around the part from the side, along the axis the whole object is narrower in when
    // the part is not off to a side (a pot's handles stick out along the other); other
    // grasps come from above only where the part sits above the object's centre.
    if label != PRESS && (label == WRAP || out.z < 0.0) {
        out.z = 0.0;
    }
    if out.norm() < 0.01 {
        out = match label {
            WRAP => {
                let (lo, hi) = object.bounds().unwrap();
                if hi[1] - lo[1] < hi[0] - lo[0] - 0.005 {
                    Vector3::y()
                } else {
                    Vector3::x()
                }
            }
            _ => Vector3::x(),
        };
    }
    let (out, surface) = if label == PRESS {
        press_side(part, object, &extent, &(pc - oc))
    } else {
        let out = out.normalize();
        let reach = part
            .vertices
            .iter()
            .map(|v| (Vector3::from(*v) - pc).dot(&out))
            .fold(0.0, f64::max);
        (out, pc + out * reach)
    };
    let palm = surface + out * 0.01;
    let approach = -out;
    // Fingers along the part's longest extent, orthogonal to the approach.
    let mut along = Vector3::zeros();
    along[extent.imax()] = 1.0;
    let mut fingers = along - approach * along.dot(&approach);
    if fingers.norm() < 1e-6 {
        fingers = Vector3::z() - approach * approach.z;
        if fingers.norm() < 1e-6 {
            fingers = Vector3::y();
        }
    }
    let fingers = fingers.normalize();
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
        fingers,
        approach.cross(&fingers),
        approach,
    ]));
    let q = UnitQuaternion::from_rotation_matrix(&rotation);
    // Preshape: close more around thin parts; a press extends the index finger.
    let width = extent.iter().cloned().fold(f64::INFINITY, f64::min);
    let close = (1.1 - 6.0 * width).clamp(0.2, 1.1);
    let mut dofs = vec![0.0; 16];
    for finger in 0..5 {
        for joint in 0..3 {
            dofs[finger * 3 + joint] = if label == PRESS && finger == 0 {
                0.1
            } else {
                close * (0.6 + 0.2 * joint as f64)
            };
        }
    }
    dofs[15] = 0.5;
    // A proxy hand (palm and five fingers as boxes), palm face at z = 0 facing +z.
    let mut hand = cuboid([-0.045, -0.04, -0.015], [0.045, 0.04, 0.0]);
    for (k, y) in [-0.03, -0.01, 0.01, 0.03].iter().enumerate() {
        let length = if label == PRESS && k == 1 { 0.09 } else { 0.07 };
        hand.append(&cuboid(
            [0.045, y - 0.008, -0.012],
            [0.045 + length, y + 0.008, 0.0],
        ));
    }
    hand.append(&cuboid([-0.02, 0.04, -0.012], [0.03, 0.1, 0.0]));
    hand.map_vertices(|v| {
        let p = rotation * Vector3::from(v) + palm;
        [p.x, p.y, p.z]
    });
    ([palm.x, palm.y, palm.z], [q.w, q.i, q.j, q.k], dofs, hand)
}

/// The interactions of object `id` of `class`: one per affordance its parts carry.
pub fn interactions(class: &str, id: &str, parts: &[(u8, Mesh)]) -> Vec<Interaction> {
    let mut object = Mesh::default();
    let mut labels = Vec::new();
    for (label, p) in parts {
        object.append(p);
        labels.extend(std::iter::repeat_n(*label, p.vertices.len()));
    }
    let mut present: Vec<u8> = parts
        .iter()
        .map(|(l, _)| *l)
        .filter(|&l| l != NONE)
        .collect();
    present.sort();
    present.dedup();
    present
        .into_iter()
        .map(|label| {
            // Grasp the largest part with this label.
            let part = parts
                .iter()
                .filter(|(l, _)| *l == label)
                .map(|(_, p)| p)
                .max_by(|a, b| a.area().total_cmp(&b.area()))
                .unwrap();
            let (palm_translation, palm_rotation, dofs, hand) = grasp_on(part, &object, label);
            Interaction {
                class_name: class.into(),
                object_id: id.into(),
                affordance: label_name(label).unwrap().into(),
                object: object.clone(),
                labels: labels.clone(),
                hand,
                dofs,
                palm_translation,
                palm_rotation,
            }
        })
        .collect()
}

/// Writes `per_class` objects of each class to `root/AffordPose/...`, one file per
/// interaction; `rng(class, k)` gives each object its own random stream.
pub fn write(
    root: &Path,
    per_class: usize,
    segments: usize,
    rng: impl Fn(&str) -> ChaCha8Rng,
) -> std::io::Result<()> {
    for class in CLASSES {
        for k in 0..per_class {
            let id = format!("{class}_{k:02}");
            let parts = build(class, &mut rng(&id), segments);
            for i in interactions(class, &id, &parts) {
                let dir = root
                    .join("AffordPose")
                    .join(class)
                    .join(&id)
                    .join(format!("{id}_{}", i.affordance));
                std::fs::create_dir_all(&dir)?;
                std::fs::write(dir.join("1.json"), to_json(&i))?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_class_is_closed_and_written_in_the_layout_the_loader_reads() {
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), 2, 16, |id| {
            ChaCha8Rng::seed_from_u64(id.len() as u64)
        })
        .unwrap();
        let dataset = crate::affordpose::load(dir.path(), true).unwrap();
        let classes: std::collections::BTreeSet<_> = dataset
            .interactions
            .iter()
            .map(|i| i.class_name.as_str())
            .collect();
        assert_eq!(classes.len(), CLASSES.len());
        for i in &dataset.interactions {
            assert_eq!(i.object.boundary_edges(), 0, "{} is open", i.object_id);
            assert_eq!(i.dofs.len(), 16);
            // The palm is outside the object but within reach of it.
            let (lo, hi) = i.object.bounds().unwrap();
            let d: f64 = (0..3)
                .map(|k| {
                    (lo[k] - i.palm_translation[k])
                        .max(i.palm_translation[k] - hi[k])
                        .max(0.0)
                        .powi(2)
                })
                .sum::<f64>()
                .sqrt();
            assert!(
                d < 0.05,
                "{} {}: palm {d} m from the object",
                i.object_id,
                i.affordance
            );
        }
        let bottle = dataset
            .interactions
            .iter()
            .find(|i| i.class_name == "bottle")
            .unwrap();
        assert_eq!(
            bottle.parts().keys().copied().collect::<Vec<_>>(),
            vec![5, 6]
        );
    }
}
