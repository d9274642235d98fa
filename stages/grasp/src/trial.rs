//! One grasp trial: an object on a table, the hand brought to a grasp pose along its
//! approach, the fingers closed, and the task's test.
//!
//! The world is the TRUE object (its mesh, decomposed into convex parts), not a
//! reconstruction: a grasp planned on a reconstruction succeeds only if it holds the real
//! thing. z is up, metres, gravity 9.81 m/s². The object stands with its lowest point on the
//! table and its bounding box centred above the origin, then is perturbed by the trial's
//! seed (a yaw about the vertical and a horizontal shift); the hand executes the grasp
//! planned for the unperturbed object, so a trial tests how robust the grasp is.
//!
//! Phases: settle (the object comes to rest, the hand opens at the pre-grasp pose,
//! `approach_m` back along its approach), approach (the palm moves to the grasp pose, and
//! on until the hand touches the object, at most `guarded_reach_m` further),
//! close (each flex joint from the pre-shape to its target; then, except for a press, each
//! joint whose phalanges touch nothing closes on until they touch the object, as a hand
//! with tactile pads does, and holds `squeeze_rad` past where they touched; then a short
//! hold), then the task's test. A grasp whose approach points down within
//! `pinch_cone_deg` of the vertical is a pinch from above instead (see [`Closing`]).
//! The tests:
//!
//! - `lift`: the palm rises `lift_m` in `lift_s` and holds still for `hold_s`. Success if the
//!   object's centre has stayed within `slip_m` of where it was in the palm's frame when
//!   the fingers had closed.
//! - `handle_grasp`: the lift test, and at least `on_part_fraction` of the hand's contact
//!   force on the object (at the end of closing) lies on the labelled part.
//! - `wrap_grasp`: the handle test, and all three fingers touch the object at the end of
//!   the hold.
//! - `press`: the palm pushes `press_depth_m` further along its approach in `press_s`.
//!   Success if some fingertip (distal phalanx) pushes the labelled part with a normal
//!   force of at least `press_force_n` at some step, and the object's centre has slid less
//!   than `press_slide_m` from where it settled.
//!
//! A contact lies on the labelled part when the nearest of the part's sample points is
//! within `part_tolerance_m` of it. An object without a labelled part (no part points)
//! counts every contact as on the part.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::Mat4;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};
use volgrasp_geometry::Mesh;

use crate::hand::{Hand, HandParams, HandPart, JOINT_LIMITS, Joints, clamp_to_limits};

/// The four tasks of the paper, as the knowledge base groups AffordPose's affordances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    Lift,
    HandleGrasp,
    WrapGrasp,
    Press,
}

impl Task {
    pub const ALL: [Task; 4] = [Task::Lift, Task::HandleGrasp, Task::WrapGrasp, Task::Press];

    pub fn name(self) -> &'static str {
        match self {
            Task::Lift => "lift",
            Task::HandleGrasp => "handle_grasp",
            Task::WrapGrasp => "wrap_grasp",
            Task::Press => "press",
        }
    }

    pub fn from_name(name: &str) -> Option<Task> {
        Task::ALL.into_iter().find(|t| t.name() == name)
    }
}

/// The simulation, the contact model and the tests' thresholds; every default is documented
/// where the README explains how a test decides.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrialParams {
    pub hand: HandParams,
    /// Simulation step in seconds (default 1/240).
    pub dt_s: f64,
    /// Constraint solver iterations per step (default 4).
    pub solver_iterations: usize,
    /// Density of the object in kg/m³ (default 500: wood, filled plastic); its mass is
    /// this times its solid volume.
    pub density_kg_m3: f64,
    /// Friction coefficient of the object (default 0.8; a contact uses the mean of its
    /// two colliders').
    pub object_friction: f64,
    /// Friction coefficient of the table (default 0.5).
    pub table_friction: f64,
    /// Largest yaw of the object's perturbation, degrees either way (default 10).
    pub perturb_yaw_deg: f64,
    /// Largest horizontal shift of the object, metres either way (default 0.01).
    pub perturb_m: f64,
    /// Time for the object to come to rest before the hand moves (default 0.3 s).
    pub settle_s: f64,
    /// How far back along its approach the palm starts (default 0.1 m).
    pub approach_m: f64,
    /// Time to move the palm to the grasp pose (default 0.5 s).
    pub approach_s: f64,
    /// A palm that reaches the grasp pose without the hand touching the object goes on
    /// along its approach, at the approach's speed, until the hand touches it or it has
    /// gone this far (default 0.06 m), as an arm's guarded move does: a grasp planned to
    /// stand back for a large part still closes on a small one. Not for a press, which is
    /// placed exactly. 0 stops at the grasp pose.
    pub guarded_reach_m: f64,
    /// The pre-shape of a pinch from above: each finger's proximal and distal flex
    /// (default −0.15 and 0.15 rad: slightly open, the tips pointing straight down).
    pub pinch_preshape_rad: [f64; 2],
    /// A grasp whose approach points down within this many degrees of the vertical is a
    /// pinch from above ([`Closing::Pinch`]; default 35; 0 makes every grasp a wrap).
    pub pinch_cone_deg: f64,
    /// The pre-shape while the palm approaches for a wrap: the proximal and distal flex of
    /// each finger (default −0.6 and 0.3 rad: opened wide, tips turned in), or its targets
    /// where those are more open; the knuckles stand at their targets. A press keeps its
    /// targets throughout; a pinch uses `pinch_preshape_rad`.
    pub preshape_rad: [f64; 2],
    /// Time to close the fingers, after which they hold for a quarter of it (default 0.6 s).
    pub close_s: f64,
    /// After closing, a finger that touches nothing keeps closing at this speed (both flex
    /// joints, rad/s) until it touches the object or its limit, as a hand with tactile
    /// pads closes until contact (default 2; 0 stops at the targets).
    pub wrap_speed_rad_s: f64,
    /// Once a finger touches, its targets are set this far past where it touched, which is
    /// what squeezes the object (default 0.3 rad).
    pub squeeze_rad: f64,
    /// Lift height (default 0.15 m, as the paper).
    pub lift_m: f64,
    /// Time to lift (default 1 s).
    pub lift_s: f64,
    /// Time to hold still after lifting (default 1 s).
    pub hold_s: f64,
    /// Largest movement of the object in the palm's frame for a lift to count (default 0.02 m).
    pub slip_m: f64,
    /// Distance from the part's sample points within which a contact is on it (default 0.01 m).
    pub part_tolerance_m: f64,
    /// Share of the contact force that must lie on the labelled part (default 0.5).
    pub on_part_fraction: f64,
    /// How far the palm pushes on for `press` (default 0.02 m: a straight finger on the
    /// compliant motors gives about 1.5 N at 1 cm).
    pub press_depth_m: f64,
    /// Time to push (default 0.5 s).
    pub press_s: f64,
    /// Normal force a fingertip must exert on the part for `press` (default 2 N).
    pub press_force_n: f64,
    /// Largest slide of the object during `press` (default 0.01 m).
    pub press_slide_m: f64,
}

impl Default for TrialParams {
    fn default() -> Self {
        TrialParams {
            hand: HandParams::default(),
            dt_s: 1.0 / 240.0,
            solver_iterations: 4,
            density_kg_m3: 500.0,
            object_friction: 0.8,
            table_friction: 0.5,
            perturb_yaw_deg: 10.0,
            perturb_m: 0.01,
            settle_s: 0.3,
            approach_m: 0.1,
            approach_s: 0.5,
            guarded_reach_m: 0.06,
            pinch_preshape_rad: [-0.15, 0.15],
            pinch_cone_deg: 35.0,
            preshape_rad: [-0.6, 0.3],
            close_s: 0.6,
            wrap_speed_rad_s: 2.0,
            squeeze_rad: 0.3,
            lift_m: 0.15,
            lift_s: 1.0,
            hold_s: 1.0,
            slip_m: 0.02,
            part_tolerance_m: 0.01,
            on_part_fraction: 0.5,
            press_depth_m: 0.02,
            press_s: 0.5,
            press_force_n: 2.0,
            press_slide_m: 0.01,
        }
    }
}

impl TrialParams {
    /// Checks every number; names the first bad one.
    pub fn check(&self) -> Result<(), String> {
        self.hand.check()?;
        let positive = [
            ("dt_s", self.dt_s),
            ("density_kg_m3", self.density_kg_m3),
            ("object_friction", self.object_friction),
            ("table_friction", self.table_friction),
            ("approach_s", self.approach_s),
            ("close_s", self.close_s),
            ("lift_m", self.lift_m),
            ("lift_s", self.lift_s),
            ("slip_m", self.slip_m),
            ("part_tolerance_m", self.part_tolerance_m),
            ("press_s", self.press_s),
            ("press_force_n", self.press_force_n),
            ("press_slide_m", self.press_slide_m),
        ];
        let non_negative = [
            ("perturb_yaw_deg", self.perturb_yaw_deg),
            ("perturb_m", self.perturb_m),
            ("settle_s", self.settle_s),
            ("approach_m", self.approach_m),
            ("guarded_reach_m", self.guarded_reach_m),
            ("pinch_cone_deg", self.pinch_cone_deg),
            ("wrap_speed_rad_s", self.wrap_speed_rad_s),
            ("squeeze_rad", self.squeeze_rad),
            ("hold_s", self.hold_s),
            ("press_depth_m", self.press_depth_m),
        ];
        for (name, value) in positive {
            if !(value > 0.0 && value.is_finite()) {
                return Err(format!("`{name}` = {value} must be a positive number"));
            }
        }
        for (name, value) in non_negative {
            if !(value >= 0.0 && value.is_finite()) {
                return Err(format!("`{name}` = {value} must be zero or more"));
            }
        }
        if !(self.dt_s <= 0.05) {
            return Err(format!(
                "`dt_s` = {} is too long a step (at most 0.05 s)",
                self.dt_s
            ));
        }
        if !(1..=100).contains(&self.solver_iterations) {
            return Err(format!(
                "`solver_iterations` = {} must be in 1..=100",
                self.solver_iterations
            ));
        }
        for (param, value) in [
            ("preshape_rad", self.preshape_rad),
            ("pinch_preshape_rad", self.pinch_preshape_rad),
        ] {
            for (k, name) in ["proximal", "distal"].into_iter().enumerate() {
                let [lo, hi] = JOINT_LIMITS[1];
                if !(lo..=hi).contains(&value[k]) {
                    return Err(format!(
                        "`{param}` {name} = {} must be within the flex limits {lo:.3}..={hi:.3}",
                        value[k]
                    ));
                }
            }
        }
        if !(self.pinch_cone_deg <= 90.0) {
            return Err(format!(
                "`pinch_cone_deg` = {} must be at most 90 (degrees from straight down)",
                self.pinch_cone_deg
            ));
        }
        if !(0.0..=1.0).contains(&self.on_part_fraction) {
            return Err(format!(
                "`on_part_fraction` = {} must be in [0, 1]",
                self.on_part_fraction
            ));
        }
        let seconds = self.settle_s
            + self.approach_s
            + self.close_s * 1.25
            + self.lift_s
            + self.hold_s
            + self.press_s;
        if seconds / self.dt_s > 1e6 {
            return Err(format!(
                "a trial of {seconds} s at dt_s = {} would take more than a million steps",
                self.dt_s
            ));
        }
        Ok(())
    }
}

/// A grasp: the palm's pose in the object's frame (row-major 4×4, metres; the palm frame
/// of [`crate::hand`]) and the eight joint targets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Grasp {
    pub palm: [f64; 16],
    pub joints: Joints,
}

impl Grasp {
    fn palm_pose(&self) -> Result<Pose, String> {
        if self.palm.iter().chain(&self.joints).any(|x| !x.is_finite()) {
            return Err("the grasp has a non-finite palm pose or joint angle".into());
        }
        let m = Mat4::from_cols_array(&self.palm.map(|x| x as f32)).transpose();
        let pose = Pose::from_mat4(m);
        if !pose.is_finite() || (pose.rotation.length() - 1.0).abs() > 1e-3 {
            return Err("the grasp's palm pose is not a rigid transform".into());
        }
        Ok(pose)
    }
}

/// An object ready to simulate: its convex decomposition, mass and labelled part, built
/// once and shared by every trial on it.
pub struct SimObject {
    pub id: String,
    shape: SharedShape,
    pub mass_kg: f64,
    /// The lowest point and the centre of the bounding box, in the object frame.
    floor_z: f64,
    centre: [f64; 3],
    /// Sample points of the labelled part (object frame); empty when none is labelled.
    part: Vec<[f64; 3]>,
}

impl SimObject {
    /// Decomposes `mesh` (object frame, metres) into convex parts; `part` are sample points
    /// of the part a task must touch. Refuses an empty, degenerate or non-finite mesh with
    /// a message naming the object.
    pub fn new(
        id: &str,
        mesh: &Mesh,
        part: Vec<[f64; 3]>,
        density_kg_m3: f64,
    ) -> Result<SimObject, String> {
        let fail = |why: String| format!("object `{id}` cannot be simulated: {why}");
        if mesh.is_empty() {
            return Err(fail("its mesh has no triangles".into()));
        }
        if mesh
            .vertices
            .iter()
            .flatten()
            .any(|c| !c.is_finite() || c.abs() > 1e3)
        {
            return Err(fail(
                "its mesh has coordinates that are not finite or lie a kilometre away".into(),
            ));
        }
        let (lo, hi) = mesh
            .bounds()
            .ok_or_else(|| fail("its mesh has no vertices".into()))?;
        let volume = mesh.signed_volume().abs();
        if !(volume > 1e-9) {
            return Err(fail(format!(
                "its mesh encloses no volume ({volume:.2e} m³): it is flat or open"
            )));
        }
        let vertices: Vec<Vector> = mesh
            .vertices
            .iter()
            .map(|v| Vector::new(v[0] as Real, v[1] as Real, v[2] as Real))
            .collect();
        let shape = SharedShape::convex_decomposition(&vertices, &mesh.triangles);
        SimObject {
            id: id.to_string(),
            shape,
            mass_kg: volume * density_kg_m3,
            floor_z: lo[2],
            centre: [0, 1, 2].map(|k| (lo[k] + hi[k]) / 2.0),
            part: Vec::new(),
        }
        .with_part(part)
    }

    /// The same object with another labelled part (the decomposition is shared).
    pub fn with_part(&self, part: Vec<[f64; 3]>) -> Result<SimObject, String> {
        if part.iter().flatten().any(|c| !c.is_finite()) {
            return Err(format!(
                "object `{}`: its labelled part has non-finite points",
                self.id
            ));
        }
        Ok(SimObject {
            id: self.id.clone(),
            shape: self.shape.clone(),
            mass_kg: self.mass_kg,
            floor_z: self.floor_z,
            centre: self.centre,
            part,
        })
    }

    /// World from object frame for the object standing unperturbed on the table.
    fn standing(&self) -> Pose {
        Pose::from_translation(Vector::new(
            -self.centre[0] as Real,
            -self.centre[1] as Real,
            -self.floor_z as Real,
        ))
    }

    /// The centre of the object's bounding box, in the object frame.
    pub fn centre(&self) -> [f64; 3] {
        self.centre
    }

    fn distance_to_part(&self, p: Vector) -> f64 {
        self.part
            .iter()
            .map(|q| {
                let d = [p.x as f64 - q[0], p.y as f64 - q[1], p.z as f64 - q[2]];
                (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// What happened in one trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    pub success: bool,
    /// Why it failed, or "ok".
    pub reason: String,
    /// How far the object moved in the palm's frame during the lift and hold (m).
    pub slip_m: f64,
    /// Whether fingers 1, 2 and the thumb touched the object at the end.
    pub fingers_touching: [bool; 3],
    /// Share of the contact force on the labelled part when the fingers had closed.
    pub on_part: f64,
    /// Largest normal force of a fingertip on the labelled part (N).
    pub press_force_n: f64,
    /// How far the object's centre moved in the world from where it settled (m).
    pub object_moved_m: f64,
    /// Simulation steps taken.
    pub steps: u64,
}

/// The contact forces on the object per phalanx (fingers 1, 2, thumb; proximal, distal),
/// in newtons, and the share on the labelled part.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Contacts {
    pub per_phalanx: [f64; 6],
    pub on_part: f64,
    pub total: f64,
    /// Largest normal force of one distal phalanx on the labelled part.
    pub tip_on_part: f64,
}

/// A running trial: the world, the hand and the object.
pub struct Scene<'o> {
    world: PhysicsWorld,
    hand: Hand,
    object: &'o SimObject,
    object_body: RigidBodyHandle,
    object_collider: ColliderHandle,
    table_collider: ColliderHandle,
    params: TrialParams,
    grasp: Grasp,
    task: Task,
    closing: Closing,
    palm_start: Pose,
    /// The palm's offset along its approach that the motors were last driven to.
    palm_offset: Vector,
    steps: u64,
}

impl<'o> Scene<'o> {
    /// Places `object` (perturbed by `seed`) and the hand at the pre-grasp pose of `grasp`,
    /// pre-shaped for `task`.
    pub fn new(
        object: &'o SimObject,
        grasp: &Grasp,
        task: Task,
        params: &TrialParams,
        seed: u64,
    ) -> Result<Scene<'o>, String> {
        params.check()?;
        let palm_in_object = grasp.palm_pose()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let yaw = rng.random_range(-1.0..=1.0) * params.perturb_yaw_deg.to_radians();
        let shift = [
            rng.random_range(-1.0..=1.0) * params.perturb_m,
            rng.random_range(-1.0..=1.0) * params.perturb_m,
        ];

        let mut world = PhysicsWorld::default();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        let ip = &mut world.integration_parameters;
        ip.dt = params.dt_s as Real;
        ip.num_solver_iterations = params.solver_iterations;
        // Objects are about 0.1 m: with rapier's default length unit of 1 m it allows 5 mm
        // of penetration.
        ip.length_unit = 0.1;
        // Keep the impulses on the manifolds, where contacts are read.
        ip.contact_clustering = false;

        let table_groups =
            InteractionGroups::new(Group::GROUP_3, Group::ALL, InteractionTestMode::And);
        let (_, table_collider) = world.insert(
            RigidBodyBuilder::fixed().translation(Vector::new(0.0, 0.0, -0.05)),
            ColliderBuilder::cuboid(1.0, 1.0, 0.05)
                .friction(params.table_friction as Real)
                .collision_groups(table_groups),
        );
        let perturbation = Pose::from_parts(
            Vector::new(shift[0] as Real, shift[1] as Real, 0.0),
            Rotation::from_rotation_z(yaw as Real),
        );
        let object_pose = perturbation * object.standing();
        let (object_body, object_collider) = world.insert(
            RigidBodyBuilder::dynamic()
                .pose(object_pose)
                .can_sleep(false),
            ColliderBuilder::new(object.shape.clone())
                .mass(object.mass_kg as Real)
                .friction(params.object_friction as Real)
                .collision_groups(InteractionGroups::new(
                    Group::GROUP_2,
                    Group::ALL,
                    InteractionTestMode::And,
                )),
        );

        let palm_grasp = object.standing() * palm_in_object;
        let back = palm_grasp.rotation * Vector::new(0.0, 0.0, -params.approach_m as Real);
        let palm_start = Pose::from_parts(palm_grasp.translation + back, palm_grasp.rotation);
        let approach = palm_start.rotation * Vector::Z;
        let closing = Closing::of(task, approach.z as f64, params);
        let open = preshape(&grasp.joints, closing, params);
        let hand = Hand::build(&mut world, &params.hand, palm_start, &open);
        Ok(Scene {
            world,
            hand,
            object,
            object_body,
            object_collider,
            table_collider,
            params: params.clone(),
            grasp: grasp.clone(),
            task,
            closing,
            palm_start,
            palm_offset: Vector::ZERO,
            steps: 0,
        })
    }

    fn step(&mut self) {
        self.world.step();
        self.steps += 1;
    }

    /// Runs `seconds` with the motors moving linearly from (`offset0`, `joints0`) to
    /// (`offset1`, `joints1`); `watch` sees the scene after each step and may stop early.
    fn move_for(
        &mut self,
        seconds: f64,
        (offset0, joints0): (Vector, Joints),
        (offset1, joints1): (Vector, Joints),
        mut watch: impl FnMut(&Scene) -> bool,
    ) {
        let n = (seconds / self.params.dt_s).round().max(1.0) as u64;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            let offset = offset0.lerp(offset1, t as Real);
            let joints: Joints =
                std::array::from_fn(|i| joints0[i] + (joints1[i] - joints0[i]) * t);
            self.hand.drive(&mut self.world, offset, &joints);
            self.palm_offset = offset;
            self.step();
            if !watch(self) {
                return;
            }
        }
    }

    /// The palm's pose in the world now.
    pub fn palm(&self) -> Pose {
        *self.world.bodies[self.hand.palm].position()
    }

    /// The object's pose in the world now.
    pub fn object_pose(&self) -> Pose {
        *self.world.bodies[self.object_body].position()
    }

    /// The object's centre of mass in the world now.
    fn object_centre(&self) -> Vector {
        self.world.bodies[self.object_body].center_of_mass()
    }

    /// The hand's contact forces on the object after the last step.
    pub fn contacts(&self) -> Contacts {
        let mut c = Contacts::default();
        let dt = self.params.dt_s;
        for pair in self
            .world
            .narrow_phase
            .contact_pairs_with(self.object_collider)
        {
            let (other, object_is_first) = if pair.collider1 == self.object_collider {
                (pair.collider2, true)
            } else {
                (pair.collider1, false)
            };
            let Some(HandPart::Phalanx { finger, phalanx }) = self.hand.part_of(other) else {
                continue;
            };
            for manifold in pair.manifolds() {
                for point in &manifold.points {
                    let force = point.data.impulse.abs() as f64 / dt;
                    if force <= 0.0 {
                        continue;
                    }
                    let on_object = if object_is_first {
                        point.local_p1
                    } else {
                        point.local_p2
                    };
                    c.per_phalanx[finger * 2 + phalanx] += force;
                    c.total += force;
                    let on_part = self.object.part.is_empty()
                        || self.object.distance_to_part(on_object) <= self.params.part_tolerance_m;
                    if on_part {
                        c.on_part += force;
                        if phalanx == 1 {
                            c.tip_on_part = c.tip_on_part.max(force);
                        }
                    }
                }
            }
        }
        c
    }

    /// Whether some part of the hand (the palm too) touches `collider` (the object's or the
    /// table's) after the last step.
    fn hand_touches(&self, collider: ColliderHandle) -> bool {
        self.world
            .narrow_phase
            .contact_pairs_with(collider)
            .any(|pair| {
                let other = if pair.collider1 == collider {
                    pair.collider2
                } else {
                    pair.collider1
                };
                self.hand.part_of(other).is_some() && pair.has_any_active_contact()
            })
    }

    /// Settles the object, brings the palm to the grasp pose (and on, see
    /// `guarded_reach_m`) and closes the fingers; returns where the object settled, the
    /// contacts once the fingers have closed, the joint targets the hand then holds and the
    /// palm's offset along its approach where it stopped.
    pub fn grip(&mut self) -> (Vector, Contacts, Joints, Vector) {
        let p = self.params.clone();
        let target = clamp_to_limits(&self.grasp.joints);
        let open = preshape(&target, self.closing, &p);
        let zero = Vector::ZERO;
        let planned = Vector::new(0.0, 0.0, p.approach_m as Real);
        let deepest = planned + Vector::new(0.0, 0.0, p.guarded_reach_m as Real);
        // The guarded part of the approach moves at the approach's speed.
        let guarded_s = p.approach_s * p.guarded_reach_m / p.approach_m.max(1e-3);
        self.move_for(p.settle_s, (zero, open), (zero, open), |_| true);
        let settled = self.object_centre();
        let mut at_grasp = planned;
        match self.closing {
            Closing::Press => {
                self.move_for(p.approach_s, (zero, open), (planned, open), |_| true);
            }
            Closing::Pinch => {
                self.move_for(
                    p.approach_s + guarded_s,
                    (zero, open),
                    (deepest, open),
                    |s| {
                        at_grasp = s.palm_offset;
                        !(s.hand_touches(s.object_collider) || s.hand_touches(s.table_collider))
                    },
                );
            }
            Closing::Wrap => {
                let mut touched = false;
                self.move_for(p.approach_s, (zero, open), (planned, open), |s| {
                    touched |= s.hand_touches(s.object_collider);
                    true
                });
                if !touched && p.guarded_reach_m > 0.0 {
                    self.move_for(guarded_s, (planned, open), (deepest, open), |s| {
                        at_grasp = s.palm_offset;
                        !s.hand_touches(s.object_collider)
                    });
                }
            }
        }
        self.move_for(p.close_s, (at_grasp, open), (at_grasp, target), |_| true);
        // A press keeps its posture (a finger that closed on the part could not push it),
        // and a pinch its parallel fingers (closing on would lift the tips off the table).
        let target = if self.closing == Closing::Wrap {
            self.close_until_contact(at_grasp, target)
        } else {
            target
        };
        let hold = (at_grasp, target);
        self.move_for(p.close_s / 4.0, hold, hold, |_| true);
        (settled, self.contacts(), target, at_grasp)
    }

    /// Closes each flex joint further, at `wrap_speed_rad_s`, until the phalanges it moves
    /// touch the object (or it reaches its limit); a joint that touches is then held
    /// `squeeze_rad` past where it touched. Returns the targets reached.
    fn close_until_contact(&mut self, palm_offset: Vector, mut target: Joints) -> Joints {
        let p = self.params.clone();
        let mut settled = [false; 8];
        let squeeze = |target: &mut Joints, settled: &mut [bool; 8], scene: &Scene| {
            let touch = scene.contacts().per_phalanx;
            let angles = scene.hand.joint_angles(&scene.world);
            for (finger, [proximal, distal]) in FLEX_JOINTS.into_iter().enumerate() {
                // The proximal joint moves both phalanges, the distal one only the tip.
                let touching = [
                    (proximal, touch[2 * finger] + touch[2 * finger + 1] > 0.0),
                    (distal, touch[2 * finger + 1] > 0.0),
                ];
                for (joint, touches) in touching {
                    if settled[joint] || !touches {
                        continue;
                    }
                    settled[joint] = true;
                    target[joint] = target[joint]
                        .max(angles[joint] + p.squeeze_rad)
                        .min(JOINT_LIMITS[joint][1]);
                }
            }
        };
        squeeze(&mut target, &mut settled, self);
        if p.wrap_speed_rad_s > 0.0 {
            let step = p.wrap_speed_rad_s * p.dt_s;
            let range = JOINT_LIMITS[1][1] - JOINT_LIMITS[1][0];
            for _ in 0..(range / step).ceil() as u64 {
                let mut closing = false;
                for joint in FLEX_JOINTS.into_iter().flatten() {
                    if !settled[joint] && target[joint] < JOINT_LIMITS[joint][1] {
                        target[joint] = (target[joint] + step).min(JOINT_LIMITS[joint][1]);
                        closing = true;
                    }
                }
                if !closing {
                    break;
                }
                self.hand.drive(&mut self.world, palm_offset, &target);
                self.step();
                squeeze(&mut target, &mut settled, self);
            }
        }
        target
    }

    /// Runs the whole trial.
    pub fn run(mut self) -> Outcome {
        let task = self.task;
        let p = self.params.clone();
        let (settled, closed, target, at_grasp) = self.grip();
        let on_part = if closed.total > 0.0 {
            closed.on_part / closed.total
        } else {
            0.0
        };
        let in_palm = |s: &Scene| s.palm().inverse_transform_point(s.object_centre());
        let held_at = in_palm(&self);

        let mut outcome = Outcome {
            success: false,
            reason: String::new(),
            slip_m: 0.0,
            fingers_touching: [false; 3],
            on_part,
            press_force_n: 0.0,
            object_moved_m: 0.0,
            steps: 0,
        };
        match task {
            Task::Press => {
                let pushed = Vector::new(0.0, 0.0, (p.approach_m + p.press_depth_m) as Real);
                let mut force: f64 = closed.tip_on_part;
                self.move_for(p.press_s, (at_grasp, target), (pushed, target), |s| {
                    force = force.max(s.contacts().tip_on_part);
                    true
                });
                outcome.press_force_n = force;
            }
            Task::Lift | Task::HandleGrasp | Task::WrapGrasp => {
                let up =
                    self.palm_start.rotation.inverse() * Vector::new(0.0, 0.0, p.lift_m as Real);
                let lifted = at_grasp + up;
                let slip = |s: &Scene| (in_palm(s) - held_at).length() as f64;
                let mut dropped = false;
                // A lift that has already lost the object can stop: it cannot succeed.
                self.move_for(p.lift_s, (at_grasp, target), (lifted, target), |s| {
                    dropped = slip(s) > 3.0 * p.slip_m;
                    !dropped
                });
                if !dropped {
                    self.move_for(p.hold_s, (lifted, target), (lifted, target), |s| {
                        slip(s) <= 3.0 * p.slip_m
                    });
                }
                outcome.slip_m = slip(&self);
            }
        }
        let end = self.contacts();
        outcome.fingers_touching =
            std::array::from_fn(|f| end.per_phalanx[2 * f] + end.per_phalanx[2 * f + 1] > 0.0);
        outcome.object_moved_m = (self.object_centre() - settled).length() as f64;
        outcome.steps = self.steps;
        let failure = match task {
            Task::Press if outcome.press_force_n < p.press_force_n => Some(format!(
                "no fingertip pushed the part with {} N (largest {:.2} N)",
                p.press_force_n, outcome.press_force_n
            )),
            Task::Press if outcome.object_moved_m >= p.press_slide_m => Some(format!(
                "the object slid {:.3} m while pressed",
                outcome.object_moved_m
            )),
            Task::Press => None,
            _ if outcome.slip_m > p.slip_m => Some(format!(
                "the object moved {:.3} m in the hand during the lift",
                outcome.slip_m
            )),
            Task::HandleGrasp | Task::WrapGrasp if on_part < p.on_part_fraction => Some(format!(
                "{:.0} % of the grip was on the labelled part",
                100.0 * on_part
            )),
            Task::WrapGrasp if !outcome.fingers_touching.iter().all(|&t| t) => {
                Some("not all three fingers touched the object".into())
            }
            _ => None,
        };
        outcome.success = failure.is_none();
        outcome.reason = failure.unwrap_or_else(|| "ok".into());
        outcome
    }
}

/// The flex joints of fingers 1, 2 and the thumb, proximal then distal, in [`Joints`] order.
const FLEX_JOINTS: [[usize; 2]; 3] = [[1, 2], [4, 5], [6, 7]];

/// How the hand comes to the object and closes on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Closing {
    /// The fingers keep their targets throughout, and the palm stops at the grasp pose.
    Press,
    /// From above, as a parallel gripper picks a flat thing off a table: the tips point
    /// straight down (`pinch_preshape_rad`), the palm comes down until the hand touches
    /// the object or the table (at most `guarded_reach_m` past the grasp pose), and the
    /// fingers close to their targets (the transfer makes them parallel: each distal flex
    /// undoing its proximal one), the tips sliding inward along the table.
    Pinch,
    /// The palm to the grasp pose and on until the hand touches the object (the guarded
    /// reach), then the fingers to their targets and on until they touch.
    Wrap,
}

impl Closing {
    /// The closing of `task` for a palm whose approach has vertical component `approach_z`.
    pub fn of(task: Task, approach_z: f64, params: &TrialParams) -> Closing {
        if task == Task::Press {
            Closing::Press
        } else if params.pinch_cone_deg > 0.0
            && approach_z < -params.pinch_cone_deg.to_radians().cos()
        {
            Closing::Pinch
        } else {
            Closing::Wrap
        }
    }
}

/// The posture of the hand while it approaches: for a press its targets; otherwise the
/// knuckles at their targets and each finger's flex joints at `pinch_preshape_rad` for a
/// pinch, or at `preshape_rad` or at their targets, whichever is more open, for a wrap.
pub fn preshape(target: &Joints, closing: Closing, params: &TrialParams) -> Joints {
    let target = clamp_to_limits(target);
    let mut open = target;
    for [proximal, distal] in FLEX_JOINTS {
        let [p, d] = match closing {
            Closing::Press => return target,
            Closing::Pinch => params.pinch_preshape_rad,
            Closing::Wrap => [
                target[proximal].min(params.preshape_rad[0]),
                target[distal].min(params.preshape_rad[1]),
            ],
        };
        open[proximal] = p;
        open[distal] = d;
    }
    open
}

/// One trial of `grasp` on `object` for `task`, perturbed by `seed`.
pub fn trial(
    object: &SimObject,
    grasp: &Grasp,
    task: Task,
    params: &TrialParams,
    seed: u64,
) -> Result<Outcome, String> {
    Ok(Scene::new(object, grasp, task, params, seed)?.run())
}
