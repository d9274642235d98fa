//! From a knowledge-base grasp (a human hand: palm pose and the 16 joint values of the
//! GraspIt port of MANO) to an SDH grasp, and the random grasp that is the floor.
//!
//! The mapping, and what it loses:
//!
//! - **Palm.** The knowledge base's palm frame has the palm's face at z = 0 facing +z (the
//!   approach) and the fingers along +x. The SDH's palm keeps the approach and is turned 90°
//!   about it, so that its fingers close across the direction the human fingers lie along:
//!   the built-in knowledge base lays them along the part's long axis, and the SDH's thumb
//!   and fingers then close around that axis, as a hand's fingers curl around a handle.
//!   AffordPose's own wrist frame was not checked against this convention.
//! - **Standoff.** A human palm grasps close to the part; the SDH's fingers stand 17 mm
//!   above its palm and are 155 mm long, so closing there they would push the object
//!   away. Its palm stands `standoff_m` (default 9 cm) further back along the approach,
//!   where the fingers, opened wide as the trial pre-shapes them, close around a large
//!   part; for a smaller one the trial's guarded reach (`guarded_reach_m`) moves the palm
//!   on until the hand touches it.
//! - **Fingers.** SDH finger 1 takes the index finger's two flexions (dofs 1, 2); finger 2
//!   the mean of the middle, ring and little fingers' (4, 7, 10 and 5, 8, 11); the thumb its
//!   last two flexions (14, 15). The knuckles take the spread between index and little
//!   finger (|dof 0 − dof 9|), clamped to 0…90°. In the trial the fingers then close until
//!   they touch, so these targets are where closing starts from, not where it ends.
//! - **Pinch.** A grasp from above (its approach within `pinch_cone_deg` of straight
//!   down) becomes a parallel pinch: every finger's proximal flex 0.6 rad and its distal
//!   −0.6, so the tips stay upright and slide inward along the table; the trial closes it
//!   as a pinch ([`crate::trial::Closing::Pinch`]). A human hand picks a knife off a table
//!   with its fingertips; the SDH's flexions, copied, would curl its fingers over the
//!   handle.
//! - **Press.** A press is a fingertip on the part, not a grip: SDH finger 1 is held
//!   straight with its tip where the human palm's approach meets the part (1 cm ahead of
//!   the palm, where the knowledge base places it), the other fingers curled out of the way.
//! - **Lost.** Four fingers become two; abduction and the thumb's opposition (12, 13) have
//!   no SDH joint; the human hand's size and finger lengths are not matched (the SDH is
//!   larger), and one standoff serves every object size, so a grasp that is tight for a
//!   human hand may close on air or collide for the SDH. PPO refinement (`grasp.train`)
//!   exists to recover that.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use serde::{Deserialize, Serialize};

use crate::hand::{JOINT_LIMITS, Joints, clamp_to_limits};
use crate::trial::{Closing, Grasp, Task, TrialParams};

/// How a knowledge-base grasp becomes an SDH grasp (see the module doc).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TransferParams {
    /// How much further back along the approach than the human palm the SDH's palm stands,
    /// in metres (default 0.09; the trial's guarded reach brings it up to 6 cm closer where
    /// it touches nothing).
    pub standoff_m: f64,
    /// Where a press's fingertip goes: this far ahead of the human palm along its approach
    /// (default 0.01, where the built-in knowledge base has the part's surface).
    pub press_reach_m: f64,
}

impl Default for TransferParams {
    fn default() -> Self {
        TransferParams {
            standoff_m: 0.09,
            press_reach_m: 0.01,
        }
    }
}

impl TransferParams {
    pub fn check(&self) -> Result<(), String> {
        for (name, value) in [
            ("standoff_m", self.standoff_m),
            ("press_reach_m", self.press_reach_m),
        ] {
            if !(value.is_finite() && value.abs() <= 0.5) {
                return Err(format!(
                    "transfer param `{name}` = {value} must be a distance within ±0.5 m"
                ));
            }
        }
        Ok(())
    }
}

/// Finger 1 straight, finger 2 and the thumb curled: the posture of a press.
const PRESS_JOINTS: Joints = [0.0, 0.0, 0.0, 0.0, 1.5, 1.5, 1.5, 1.5];

/// Each finger's proximal and distal flex when it pinches from above: the distal undoes the
/// proximal, so the tips stay upright and low while they close.
const PINCH_FLEX: [f64; 2] = [0.6, -0.6];

/// The SDH grasp of `task` for a knowledge-base palm pose (row-major 4×4, object frame) and
/// its 16 joint values. `None` when the joint values are fewer than 16 or not finite.
pub fn from_knowledge_base(
    palm: &[f64],
    dofs: &[f64],
    task: Task,
    transfer: &TransferParams,
    trial: &TrialParams,
) -> Option<Grasp> {
    if palm.len() != 16 || dofs.len() < 16 || palm.iter().chain(dofs).any(|x| !x.is_finite()) {
        return None;
    }
    // Columns of the rotation: the SDH's x is the human palm's y, its y the human's −x.
    let mut sdh = [0.0; 16];
    for row in 0..3 {
        sdh[row * 4] = palm[row * 4 + 1];
        sdh[row * 4 + 1] = -palm[row * 4];
        sdh[row * 4 + 2] = palm[row * 4 + 2];
        sdh[row * 4 + 3] = palm[row * 4 + 3];
    }
    sdh[15] = 1.0;
    let rotation = sdh;
    let axis = |row: usize, column: usize| rotation[row * 4 + column];
    let joints = if task == Task::Press {
        // The palm goes back by the straight fingertip's offset, so the tip lands on the part.
        let tip = trial.hand.straight_fingertip(0);
        for row in 0..3 {
            let tip_in_object: f64 = (0..3).map(|k| axis(row, k) * tip[k]).sum();
            sdh[row * 4 + 3] += transfer.press_reach_m * axis(row, 2) - tip_in_object;
        }
        PRESS_JOINTS
    } else {
        for row in 0..3 {
            sdh[row * 4 + 3] -= transfer.standoff_m * axis(row, 2);
        }
        let mean = |i: [usize; 3]| i.iter().map(|&k| dofs[k]).sum::<f64>() / 3.0;
        let spread = (dofs[0] - dofs[9]).abs();
        if Closing::of(task, axis(2, 2), trial) == Closing::Pinch {
            let [p, d] = PINCH_FLEX;
            [spread, p, d, spread, p, d, p, d]
        } else {
            [
                spread,
                dofs[1],
                dofs[2],
                spread,
                mean([4, 7, 10]),
                mean([5, 8, 11]),
                dofs[14],
                dofs[15],
            ]
        }
    };
    Some(Grasp {
        palm: sdh,
        joints: clamp_to_limits(&joints),
    })
}

/// A random grasp around `centre`: the palm moved by up to `region_m` along each axis
/// (the paper's ±3 cm) and every joint uniform within its limits.
pub fn random_near(centre: &Grasp, region_m: f64, rng: &mut ChaCha8Rng) -> Grasp {
    let mut palm = centre.palm;
    for row in 0..3 {
        palm[row * 4 + 3] += rng.random_range(-region_m..=region_m);
    }
    let joints: Joints =
        std::array::from_fn(|i| rng.random_range(JOINT_LIMITS[i][0]..=JOINT_LIMITS[i][1]));
    Grasp { palm, joints }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn the_palm_keeps_its_approach_turns_about_it_and_stands_back() {
        // A palm at (1, 2, 3) approaching along −y (turned 90° about x).
        let palm = [
            1.0, 0.0, 0.0, 1.0, //
            0.0, 0.0, -1.0, 2.0, //
            0.0, 1.0, 0.0, 3.0, //
            0.0, 0.0, 0.0, 1.0,
        ];
        let mut dofs = vec![0.0; 16];
        dofs[1] = 0.4;
        dofs[4] = 0.3;
        dofs[7] = 0.6;
        dofs[10] = 0.9;
        dofs[9] = 0.2;
        let (transfer, trial) = (TransferParams::default(), TrialParams::default());
        let g = from_knowledge_base(&palm, &dofs, Task::Lift, &transfer, &trial).unwrap();
        // 9 cm further back along the approach (−y).
        assert_eq!([g.palm[3], g.palm[11]], [1.0, 3.0]);
        assert!((g.palm[7] - 2.09).abs() < 1e-12);
        assert_eq!([g.palm[2], g.palm[6], g.palm[10]], [0.0, -1.0, 0.0]);
        // Still a rotation: x × y = z.
        let col = |c: usize| [g.palm[c], g.palm[4 + c], g.palm[8 + c]];
        let (x, y, z) = (col(0), col(1), col(2));
        let cross = [
            x[1] * y[2] - x[2] * y[1],
            x[2] * y[0] - x[0] * y[2],
            x[0] * y[1] - x[1] * y[0],
        ];
        assert_eq!(cross, z);
        assert!((g.joints[0] - 0.2).abs() < 1e-12 && g.joints[0] == g.joints[3]);
        assert_eq!(g.joints[1], 0.4);
        assert!((g.joints[4] - 0.6).abs() < 1e-12);
        assert!(from_knowledge_base(&palm, &dofs[..15], Task::Lift, &transfer, &trial).is_none());

        // The same palm turned to approach from above pinches with parallel fingers.
        let from_above = [
            1.0, 0.0, 0.0, 1.0, //
            0.0, -1.0, 0.0, 2.0, //
            0.0, 0.0, -1.0, 3.0, //
            0.0, 0.0, 0.0, 1.0,
        ];
        let g = from_knowledge_base(&from_above, &dofs, Task::Lift, &transfer, &trial).unwrap();
        assert!((g.palm[11] - 3.09).abs() < 1e-12);
        let [p, d] = PINCH_FLEX;
        assert_eq!(g.joints[1..], [p, d, g.joints[0], p, d, p, d]);
    }

    #[test]
    fn a_press_puts_the_straight_fingertip_where_the_approach_meets_the_part() {
        let palm = [
            1.0, 0.0, 0.0, 0.1, //
            0.0, 1.0, 0.0, 0.2, //
            0.0, 0.0, 1.0, 0.3, //
            0.0, 0.0, 0.0, 1.0,
        ];
        let (transfer, trial) = (TransferParams::default(), TrialParams::default());
        let g = from_knowledge_base(&palm, &[0.5; 16], Task::Press, &transfer, &trial).unwrap();
        assert_eq!(g.joints, PRESS_JOINTS);
        let tip = trial.hand.straight_fingertip(0);
        let tip_in_object: Vec<f64> = (0..3)
            .map(|row| {
                g.palm[row * 4 + 3] + (0..3).map(|k| g.palm[row * 4 + k] * tip[k]).sum::<f64>()
            })
            .collect();
        for (got, want) in tip_in_object.iter().zip([0.1, 0.2, 0.31]) {
            assert!((got - want).abs() < 1e-12, "{tip_in_object:?}");
        }
    }

    #[test]
    fn random_grasps_stay_in_the_region_and_the_limits() {
        let centre = Grasp {
            palm: [
                1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.5, 0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 1.0,
            ],
            joints: [0.0; 8],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..100 {
            let g = random_near(&centre, 0.03, &mut rng);
            for k in [3, 7, 11] {
                assert!((g.palm[k] - 0.5).abs() <= 0.03);
            }
            for (j, l) in g.joints.iter().zip(JOINT_LIMITS) {
                assert!(*j >= l[0] && *j <= l[1]);
            }
        }
    }
}
