//! The built-in knowledge base's own grasps tried on their own objects: how often each
//! class and task succeeds, and why it fails. This is the ceiling every retrieval method
//! sees, so it says what the hand, the transfer and the tests allow. Its objects come from
//! seeds of their own, not those of any pipeline's knowledge base, so tuning the hand on
//! them never looks at a pipeline's test objects.
//!
//! cargo run --release -p volgrasp-grasp --example kb_grasps [OBJECTS_PER_CLASS] [TRIALS] [STANDOFF_M] [GUARDED_REACH_M]

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use volgrasp_affordance::household;
use volgrasp_geometry::camera::pose_matrix;
use volgrasp_geometry::cloud::sample_surface;
use volgrasp_grasp::transfer::{TransferParams, from_knowledge_base};
use volgrasp_grasp::{SimObject, Task, TrialParams, trial};

fn main() {
    let mut args = std::env::args().skip(1).map(|a| {
        a.parse::<f64>()
            .expect("numbers: OBJECTS_PER_CLASS TRIALS [STANDOFF_M] [GUARDED_REACH_M]")
    });
    let per_class = args.next().unwrap_or(2.0) as usize;
    let trials = args.next().unwrap_or(5.0) as u64;
    let mut transfer = TransferParams::default();
    if let Some(standoff) = args.next() {
        transfer.standoff_m = standoff;
    }
    let mut params = TrialParams::default();
    if let Some(reach) = args.next() {
        params.guarded_reach_m = reach;
    }
    let mut tally: BTreeMap<(String, String), (usize, usize, BTreeMap<String, usize>)> =
        BTreeMap::new();
    for class in household::CLASSES {
        for k in 0..per_class {
            let id = format!("{class}_{k:02}");
            let mut rng = ChaCha8Rng::seed_from_u64(k as u64 * 1000 + class.len() as u64);
            let parts = household::build(class, &mut rng, 32);
            for i in household::interactions(class, &id, &parts) {
                let Some(task) =
                    volgrasp_affordance::task_of(&i.affordance).and_then(Task::from_name)
                else {
                    continue;
                };
                let part_mesh = i.parts().remove(&label_of(&i.affordance)).unwrap();
                let part = if task == Task::Lift {
                    Vec::new()
                } else {
                    sample_surface(&part_mesh, 512, &mut rng)
                };
                let object = SimObject::new(&id, &i.object, part, params.density_kg_m3).unwrap();
                let [w, x, y, z] = i.palm_rotation;
                let palm = pose_matrix(&Isometry3::from_parts(
                    Translation3::from(i.palm_translation),
                    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
                ));
                let grasp = from_knowledge_base(&palm, &i.dofs, task, &transfer, &params).unwrap();
                let entry = tally
                    .entry((class.to_string(), task.name().to_string()))
                    .or_default();
                for seed in 0..trials {
                    let o = trial(&object, &grasp, task, &params, seed).unwrap();
                    entry.1 += 1;
                    if o.success {
                        entry.0 += 1;
                    } else {
                        let reason: String = o
                            .reason
                            .chars()
                            .map(|c| {
                                if c.is_ascii_digit() || c == '.' {
                                    '#'
                                } else {
                                    c
                                }
                            })
                            .collect();
                        *entry.2.entry(reason).or_default() += 1;
                    }
                }
            }
        }
    }
    let (mut all, mut n) = (0, 0);
    for ((class, task), (ok, total, why)) in &tally {
        println!("{class:9} {task:13} {ok:3}/{total:3}  {why:?}");
        all += ok;
        n += total;
    }
    println!("all {all}/{n} = {:.1} %", 100.0 * all as f64 / n as f64);
}

fn label_of(affordance: &str) -> u8 {
    match affordance {
        "Handle-grasp" => 1,
        "Press" => 3,
        "Lift" => 4,
        "Wrap-grasp" => 5,
        other => panic!("{other}"),
    }
}
