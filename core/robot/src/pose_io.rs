//! Joint vectors and poses as people type and read them (the `fiveshot robot` command, logs).

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use crate::Joints;

/// A safe, singularity-free configuration above the table: shoulder lifted, elbow bent, the
/// gripper pointing down. Drivers start here and IK seeds default to it.
pub const HOME_JOINTS: Joints = [
    0.0,
    -std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

/// A value list that does not have the expected length or holds a non-finite number.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseError {
    #[error("expected {expected} values ({what}), got {got}")]
    Length {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{what}: value {index} is not finite ({value})")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
}

fn check(values: &[f64], what: &'static str, expected: usize) -> Result<(), ParseError> {
    if values.len() != expected {
        return Err(ParseError::Length {
            what,
            expected,
            got: values.len(),
        });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ParseError::NonFinite {
            what,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

/// Six joint angles (rad) from a slice.
pub fn joints_from_slice(values: &[f64]) -> Result<Joints, ParseError> {
    check(values, "joint angles in rad", 6)?;
    let mut q = [0.0; 6];
    q.copy_from_slice(values);
    Ok(q)
}

/// A named joint vector (a `sensor_msgs/JointState`'s names with its positions or velocities)
/// in [`crate::JOINT_NAMES`] order: joints are found by name, never by position, so a message
/// in another order (a ROS bag's alphabetical one) reads right and one that lacks an arm joint
/// is an error, never a 0.
pub fn joints_by_name(names: &[String], values: &[f64]) -> Result<Joints, JointNameError> {
    if names.len() != values.len() {
        return Err(JointNameError::Lengths {
            names: names.len(),
            values: values.len(),
        });
    }
    let mut q = [0.0; 6];
    for (slot, joint) in q.iter_mut().zip(crate::JOINT_NAMES) {
        let k = names
            .iter()
            .position(|n| n == joint)
            .ok_or_else(|| JointNameError::Missing {
                joint,
                names: names.join(", "),
            })?;
        *slot = values[k];
    }
    Ok(q)
}

/// Why [`joints_by_name`] failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JointNameError {
    #[error("{names} joint names for {values} values")]
    Lengths { names: usize, values: usize },
    #[error("no {joint} among the joints [{names}]")]
    Missing { joint: &'static str, names: String },
}

/// A pose from `x y z` (m) and `roll pitch yaw` (rad, extrinsic X-Y-Z as in ROS).
pub fn pose_from_xyz_rpy(values: &[f64]) -> Result<Isometry3<f64>, ParseError> {
    check(values, "x y z roll pitch yaw", 6)?;
    Ok(Isometry3::from_parts(
        Translation3::new(values[0], values[1], values[2]),
        UnitQuaternion::from_euler_angles(values[3], values[4], values[5]),
    ))
}

/// `x y z (m)  roll pitch yaw (rad)  qx qy qz qw`.
pub fn format_pose(pose: &Isometry3<f64>) -> String {
    let t = pose.translation.vector;
    let (roll, pitch, yaw) = pose.rotation.euler_angles();
    let q = pose.rotation.quaternion();
    format!(
        "xyz_m: {:.6} {:.6} {:.6}  rpy_rad: {roll:.6} {pitch:.6} {yaw:.6}  quat_xyzw: {:.6} {:.6} {:.6} {:.6}",
        t.x, t.y, t.z, q.i, q.j, q.k, q.w
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_round_trips_through_xyz_rpy() {
        let pose = pose_from_xyz_rpy(&[0.3, -0.1, 0.2, 3.0, 0.1, -0.5]).unwrap();
        let (r, p, y) = pose.rotation.euler_angles();
        assert!((r - 3.0).abs() < 1e-12 && (p - 0.1).abs() < 1e-12 && (y + 0.5).abs() < 1e-12);
        assert!(format_pose(&pose).starts_with("xyz_m: 0.300000 -0.100000 0.200000"));
    }

    #[test]
    fn joints_are_found_by_name() {
        // ROS bags list joints alphabetically; a gripper joint may ride along.
        let mut names: Vec<String> = crate::JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect();
        names.reverse();
        names.push("finger_joint".into());
        let values = [5.0, 4.0, 3.0, 2.0, 1.0, 0.0, 9.0];
        assert_eq!(
            joints_by_name(&names, &values).unwrap(),
            [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        );
        names.remove(2);
        let err = joints_by_name(&names, &values[1..])
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("no wrist_1_joint among"), "{err}");
        assert!(joints_by_name(&names, &values).is_err());
    }

    #[test]
    fn bad_lists_are_named() {
        assert_eq!(
            joints_from_slice(&[0.0; 5]).unwrap_err().to_string(),
            "expected 6 values (joint angles in rad), got 5"
        );
        assert!(
            joints_from_slice(&[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0])
                .unwrap_err()
                .to_string()
                .contains("value 1")
        );
    }

    #[test]
    fn home_is_within_limits() {
        let desc = crate::RobotDescription::new(crate::RobotModel::Ur3);
        assert!(desc.within_limits(&HOME_JOINTS));
    }
}
