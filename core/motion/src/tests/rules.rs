//! Every safety rule refuses its violation with the right structured error, and the arm keeps
//! following the previous target exactly as if the bad command had never come.

use std::f64::consts::PI;

use fiveshot_robot::JOINT_NAMES;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::{
    Axis, JointPositionLimits, JointVelocityLimits, MotionState, SafetyRule, SafetyViolation,
};

const GOOD: Joints = [0.5, -1.3, 1.3, -1.7, -1.4, 0.5];

fn pose_at(x: f64, y: f64, z: f64) -> Isometry3<f64> {
    let down = controller().description().fk_tcp(&HOME).rotation;
    Isometry3::from_parts(Translation3::new(x, y, z), down)
}

/// Sends `bad` mid-motion; it must fail with an error `expect` accepts, be recorded, and leave
/// the output identical to a run that never saw it.
fn assert_refused(bad: Command, gripper_m: Option<f64>, expect: impl Fn(&SafetyViolation) -> bool) {
    let mut with_bad = Sim::new(controller());
    let mut reference = Sim::new(controller());
    for sim in [&mut with_bad, &mut reference] {
        sim.stream(Command::Joints(GOOD), 0.3, 0.02);
        let _ = sim.kinds();
    }
    let err = with_bad
        .mc
        .set_target(bad, gripper_m, with_bad.now_s)
        .unwrap_err();
    assert!(expect(&err), "unexpected error {err:?}");
    assert!(!err.to_string().is_empty());
    assert_eq!(with_bad.kinds(), vec![MotionEventKind::TargetRejected(err)]);
    for sim in [&mut with_bad, &mut reference] {
        sim.stream(Command::Joints(GOOD), 2.5, 0.02);
    }
    assert_eq!(
        with_bad.log, reference.log,
        "the refused command changed the motion"
    );
    assert!(max_abs_diff(&with_bad.last().position_rad, &GOOD) < 1e-9);
    assert_eq!(
        with_bad.last().gripper_opening_m,
        reference.last().gripper_opening_m
    );
}

#[test]
fn joint_position_limit() {
    let mut q = GOOD;
    q[2] = 3.5;
    assert_refused(Command::Joints(q), None, |e| {
        *e == SafetyViolation::OutOfLimit {
            joint: "elbow_joint",
            value: 3.5,
            limit: PI,
        }
    });
}

#[test]
fn non_finite_joint() {
    let mut q = GOOD;
    q[4] = f64::NAN;
    assert_refused(Command::Joints(q), None, |e| {
        *e == SafetyViolation::NonFinite {
            field: JOINT_NAMES[4],
        }
    });
}

#[test]
fn workspace_box() {
    assert_refused(Command::TcpPose(pose_at(0.7, 0.0, 0.2)), None, |e| {
        *e == SafetyViolation::Workspace {
            axis: Axis::X,
            value_m: 0.7,
            min_m: -0.6,
            max_m: 0.6,
        }
    });
}

#[test]
fn floor_plane_for_a_pose() {
    assert_refused(Command::TcpPose(pose_at(-0.3, -0.1, 0.005)), None, |e| {
        *e == SafetyViolation::BelowFloor {
            z_m: 0.005,
            min_z_m: 0.01,
        }
    });
}

#[test]
fn floor_plane_for_joints() {
    // Lower the arm by swinging the shoulder forward until the TCP is under the table.
    let desc = controller().description().clone();
    let q = (0..200)
        .map(|k| {
            let mut q = HOME;
            q[1] += 0.01 * f64::from(k);
            q
        })
        .find(|q| desc.fk_tcp(q).translation.z < 0.0)
        .expect("a configuration below the table");
    assert_refused(Command::Joints(q), None, |e| {
        matches!(e, SafetyViolation::BelowFloor { .. })
    });
}

#[test]
fn ik_failure() {
    // Inside the box, out of reach.
    assert_refused(Command::TcpPose(pose_at(0.55, 0.55, 0.7)), None, |e| {
        matches!(e, SafetyViolation::Ik(_))
    });
}

#[test]
fn malformed_pose() {
    let mut p = pose_at(-0.3, -0.1, 0.2);
    p.translation.y = f64::INFINITY;
    assert_refused(Command::TcpPose(p), None, |e| {
        *e == SafetyViolation::NonFinite {
            field: "tcp_pose.translation",
        }
    });
    let skewed = Isometry3::from_parts(
        Translation3::new(-0.3, -0.1, 0.2),
        UnitQuaternion::new_unchecked(Quaternion::new(0.5, 0.5, 0.0, 0.0)),
    );
    assert_refused(Command::TcpPose(skewed), None, |e| {
        matches!(
            e,
            SafetyViolation::Malformed {
                field: "tcp_pose.rotation",
                ..
            }
        )
    });
}

#[test]
fn twist_checks() {
    let twist = |lin: [f64; 3], ang: [f64; 3]| Command::TcpTwist {
        linear_m_s: Vector3::from(lin),
        angular_rad_s: Vector3::from(ang),
    };
    assert_refused(twist([0.0, f64::NAN, 0.0], [0.0; 3]), None, |e| {
        *e == SafetyViolation::NonFinite {
            field: "twist.linear_m_s",
        }
    });
    assert_refused(twist([0.0; 3], [0.0, 0.0, f64::INFINITY]), None, |e| {
        *e == SafetyViolation::NonFinite {
            field: "twist.angular_rad_s",
        }
    });
    assert_refused(twist([0.6, 0.0, 0.0], [0.0; 3]), None, |e| {
        *e == SafetyViolation::TcpSpeed {
            quantity: "linear",
            value: 0.6,
            limit: 0.5,
        }
    });
    assert_refused(twist([0.0; 3], [0.0, 3.0, 0.0]), None, |e| {
        *e == SafetyViolation::TcpSpeed {
            quantity: "angular",
            value: 3.0,
            limit: 2.0,
        }
    });
    // Straight down at 0.5 m/s: the end point of the twist is under the table.
    assert_refused(twist([0.0, 0.0, -0.5], [0.0; 3]), None, |e| {
        matches!(e, SafetyViolation::BelowFloor { .. })
    });
}

#[test]
fn gripper_opening() {
    assert_refused(Command::Joints(GOOD), Some(0.1), |e| {
        *e == SafetyViolation::GripperOutOfRange {
            value_m: 0.1,
            min_m: 0.0,
            max_m: 0.085,
        }
    });
    assert_refused(Command::Joints(GOOD), Some(-0.01), |e| {
        matches!(e, SafetyViolation::GripperOutOfRange { .. })
    });
    assert_refused(Command::Stop, Some(f64::NAN), |e| {
        *e == SafetyViolation::NonFinite {
            field: "gripper_opening_m",
        }
    });
}

#[test]
fn planned_path_through_the_table() {
    // Both ends are fine, the joint-space path between them is not: found by a seeded search.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut mc = controller();
    let mut found = None;
    for _ in 0..5000 {
        let q: Joints = std::array::from_fn(|i| HOME[i] + rng.random_range(-1.6..1.6));
        match mc.set_target(Command::Joints(q), None, 0.0) {
            Err(SafetyViolation::Path { at_s, violation }) => {
                found = Some((q, at_s, violation));
                break;
            }
            Ok(()) => mc = controller(),
            Err(_) => {}
        }
    }
    let (q, at_s, violation) = found.expect("a target whose path leaves the limits");
    assert!(at_s > 0.0);
    assert!(
        matches!(
            *violation,
            SafetyViolation::BelowFloor { .. } | SafetyViolation::Workspace { .. }
        ),
        "{violation:?}"
    );
    assert_refused(Command::Joints(q), None, |e| {
        matches!(e, SafetyViolation::Path { .. })
    });
}

#[test]
fn speed_scaling_out_of_range() {
    let mut mc = controller();
    assert_eq!(
        mc.set_speed_scaling(1.5, 0.0),
        Err(SafetyViolation::SpeedScaling { value: 1.5 })
    );
    assert!(mc.set_speed_scaling(f64::NAN, 0.0).is_err());
    assert_eq!(mc.speed_scaling(), 1.0);
    assert_eq!(mc.drain_events().len(), 2);
}

#[test]
fn twist_end_point_holds_the_tcp_above_the_table() {
    let mut sim = Sim::new(controller());
    let floor_m = 0.01;
    let twist = Command::TcpTwist {
        linear_m_s: Vector3::new(0.0, 0.0, -0.1),
        angular_rad_s: Vector3::zeros(),
    };
    let mut refused = 0;
    for cycle in 0..1500 {
        if cycle % 5 == 0 && sim.set(twist).is_err() {
            refused += 1;
        }
        let s = sim.step();
        let z = sim.mc.description().fk_tcp(&s.position_rad).translation.z;
        assert!(z >= floor_m - 1e-9, "TCP at {z} m");
    }
    assert!(refused > 0);
    // The stream ends: the watchdog stops and holds the arm.
    for _ in 0..500 {
        sim.step();
    }
    let lowest = sim
        .log
        .iter()
        .map(|s| sim.mc.description().fk_tcp(&s.position_rad).translation.z)
        .fold(f64::INFINITY, f64::min);
    assert!(
        lowest < 0.06,
        "the twist moved down towards the table: lowest {lowest}"
    );
    let kinds = sim.kinds();
    assert!(kinds.iter().any(|k| matches!(
        k,
        MotionEventKind::TargetRejected(SafetyViolation::BelowFloor { .. })
    )));
    assert_eq!(sim.last().state, MotionState::Holding);
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

#[test]
fn rules_directly() {
    let desc = controller().description().clone();
    let pos = JointPositionLimits::from_description(&desc);
    let mut q = [0.0; 6];
    q[0] = -7.0;
    assert_eq!(
        pos.check_joints(&q, &[0.0; 6]),
        Err(SafetyViolation::OutOfLimit {
            joint: "shoulder_pan_joint",
            value: -7.0,
            limit: -2.0 * PI
        })
    );
    let vel = JointVelocityLimits::from_description(&desc);
    let mut v = [0.0; 6];
    v[5] = -7.0;
    assert_eq!(
        vel.check_joints(&[0.0; 6], &v),
        Err(SafetyViolation::VelocityLimit {
            joint: "wrist_3_joint",
            value_rad_s: -7.0,
            limit_rad_s: desc.joints[5].max_velocity_rad_s
        })
    );
    assert_eq!(
        controller().rules().names(),
        vec![
            "joint_position_limits",
            "joint_velocity_limits",
            "floor_plane",
            "workspace_box"
        ]
    );
}

#[test]
fn initial_state_is_checked() {
    let desc = controller().description().clone();
    let mut q = HOME;
    q[2] = 4.0;
    let err = MotionController::new(desc.clone(), MotionConfig::default(), q, 0.0).unwrap_err();
    assert!(matches!(
        err,
        crate::MotionError::InitialState(SafetyViolation::OutOfLimit { .. })
    ));
    let err = MotionController::new(desc, MotionConfig::default(), HOME, 0.2).unwrap_err();
    assert!(matches!(
        err,
        crate::MotionError::InitialState(SafetyViolation::GripperOutOfRange { .. })
    ));
}
