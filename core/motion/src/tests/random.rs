//! A seeded random 10 s run at 500 Hz: random joint, pose and twist targets (some invalid),
//! stops, gaps that trip the watchdog and speed-scaling changes, arriving at random 10-100 Hz
//! intervals. Every output sample stays inside every limit, and Ruckig never sees a waypoint.

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::{MotionState, StopCause};

#[derive(Debug, Clone, Copy)]
enum Mode {
    Joints,
    Pose,
    Twist,
}

fn random_command(rng: &mut ChaCha8Rng, mc: &MotionController, mode: Mode) -> Command {
    let q = mc.commanded().position_rad;
    let invalid = rng.random_bool(0.1);
    match mode {
        Mode::Joints => {
            let mut target: Joints = std::array::from_fn(|i| q[i] + rng.random_range(-0.8..0.8));
            if invalid {
                let i = rng.random_range(0..6);
                target[i] = if rng.random_bool(0.5) { f64::NAN } else { 7.0 };
            }
            Command::Joints(target)
        }
        Mode::Pose => {
            let tcp = mc.description().fk_tcp(&q);
            let mut offset_m = Vector3::from_fn(|_, _| rng.random_range(-0.15..0.15));
            if invalid {
                offset_m.z = -1.0; // under the table
            }
            let turn = UnitQuaternion::from_scaled_axis(Vector3::from_fn(|_, _| {
                rng.random_range(-0.3..0.3)
            }));
            Command::TcpPose(Translation3::from(offset_m) * tcp * turn)
        }
        Mode::Twist => {
            let mut linear_m_s = Vector3::from_fn(|_, _| rng.random_range(-0.2..0.2));
            let angular_rad_s = Vector3::from_fn(|_, _| rng.random_range(-0.6..0.6));
            if invalid {
                linear_m_s.x = if rng.random_bool(0.5) {
                    f64::INFINITY
                } else {
                    0.9
                };
            }
            Command::TcpTwist {
                linear_m_s,
                angular_rad_s,
            }
        }
    }
}

/// Every output sample inside the joint position and velocity limits, the workspace box and
/// above the floor; gripper inside its stroke.
fn assert_inside_limits(s: &Setpoint, mc: &MotionController) {
    let desc = mc.description();
    let cfg = mc.config();
    for i in 0..6 {
        let j = &desc.joints[i];
        let q = s.position_rad[i];
        assert!(
            q >= j.lower_rad && q <= j.upper_rad,
            "{} at {q} ({s:?})",
            j.name
        );
        let v = s.velocity_rad_s[i];
        assert!(
            v.abs() <= j.max_velocity_rad_s * (1.0 + 1e-9),
            "{} at {v} rad/s",
            j.name
        );
        assert!(s.acceleration_rad_s2[i].is_finite());
    }
    let p = desc.fk_tcp(&s.position_rad).translation.vector;
    for axis in 0..3 {
        assert!(
            p[axis] >= cfg.workspace.min_m[axis] - 1e-9
                && p[axis] <= cfg.workspace.max_m[axis] + 1e-9,
            "TCP {p:?} outside the workspace at {}",
            s.stamp_s
        );
    }
    assert!(
        p.z >= cfg.floor.z_m + cfg.floor.margin_m - 1e-9,
        "TCP {p:?} under the floor"
    );
    assert!((0.0..=desc.gripper.stroke_m).contains(&s.gripper_opening_m));
}

fn random_run(seed: u64) -> (Vec<Setpoint>, Vec<crate::MotionEvent>, usize, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sim = Sim::new(controller());
    let mut events = Vec::new();
    let (mut accepted, mut refused) = (0, 0);
    let mut next_cmd_s = 0.0;
    let mut mode = Mode::Joints;
    let mut mode_until_s = 0.0;
    while sim.now_s < 10.0 {
        if sim.now_s >= mode_until_s {
            mode = match rng.random_range(0..3) {
                0 => Mode::Joints,
                1 => Mode::Pose,
                _ => Mode::Twist,
            };
            mode_until_s = sim.now_s + rng.random_range(0.2..1.2);
        }
        if sim.now_s >= next_cmd_s {
            let roll: f64 = rng.random();
            if roll < 0.03 {
                let _ = sim.set(Command::Stop);
            } else if roll < 0.06 {
                // A gap: the watchdog must catch it.
                next_cmd_s = sim.now_s + rng.random_range(0.15..0.4);
            } else if roll < 0.08 {
                let scaling = [1.0, 0.6, 0.2, 0.0][rng.random_range(0..4)];
                sim.mc
                    .set_speed_scaling(scaling, sim.now_s)
                    .expect("valid scaling");
            } else {
                let cmd = random_command(&mut rng, &sim.mc, mode);
                let gripper_m = match rng.random_range(0..10) {
                    0 => Some(0.2),
                    1..=3 => Some(rng.random_range(0.0..0.085)),
                    _ => None,
                };
                match sim.mc.set_target(cmd, gripper_m, sim.now_s) {
                    Ok(()) => accepted += 1,
                    Err(_) => refused += 1,
                }
            }
            if next_cmd_s <= sim.now_s {
                next_cmd_s = sim.now_s + rng.random_range(0.01..0.1);
            }
        }
        let s = sim.step();
        assert_inside_limits(&s, &sim.mc);
        events.extend(sim.mc.drain_events());
    }
    (sim.log, events, accepted, refused)
}

#[test]
fn seeded_random_run_stays_inside_every_limit() {
    let (log, events, accepted, refused) = random_run(42);
    assert_eq!(log.len(), 5000);
    assert!(
        accepted > 50 && refused > 10,
        "accepted {accepted}, refused {refused}"
    );
    // It moved, stopped and held along the way.
    let travel_rad: f64 = log
        .windows(2)
        .map(|w| max_abs_diff(&w[0].position_rad, &w[1].position_rad))
        .sum();
    assert!(travel_rad > 1.0, "travel {travel_rad} rad");
    for state in [
        MotionState::Tracking,
        MotionState::Stopping,
        MotionState::Holding,
    ] {
        assert!(log.iter().any(|s| s.state == state), "never {state:?}");
    }
    // Targets and paths were refused before they could reach the output: the output monitor
    // (belt and braces) never had to step in.
    let monitor_stops: Vec<_> = events
        .iter()
        .filter(|e| {
            matches!(&e.kind, MotionEventKind::StopStarted(StopCause::Violation(v))
                if !matches!(v, crate::SafetyViolation::WatchdogExpired { .. }))
        })
        .collect();
    assert!(monitor_stops.is_empty(), "{monitor_stops:?}");
    assert!(events.iter().any(|e| matches!(
        e.kind,
        MotionEventKind::StopStarted(StopCause::Violation(
            crate::SafetyViolation::WatchdogExpired { .. }
        ))
    )));
}

#[test]
fn other_seeds_stay_inside_every_limit() {
    for seed in [1, 2] {
        let (log, ..) = random_run(seed);
        assert_eq!(log.len(), 5000);
    }
}
