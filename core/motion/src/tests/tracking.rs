//! Tracking joint, pose and twist targets; limits; re-planning; speed scaling.

use fiveshot_robot::RobotModel;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use super::*;
use crate::{MotionState, SafetyViolation};

const TARGET: Joints = [0.6, -1.2, 1.2, -1.9, -1.3, 0.8];

#[test]
fn joint_target_is_reached_within_limits() {
    let mut sim = Sim::new(controller());
    sim.stream(Command::Joints(TARGET), 3.0, 0.02);
    let last = sim.last();
    assert_eq!(last.state, MotionState::Tracking);
    assert!(max_abs_diff(&last.position_rad, &TARGET) < 1e-9, "{last:?}");
    assert!(last.velocity_rad_s.iter().all(|v| v.abs() < 1e-12));
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

#[test]
fn ur3_runs_at_125_hz() {
    let mut sim = Sim::new(controller_with(RobotModel::Ur3, MotionConfig::default()));
    assert_eq!(sim.mc.rate_hz(), 125.0);
    sim.stream(Command::Joints(TARGET), 3.0, 0.05);
    assert!(max_abs_diff(&sim.last().position_rad, &TARGET) < 1e-9);
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

#[test]
fn configured_rate_overrides_the_model() {
    let cfg = MotionConfig {
        controller_rate_hz: Some(250.0),
        ..MotionConfig::default()
    };
    let mc = controller_with(RobotModel::Ur3e, cfg);
    assert_eq!(mc.rate_hz(), 250.0);
}

#[test]
fn pose_target_is_reached() {
    let mut sim = Sim::new(controller());
    let start = sim.mc.description().fk_tcp(&HOME);
    let goal = Translation3::new(0.05, 0.1, -0.05)
        * start
        * UnitQuaternion::from_euler_angles(0.0, 0.2, 0.3);
    sim.stream(Command::TcpPose(goal), 3.0, 0.02);
    let reached = sim.mc.description().fk_tcp(&sim.last().position_rad);
    let err_m = (reached.translation.vector - goal.translation.vector).norm();
    assert!(err_m < 1e-4, "position error {err_m} m");
    assert!(reached.rotation.angle_to(&goal.rotation) < 1e-3);
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

#[test]
fn twist_moves_the_tcp_and_stops_with_the_stream() {
    let mut sim = Sim::new(controller());
    let start = sim.mc.description().fk_tcp(&HOME);
    let twist = Command::TcpTwist {
        linear_m_s: Vector3::new(0.05, 0.0, 0.0),
        angular_rad_s: Vector3::zeros(),
    };
    sim.stream(twist, 1.0, 0.01);
    // The stream ends: the watchdog stops the arm.
    for _ in 0..1000 {
        sim.step();
    }
    assert_eq!(sim.last().state, MotionState::Holding);
    let end = sim.mc.description().fk_tcp(&sim.last().position_rad);
    let moved = end.translation.vector - start.translation.vector;
    assert!((moved.x - 0.05).abs() < 0.01, "moved {moved:?}");
    assert!(
        moved.y.abs() < 1e-3 && moved.z.abs() < 1e-3,
        "moved {moved:?}"
    );
    let turned = end.rotation.angle_to(&start.rotation);
    assert!(turned < 1e-3, "turned {turned}");
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
    let kinds = sim.kinds();
    assert!(kinds.iter().any(|k| matches!(
        k,
        MotionEventKind::StopStarted(crate::StopCause::Violation(
            SafetyViolation::WatchdogExpired { .. }
        ))
    )));
}

#[test]
fn angular_twist_rotates_about_the_tcp() {
    let mut sim = Sim::new(controller());
    let start = sim.mc.description().fk_tcp(&HOME);
    let twist = Command::TcpTwist {
        linear_m_s: Vector3::zeros(),
        angular_rad_s: Vector3::new(0.0, 0.0, 0.5),
    };
    sim.stream(twist, 0.5, 0.01);
    for _ in 0..1000 {
        sim.step();
    }
    let end = sim.mc.description().fk_tcp(&sim.last().position_rad);
    assert!((end.translation.vector - start.translation.vector).norm() < 2e-3);
    // The arm lags the twist while it accelerates (acceleration and jerk limits), follows it
    // for the 0.5 s of streaming plus the 0.1 s the watchdog lets the last twist run, then
    // the watchdog's fault stop brakes it within ~0.1 s: about 0.17 rad, never more than the
    // 0.3 rad the twist asked for.
    let turned = end.rotation.angle_to(&start.rotation);
    assert!((0.12..0.3).contains(&turned), "turned {turned}");
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

#[test]
fn new_target_mid_motion_changes_course_without_a_jump() {
    let mut sim = Sim::new(controller());
    sim.stream(Command::Joints(TARGET), 0.4, 0.02);
    let before = sim.last();
    assert!(
        before.velocity_rad_s[0] > 0.3,
        "moving towards the first target: {before:?}"
    );
    let other: Joints = [-0.5, -1.7, 1.8, -1.5, -1.8, -0.4];
    sim.stream(Command::Joints(other), 3.5, 0.02);
    assert!(max_abs_diff(&sim.last().position_rad, &other) < 1e-9);
    // Joint 0 reversed (it was heading to +0.6, now to -0.5) ...
    assert!(sim.log.iter().any(|s| s.velocity_rad_s[0] < -0.3));
    // ... and velocity, acceleration and jerk stayed bounded through the switch.
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

#[test]
fn speed_scaling_scales_velocity_and_acceleration() {
    let mut sim = Sim::new(controller());
    sim.mc.set_speed_scaling(0.25, 0.0).expect("scaling");
    sim.stream(Command::Joints(TARGET), 5.0, 0.02);
    assert!(max_abs_diff(&sim.last().position_rad, &TARGET) < 1e-9);
    assert_kinematic_limits(&sim.log, &sim.mc, 0.25);

    // Lowering it mid-motion re-plans; speeds then settle under the new limit.
    let mut sim = Sim::new(controller());
    sim.stream(
        Command::Joints([1.5, -1.2, 1.2, -1.9, -1.3, 0.8]),
        0.6,
        0.02,
    );
    sim.mc.set_speed_scaling(0.2, sim.now_s).expect("scaling");
    let switch = sim.log.len();
    sim.stream(
        Command::Joints([1.5, -1.2, 1.2, -1.9, -1.3, 0.8]),
        6.0,
        0.02,
    );
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
    let settled = &sim.log[switch + 600..];
    assert_kinematic_limits(settled, &sim.mc, 0.2);
}

#[test]
fn speed_scaling_zero_pauses_and_resumes() {
    let mut sim = Sim::new(controller());
    sim.stream(Command::Joints(TARGET), 0.3, 0.02);
    sim.mc.set_speed_scaling(0.0, sim.now_s).expect("scaling");
    sim.stream(Command::Joints(TARGET), 1.5, 0.02);
    assert_eq!(sim.last().state, MotionState::Holding);
    let held = sim.last().position_rad;
    assert!(max_abs_diff(&held, &TARGET) > 0.1);
    sim.mc.set_speed_scaling(1.0, sim.now_s).expect("scaling");
    sim.stream(Command::Joints(TARGET), 3.0, 0.02);
    assert!(max_abs_diff(&sim.last().position_rad, &TARGET) < 1e-9);
    let kinds = sim.kinds();
    assert!(kinds.contains(&MotionEventKind::StopStarted(
        crate::StopCause::SpeedScalingZero
    )));
    assert!(kinds.contains(&MotionEventKind::Resumed));
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

#[test]
fn gripper_is_rate_limited() {
    let mut sim = Sim::new(controller());
    sim.mc
        .set_target(Command::Joints(HOME), Some(0.0), 0.0)
        .expect("accepted");
    let max_speed_m_s = sim.mc.description().gripper.max_speed_m_s;
    let dt_s = sim.mc.dt_s();
    let mut prev_m = sim.mc.gripper_opening_m();
    let cycles = (0.085 / max_speed_m_s / dt_s).ceil() as usize;
    for _ in 0..cycles + 5 {
        let s = sim.step();
        assert!((s.gripper_opening_m - prev_m).abs() <= max_speed_m_s * dt_s + 1e-12);
        assert!(s.gripper_velocity_m_s.abs() <= max_speed_m_s + 1e-12);
        prev_m = s.gripper_opening_m;
    }
    assert_eq!(sim.last().gripper_opening_m, 0.0);
}

#[test]
fn controller_is_deterministic() {
    let run = || {
        let mut sim = Sim::new(controller());
        sim.stream(Command::Joints(TARGET), 0.5, 0.02);
        sim.stream(
            Command::TcpTwist {
                linear_m_s: Vector3::new(0.0, 0.03, 0.02),
                angular_rad_s: Vector3::new(0.1, 0.0, 0.0),
            },
            0.5,
            0.01,
        );
        sim.log
    };
    assert_eq!(run(), run());
}
