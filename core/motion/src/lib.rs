//! The motion layer the MuJoCo and the ROS 2 drivers both run at the controller rate (125 Hz
//! UR3 CB3, 500 Hz UR3e), so the arm moves the same way in sim and on the real robot.
//!
//! - [`MotionController`] takes [`Command`]s (joint, TCP pose, TCP twist targets, stop) as they
//!   arrive (10-100 Hz) and produces one [`Setpoint`] per cycle: a jerk-limited Ruckig
//!   trajectory from the commanded state to the target, re-planned at once on every new target.
//!   A gripper opening rides along, rate-limited ([`GripperChannel`]).
//! - Safety composes around it: [`SafetyRules`] holds small [`SafetyRule`]s
//!   ([`JointPositionLimits`], [`JointVelocityLimits`], [`WorkspaceBox`], [`FloorPlane`]) that
//!   every target, every planned path and every output setpoint pass; a [`Watchdog`] stops the
//!   arm when targets stop coming. Each refusal is a [`SafetyViolation`], returned and recorded
//!   as a [`MotionEvent`] ([`MotionController::drain_events`]).
//! - [`TargetIntake`] decides which of the targets that arrived since the last cycle a driver
//!   applies: the newest fresh one (a STOP wins), never a stale one; the driver hands it to
//!   [`MotionController::apply_target`], the one path from a bus `Target` to a command.
//! - [`MotionConfig`] holds the tunables (serde, documented defaults in `config/motion.toml`).
//!
//! Time is injected: `set_target(.., now_s)` and `update(now_s)` take it; nothing here reads a
//! clock. Ruckig is only asked for state-to-state trajectories (see the `otg` module).
//!
//! ```no_run
//! use fiveshot_motion::{Command, MotionConfig, MotionController};
//! use fiveshot_robot::{RobotDescription, RobotModel};
//!
//! let desc = RobotDescription::new(RobotModel::Ur3e);
//! let home = [0.0, -1.2, 1.4, -1.8, -1.57, 0.0];
//! let mut motion = MotionController::new(desc, MotionConfig::default(), home, 0.085)?;
//! let dt_s = motion.dt_s();
//! for cycle in 0..500 {
//!     let now_s = cycle as f64 * dt_s;
//!     if cycle % 10 == 0 {
//!         let _ = motion.set_target(Command::Joints([0.2, -1.2, 1.4, -1.8, -1.57, 0.0]), None, now_s);
//!     }
//!     let setpoint = motion.update(now_s);
//!     // send setpoint.position_rad to the robot; publish motion.drain_events()
//! #   let _ = setpoint;
//! }
//! # Ok::<(), fiveshot_motion::MotionError>(())
//! ```

mod config;
mod controller;
mod gripper;
mod intake;
mod otg;
mod report;
mod safety;
mod target_msg;

#[cfg(test)]
mod tests;

pub use config::{FloorConfig, MotionConfig, WorkspaceConfig};
pub use controller::{
    Command, MIN_SPEED_SCALING, MotionController, MotionEvent, MotionEventKind, MotionState,
    Setpoint, StopCause,
};
pub use gripper::GripperChannel;
pub use intake::{
    DEFAULT_MAX_TARGET_AGE_S, DEFAULT_MAX_TARGET_LEAD_S, Intake, RULE_STALE_TARGET, RateLimited,
    StaleTarget, TARGETS_PER_CYCLE, TargetIntake,
};
pub use otg::JointState;
pub use report::RULE_DRIVER_FAULT;
pub use safety::{
    Axis, FloorPlane, JointPositionLimits, JointVelocityLimits, SafetyRule, SafetyRules,
    SafetyViolation, Watchdog, WorkspaceBox, check_finite_joints, check_pose_well_formed,
};
pub use target_msg::{DecodedTarget, TargetError, TargetOutcome, decode_target};

/// Errors building a [`MotionController`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionError {
    /// A config field has an unusable value.
    #[error("invalid motion config: {field} = {value}: {reason}")]
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// Its value (for arrays: the offending element).
        value: f64,
        /// What is wrong.
        reason: &'static str,
    },
    /// The initial state breaks a safety rule.
    #[error("initial state refused: {0}")]
    InitialState(#[source] SafetyViolation),
}
