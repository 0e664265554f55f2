//! Stop command, watchdog and the output monitor.

use std::cell::Cell;
use std::rc::Rc;

use super::*;
use crate::{MotionState, SafetyRule, SafetyViolation, StopCause};

const TARGET: Joints = [1.2, -1.0, 0.9, -1.9, -0.8, 1.5];

/// Upper bound of a jerk-limited stop from (v0, a0): ramp the acceleration to full braking,
/// brake, ramp it back to zero.
fn stop_bound_s(v0: f64, a0: f64, a_max: f64, j_max: f64) -> f64 {
    (a0.abs() + a_max) / j_max + (v0.abs() + a0 * a0 / (2.0 * j_max)) / a_max + a_max / j_max
}

#[test]
fn stop_reaches_zero_velocity_in_jerk_limited_time_then_holds() {
    let mut sim = Sim::new(controller());
    sim.stream(Command::Joints(TARGET), 0.6, 0.02);
    let moving = sim.last();
    assert_eq!(moving.state, MotionState::Tracking);
    let cfg = sim.mc.config().clone();
    let bound_s = (0..6)
        .map(|i| {
            stop_bound_s(
                moving.velocity_rad_s[i],
                moving.acceleration_rad_s2[i],
                cfg.max_acceleration_rad_s2[i],
                cfg.max_jerk_rad_s3[i],
            )
        })
        .fold(0.0, f64::max);
    let fastest_possible_s = (0..6)
        .map(|i| moving.velocity_rad_s[i].abs() / cfg.max_acceleration_rad_s2[i])
        .fold(0.0, f64::max);
    assert!(fastest_possible_s > 0.1, "the arm was moving: {moving:?}");

    sim.set(Command::Stop).expect("stop");
    let start_s = sim.now_s;
    while sim.step().state == MotionState::Stopping {
        assert!(sim.now_s - start_s < 5.0, "stop never finished");
    }
    let took_s = sim.now_s - start_s;
    assert!(
        took_s <= bound_s + 2.0 * sim.mc.dt_s(),
        "stop took {took_s} s, bound {bound_s} s"
    );
    assert!(
        took_s >= fastest_possible_s,
        "faster than physics: {took_s} s"
    );
    let held = sim.last();
    assert_eq!(held.state, MotionState::Holding);
    assert!(held.velocity_rad_s.iter().all(|v| v.abs() < 1e-9));
    for _ in 0..200 {
        let s = sim.step();
        assert_eq!(s.position_rad, held.position_rad);
        assert_eq!(s.velocity_rad_s, [0.0; 6]);
        assert_eq!(s.state, MotionState::Holding);
    }
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
    let kinds = sim.kinds();
    assert_eq!(
        kinds,
        vec![
            MotionEventKind::Resumed,
            MotionEventKind::StopStarted(StopCause::Commanded),
            MotionEventKind::Holding
        ]
    );
}

#[test]
fn watchdog_stops_holds_and_a_fresh_target_resumes() {
    let mut sim = Sim::new(controller());
    sim.stream(Command::Joints(TARGET), 0.4, 0.02);
    let last_sent_s = sim.last_accepted_s;
    let _ = sim.kinds();
    // No more targets.
    let mut stop_seen_s = None;
    for _ in 0..1500 {
        let s = sim.step();
        if s.state != MotionState::Tracking && stop_seen_s.is_none() {
            stop_seen_s = Some(sim.now_s);
        }
    }
    let stop_s = stop_seen_s.expect("watchdog stopped the arm");
    let timeout_s = sim.mc.config().watchdog_timeout_s;
    assert!(stop_s - last_sent_s > timeout_s - 1e-9);
    assert!(
        stop_s - last_sent_s < timeout_s + 0.03,
        "stopped {} s after",
        stop_s - last_sent_s
    );
    assert_eq!(sim.last().state, MotionState::Holding);
    let kinds = sim.kinds();
    match &kinds[..] {
        [
            MotionEventKind::StopStarted(StopCause::Violation(SafetyViolation::WatchdogExpired {
                age_s,
                timeout_s: t,
            })),
            MotionEventKind::Holding,
        ] => {
            assert!(*age_s > 0.1 && *age_s < 0.13, "{age_s}");
            assert_eq!(*t, 0.1);
        }
        other => panic!("unexpected events {other:?}"),
    }
    assert!(
        max_abs_diff(&sim.last().position_rad, &TARGET) > 0.05,
        "stopped short of it"
    );

    sim.stream(Command::Joints(TARGET), 3.0, 0.02);
    assert!(max_abs_diff(&sim.last().position_rad, &TARGET) < 1e-9);
    assert_eq!(sim.kinds().first(), Some(&MotionEventKind::Resumed));
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

/// A watchdog stop from full speed: a 50 Hz joint stream dies while the base turns at
/// ~3.1 rad/s. The fault-stop limits bring the arm to rest within 0.5 s of the last target
/// (the normal motion limits took 1.25 s and about 2 rad of base rotation).
#[test]
fn a_watchdog_stop_from_full_speed_is_at_rest_within_half_a_second() {
    for model in [RobotModel::Ur3, RobotModel::Ur3e] {
        let mut sim = Sim::new(controller_with(model, MotionConfig::default()));
        let mut far = HOME;
        far[0] = 6.0;
        sim.stream(Command::Joints(far), 1.5, 0.02);
        let moving = sim.last();
        let v_max = sim.mc.description().joints[0].max_velocity_rad_s;
        assert!(
            moving.velocity_rad_s[0] > 0.95 * v_max,
            "{model:?}: base at {} rad/s",
            moving.velocity_rad_s[0]
        );
        let (last_s, q_last) = (sim.last_accepted_s, moving.position_rad[0]);
        while sim.step().state != MotionState::Holding {
            assert!(sim.now_s - last_s < 5.0, "never came to rest");
        }
        let to_rest_s = sim.now_s - last_s;
        let travel_rad = sim.last().position_rad[0] - q_last;
        assert!(
            to_rest_s <= 0.5,
            "{model:?}: at rest {to_rest_s:.3} s after the last target (travel {travel_rad:.3} rad)"
        );
        assert!(travel_rad < 0.75, "{model:?}: {travel_rad:.3} rad to rest");
        assert!(
            sim.kinds().iter().any(|k| matches!(
                k,
                MotionEventKind::StopStarted(StopCause::Violation(
                    SafetyViolation::WatchdogExpired { .. }
                ))
            )),
            "{model:?}: not a watchdog stop"
        );
        assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
    }
}

/// A fault stop runs to rest: a target that arrives while it brakes is refused (it would
/// carry the fault-stop deceleration into a trajectory under the motion limits), one after it
/// holds is followed again.
#[test]
fn targets_during_a_fault_stop_are_refused_until_it_holds() {
    let mut sim = Sim::new(controller());
    let mut far = HOME;
    far[0] = 6.0;
    sim.stream(Command::Joints(far), 1.0, 0.02);
    while sim.step().state != MotionState::Stopping {}
    assert_eq!(
        sim.set(Command::Joints(far)),
        Err(SafetyViolation::FaultStopping)
    );
    // A stop is still accepted (it changes nothing).
    sim.set(Command::Stop).expect("stop during a fault stop");
    while sim.step().state != MotionState::Holding {}
    sim.set(Command::Joints(far))
        .expect("followed again once holding");
    sim.step();
    assert_eq!(sim.last().state, MotionState::Tracking);
    assert!(sim.kinds().contains(&MotionEventKind::TargetRejected(
        SafetyViolation::FaultStopping
    )));
    assert_kinematic_limits(&sim.log, &sim.mc, 1.0);
}

/// A commanded stop (the operator's deadman) keeps the gentler motion limits.
#[test]
fn a_commanded_stop_brakes_with_the_motion_limits() {
    let mut sim = Sim::new(controller());
    let mut far = HOME;
    far[0] = 6.0;
    sim.stream(Command::Joints(far), 1.5, 0.02);
    sim.set(Command::Stop).expect("stop");
    let a_max = sim.mc.config().max_acceleration_rad_s2[0];
    let start = sim.log.len();
    while sim.step().state == MotionState::Stopping {}
    for s in &sim.log[start..] {
        assert!(s.acceleration_rad_s2[0].abs() <= a_max + 1e-6, "{s:?}");
    }
}

#[test]
fn stop_while_holding_is_quiet_and_sets_the_gripper() {
    let mut sim = Sim::new(controller());
    sim.mc
        .set_target(Command::Stop, Some(0.04), 0.0)
        .expect("stop");
    for _ in 0..500 {
        sim.step();
    }
    assert_eq!(sim.last().state, MotionState::Holding);
    assert_eq!(sim.last().position_rad, HOME);
    assert!((sim.last().gripper_opening_m - 0.04).abs() < 1e-12);
    assert!(sim.kinds().is_empty());
}

/// A rule that starts refusing `shoulder_pan_joint` beyond a threshold once armed.
#[derive(Debug)]
struct Tripwire {
    max_rad: Rc<Cell<f64>>,
}

impl SafetyRule for Tripwire {
    fn name(&self) -> &'static str {
        "tripwire"
    }

    fn check_joints(&self, q: &Joints, _: &Joints) -> Result<(), SafetyViolation> {
        let limit = self.max_rad.get();
        if q[0] > limit {
            return Err(SafetyViolation::OutOfLimit {
                joint: "shoulder_pan_joint",
                value: q[0],
                limit,
            });
        }
        Ok(())
    }
}

#[test]
fn output_monitor_stops_the_arm_on_a_violation() {
    let mut sim = Sim::new(controller());
    let max_rad = Rc::new(Cell::new(f64::INFINITY));
    sim.mc
        .add_rule(Box::new(Tripwire {
            max_rad: max_rad.clone(),
        }))
        .expect("rule");
    sim.stream(Command::Joints(TARGET), 0.5, 0.02);
    let q0 = sim.last().position_rad[0];
    // The rule tightens under the moving arm: the next outputs would cross it.
    max_rad.set(q0 + 0.002);
    for _ in 0..300 {
        let s = sim.step();
        assert!(
            s.position_rad[0] <= q0 + 0.002 + 1e-12,
            "crossed the tripwire: {s:?}"
        );
    }
    assert_eq!(sim.last().state, MotionState::Holding);
    let kinds = sim.kinds();
    assert!(
        kinds.iter().any(|k| matches!(
            k,
            MotionEventKind::StopStarted(StopCause::Violation(SafetyViolation::OutOfLimit {
                joint: "shoulder_pan_joint",
                ..
            }))
        )),
        "{kinds:?}"
    );
    assert!(kinds.contains(&MotionEventKind::Holding));
}

#[test]
fn a_rule_the_arm_already_breaks_is_refused() {
    let mut mc = controller();
    let rule = Tripwire {
        max_rad: Rc::new(Cell::new(-1.0)),
    };
    assert!(matches!(
        mc.add_rule(Box::new(rule)),
        Err(SafetyViolation::OutOfLimit { .. })
    ));
}
