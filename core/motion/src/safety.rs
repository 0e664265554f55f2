//! Safety rules composed around the motion layer.
//!
//! Each rule is a small [`SafetyRule`]; [`SafetyRules`] runs all of them on every accepted
//! target, on samples of every planned path and on every output setpoint. A failed check is a
//! structured [`SafetyViolation`]; nothing is clamped silently.

use std::fmt;

use fiveshot_robot::{IkError, JOINT_NAMES, Joints, RobotDescription};
use nalgebra::Isometry3;

use crate::config::MotionConfig;

/// Slack for comparisons against limits, so a value exactly at a limit (or off by rounding)
/// passes.
const LIMIT_EPS: f64 = 1e-9;

/// A Cartesian axis of base_link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    /// x
    X,
    /// y
    Y,
    /// z
    Z,
}

impl Axis {
    /// The three axes in index order.
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Axis::X => "x",
            Axis::Y => "y",
            Axis::Z => "z",
        })
    }
}

/// Why a target, a planned path or an output setpoint was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SafetyViolation {
    /// A NaN or infinite value in a command.
    #[error("non-finite value in {field}")]
    NonFinite {
        /// Which field (a joint name, `tcp_pose.translation`, `twist.linear_m_s`, ...).
        field: &'static str,
    },
    /// A value that is finite but not well formed (e.g. a rotation that is not unit length).
    #[error("malformed {field}: {reason}")]
    Malformed {
        /// Which field.
        field: &'static str,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A joint position outside its limit.
    #[error("{joint} at {value:.4} rad is beyond its limit {limit:.4} rad")]
    OutOfLimit {
        /// Joint name.
        joint: &'static str,
        /// The offending position (rad).
        value: f64,
        /// The limit it crossed (rad).
        limit: f64,
    },
    /// A joint speed above its limit.
    #[error("{joint} at {value_rad_s:.4} rad/s exceeds its velocity limit {limit_rad_s:.4} rad/s")]
    VelocityLimit {
        /// Joint name.
        joint: &'static str,
        /// The offending velocity (rad/s).
        value_rad_s: f64,
        /// The limit on its magnitude (rad/s).
        limit_rad_s: f64,
    },
    /// The TCP outside the workspace box.
    #[error("TCP {axis} = {value_m:.4} m is outside the workspace [{min_m:.3}, {max_m:.3}] m")]
    Workspace {
        /// The axis that is out.
        axis: Axis,
        /// TCP coordinate on that axis (m, base_link).
        value_m: f64,
        /// Box lower bound (m).
        min_m: f64,
        /// Box upper bound (m).
        max_m: f64,
    },
    /// The TCP below the floor plane plus its margin.
    #[error("TCP z = {z_m:.4} m is below the floor limit {min_z_m:.4} m")]
    BelowFloor {
        /// TCP height (m, base_link).
        z_m: f64,
        /// Lowest allowed height: plane plus margin (m).
        min_z_m: f64,
    },
    /// A TCP twist faster than allowed.
    #[error("TCP {quantity} speed {value:.4} exceeds the limit {limit:.4}")]
    TcpSpeed {
        /// `linear` (m/s) or `angular` (rad/s).
        quantity: &'static str,
        /// Requested speed.
        value: f64,
        /// Limit.
        limit: f64,
    },
    /// A gripper opening outside 0..stroke.
    #[error("gripper opening {value_m:.4} m is outside [{min_m:.3}, {max_m:.3}] m")]
    GripperOutOfRange {
        /// Requested opening (m).
        value_m: f64,
        /// Smallest opening (m).
        min_m: f64,
        /// Largest opening: the stroke (m).
        max_m: f64,
    },
    /// The commanded gripper moved faster than its maximum speed (output monitor only).
    #[error("gripper at {value_m_s:.4} m/s exceeds its speed limit {limit_m_s:.4} m/s")]
    GripperSpeed {
        /// Opening rate (m/s).
        value_m_s: f64,
        /// Limit (m/s).
        limit_m_s: f64,
    },
    /// A speed scaling outside 0..=1.
    #[error("speed scaling {value} is outside [0, 1]")]
    SpeedScaling {
        /// The requested scaling.
        value: f64,
    },
    /// Inverse kinematics found no solution for a TCP pose.
    #[error("inverse kinematics failed: {0}")]
    Ik(IkError),
    /// The planned path from the current state to an otherwise valid target breaks a rule.
    #[error("planned path breaks a limit {at_s:.3} s ahead: {violation}")]
    Path {
        /// Time along the planned path (s from now).
        at_s: f64,
        /// The rule it breaks.
        violation: Box<SafetyViolation>,
    },
    /// No trajectory: Ruckig refused the input (its negative result code), or -1001 (a path too
    /// long to check).
    #[error("trajectory generation failed (code {code})")]
    Planning {
        /// Ruckig's result code, or -1001 as above.
        code: i32,
    },
    /// A target while the arm brakes after a fault (the watchdog, the output monitor, the
    /// driver): a fault stop runs to rest with the fault-stop limits; targets are accepted
    /// again once the arm holds.
    #[error(
        "the arm is braking to rest after a fault stop; targets are accepted again once it holds"
    )]
    FaultStopping,
    /// No fresh target within the watchdog timeout.
    #[error("no fresh target for {age_s:.3} s (timeout {timeout_s:.3} s)")]
    WatchdogExpired {
        /// Time since the last accepted target (s).
        age_s: f64,
        /// The timeout (s).
        timeout_s: f64,
    },
}

/// One safety rule. A rule checks joint states, TCP poses, or both; the default methods pass.
///
/// Joint checks see targets (with their target velocity), samples of planned paths and output
/// setpoints; TCP checks see the TCP pose of each of those and the end points of twists.
pub trait SafetyRule: fmt::Debug {
    /// Short name for logs.
    fn name(&self) -> &'static str;

    /// Checks a joint position and velocity.
    fn check_joints(
        &self,
        _position_rad: &Joints,
        _velocity_rad_s: &Joints,
    ) -> Result<(), SafetyViolation> {
        Ok(())
    }

    /// Checks a TCP pose (base_link_from_tcp).
    fn check_tcp(&self, _base_from_tcp: &Isometry3<f64>) -> Result<(), SafetyViolation> {
        Ok(())
    }
}

/// Joint position limits from the robot description; targets outside are rejected.
#[derive(Debug, Clone, PartialEq)]
pub struct JointPositionLimits {
    lower_rad: Joints,
    upper_rad: Joints,
}

impl JointPositionLimits {
    /// The limits of `desc`.
    pub fn from_description(desc: &RobotDescription) -> Self {
        Self {
            lower_rad: desc.joints.each_ref().map(|j| j.lower_rad),
            upper_rad: desc.joints.each_ref().map(|j| j.upper_rad),
        }
    }
}

impl SafetyRule for JointPositionLimits {
    fn name(&self) -> &'static str {
        "joint_position_limits"
    }

    fn check_joints(&self, position_rad: &Joints, _: &Joints) -> Result<(), SafetyViolation> {
        for (i, &value) in position_rad.iter().enumerate() {
            let joint = JOINT_NAMES[i];
            if value < self.lower_rad[i] - LIMIT_EPS {
                return Err(SafetyViolation::OutOfLimit {
                    joint,
                    value,
                    limit: self.lower_rad[i],
                });
            }
            if value > self.upper_rad[i] + LIMIT_EPS {
                return Err(SafetyViolation::OutOfLimit {
                    joint,
                    value,
                    limit: self.upper_rad[i],
                });
            }
        }
        Ok(())
    }
}

/// Joint velocity limits from the robot description (180 deg/s base joints, 360 deg/s wrists
/// on the UR3).
#[derive(Debug, Clone, PartialEq)]
pub struct JointVelocityLimits {
    max_rad_s: Joints,
}

impl JointVelocityLimits {
    /// The limits of `desc`.
    pub fn from_description(desc: &RobotDescription) -> Self {
        Self {
            max_rad_s: desc.joints.each_ref().map(|j| j.max_velocity_rad_s),
        }
    }
}

impl SafetyRule for JointVelocityLimits {
    fn name(&self) -> &'static str {
        "joint_velocity_limits"
    }

    fn check_joints(&self, _: &Joints, velocity_rad_s: &Joints) -> Result<(), SafetyViolation> {
        for (i, &value_rad_s) in velocity_rad_s.iter().enumerate() {
            let limit_rad_s = self.max_rad_s[i];
            if value_rad_s.abs() > limit_rad_s * (1.0 + LIMIT_EPS) + LIMIT_EPS {
                return Err(SafetyViolation::VelocityLimit {
                    joint: JOINT_NAMES[i],
                    value_rad_s,
                    limit_rad_s,
                });
            }
        }
        Ok(())
    }
}

/// Axis-aligned box the TCP must stay in (base_link).
#[derive(Debug, Clone, PartialEq)]
pub struct WorkspaceBox {
    min_m: [f64; 3],
    max_m: [f64; 3],
}

impl WorkspaceBox {
    /// A box from its corners (m).
    pub fn new(min_m: [f64; 3], max_m: [f64; 3]) -> Self {
        Self { min_m, max_m }
    }
}

impl SafetyRule for WorkspaceBox {
    fn name(&self) -> &'static str {
        "workspace_box"
    }

    fn check_tcp(&self, base_from_tcp: &Isometry3<f64>) -> Result<(), SafetyViolation> {
        let p = base_from_tcp.translation.vector;
        for (i, axis) in Axis::ALL.into_iter().enumerate() {
            let (min_m, max_m) = (self.min_m[i], self.max_m[i]);
            if p[i] < min_m - LIMIT_EPS || p[i] > max_m + LIMIT_EPS {
                return Err(SafetyViolation::Workspace {
                    axis,
                    value_m: p[i],
                    min_m,
                    max_m,
                });
            }
        }
        Ok(())
    }
}

/// Horizontal floor (table) plane: TCP z >= plane + margin.
#[derive(Debug, Clone, PartialEq)]
pub struct FloorPlane {
    min_z_m: f64,
}

impl FloorPlane {
    /// A plane at `z_m` with clearance `margin_m`.
    pub fn new(z_m: f64, margin_m: f64) -> Self {
        Self {
            min_z_m: z_m + margin_m,
        }
    }
}

impl SafetyRule for FloorPlane {
    fn name(&self) -> &'static str {
        "floor_plane"
    }

    fn check_tcp(&self, base_from_tcp: &Isometry3<f64>) -> Result<(), SafetyViolation> {
        let z_m = base_from_tcp.translation.vector.z;
        if z_m < self.min_z_m - LIMIT_EPS {
            return Err(SafetyViolation::BelowFloor {
                z_m,
                min_z_m: self.min_z_m,
            });
        }
        Ok(())
    }
}

/// An ordered set of rules; the first violation wins.
#[derive(Debug, Default)]
pub struct SafetyRules {
    rules: Vec<Box<dyn SafetyRule>>,
}

impl SafetyRules {
    /// No rules.
    pub fn empty() -> Self {
        Self::default()
    }

    /// The standard set: joint position and velocity limits from `desc`, the floor plane and
    /// the workspace box from `cfg` (floor first: it names the more specific problem).
    pub fn standard(desc: &RobotDescription, cfg: &MotionConfig) -> Self {
        let mut rules = Self::empty();
        rules.push(Box::new(JointPositionLimits::from_description(desc)));
        rules.push(Box::new(JointVelocityLimits::from_description(desc)));
        rules.push(Box::new(FloorPlane::new(cfg.floor.z_m, cfg.floor.margin_m)));
        rules.push(Box::new(WorkspaceBox::new(
            cfg.workspace.min_m,
            cfg.workspace.max_m,
        )));
        rules
    }

    /// Adds a rule, checked after the existing ones.
    pub fn push(&mut self, rule: Box<dyn SafetyRule>) {
        self.rules.push(rule);
    }

    /// Names of the rules, in order.
    pub fn names(&self) -> Vec<&'static str> {
        self.rules.iter().map(|r| r.name()).collect()
    }

    /// Runs every joint check.
    pub fn check_joints(
        &self,
        position_rad: &Joints,
        velocity_rad_s: &Joints,
    ) -> Result<(), SafetyViolation> {
        self.rules
            .iter()
            .try_for_each(|r| r.check_joints(position_rad, velocity_rad_s))
    }

    /// Runs every TCP check.
    pub fn check_tcp(&self, base_from_tcp: &Isometry3<f64>) -> Result<(), SafetyViolation> {
        self.rules
            .iter()
            .try_for_each(|r| r.check_tcp(base_from_tcp))
    }
}

/// Fails with [`SafetyViolation::NonFinite`] naming the first non-finite joint.
pub fn check_finite_joints(values: &Joints) -> Result<(), SafetyViolation> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(SafetyViolation::NonFinite {
            field: JOINT_NAMES[i],
        }),
        None => Ok(()),
    }
}

/// Fails unless every value is finite.
pub(crate) fn check_finite(field: &'static str, values: &[f64]) -> Result<(), SafetyViolation> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(SafetyViolation::NonFinite { field })
    }
}

/// Checks a TCP pose for NaN/inf and a non-unit rotation.
pub fn check_pose_well_formed(base_from_tcp: &Isometry3<f64>) -> Result<(), SafetyViolation> {
    check_finite(
        "tcp_pose.translation",
        base_from_tcp.translation.vector.as_slice(),
    )?;
    let q = base_from_tcp.rotation.as_ref().coords;
    check_finite("tcp_pose.rotation", q.as_slice())?;
    if (q.norm() - 1.0).abs() > 1e-6 {
        return Err(SafetyViolation::Malformed {
            field: "tcp_pose.rotation",
            reason: "quaternion is not unit length",
        });
    }
    Ok(())
}

/// Command watchdog: expires when no fresh target was accepted within the timeout.
#[derive(Debug, Clone, PartialEq)]
pub struct Watchdog {
    timeout_s: f64,
    last_fresh_s: Option<f64>,
}

impl Watchdog {
    /// A watchdog that has not been fed yet (and so does not expire until it is).
    pub fn new(timeout_s: f64) -> Self {
        Self {
            timeout_s,
            last_fresh_s: None,
        }
    }

    /// Marks a fresh target at `now_s`.
    pub fn feed(&mut self, now_s: f64) {
        self.last_fresh_s = Some(now_s);
    }

    /// Forgets the last target (after a stop), so it does not expire again.
    pub fn disarm(&mut self) {
        self.last_fresh_s = None;
    }

    /// [`SafetyViolation::WatchdogExpired`] when the last fresh target is older than the timeout.
    pub fn check(&self, now_s: f64) -> Result<(), SafetyViolation> {
        match self.last_fresh_s {
            Some(last_s) if now_s - last_s > self.timeout_s => {
                Err(SafetyViolation::WatchdogExpired {
                    age_s: now_s - last_s,
                    timeout_s: self.timeout_s,
                })
            }
            _ => Ok(()),
        }
    }

    /// The timeout (s).
    pub fn timeout_s(&self) -> f64 {
        self.timeout_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    fn pose(x: f64, y: f64, z: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
    }

    #[test]
    fn workspace_box_names_axis_and_bounds() {
        let rule = WorkspaceBox::new([-0.5, -0.5, 0.0], [0.5, 0.5, 0.7]);
        assert_eq!(rule.check_tcp(&pose(0.1, 0.2, 0.3)), Ok(()));
        assert_eq!(
            rule.check_tcp(&pose(0.1, -0.7, 0.3)),
            Err(SafetyViolation::Workspace {
                axis: Axis::Y,
                value_m: -0.7,
                min_m: -0.5,
                max_m: 0.5
            })
        );
        let msg = rule
            .check_tcp(&pose(0.1, -0.7, 0.3))
            .unwrap_err()
            .to_string();
        assert_eq!(
            msg,
            "TCP y = -0.7000 m is outside the workspace [-0.500, 0.500] m"
        );
    }

    #[test]
    fn floor_plane_adds_margin() {
        let rule = FloorPlane::new(0.02, 0.01);
        assert_eq!(rule.check_tcp(&pose(0.0, 0.0, 0.03)), Ok(()));
        assert_eq!(
            rule.check_tcp(&pose(0.0, 0.0, 0.025)),
            Err(SafetyViolation::BelowFloor {
                z_m: 0.025,
                min_z_m: 0.03
            })
        );
    }

    #[test]
    fn finite_and_well_formed_checks() {
        let mut q = [0.0; 6];
        q[3] = f64::NAN;
        assert_eq!(
            check_finite_joints(&q),
            Err(SafetyViolation::NonFinite {
                field: JOINT_NAMES[3]
            })
        );
        let mut bad = pose(0.0, 0.0, 0.1);
        bad.translation.vector.x = f64::INFINITY;
        assert_eq!(
            check_pose_well_formed(&bad),
            Err(SafetyViolation::NonFinite {
                field: "tcp_pose.translation"
            })
        );
        let skewed = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.1),
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(2.0, 0.0, 0.0, 0.0)),
        );
        assert!(matches!(
            check_pose_well_formed(&skewed),
            Err(SafetyViolation::Malformed {
                field: "tcp_pose.rotation",
                ..
            })
        ));
    }

    #[test]
    fn watchdog_expires_after_timeout_only_when_fed() {
        let mut w = Watchdog::new(0.1);
        assert_eq!(w.check(100.0), Ok(()));
        w.feed(1.0);
        assert_eq!(w.check(1.09), Ok(()));
        assert!(matches!(
            w.check(1.15),
            Err(SafetyViolation::WatchdogExpired { timeout_s, .. }) if timeout_s == 0.1
        ));
        w.disarm();
        assert_eq!(w.check(5.0), Ok(()));
    }

    #[test]
    fn path_violation_display_nests_the_cause() {
        let v = SafetyViolation::Path {
            at_s: 0.25,
            violation: Box::new(SafetyViolation::BelowFloor {
                z_m: 0.0,
                min_z_m: 0.01,
            }),
        };
        assert_eq!(
            v.to_string(),
            "planned path breaks a limit 0.250 s ahead: TCP z = 0.0000 m is below the floor limit 0.0100 m"
        );
    }
}
