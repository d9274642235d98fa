//! Grasp execution: the Schunk Dexterous Hand in a rapier3d simulation ([`hand`]), one
//! trial of a grasp on a true object mesh with the test of each task ([`trial`]), the
//! transfer of a knowledge-base grasp to the SDH ([`transfer`]), PPO refinement of
//! retrieved grasps (`grasp.train`, [`refine`]), and the `grasp.eval` stage that scores
//! methods by success rate ([`eval`]).
//!
//! Trials run on one thread with rapier's enhanced determinism, so the same object,
//! grasp, task and seed give the same outcome on any machine and with any number of jobs.

pub mod eval;
pub mod export;
pub mod hand;
pub mod refine;
pub mod transfer;
pub mod trial;

pub use eval::GraspEval;
pub use hand::{HandParams, JOINT_LIMITS, JOINT_NAMES, Joints};
pub use refine::GraspTrain;
pub use trial::{Grasp, Outcome, SimObject, Task, TrialParams, trial};

#[cfg(test)]
mod tests {
    use super::*;
    use volgrasp_geometry::shapes;

    const KNUCKLE_60: f64 = std::f64::consts::FRAC_PI_3;

    /// A palm facing down (palm +z = world −z) with its origin at `(x, y, z)` of the object.
    fn from_above(x: f64, y: f64, z: f64) -> [f64; 16] {
        [
            1.0, 0.0, 0.0, x, //
            0.0, -1.0, 0.0, y, //
            0.0, 0.0, -1.0, z, //
            0.0, 0.0, 0.0, 1.0,
        ]
    }

    /// Fingers spread at 120° (knuckles at 60°) and closed by `flex` at every joint.
    fn three_jaw(flex: f64) -> Joints {
        [KNUCKLE_60, flex, flex, KNUCKLE_60, flex, flex, flex, flex]
    }

    fn cylinder() -> volgrasp_geometry::Mesh {
        shapes::cylinder(0.025, 0.0, 0.2, 32)
    }

    /// Points on the cylinder's side above `z`.
    fn side_above(z: f64) -> Vec<[f64; 3]> {
        (0..40)
            .flat_map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 40.0;
                (0..20).map(move |j| {
                    let h = z + (0.2 - z) * j as f64 / 19.0;
                    [0.025 * a.cos(), 0.025 * a.sin(), h]
                })
            })
            .collect()
    }

    fn wrap_around_the_top(dx: f64) -> Grasp {
        Grasp {
            palm: from_above(dx, 0.0, 0.21),
            joints: three_jaw(0.3),
        }
    }

    fn run(object: &SimObject, grasp: &Grasp, task: Task) -> Outcome {
        trial(object, grasp, task, &TrialParams::default(), 7).unwrap()
    }

    #[test]
    fn a_wrap_around_a_cylinder_lifts_it_and_a_grasp_10_cm_off_does_not() {
        let params = TrialParams::default();
        let object = SimObject::new(
            "cylinder",
            &cylinder(),
            side_above(0.0),
            params.density_kg_m3,
        )
        .unwrap();
        for task in [Task::Lift, Task::HandleGrasp, Task::WrapGrasp] {
            let good = run(&object, &wrap_around_the_top(0.0), task);
            assert!(good.success, "{task:?}: {good:?}");
            assert!(good.slip_m < 0.01, "{good:?}");
            let off = run(&object, &wrap_around_the_top(0.1), task);
            assert!(!off.success, "{task:?} 10 cm off: {off:?}");
            assert!(off.slip_m > params.slip_m, "{off:?}");
        }
    }

    #[test]
    fn fingers_aimed_short_of_the_object_close_on_until_they_touch() {
        // From 5 cm above the top, fingers aimed 0.1 rad open stand clear of the 5 cm
        // cylinder: only closing until contact grips it (a wrap, not a pinch, and without
        // the guarded reach, which would bring the palm down to the top).
        let params = TrialParams {
            guarded_reach_m: 0.0,
            pinch_cone_deg: 0.0,
            ..TrialParams::default()
        };
        let object =
            SimObject::new("cylinder", &cylinder(), Vec::new(), params.density_kg_m3).unwrap();
        let short = Grasp {
            palm: from_above(0.0, 0.0, 0.25),
            joints: three_jaw(-0.1),
        };
        let stopping = TrialParams {
            wrap_speed_rad_s: 0.0,
            ..params.clone()
        };
        for seed in 0..5 {
            let closing = trial(&object, &short, Task::Lift, &params, seed).unwrap();
            assert!(closing.success, "seed {seed}: {closing:?}");
            assert!(closing.fingers_touching.iter().all(|&t| t), "{closing:?}");
            let stopped = trial(&object, &short, Task::Lift, &stopping, seed).unwrap();
            assert!(!stopped.success, "seed {seed}: {stopped:?}");
        }
    }

    #[test]
    fn a_palm_planned_short_of_the_object_reaches_on_until_the_hand_touches_it() {
        // Wraps from above (pinching off), planned higher and higher over the cylinder.
        let params = TrialParams {
            guarded_reach_m: 0.1,
            pinch_cone_deg: 0.0,
            ..TrialParams::default()
        };
        let object =
            SimObject::new("cylinder", &cylinder(), Vec::new(), params.density_kg_m3).unwrap();
        // How far past the planned pose the palm stopped.
        let reach = |lift: f64, params: &TrialParams| {
            let mut grasp = wrap_around_the_top(0.0);
            grasp.palm[11] += lift;
            let mut scene = trial::Scene::new(&object, &grasp, Task::Lift, params, 0).unwrap();
            let (.., offset) = scene.grip();
            offset.z as f64 - params.approach_m
        };
        // Planned where the fingers already touch: it stops there.
        assert!(reach(0.0, &params).abs() < 1e-6);
        // 30 cm above the top, nothing is within reach: it goes the whole way.
        assert!((reach(0.3, &params) - 0.1).abs() < 1e-6);
        // 6 cm higher, it stops partway down, where the hand meets the top.
        let partway = reach(0.06, &params);
        assert!(partway > 0.02 && partway < 0.09, "{partway}");
        let stopping = TrialParams {
            guarded_reach_m: 0.0,
            ..params.clone()
        };
        assert!(reach(0.06, &stopping).abs() < 1e-6);
    }

    #[test]
    fn a_grasp_from_above_pinches_a_flat_bar_off_the_table() {
        // A 2 cm wide, 1.4 cm tall bar lying on the table, approached from above as the
        // transfer makes a pinch: parallel fingers close on it and lift it; aimed 10 cm off,
        // they close on the table.
        let params = TrialParams::default();
        let bar = shapes::cuboid([-0.01, -0.06, 0.0], [0.01, 0.06, 0.014]);
        let object = SimObject::new("bar", &bar, Vec::new(), params.density_kg_m3).unwrap();
        let pinch = |dy: f64| Grasp {
            palm: from_above(dy, 0.0, 0.114),
            joints: [0.0, 0.6, -0.6, 0.0, 0.6, -0.6, 0.6, -0.6],
        };
        assert_eq!(
            trial::Closing::of(Task::Lift, pinch(0.0).palm[10], &params),
            trial::Closing::Pinch
        );
        for seed in 0..3 {
            let held = trial(&object, &pinch(0.0), Task::Lift, &params, seed).unwrap();
            assert!(held.success, "seed {seed}: {held:?}");
            let off = trial(&object, &pinch(0.1), Task::Lift, &params, seed).unwrap();
            assert!(!off.success, "seed {seed}: {off:?}");
        }
    }

    #[test]
    fn the_wrap_holds_under_the_perturbations_of_most_seeds() {
        let params = TrialParams::default();
        let object =
            SimObject::new("cylinder", &cylinder(), Vec::new(), params.density_kg_m3).unwrap();
        let grasp = wrap_around_the_top(0.0);
        let held = (0..10)
            .filter(|&seed| {
                trial(&object, &grasp, Task::Lift, &params, seed)
                    .unwrap()
                    .success
            })
            .count();
        assert!(held >= 9, "held in {held} of 10 seeds");
    }

    #[test]
    fn a_grip_off_the_labelled_part_fails_the_affordance_tests_but_lifts() {
        let params = TrialParams::default();
        // The fingertips hold the cylinder low; the labelled part is its top, out of reach.
        let top = side_above(0.16);
        let object = SimObject::new("cylinder", &cylinder(), top, params.density_kg_m3).unwrap();
        let grasp = wrap_around_the_top(0.0);
        assert!(run(&object, &grasp, Task::Lift).success);
        for task in [Task::HandleGrasp, Task::WrapGrasp] {
            let outcome = run(&object, &grasp, task);
            assert!(
                !outcome.success && outcome.reason.contains("labelled part"),
                "{outcome:?}"
            );
        }
    }

    #[test]
    fn fingertips_press_a_box_and_a_press_10_cm_off_touches_nothing() {
        let params = TrialParams::default();
        let box_mesh = shapes::cuboid([-0.04, -0.04, 0.0], [0.04, 0.04, 0.06]);
        let object = SimObject::new("box", &box_mesh, Vec::new(), params.density_kg_m3).unwrap();
        // Straight fingers whose tips reach the lid when the palm is at the grasp pose.
        let reach = params.hand.base_height_m
            + params.hand.proximal_m
            + params.hand.distal_m
            + params.hand.finger_radius_m;
        let straight = Grasp {
            palm: from_above(0.0, 0.0, 0.06 + reach),
            joints: [0.0; 8],
        };
        let good = run(&object, &straight, Task::Press);
        assert!(good.success, "{good:?}");
        let mut off = straight.clone();
        off.palm[3] += 0.1;
        let bad = run(&object, &off, Task::Press);
        assert!(!bad.success && bad.press_force_n < 0.5, "{bad:?}");
    }

    #[test]
    fn the_same_seed_gives_the_same_outcome() {
        let params = TrialParams::default();
        let object =
            SimObject::new("cylinder", &cylinder(), Vec::new(), params.density_kg_m3).unwrap();
        let grasp = wrap_around_the_top(0.005);
        let a = trial(&object, &grasp, Task::Lift, &params, 3).unwrap();
        let b = trial(&object, &grasp, Task::Lift, &params, 3).unwrap();
        assert_eq!(a, b);
        // Run on another thread too: outcomes do not depend on where they run.
        let c = std::thread::scope(|s| {
            s.spawn(|| trial(&object, &grasp, Task::Lift, &params, 3).unwrap())
                .join()
                .unwrap()
        });
        assert_eq!(a, c);
    }

    #[test]
    fn the_posed_surface_reaches_as_far_as_the_fingers_do() {
        let p = HandParams::default();
        let identity = [
            1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let straight = hand::posed_surface(&p, &identity, &[0.0; 8]);
        let (_, hi) = straight.bounds().unwrap();
        let reach = p.base_height_m + p.proximal_m + p.distal_m;
        assert!((hi[2] - reach).abs() < 1e-4, "{} vs {reach}", hi[2]);
        // Flexed 90° at the proximal joints, the fingers lie flat over the palm.
        let flexed = hand::posed_surface(&p, &identity, &[0.0, 1.6, 0.0, 0.0, 1.6, 0.0, 1.6, 0.0]);
        let (_, hi) = flexed.bounds().unwrap();
        assert!(
            hi[2] < p.base_height_m + p.finger_radius_m + 1e-3,
            "{}",
            hi[2]
        );
    }

    #[test]
    fn bad_objects_and_grasps_get_clear_errors() {
        let params = TrialParams::default();
        let empty = volgrasp_geometry::Mesh::default();
        let err = SimObject::new("ghost", &empty, Vec::new(), 500.0)
            .err()
            .unwrap();
        assert!(
            err.contains("`ghost`") && err.contains("no triangles"),
            "{err}"
        );
        let flat = shapes::cuboid([0.0, 0.0, 0.0], [0.1, 0.1, 0.0]);
        let err = SimObject::new("sheet", &flat, Vec::new(), 500.0)
            .err()
            .unwrap();
        assert!(
            err.contains("`sheet`") && err.contains("no volume"),
            "{err}"
        );
        let object = SimObject::new("cylinder", &cylinder(), Vec::new(), 500.0).unwrap();
        let mut nan = wrap_around_the_top(0.0);
        nan.palm[3] = f64::NAN;
        let err = trial(&object, &nan, Task::Lift, &params, 0).unwrap_err();
        assert!(err.contains("non-finite"), "{err}");
        let slow = TrialParams {
            dt_s: 0.0,
            ..params
        };
        let err = trial(&object, &wrap_around_the_top(0.0), Task::Lift, &slow, 0).unwrap_err();
        assert!(err.contains("dt_s"), "{err}");
    }
}
