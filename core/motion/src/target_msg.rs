//! `fiveshot_msgs/Target` from the bus into a [`Command`], and into the controller: the one
//! target-application path both drivers run ([`MotionController::apply_target`]).

use fiveshot_msgs::fiveshot_msgs::{SafetyEvent, Target};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_robot::{JOINT_NAMES, Joints};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::{Command, MotionController};

/// What became of one bus target handed to [`MotionController::apply_target`].
#[derive(Debug, Clone, PartialEq)]
pub enum TargetOutcome {
    Accepted,
    /// Refused by a safety rule: the refusal is among the controller's events
    /// ([`MotionController::drain_events`]), published from there.
    Refused,
    /// Not a valid target message at all: the `safety/events` report to publish, stamped on
    /// the controller's clock (a driver whose bus clock differs shifts the header).
    Malformed(Box<SafetyEvent>),
}

impl MotionController {
    /// Decodes one bus target and hands it to the controller at `now_s`: an arm command (with
    /// its gripper opening), a gripper-only opening, or nothing for an empty gripper-only
    /// message. The simulator and the UR3 bridge both apply every target they take through
    /// here, so a message means the same on either.
    pub fn apply_target(&mut self, msg: &Target, now_s: f64) -> TargetOutcome {
        let decoded = match decode_target(msg) {
            Ok(decoded) => decoded,
            Err(e) => {
                return TargetOutcome::Malformed(Box::new(SafetyEvent {
                    header: Header::at_secs(now_s, "base_link"),
                    rule: e.rule().into(),
                    message: format!("target from {:?}: {e}", msg.source),
                    action: SafetyEvent::REJECTED,
                    value: f64::NAN,
                    limit: f64::NAN,
                    ..SafetyEvent::default()
                }));
            }
        };
        let result = match (decoded.command, decoded.gripper_opening_m) {
            (Some(command), gripper) => self.set_target(command, gripper, now_s),
            (None, Some(opening_m)) => self.set_gripper(opening_m, now_s),
            (None, None) => Ok(()),
        };
        match result {
            Ok(()) => TargetOutcome::Accepted,
            Err(v) => {
                tracing::debug!("target from {:?} rejected: {v}", msg.source);
                TargetOutcome::Refused
            }
        }
    }
}

/// What a driver does with one target message.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedTarget {
    /// The arm command, `None` for gripper-only messages.
    pub command: Option<Command>,
    /// The gripper opening (m), if the message carries one.
    pub gripper_opening_m: Option<f64>,
}

/// A target message that cannot be turned into a command.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TargetError {
    #[error(
        "target mode {0} is not one of joints (0), tcp_pose (1), tcp_twist (2), stop (3), gripper_only (4)"
    )]
    UnknownMode(u8),
    #[error("joint target has {got} positions, expected 6")]
    WrongLength { got: usize },
    #[error("joint target names {names} for {positions} positions")]
    NamesMismatch { names: usize, positions: usize },
    #[error("joint target names unknown joint {0:?} (joints: {joints})", joints = JOINT_NAMES.join(", "))]
    UnknownJoint(String),
    #[error("joint target names {0:?} twice")]
    DuplicateJoint(String),
    #[error("tcp_pose orientation is not a unit quaternion (norm {0:.6})")]
    NotUnitQuaternion(f64),
}

impl TargetError {
    /// Rule name for the `safety/events` report.
    pub fn rule(&self) -> &'static str {
        "malformed_target"
    }
}

/// Decodes a bus target. Non-finite values are passed through: the motion layer's rules reject
/// them with a field name.
pub fn decode_target(msg: &Target) -> Result<DecodedTarget, TargetError> {
    let gripper_opening_m = msg.has_gripper.then_some(msg.gripper_opening_m);
    let command = match msg.mode {
        Target::MODE_JOINTS => Some(Command::Joints(joints(msg)?)),
        Target::MODE_TCP_POSE => {
            let p = &msg.tcp_pose;
            let q = Quaternion::new(
                p.orientation.w,
                p.orientation.x,
                p.orientation.y,
                p.orientation.z,
            );
            let norm = q.norm();
            // Finite-but-wrong quaternions are a sender bug; NaN goes on to the NonFinite rule.
            if norm.is_finite() && (norm - 1.0).abs() > 1e-3 {
                return Err(TargetError::NotUnitQuaternion(norm));
            }
            let rotation =
                UnitQuaternion::new_unchecked(if norm.is_finite() { q / norm } else { q });
            Some(Command::TcpPose(Isometry3::from_parts(
                Translation3::new(p.position.x, p.position.y, p.position.z),
                rotation,
            )))
        }
        Target::MODE_TCP_TWIST => {
            let t = &msg.tcp_twist;
            Some(Command::TcpTwist {
                linear_m_s: Vector3::new(t.linear.x, t.linear.y, t.linear.z),
                angular_rad_s: Vector3::new(t.angular.x, t.angular.y, t.angular.z),
            })
        }
        Target::MODE_STOP => Some(Command::Stop),
        Target::MODE_GRIPPER_ONLY => None,
        other => return Err(TargetError::UnknownMode(other)),
    };
    Ok(DecodedTarget {
        command,
        gripper_opening_m,
    })
}

fn joints(msg: &Target) -> Result<Joints, TargetError> {
    if msg.joint_positions.len() != 6 {
        return Err(TargetError::WrongLength {
            got: msg.joint_positions.len(),
        });
    }
    let mut q = [0.0; 6];
    if msg.joint_names.is_empty() {
        q.copy_from_slice(&msg.joint_positions);
        return Ok(q);
    }
    if msg.joint_names.len() != msg.joint_positions.len() {
        return Err(TargetError::NamesMismatch {
            names: msg.joint_names.len(),
            positions: msg.joint_positions.len(),
        });
    }
    let mut seen = [false; 6];
    for (name, value) in msg.joint_names.iter().zip(&msg.joint_positions) {
        let i = JOINT_NAMES
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| TargetError::UnknownJoint(name.clone()))?;
        if seen[i] {
            return Err(TargetError::DuplicateJoint(name.clone()));
        }
        seen[i] = true;
        q[i] = *value;
    }
    Ok(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn joint_target(names: &[&str], q: &[f64]) -> Target {
        Target {
            mode: Target::MODE_JOINTS,
            joint_names: names.iter().map(|s| (*s).to_owned()).collect(),
            joint_positions: q.to_vec(),
            ..Target::default()
        }
    }

    #[test]
    fn named_joints_are_reordered() {
        let mut names: Vec<&str> = JOINT_NAMES.to_vec();
        names.reverse();
        let t = joint_target(&names, &[6.0, 5.0, 4.0, 3.0, 2.0, 1.0]);
        assert_eq!(
            decode_target(&t).unwrap().command,
            Some(Command::Joints([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
        );
    }

    #[test]
    fn bad_joint_targets_are_named() {
        let mut names: Vec<&str> = JOINT_NAMES.to_vec();
        names[2] = "elbow";
        let err = decode_target(&joint_target(&names, &[0.0; 6])).unwrap_err();
        assert!(err.to_string().contains("\"elbow\""), "{err}");
        assert_eq!(
            decode_target(&joint_target(&[], &[0.0; 5])).unwrap_err(),
            TargetError::WrongLength { got: 5 }
        );
        let t = Target {
            mode: 9,
            ..Target::default()
        };
        assert_eq!(decode_target(&t).unwrap_err(), TargetError::UnknownMode(9));
    }

    #[test]
    fn pose_quaternion_must_be_unit_and_gripper_rides_along() {
        let mut t = Target {
            mode: Target::MODE_TCP_POSE,
            has_gripper: true,
            gripper_opening_m: 0.04,
            ..Target::default()
        };
        let d = decode_target(&t).unwrap();
        assert!(matches!(d.command, Some(Command::TcpPose(_))));
        assert_eq!(d.gripper_opening_m, Some(0.04));
        t.tcp_pose.orientation.w = 2.0;
        assert!(matches!(
            decode_target(&t),
            Err(TargetError::NotUnitQuaternion(_))
        ));
        let g = Target {
            mode: Target::MODE_GRIPPER_ONLY,
            has_gripper: true,
            gripper_opening_m: 0.0,
            ..Target::default()
        };
        assert_eq!(
            decode_target(&g).unwrap(),
            DecodedTarget {
                command: None,
                gripper_opening_m: Some(0.0)
            }
        );
    }

    #[test]
    fn apply_target_accepts_refuses_and_reports_malformed_messages() {
        use crate::{MotionConfig, MotionEventKind};
        use fiveshot_robot::{HOME_JOINTS, RobotDescription, RobotModel};

        let desc = RobotDescription::new(RobotModel::Ur3);
        let mut motion = MotionController::new(desc, MotionConfig::default(), HOME_JOINTS, 0.085)
            .expect("controller");
        let mut q = HOME_JOINTS;
        q[0] += 0.1;
        let ok = joint_target(&[], &q);
        assert_eq!(motion.apply_target(&ok, 0.0), TargetOutcome::Accepted);

        q[1] = f64::NAN;
        let nan = joint_target(&[], &q);
        assert_eq!(motion.apply_target(&nan, 0.01), TargetOutcome::Refused);
        assert!(
            motion
                .drain_events()
                .iter()
                .any(|e| matches!(e.kind, MotionEventKind::TargetRejected(_))),
            "a refusal is among the controller's events"
        );

        let mut short = joint_target(&[], &[0.0; 5]);
        short.source = "teleop".into();
        match motion.apply_target(&short, 0.02) {
            TargetOutcome::Malformed(event) => {
                assert_eq!(event.rule, "malformed_target");
                assert_eq!(event.action, SafetyEvent::REJECTED);
                assert!(event.message.contains("\"teleop\""), "{}", event.message);
                assert!(event.message.contains("5 positions"), "{}", event.message);
                assert!((event.header.stamp.to_secs_f64() - 0.02).abs() < 1e-9);
            }
            other => panic!("expected a malformed-target report, got {other:?}"),
        }

        let gripper = Target {
            mode: Target::MODE_GRIPPER_ONLY,
            has_gripper: true,
            gripper_opening_m: 0.02,
            ..Target::default()
        };
        assert_eq!(motion.apply_target(&gripper, 0.03), TargetOutcome::Accepted);
    }
}
