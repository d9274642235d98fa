//! The Schunk Dexterous Hand (SDH) as a rapier3d multibody.
//!
//! Three fingers on a palm: fingers 1 and 2 turn about the palm normal on their knuckles
//! (`knuckle`, and `finger_21`, its mirror) and flex at two joints each; the thumb flexes
//! at two. These are the eight revolute joints of the SDH's URDF, in its order:
//!
//! | index | joint | what it moves | limits |
//! | --- | --- | --- | --- |
//! | 0 | `knuckle` | finger 1 about the palm normal | 0…90° |
//! | 1 | `finger_12` | finger 1, proximal flex | −90…90° |
//! | 2 | `finger_13` | finger 1, distal flex | −90…90° |
//! | 3 | `finger_21` | finger 2 about the palm normal (mirrored) | 0…90° |
//! | 4 | `finger_22` | finger 2, proximal flex | −90…90° |
//! | 5 | `finger_23` | finger 2, distal flex | −90…90° |
//! | 6 | `thumb_2` | thumb, proximal flex | −90…90° |
//! | 7 | `thumb_3` | thumb, distal flex | −90…90° |
//!
//! The real hand drives `knuckle` and `finger_21` with one motor; here each joint has its
//! own, as the URDF lists them.
//!
//! The palm frame: origin at the centre of the palm's face, +z out of the palm (the
//! approach direction: fingers point along +z when straight), the thumb on the −x side and
//! fingers 1 and 2 on the +x side at ±y. A positive flex closes a finger towards the
//! opposite side; at knuckle 0 fingers 1 and 2 close towards the thumb.
//!
//! A kinematic body at a multibody's root cannot be moved (rapier rewrites its pose every
//! step), so the palm hangs from a fixed base by a three-axis prismatic joint whose motors
//! move it, as an arm would. Hand links ignore gravity (the arm carries them) and do not
//! collide with one another.

use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};
use volgrasp_geometry::Mesh;

/// The URDF names of the eight joints, in [`Joints`] order.
pub const JOINT_NAMES: [&str; 8] = [
    "knuckle",
    "finger_12",
    "finger_13",
    "finger_21",
    "finger_22",
    "finger_23",
    "thumb_2",
    "thumb_3",
];

const DEG: f64 = std::f64::consts::PI / 180.0;

/// Joint limits in radians, in [`Joints`] order (the SDH's URDF).
pub const JOINT_LIMITS: [[f64; 2]; 8] = [
    [0.0, 90.0 * DEG],
    [-90.0 * DEG, 90.0 * DEG],
    [-90.0 * DEG, 90.0 * DEG],
    [0.0, 90.0 * DEG],
    [-90.0 * DEG, 90.0 * DEG],
    [-90.0 * DEG, 90.0 * DEG],
    [-90.0 * DEG, 90.0 * DEG],
    [-90.0 * DEG, 90.0 * DEG],
];

/// The eight joint angles (radians), in URDF order (see the module doc).
pub type Joints = [f64; 8];

/// Clamps each joint to its limits.
pub fn clamp_to_limits(joints: &Joints) -> Joints {
    std::array::from_fn(|i| joints[i].clamp(JOINT_LIMITS[i][0], JOINT_LIMITS[i][1]))
}

/// Dimensions, masses and motors of the hand. The defaults are the SDH's dimensions and
/// motor settings that hold a grasp in rapier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HandParams {
    /// Proximal phalanx length in metres (default 0.0865, the SDH's).
    pub proximal_m: f64,
    /// Distal phalanx length in metres (default 0.0685).
    pub distal_m: f64,
    /// Side of the triangle the three finger bases stand on, in metres (default 0.066).
    pub base_side_m: f64,
    /// Height of the finger bases above the palm's face, in metres (default 0.017).
    pub base_height_m: f64,
    /// Radius of the capsules that model the phalanges, in metres (default 0.011).
    pub finger_radius_m: f64,
    /// Half the side of the square palm, in metres (default 0.045).
    pub palm_half_side_m: f64,
    /// Mass of the palm in kg (default 0.6).
    pub palm_mass_kg: f64,
    /// Mass of one phalanx in kg (default 0.05).
    pub phalanx_mass_kg: f64,
    /// Finger motor stiffness in N·m/rad (default 2; force-based, as rapier's default
    /// acceleration-based motors give light links almost no grip).
    pub finger_stiffness: f64,
    /// Finger motor damping in N·m·s/rad (default 0.05).
    pub finger_damping: f64,
    /// Largest torque a finger motor gives, in N·m (default 3).
    pub finger_max_torque: f64,
    /// Palm (arm) motor stiffness in N/m (default 4000).
    pub palm_stiffness: f64,
    /// Palm (arm) motor damping in N·s/m (default 150).
    pub palm_damping: f64,
    /// Friction coefficient of the fingers and palm (default 1.0, rubber pads).
    pub friction: f64,
}

impl Default for HandParams {
    fn default() -> Self {
        HandParams {
            proximal_m: 0.0865,
            distal_m: 0.0685,
            base_side_m: 0.066,
            base_height_m: 0.017,
            finger_radius_m: 0.011,
            palm_half_side_m: 0.045,
            palm_mass_kg: 0.6,
            phalanx_mass_kg: 0.05,
            finger_stiffness: 2.0,
            finger_damping: 0.05,
            finger_max_torque: 3.0,
            palm_stiffness: 4000.0,
            palm_damping: 150.0,
            friction: 1.0,
        }
    }
}

impl HandParams {
    /// Checks that every dimension and coefficient is positive and finite.
    pub fn check(&self) -> Result<(), String> {
        let fields = [
            ("proximal_m", self.proximal_m),
            ("distal_m", self.distal_m),
            ("base_side_m", self.base_side_m),
            ("base_height_m", self.base_height_m),
            ("finger_radius_m", self.finger_radius_m),
            ("palm_half_side_m", self.palm_half_side_m),
            ("palm_mass_kg", self.palm_mass_kg),
            ("phalanx_mass_kg", self.phalanx_mass_kg),
            ("finger_stiffness", self.finger_stiffness),
            ("finger_damping", self.finger_damping),
            ("finger_max_torque", self.finger_max_torque),
            ("palm_stiffness", self.palm_stiffness),
            ("palm_damping", self.palm_damping),
            ("friction", self.friction),
        ];
        for (name, value) in fields {
            if !(value > 0.0 && value.is_finite() && value < 1e6) {
                return Err(format!(
                    "hand param `{name}` = {value} must be a positive number"
                ));
            }
        }
        Ok(())
    }

    /// The tip of finger `f` held straight (knuckle 0), in the palm frame: the end of its
    /// distal capsule.
    pub fn straight_fingertip(&self, f: usize) -> [f64; 3] {
        let (base, _) = self.finger_base(f);
        let reach = self.proximal_m + self.distal_m + self.finger_radius_m;
        [base.x as f64, base.y as f64, base.z as f64 + reach]
    }

    /// Where finger `f` (0, 1: fingers 1 and 2; 2: the thumb) stands on the palm, and the
    /// direction it closes towards at knuckle 0, in the palm frame.
    fn finger_base(&self, f: usize) -> (Vector, Vector) {
        let r = self.base_side_m / 3f64.sqrt(); // circumradius of the triangle
        let h = self.base_height_m;
        let half = self.base_side_m / 2.0;
        match f {
            0 => (vec(r / 2.0, half, h), vec(-1.0, 0.0, 0.0)),
            1 => (vec(r / 2.0, -half, h), vec(-1.0, 0.0, 0.0)),
            _ => (vec(-r, 0.0, h), vec(1.0, 0.0, 0.0)),
        }
    }
}

/// The hand's surface at a palm pose (row-major 4×4) and joint angles, by forward
/// kinematics: the palm a box, each phalanx a cylinder of the capsule's radius — to look
/// at in MeshLab or Blender, not to simulate. At a grasp's joint targets the fingers pass
/// into the object by as much as the simulated fingers, stopped by it, squeeze it.
pub fn posed_surface(params: &HandParams, palm: &[f64; 16], joints: &Joints) -> Mesh {
    use volgrasp_geometry::shapes::{cuboid, cylinder};
    let palm = Pose::from_mat4(
        rapier3d::glamx::Mat4::from_cols_array(&palm.map(|x| x as f32)).transpose(),
    );
    let joints = clamp_to_limits(joints);
    let mut surface = Mesh::default();
    let mut add = |mut part: Mesh, pose: Pose| {
        part.map_vertices(|v| {
            let p = pose.transform_point(Vector::new(v[0] as Real, v[1] as Real, v[2] as Real));
            [p.x as f64, p.y as f64, p.z as f64]
        });
        surface.append(&part);
    };
    let s = params.palm_half_side_m;
    add(cuboid([-s, -s, -s / 2.0], [s, s, 0.0]), palm);
    let r = params.finger_radius_m;
    for finger in 0..3 {
        let (at, closes_towards) = params.finger_base(finger);
        let flex_axis = Vector::Z.cross(closes_towards);
        let mut frame = palm * Pose::from_translation(at);
        let first = if finger < 2 {
            let axis = if finger == 0 { Vector::Z } else { -Vector::Z };
            frame = frame
                * Pose::from_rotation(Rotation::from_axis_angle(axis, joints[finger * 3] as Real));
            finger * 3 + 1
        } else {
            6
        };
        let proximal = frame
            * Pose::from_rotation(Rotation::from_axis_angle(flex_axis, joints[first] as Real));
        add(cylinder(r, 0.0, params.proximal_m, 12), proximal);
        let distal = proximal
            * Pose::from_translation(Vector::new(0.0, 0.0, params.proximal_m as Real))
            * Pose::from_rotation(Rotation::from_axis_angle(
                flex_axis,
                joints[first + 1] as Real,
            ));
        add(cylinder(r, 0.0, params.distal_m, 12), distal);
    }
    surface
}

fn vec(x: f64, y: f64, z: f64) -> Vector {
    Vector::new(x as Real, y as Real, z as Real)
}

/// Collision group of the hand's colliders: they touch the object and the table, never
/// one another.
pub const HAND_GROUP: Group = Group::GROUP_1;

/// Which finger a hand collider belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HandPart {
    Palm,
    /// Finger 0, 1 (fingers 1, 2) or 2 (the thumb), and its phalanx (0 proximal, 1 distal).
    Phalanx {
        finger: usize,
        phalanx: usize,
    },
}

/// The hand in a world: handles to drive its joints and to tell its colliders apart.
pub struct Hand {
    pub palm: RigidBodyHandle,
    palm_joint: MultibodyJointHandle,
    /// The multibody joint of each of the eight joints, in [`Joints`] order.
    joints: [MultibodyJointHandle; 8],
    colliders: Vec<(ColliderHandle, HandPart)>,
    params: HandParams,
}

impl Hand {
    /// Builds the hand with its palm frame at `palm` (world), its joints at `joints`.
    pub fn build(
        world: &mut PhysicsWorld,
        params: &HandParams,
        palm: Pose,
        joints: &Joints,
    ) -> Hand {
        let groups = InteractionGroups::new(
            HAND_GROUP,
            Group::ALL.difference(HAND_GROUP),
            InteractionTestMode::And,
        );
        let friction = params.friction as Real;
        let link = |world: &mut PhysicsWorld, pose: Pose| {
            world.insert_body(
                RigidBodyBuilder::dynamic()
                    .pose(pose)
                    .gravity_scale(0.0)
                    .can_sleep(false),
            )
        };
        // The arm's base sits where the palm starts, turned as the palm is: the prismatic
        // joint's axes are then the palm's axes.
        let base = world.insert_body(RigidBodyBuilder::fixed().pose(palm));
        let palm_body = link(world, palm);
        let s = params.palm_half_side_m as Real;
        let mut colliders = vec![(
            world.insert_collider(
                ColliderBuilder::cuboid(s, s, s / 2.0)
                    .translation(Vector::new(0.0, 0.0, -s / 2.0))
                    .mass(params.palm_mass_kg as Real)
                    .friction(friction)
                    .collision_groups(groups),
                Some(palm_body),
            ),
            HandPart::Palm,
        )];
        let mut palm_joint =
            GenericJointBuilder::new(JointAxesMask::ANG_AXES).contacts_enabled(false);
        for axis in [JointAxis::LinX, JointAxis::LinY, JointAxis::LinZ] {
            palm_joint = palm_joint
                .motor_model(axis, MotorModel::ForceBased)
                .motor_position(
                    axis,
                    0.0,
                    params.palm_stiffness as Real,
                    params.palm_damping as Real,
                );
        }
        let palm_joint = world
            .insert_multibody_joint(base, palm_body, palm_joint.build())
            .expect("the palm is the first link of its multibody");

        let phalanx = |world: &mut PhysicsWorld, body, length: f64, finger, index| {
            let r = params.finger_radius_m as Real;
            let handle = world.insert_collider(
                ColliderBuilder::capsule_from_endpoints(
                    Vector::ZERO,
                    Vector::new(0.0, 0.0, length as Real),
                    r,
                )
                .mass(params.phalanx_mass_kg as Real)
                .friction(friction)
                .collision_groups(groups),
                Some(body),
            );
            let part = HandPart::Phalanx {
                finger,
                phalanx: index,
            };
            (handle, part)
        };
        let revolute = |axis: Vector, anchor1: Vector, angle: f64, limits: [f64; 2]| {
            RevoluteJointBuilder::new(axis)
                .local_anchor1(anchor1)
                .local_anchor2(Vector::ZERO)
                .contacts_enabled(false)
                .limits([limits[0] as Real, limits[1] as Real])
                .motor_model(MotorModel::ForceBased)
                .motor_position(
                    angle as Real,
                    params.finger_stiffness as Real,
                    params.finger_damping as Real,
                )
                .motor_max_force(params.finger_max_torque as Real)
        };
        let mut handles = Vec::with_capacity(8);
        for finger in 0..3 {
            let (at, closes_towards) = params.finger_base(finger);
            // The proximal joint hangs from a knuckle link on fingers 1 and 2 and from the
            // palm on the thumb.
            let parent = if finger < 2 {
                let knuckle_index = finger * 3;
                let knuckle = link(world, palm * Pose::from_translation(at));
                // A knuckle is a joint, not a body that touches things: a little mass
                // (spread as a small ball's inertia) keeps the multibody well posed.
                world.insert_collider(
                    ColliderBuilder::ball(0.005)
                        .mass(0.01)
                        .collision_groups(InteractionGroups::none()),
                    Some(knuckle),
                );
                // Finger 2's knuckle turns the other way (the mirrored joint).
                let axis = if finger == 0 { Vector::Z } else { -Vector::Z };
                handles.push(
                    world
                        .insert_multibody_joint(
                            palm_body,
                            knuckle,
                            revolute(axis, at, joints[knuckle_index], JOINT_LIMITS[knuckle_index]),
                        )
                        .expect("finger links form a tree"),
                );
                (knuckle, Vector::ZERO)
            } else {
                (palm_body, at)
            };
            let first = if finger < 2 { finger * 3 + 1 } else { 6 };
            let flex_axis = Vector::Z.cross(closes_towards);
            let proximal = link(world, palm * Pose::from_translation(at));
            handles.push(
                world
                    .insert_multibody_joint(
                        parent.0,
                        proximal,
                        revolute(flex_axis, parent.1, joints[first], JOINT_LIMITS[first]),
                    )
                    .expect("finger links form a tree"),
            );
            colliders.push(phalanx(world, proximal, params.proximal_m, finger, 0));
            let tip_of_proximal = Vector::new(0.0, 0.0, params.proximal_m as Real);
            let distal = link(world, palm * Pose::from_translation(at + tip_of_proximal));
            handles.push(
                world
                    .insert_multibody_joint(
                        proximal,
                        distal,
                        revolute(
                            flex_axis,
                            tip_of_proximal,
                            joints[first + 1],
                            JOINT_LIMITS[first + 1],
                        ),
                    )
                    .expect("finger links form a tree"),
            );
            colliders.push(phalanx(world, distal, params.distal_m, finger, 1));
        }
        Hand {
            palm: palm_body,
            palm_joint,
            joints: handles.try_into().expect("eight joints"),
            colliders,
            params: params.clone(),
        }
    }

    /// The hand part a collider belongs to, if it is the hand's.
    pub fn part_of(&self, collider: ColliderHandle) -> Option<HandPart> {
        self.colliders
            .iter()
            .find(|(h, _)| *h == collider)
            .map(|(_, p)| *p)
    }

    /// Every collider of the hand.
    pub fn colliders(&self) -> impl Iterator<Item = (ColliderHandle, HandPart)> + '_ {
        self.colliders.iter().copied()
    }

    /// Sets the motor targets: the palm's offset from where it started, in the palm's own
    /// axes, and the eight joint angles.
    pub fn drive(&self, world: &mut PhysicsWorld, palm_offset: Vector, joints: &Joints) {
        let p = &self.params;
        if let Some((multibody, link)) = world.multibody_joints.get_mut(self.palm_joint)
            && let Some(link) = multibody.link_mut(link)
        {
            for (axis, target) in [
                (JointAxis::LinX, palm_offset.x),
                (JointAxis::LinY, palm_offset.y),
                (JointAxis::LinZ, palm_offset.z),
            ] {
                link.joint.data.set_motor_position(
                    axis,
                    target,
                    p.palm_stiffness as Real,
                    p.palm_damping as Real,
                );
            }
        }
        for (handle, target) in self.joints.iter().zip(clamp_to_limits(joints)) {
            if let Some((multibody, link)) = world.multibody_joints.get_mut(*handle)
                && let Some(link) = multibody.link_mut(link)
            {
                link.joint.data.set_motor_position(
                    JointAxis::AngX,
                    target as Real,
                    p.finger_stiffness as Real,
                    p.finger_damping as Real,
                );
            }
        }
    }

    /// The eight joint angles the hand has now.
    pub fn joint_angles(&self, world: &PhysicsWorld) -> Joints {
        std::array::from_fn(|i| {
            world
                .multibody_joints
                .get(self.joints[i])
                .and_then(|(multibody, link)| multibody.link(link))
                .map_or(f64::NAN, |link| link.joint.coords()[3] as f64)
        })
    }
}
