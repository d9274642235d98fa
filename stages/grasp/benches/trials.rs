//! Grasp trials per CPU-second: the wrap around a cylinder of the crate's tests (a lift
//! trial: settle, approach, close, lift 15 cm, hold 1 s at 240 Hz), on one thread.
//! `bench/grasp_mujoco.py` runs the same scene, phases and step in MuJoCo.
//!
//! cargo bench -p volgrasp-grasp

use std::time::Instant;

use volgrasp_geometry::shapes;
use volgrasp_grasp::{Grasp, SimObject, Task, TrialParams, trial};

fn main() {
    // `cargo test --all-targets` runs benches once without `--bench`: skip the timing then.
    if !std::env::args().any(|a| a == "--bench") {
        println!("benchmark skipped (run it with cargo bench)");
        return;
    }
    // The MuJoCo script runs the wrap's phases: no pinch from above, no guarded reach (the
    // fingers touch at the grasp pose, so it would not move anyway).
    let params = TrialParams {
        pinch_cone_deg: 0.0,
        guarded_reach_m: 0.0,
        ..TrialParams::default()
    };
    let decomposition = Instant::now();
    let object = SimObject::new(
        "cylinder",
        &shapes::cylinder(0.025, 0.0, 0.2, 32),
        Vec::new(),
        params.density_kg_m3,
    )
    .unwrap();
    let decomposition = decomposition.elapsed().as_secs_f64();
    let k = std::f64::consts::FRAC_PI_3;
    let grasp = Grasp {
        palm: [
            1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.21, 0.0, 0.0, 0.0, 1.0,
        ],
        joints: [k, 0.3, 0.3, k, 0.3, 0.3, 0.3, 0.3],
    };
    let trials = 40;
    let started = Instant::now();
    let (mut steps, mut held) = (0, 0);
    for seed in 0..trials {
        let outcome = trial(&object, &grasp, Task::Lift, &params, seed).unwrap();
        steps += outcome.steps;
        held += outcome.success as u32;
    }
    let seconds = started.elapsed().as_secs_f64();
    println!(
        "rapier3d: {trials} lift trials in {seconds:.2} s: {:.1} trials/s, {:.0} steps/s, {held} held; convex decomposition {:.3} s (once per object)",
        trials as f64 / seconds,
        steps as f64 / seconds,
        decomposition
    );
}
