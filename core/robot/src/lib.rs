//! The robot, described once: a UR3 (CB3) or UR3e arm with a Robotiq 2F-85-like parallel gripper.
//!
//! [`RobotDescription::new`] builds the single source of truth (DH parameters, joint limits, link
//! masses, gripper geometry) for a [`RobotModel`]. Everything else is derived from it, so the
//! geometry and limits of the two simulators' views of the robot cannot drift apart:
//!
//! - [`RobotDescription::urdf`]: a complete URDF (for ROS 2, MoveIt, viewers).
//! - [`RobotDescription::mjcf`]: a complete standalone MuJoCo model, and
//!   [`RobotDescription::mjcf_parts`]: the same robot cut into [`MjcfParts`] for a scene builder.
//! - Kinematics on [`RobotDescription`] (module [`kinematics`]): [`fk`](RobotDescription::fk),
//!   [`fk_tcp`](RobotDescription::fk_tcp), [`link_poses`](RobotDescription::link_poses),
//!   [`jacobian`](RobotDescription::jacobian), closed-form
//!   [`ik_solutions`](RobotDescription::ik_solutions) and seeded [`ik`](RobotDescription::ik) /
//!   [`ik_tcp`](RobotDescription::ik_tcp), failing with [`IkError`].
//!
//! # Frames
//!
//! Names follow `Universal_Robots_ROS2_Description`:
//!
//! - `base_link`: the robot's root, z up. Every pose this crate takes or returns is
//!   `base_link_from_*`.
//! - `base_link_inertia` (and `base`, which the URDF also carries): `base_link` rotated by pi about
//!   z. This is UR's controller "base" frame and DH frame 0. **Poses read on the teach pendant or
//!   from URScript are in this frame**: `base_link_from_x = Rz(pi) * base_from_x`, i.e. x and y
//!   change sign.
//! - DH frames 1..6 follow the standard DH convention with zero theta offsets
//!   (`T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`), so
//!   `base_link_from_tool0 = Rz(pi) * T_1 ... T_6`.
//! - `tool0`: the flange, equal to DH frame 6 (z out of the flange).
//! - `tcp`: between the gripper pads, `tool0` translated by [`GripperSpec::tool0_to_tcp_m`] along
//!   tool0's z, same orientation.
//!
//! The URDF/MJCF link frames (`shoulder_link` ... `wrist_3_link`) sit on their joint axes with z
//! along the axis: link i is `DH_(i-1) * Tz(d_i) * Rz(q_i)`. This is a different (equivalent)
//! parametrisation from UR's own description, chosen so that chaining the URDF joints reproduces
//! the DH tool0 pose exactly.
//!
//! # Gripper
//!
//! Two fingers slide symmetrically along tool0's y axis, each from 0 (pads touching) to
//! `stroke_m / 2`. The joint named [`GripperSpec::joint_name`] moves the +y finger and is the one
//! that is actuated; [`GRIPPER_MIMIC_JOINT`] moves the -y finger and follows it (URDF `<mimic>`,
//! MJCF `<equality><joint>`). The MuJoCo actuator [`MJCF_GRIPPER_ACTUATOR`] pulls on the fixed
//! tendon [`MJCF_GRIPPER_TENDON`] (the sum of both travels), so its control is the opening width
//! between the pads in metres, `0..=stroke_m`.
//!
//! ```
//! use fiveshot_robot::{RobotDescription, RobotModel};
//!
//! let robot = RobotDescription::new(RobotModel::Ur3e);
//! let q = [0.3, -1.2, 1.4, -1.8, -1.57, 0.2];
//! let base_link_from_tcp = robot.fk_tcp(&q);
//! let q_back = robot.ik_tcp(&base_link_from_tcp, &q).expect("reachable");
//! assert!(q.iter().zip(q_back).all(|(a, b)| (a - b).abs() < 1e-9));
//! ```

mod geometry;
pub mod kinematics;
mod mjcf;
mod pose_io;
mod urdf;

use std::f64::consts::{FRAC_PI_2, PI};

pub use kinematics::IkError;
pub use mjcf::{
    MJCF_COLLISION_CLASS, MJCF_COMPILER, MJCF_FINGER_CLASS, MJCF_GRIPPER_ACTUATOR,
    MJCF_GRIPPER_TENDON, MJCF_PAD_CLASS, MJCF_ROBOT_CLASS, MJCF_VISUAL_CLASS, MJCF_WRIST_CAMERA,
    MjcfParts,
};
pub use pose_io::{
    HOME_JOINTS, JointNameError, ParseError, format_pose, joints_by_name, joints_from_slice,
    pose_from_xyz_rpy,
};

/// ROS joint names of the arm, base to wrist.
pub const JOINT_NAMES: [&str; 6] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
];

/// Link names of the arm, in the order of [`JOINT_NAMES`] (link i is moved by joint i).
pub const LINK_NAMES: [&str; 6] = [
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
];

/// The gripper joint that mirrors [`GripperSpec::joint_name`] (the -y finger).
pub const GRIPPER_MIMIC_JOINT: &str = "gripper_mimic_finger_joint";

/// Mass of the gripper body without fingers (2F-85: 0.925 kg in total).
pub const GRIPPER_BASE_MASS_KG: f64 = 0.825;
/// Mass of one gripper finger with its pad.
pub const GRIPPER_FINGER_MASS_KG: f64 = 0.05;
/// Mass given to the (static) base housing; UR does not publish it, so the UR ROS description's
/// value is used. It only matters if the base is mounted on something movable.
pub const BASE_MASS_KG: f64 = 2.0;

/// Arm joint positions in radians, in the order of [`JOINT_NAMES`].
pub type Joints = [f64; 6];

/// Which arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RobotModel {
    /// UR3, CB3 controller.
    Ur3,
    /// UR3e, e-Series controller.
    Ur3e,
}

impl RobotModel {
    /// Every model, for listing and iteration.
    pub const ALL: [RobotModel; 2] = [RobotModel::Ur3, RobotModel::Ur3e];

    /// Lower-case name, as used in configs and as the URDF/MJCF robot name.
    pub fn name(self) -> &'static str {
        match self {
            RobotModel::Ur3 => "ur3",
            RobotModel::Ur3e => "ur3e",
        }
    }

    /// Rate of the robot controller's real-time loop: 125 Hz on CB3, 500 Hz on the e-Series.
    pub fn controller_rate_hz(self) -> f64 {
        match self {
            RobotModel::Ur3 => 125.0,
            RobotModel::Ur3e => 500.0,
        }
    }
}

impl std::fmt::Display for RobotModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A robot model name that is not one of [`RobotModel::ALL`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown robot model {name:?}: expected one of {}", valid_names())]
pub struct UnknownModel {
    /// The name that was given.
    pub name: String,
}

fn valid_names() -> String {
    RobotModel::ALL.map(RobotModel::name).join(", ")
}

impl std::str::FromStr for RobotModel {
    type Err = UnknownModel;

    /// Parses `ur3` or `ur3e` (ASCII case-insensitive).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        RobotModel::ALL
            .into_iter()
            .find(|m| m.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| UnknownModel { name: s.to_owned() })
    }
}

/// Limits of one joint (revolute: radians; prismatic: metres, see [`GripperSpec`]).
#[derive(Clone, Debug, PartialEq)]
pub struct JointLimit {
    /// ROS joint name.
    pub name: &'static str,
    /// Lowest position, rad.
    pub lower_rad: f64,
    /// Highest position, rad.
    pub upper_rad: f64,
    /// Speed limit, rad/s.
    pub max_velocity_rad_s: f64,
    /// Torque limit, N m.
    pub max_effort_nm: f64,
}

impl JointLimit {
    /// Whether `value_rad` is inside `[lower_rad, upper_rad]`.
    pub fn contains(&self, value_rad: f64) -> bool {
        (self.lower_rad..=self.upper_rad).contains(&value_rad)
    }
}

/// The parallel gripper (modelled on the Robotiq 2F-85).
#[derive(Clone, Debug, PartialEq)]
pub struct GripperSpec {
    /// The actuated finger joint (prismatic, moves the +y finger, metres from the centre line).
    pub joint_name: &'static str,
    /// Largest opening between the pads, m (each finger travels half of it).
    pub stroke_m: f64,
    /// Distance from tool0 to the TCP (between the pads' centres) along tool0's z, m.
    pub tool0_to_tcp_m: f64,
    /// Fastest change of the opening width, m/s.
    pub max_speed_m_s: f64,
    /// Largest grip force, N.
    pub max_force_n: f64,
}

impl GripperSpec {
    /// The 2F-85's datasheet values: 85 mm stroke, 20..150 mm/s, 20..235 N.
    pub fn robotiq_2f85() -> Self {
        GripperSpec {
            joint_name: "gripper_finger_joint",
            stroke_m: 0.085,
            tool0_to_tcp_m: 0.15,
            max_speed_m_s: 0.15,
            max_force_n: 235.0,
        }
    }

    /// Travel of one finger at full opening, m.
    pub fn finger_travel_m(&self) -> f64 {
        self.stroke_m / 2.0
    }
}

/// Standard DH parameters (theta offsets are zero), metres and radians.
#[derive(Clone, Debug, PartialEq)]
pub struct Dh {
    /// Offsets along the previous z, m.
    pub d: [f64; 6],
    /// Lengths along the new x, m.
    pub a: [f64; 6],
    /// Twists about the new x, rad.
    pub alpha: [f64; 6],
}

/// The robot: one source for URDF, MJCF and kinematics.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotDescription {
    /// Which arm.
    pub model: RobotModel,
    /// Kinematic parameters.
    pub dh: Dh,
    /// Limits of the six arm joints, in the order of [`JOINT_NAMES`].
    pub joints: [JointLimit; 6],
    /// Masses of `shoulder_link` ... `wrist_3_link`, kg.
    pub link_masses_kg: [f64; 6],
    /// The gripper on tool0.
    pub gripper: GripperSpec,
}

const ALPHA: [f64; 6] = [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0];

impl RobotDescription {
    /// The published parameters of `model` (Universal Robots' DH table and the ROS description's
    /// limits) with a 2F-85-like gripper.
    ///
    /// Joint limits: +-2 pi, the elbow +-pi (as in the ROS description); 180 deg/s for the first
    /// three joints and 360 deg/s for the wrists; torques 56/56/28/12/12/12 N m. The UR3e uses the
    /// UR3's torques, which match UR's ROS description for both; the reference sheet this crate
    /// was written from lists only the UR3's.
    pub fn new(model: RobotModel) -> Self {
        let (dh, link_masses_kg) = match model {
            RobotModel::Ur3 => (
                Dh {
                    d: [0.1519, 0.0, 0.0, 0.11235, 0.08535, 0.0819],
                    a: [0.0, -0.24365, -0.21325, 0.0, 0.0, 0.0],
                    alpha: ALPHA,
                },
                [2.0, 3.42, 1.26, 0.8, 0.8, 0.35],
            ),
            RobotModel::Ur3e => (
                Dh {
                    d: [0.15185, 0.0, 0.0, 0.13105, 0.08535, 0.0921],
                    a: [0.0, -0.24355, -0.2132, 0.0, 0.0, 0.0],
                    alpha: ALPHA,
                },
                [1.98, 3.4445, 1.437, 0.871, 0.805, 0.261],
            ),
        };
        let two_pi = 2.0 * PI;
        let slow = PI; // 180 deg/s
        let fast = 2.0 * PI; // 360 deg/s
        let limit = |i: usize, range: f64, vel: f64, effort: f64| JointLimit {
            name: JOINT_NAMES[i],
            lower_rad: -range,
            upper_rad: range,
            max_velocity_rad_s: vel,
            max_effort_nm: effort,
        };
        RobotDescription {
            model,
            dh,
            joints: [
                limit(0, two_pi, slow, 56.0),
                limit(1, two_pi, slow, 56.0),
                limit(2, PI, slow, 28.0),
                limit(3, two_pi, fast, 12.0),
                limit(4, two_pi, fast, 12.0),
                limit(5, two_pi, fast, 12.0),
            ],
            link_masses_kg,
            gripper: GripperSpec::robotiq_2f85(),
        }
    }

    /// Whether every joint of `q` is within its position limits.
    pub fn within_limits(&self, q: &Joints) -> bool {
        self.joints.iter().zip(q).all(|(l, &v)| l.contains(v))
    }

    /// Complete URDF; the robot is named after the model (`ur3` / `ur3e`).
    pub fn urdf(&self) -> String {
        urdf::urdf(self)
    }

    /// Complete standalone MuJoCo model: the robot on the world origin, a light and a floor.
    pub fn mjcf(&self) -> String {
        mjcf::standalone(self)
    }

    /// The robot's MJCF pieces, for a scene builder that adds tables, objects and cameras.
    pub fn mjcf_parts(&self) -> MjcfParts {
        mjcf::parts(self)
    }
}

/// `(sin, cos)` with exact zeros and ones at multiples of pi/2, so the generated model files and
/// the kinematics share the same numbers and stay readable.
pub(crate) fn sin_cos_exact(angle_rad: f64) -> (f64, f64) {
    let snap = |v: f64| {
        if v.abs() < 1e-15 {
            0.0
        } else if (v.abs() - 1.0).abs() < 1e-15 {
            v.signum()
        } else {
            v
        }
    };
    let (s, c) = angle_rad.sin_cos();
    (snap(s), snap(c))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_names_round_trip() {
        for m in RobotModel::ALL {
            assert_eq!(m.name().parse::<RobotModel>().unwrap(), m);
            assert_eq!(m.to_string(), m.name());
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{}\"", m.name()));
            assert_eq!(serde_json::from_str::<RobotModel>(&json).unwrap(), m);
        }
        assert_eq!("UR3e".parse::<RobotModel>().unwrap(), RobotModel::Ur3e);
        let err = "ur5".parse::<RobotModel>().unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown robot model \"ur5\": expected one of ur3, ur3e"
        );
    }

    #[test]
    fn controller_rates() {
        assert_eq!(RobotModel::Ur3.controller_rate_hz(), 125.0);
        assert_eq!(RobotModel::Ur3e.controller_rate_hz(), 500.0);
    }
}
