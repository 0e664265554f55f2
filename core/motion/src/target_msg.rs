//! `fiveshot_msgs/Target` from the bus into a [`Command`], shared by both drivers.

use fiveshot_msgs::fiveshot_msgs::Target;
use fiveshot_robot::{JOINT_NAMES, Joints};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::Command;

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
}
