//! The action and proprioception vectors the models see.
//!
//! - **Action step** (7): the target TCP pose relative to the TCP at the sample time: position
//!   offset (3, m) in the [`ActionFrame`] (the robot base's axes by default, or the tool's),
//!   rotation offset `R_tcp^T R_target` as a rotation vector (3, rad; in the tool's axes
//!   either way), and the absolute gripper opening (1, m). Relative chunks make a skill ("lift 10 cm",
//!   "rotate a quarter turn") the same wherever it happens, which is what a skill codebook shared
//!   across tasks needs; the gripper opening stays absolute because open/closed is a state.
//! - **Proprioception** (16): joint positions (6, rad), TCP position (3, m), TCP rotation as the
//!   first two columns of its matrix (6, continuous unlike quaternions or Euler angles), gripper
//!   opening (1, m).

use nalgebra::{Isometry3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};

pub const ACTION_DIM: usize = 7;
pub const PROPRIO_DIM: usize = 16;

/// The axes an action step's position offset is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionFrame {
    /// The robot base's: `p_target - p_tcp`. "Toward the robot" is the same offset wherever
    /// the gripper points.
    #[default]
    Base,
    /// The tool's: `R_tcp^T (p_target - p_tcp)`, the frame the wrist camera sees in. "Forward
    /// along the jaw" is the same offset whatever the wrist's yaw.
    Tool,
}

impl ActionFrame {
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::Base => "base",
            Self::Tool => "tool",
        }
    }

    /// A base-frame action step ([`encode_action`]) written in this frame at `tcp`.
    pub fn from_base(self, tcp: &Isometry3<f64>, a: &[f64; ACTION_DIM]) -> [f64; ACTION_DIM] {
        match self {
            Self::Base => *a,
            Self::Tool => {
                let p = tcp.rotation.inverse() * Vector3::new(a[0], a[1], a[2]);
                [p.x, p.y, p.z, a[3], a[4], a[5], a[6]]
            }
        }
    }

    /// An action step in this frame at `tcp`, written in the base's axes.
    pub fn to_base(self, tcp: &Isometry3<f64>, a: &[f64]) -> [f64; ACTION_DIM] {
        let mut out = [0.0; ACTION_DIM];
        out.copy_from_slice(&a[..ACTION_DIM]);
        if self == Self::Tool {
            let p = tcp.rotation * Vector3::new(a[0], a[1], a[2]);
            out[..3].copy_from_slice(&[p.x, p.y, p.z]);
        }
        out
    }
}

impl std::fmt::Display for ActionFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for ActionFrame {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "base" => Ok(Self::Base),
            "tool" => Ok(Self::Tool),
            _ => Err(format!("unknown action frame `{s}` (base, tool)")),
        }
    }
}

/// A TCP pose as recorded: x y z, qx qy qz qw.
pub fn pose_from_array(p: &[f64; 7]) -> Isometry3<f64> {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(p[6], p[3], p[4], p[5]));
    Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), q)
}

/// One recorded action step (`[x y z qx qy qz qw gripper]`, absolute) relative to `tcp`, the
/// position offset in the base frame.
pub fn encode_action(tcp: &Isometry3<f64>, step: &[f64; 8]) -> [f64; ACTION_DIM] {
    let target = pose_from_array(&[
        step[0], step[1], step[2], step[3], step[4], step[5], step[6],
    ]);
    let dp = target.translation.vector - tcp.translation.vector;
    let dr = (tcp.rotation.inverse() * target.rotation).scaled_axis();
    [dp.x, dp.y, dp.z, dr.x, dr.y, dr.z, step[7]]
}

/// The absolute target pose and gripper opening of a base-frame action step predicted at `tcp`
/// (see [`ActionFrame::to_base`] for the tool frame).
pub fn decode_action(tcp: &Isometry3<f64>, a: &[f64]) -> (Isometry3<f64>, f64) {
    let p = tcp.translation.vector + Vector3::new(a[0], a[1], a[2]);
    let r = tcp.rotation * UnitQuaternion::from_scaled_axis(Vector3::new(a[3], a[4], a[5]));
    (Isometry3::from_parts(Translation3::from(p), r), a[6])
}

/// The proprioception vector.
pub fn proprio(joints: &[f64], tcp: &Isometry3<f64>, gripper_m: f64) -> [f64; PROPRIO_DIM] {
    let mut v = [0.0; PROPRIO_DIM];
    for (slot, q) in v.iter_mut().zip(joints.iter().take(6)) {
        *slot = *q;
    }
    let t = tcp.translation.vector;
    v[6..9].copy_from_slice(&[t.x, t.y, t.z]);
    let m: Rotation3<f64> = tcp.rotation.to_rotation_matrix();
    let m = m.matrix();
    v[9..15].copy_from_slice(&[
        m[(0, 0)],
        m[(1, 0)],
        m[(2, 0)],
        m[(0, 1)],
        m[(1, 1)],
        m[(2, 1)],
    ]);
    v[15] = gripper_m;
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_round_trip_through_the_relative_encoding() {
        let tcp = Isometry3::from_parts(
            Translation3::new(0.3, -0.1, 0.2),
            UnitQuaternion::from_euler_angles(3.1, 0.1, -0.4),
        );
        let target = Isometry3::from_parts(
            Translation3::new(0.32, -0.05, 0.15),
            UnitQuaternion::from_euler_angles(3.0, 0.15, 0.2),
        );
        let q = target.rotation.quaternion();
        let t = target.translation.vector;
        let step = [t.x, t.y, t.z, q.i, q.j, q.k, q.w, 0.04];
        let a = encode_action(&tcp, &step);
        assert!((a[0] - 0.02).abs() < 1e-12 && (a[2] + 0.05).abs() < 1e-12);
        let (back, g) = decode_action(&tcp, &a);
        assert!((back.translation.vector - t).norm() < 1e-12);
        assert!(back.rotation.angle_to(&target.rotation) < 1e-9);
        assert_eq!(g, 0.04);
        // The same motion elsewhere encodes the same (position offsets are in the base frame,
        // rotation offsets in the TCP frame).
        let shifted = Isometry3::from_parts(Translation3::new(0.1, 0.2, 0.3), tcp.rotation);
        let step2 = [t.x - 0.2, t.y + 0.3, t.z + 0.1, q.i, q.j, q.k, q.w, 0.04];
        let a2 = encode_action(&shifted, &step2);
        for (x, y) in a.iter().zip(&a2) {
            assert!((x - y).abs() < 1e-9);
        }
    }

    #[test]
    fn proprio_layout() {
        let tcp =
            Isometry3::from_parts(Translation3::new(0.3, 0.0, 0.2), UnitQuaternion::identity());
        let p = proprio(&[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], &tcp, 0.05);
        assert_eq!(&p[..6], &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        assert_eq!(&p[6..9], &[0.3, 0.0, 0.2]);
        assert_eq!(&p[9..15], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        assert_eq!(p[15], 0.05);
    }

    #[test]
    fn tool_frame_round_trips_and_reads_along_the_tool() {
        // The TCP yawed 90 degrees about the base z axis, pointing down (rotated pi about x).
        let tcp = Isometry3::from_parts(
            Translation3::new(0.3, -0.1, 0.2),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2)
                * UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        );
        // A target 5 cm along base +y, same orientation, gripper 0.04.
        let q = tcp.rotation.into_inner();
        let step = [0.3, -0.05, 0.2, q.i, q.j, q.k, q.w, 0.04];
        let base = encode_action(&tcp, &step);
        assert!((base[1] - 0.05).abs() < 1e-12 && base[0].abs() < 1e-12);
        let tool = ActionFrame::Tool.from_base(&tcp, &base);
        // After the 90 degree yaw, base +y is the tool's +x (the flip about x leaves x alone).
        let expected = tcp.rotation.inverse() * Vector3::new(0.0, 0.05, 0.0);
        for i in 0..3 {
            assert!(
                (tool[i] - expected[i]).abs() < 1e-12,
                "{tool:?} vs {expected:?}"
            );
        }
        assert!((tool[0] - 0.05).abs() < 1e-12, "{tool:?}");
        assert_eq!(&tool[3..], &base[3..]);
        let back = ActionFrame::Tool.to_base(&tcp, &tool);
        for i in 0..ACTION_DIM {
            assert!((back[i] - base[i]).abs() < 1e-12);
        }
        assert_eq!(ActionFrame::Base.from_base(&tcp, &base), base);
        let (target, grip) = decode_action(&tcp, &back);
        assert!((target.translation.vector.y + 0.05).abs() < 1e-12);
        assert_eq!(grip, 0.04);
    }
}
