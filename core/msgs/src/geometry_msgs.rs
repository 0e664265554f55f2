//! `geometry_msgs`: poses, twists and transforms.

use serde::{Deserialize, Serialize};

use crate::std_msgs::{HEADER, Header};

/// `geometry_msgs/msg/Point` (m).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}
crate::ros_message!(
    Point,
    POINT,
    "geometry_msgs/msg/Point",
    [],
    "float64 x\nfloat64 y\nfloat64 z\n"
);

/// `geometry_msgs/msg/Quaternion` (x, y, z, w).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}
crate::ros_message!(
    Quaternion,
    QUATERNION,
    "geometry_msgs/msg/Quaternion",
    [],
    "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"
);

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/msg/Vector3`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}
crate::ros_message!(
    Vector3,
    VECTOR3,
    "geometry_msgs/msg/Vector3",
    [],
    "float64 x\nfloat64 y\nfloat64 z\n"
);

/// `geometry_msgs/msg/Pose`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}
crate::ros_message!(
    Pose,
    POSE,
    "geometry_msgs/msg/Pose",
    [POINT, QUATERNION],
    "Point position\nQuaternion orientation\n"
);

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}
crate::ros_message!(
    PoseStamped,
    POSE_STAMPED,
    "geometry_msgs/msg/PoseStamped",
    [HEADER, POSE],
    "std_msgs/Header header\nPose pose\n"
);

/// `geometry_msgs/msg/Twist`: linear (m/s) and angular (rad/s) velocity.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}
crate::ros_message!(
    Twist,
    TWIST,
    "geometry_msgs/msg/Twist",
    [VECTOR3],
    "Vector3 linear\nVector3 angular\n"
);

/// `geometry_msgs/msg/TwistStamped`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}
crate::ros_message!(
    TwistStamped,
    TWIST_STAMPED,
    "geometry_msgs/msg/TwistStamped",
    [HEADER, TWIST],
    "std_msgs/Header header\nTwist twist\n"
);

impl Pose {
    /// The message for a nalgebra pose (`base_link_from_x`).
    pub fn from_isometry(pose: &nalgebra::Isometry3<f64>) -> Self {
        let t = pose.translation.vector;
        let q = pose.rotation.quaternion();
        Self {
            position: Point {
                x: t.x,
                y: t.y,
                z: t.z,
            },
            orientation: Quaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            },
        }
    }

    /// The nalgebra pose; the quaternion is normalised (a received one may not be unit).
    pub fn to_isometry(&self) -> nalgebra::Isometry3<f64> {
        let (p, q) = (&self.position, &self.orientation);
        nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(p.x, p.y, p.z),
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q.w, q.x, q.y, q.z,
            )),
        )
    }
}

/// `geometry_msgs/msg/Transform`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}
crate::ros_message!(
    Transform,
    TRANSFORM,
    "geometry_msgs/msg/Transform",
    [VECTOR3, QUATERNION],
    "Vector3 translation\nQuaternion rotation\n"
);

impl Transform {
    /// The message for a nalgebra transform.
    pub fn from_isometry(pose: &nalgebra::Isometry3<f64>) -> Self {
        let Pose {
            position,
            orientation,
        } = Pose::from_isometry(pose);
        Self {
            translation: Vector3 {
                x: position.x,
                y: position.y,
                z: position.z,
            },
            rotation: orientation,
        }
    }
}

/// `geometry_msgs/msg/TransformStamped`: `header.frame_id` from `child_frame_id`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}
crate::ros_message!(
    TransformStamped,
    TRANSFORM_STAMPED,
    "geometry_msgs/msg/TransformStamped",
    [HEADER, TRANSFORM],
    "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_convert_to_and_from_nalgebra() {
        let iso = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(0.3, -0.1, 0.2),
            nalgebra::UnitQuaternion::from_euler_angles(3.1, 0.2, -1.5),
        );
        let pose = Pose::from_isometry(&iso);
        assert!((pose.to_isometry().to_homogeneous() - iso.to_homogeneous()).norm() < 1e-12);
        let t = Transform::from_isometry(&iso);
        assert_eq!(
            (t.translation.x, t.translation.y, t.translation.z),
            (0.3, -0.1, 0.2)
        );
        assert_eq!(t.rotation, pose.orientation);
        // A received quaternion that is not unit is normalised.
        let mut scaled = pose;
        scaled.orientation.w *= 2.0;
        scaled.orientation.x *= 2.0;
        scaled.orientation.y *= 2.0;
        scaled.orientation.z *= 2.0;
        assert!((scaled.to_isometry().rotation.angle_to(&iso.rotation)).abs() < 1e-12);
    }
}
