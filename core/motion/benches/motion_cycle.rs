//! Cost of one 500 Hz controller cycle (UR3e) with a new target every cycle, the worst case:
//! a TCP pose target (IK + target checks + Ruckig calculation + path check + output monitor),
//! a joint target, a twist, a cycle with no new target, and plain Ruckig updates for the ratio.
//!
//! `cargo bench -p fiveshot-motion -- --warm-up-time 1 --measurement-time 3`
#![allow(clippy::expect_used)] // a benchmark setup that fails should stop the run

use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use fiveshot_motion::{Command, MotionConfig, MotionController, MotionEventKind};
use fiveshot_robot::{Joints, RobotDescription, RobotModel};
use nalgebra::{Translation3, Vector3};
use ruckig::{InputParameter, OutputParameter, Ruckig};

const HOME: Joints = [0.0, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, 0.0];

fn controller() -> MotionController {
    let desc = RobotDescription::new(RobotModel::Ur3e);
    MotionController::new(desc, MotionConfig::default(), HOME, 0.085).expect("controller")
}

fn assert_no_refusals(mc: &mut MotionController) {
    let refused: Vec<_> = mc
        .drain_events()
        .into_iter()
        .filter(|e| matches!(e.kind, MotionEventKind::TargetRejected(_)))
        .collect();
    assert!(refused.is_empty(), "targets were refused: {refused:?}");
}

/// A target moving on a small circle (period 2 s), streamed every cycle.
fn circle(k: u64, dt_s: f64, radius: f64) -> (f64, f64) {
    let phase = TAU * (k as f64 * dt_s) / 2.0;
    (radius * phase.cos(), radius * phase.sin())
}

fn bench_cycles(c: &mut Criterion) {
    let mut group = c.benchmark_group("cycle_500hz");

    let mut mc = controller();
    let dt_s = mc.dt_s();
    let home_tcp = mc.description().fk_tcp(&HOME);
    let mut k = 0u64;
    group.bench_function("tcp_pose_target", |b| {
        b.iter(|| {
            k += 1;
            let now_s = k as f64 * dt_s;
            let (dx, dy) = circle(k, dt_s, 0.03);
            let target = Translation3::new(dx, dy, 0.0) * home_tcp;
            let _ = mc.set_target(Command::TcpPose(black_box(target)), None, now_s);
            black_box(mc.update(now_s))
        });
    });
    assert_no_refusals(&mut mc);

    let mut mc = controller();
    let mut k = 0u64;
    group.bench_function("joint_target", |b| {
        b.iter(|| {
            k += 1;
            let now_s = k as f64 * dt_s;
            let (d0, d1) = circle(k, dt_s, 0.1);
            let mut q = HOME;
            q[0] += d0;
            q[1] += d1;
            let _ = mc.set_target(Command::Joints(black_box(q)), None, now_s);
            black_box(mc.update(now_s))
        });
    });
    assert_no_refusals(&mut mc);

    let mut mc = controller();
    let mut k = 0u64;
    group.bench_function("tcp_twist", |b| {
        b.iter(|| {
            k += 1;
            let now_s = k as f64 * dt_s;
            let (vx, vy) = circle(k, dt_s, 0.05);
            let twist = Command::TcpTwist {
                linear_m_s: Vector3::new(vx, vy, 0.0),
                angular_rad_s: Vector3::zeros(),
            };
            let _ = mc.set_target(black_box(twist), None, now_s);
            black_box(mc.update(now_s))
        });
    });
    assert_no_refusals(&mut mc);

    let mut mc = controller();
    let mut q = HOME;
    q[0] += 2.0;
    mc.set_target(Command::Joints(q), None, 0.0)
        .expect("target");
    group.bench_function("no_new_target", |b| {
        // The clock stands still so the watchdog never fires; the trajectory still advances
        // one period per call (and holds at the target once there).
        b.iter(|| black_box(mc.update(0.0)));
    });
    group.finish();
}

fn bench_ruckig(c: &mut Criterion) {
    let mut group = c.benchmark_group("ruckig");
    let mut otg = Ruckig::new_direct(6, 0.002);
    let mut input = InputParameter::new(6);
    let mut output = OutputParameter::new_direct(6);
    input.current_position = HOME.to_vec();
    input.max_velocity = vec![PI, PI, PI, TAU, TAU, TAU];
    input.max_acceleration = vec![3.0; 6];
    input.max_jerk = vec![30.0; 6];
    let mut k = 0u64;
    group.bench_function("update_new_target", |b| {
        b.iter(|| {
            k += 1;
            let (d0, d1) = circle(k, 0.002, 0.1);
            input.target_position = HOME.to_vec();
            input.target_position[0] += d0;
            input.target_position[1] += d1;
            let result = otg.update(&mut input, &mut output);
            output.pass_to_input(&mut input);
            black_box(result)
        });
    });

    let mut otg = Ruckig::new_direct(6, 0.002);
    input.current_position = HOME.to_vec();
    input.current_velocity = vec![0.0; 6];
    input.current_acceleration = vec![0.0; 6];
    input.target_position = HOME.map(|q| q + 1.0).to_vec();
    group.bench_function("update_same_target", |b| {
        b.iter(|| {
            let result = otg.update(&mut input, &mut output);
            output.pass_to_input(&mut input);
            if output.time > 1.0 {
                // Start over before the trajectory ends, so every update is a step along it.
                input.current_position = HOME.to_vec();
                input.current_velocity = vec![0.0; 6];
                input.current_acceleration = vec![0.0; 6];
            }
            black_box(result)
        });
    });
    group.finish();
}

criterion_group!(benches, bench_cycles, bench_ruckig);
criterion_main!(benches);
