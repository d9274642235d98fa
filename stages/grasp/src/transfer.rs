//! From a knowledge-base grasp (a human hand: palm pose and the 16 joint values of the
//! GraspIt port of MANO) to an SDH grasp, and the random grasp that is the floor.
//!
//! The mapping, and what it loses:
//!
//! - **Palm.** The knowledge base's palm frame has the palm's face at z = 0 facing +z (the
//!   approach) and the fingers along +x. The SDH's palm keeps the position and the approach
//!   and is turned 90° about it, so that its fingers close across the direction the human
//!   fingers lie along: the built-in knowledge base lays them along the part's long axis,
//!   and the SDH's thumb and fingers then close around that axis, as a hand's fingers curl
//!   around a handle. AffordPose's own wrist frame was not checked against this convention.
//! - **Fingers.** SDH finger 1 takes the index finger's two flexions (dofs 1, 2); finger 2
//!   the mean of the middle, ring and little fingers' (4, 7, 10 and 5, 8, 11); the thumb its
//!   last two flexions (14, 15). The knuckles take the spread between index and little
//!   finger (|dof 0 − dof 9|), clamped to 0…90°. Lost: four fingers become two, abduction
//!   and the thumb's opposition (12, 13) have no SDH joint, and the human hand's size and
//!   finger lengths (the SDH is larger) are not matched, so a grasp that is tight for a human
//!   hand may close on air or collide for the SDH. PPO refinement (`grasp.train`) exists to
//!   recover that.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::hand::{JOINT_LIMITS, Joints, clamp_to_limits};
use crate::trial::Grasp;

/// The SDH grasp for a knowledge-base palm pose (row-major 4×4, object frame) and its 16
/// joint values. `None` when the joint values are fewer than 16 or not finite.
pub fn from_knowledge_base(palm: &[f64], dofs: &[f64]) -> Option<Grasp> {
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
    let mean = |i: [usize; 3]| i.iter().map(|&k| dofs[k]).sum::<f64>() / 3.0;
    let spread = (dofs[0] - dofs[9]).abs();
    let joints = [
        spread,
        dofs[1],
        dofs[2],
        spread,
        mean([4, 7, 10]),
        mean([5, 8, 11]),
        dofs[14],
        dofs[15],
    ];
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
    fn the_palm_keeps_its_position_and_approach_and_turns_about_it() {
        // A palm at (1, 2, 3) approaching along −z (turned 180° about x).
        let palm = [
            1.0, 0.0, 0.0, 1.0, //
            0.0, -1.0, 0.0, 2.0, //
            0.0, 0.0, -1.0, 3.0, //
            0.0, 0.0, 0.0, 1.0,
        ];
        let mut dofs = vec![0.0; 16];
        dofs[1] = 0.4;
        dofs[4] = 0.3;
        dofs[7] = 0.6;
        dofs[10] = 0.9;
        dofs[9] = 0.2;
        let g = from_knowledge_base(&palm, &dofs).unwrap();
        assert_eq!([g.palm[3], g.palm[7], g.palm[11]], [1.0, 2.0, 3.0]);
        assert_eq!([g.palm[2], g.palm[6], g.palm[10]], [0.0, 0.0, -1.0]);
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
        assert!(from_knowledge_base(&palm, &dofs[..15]).is_none());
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
