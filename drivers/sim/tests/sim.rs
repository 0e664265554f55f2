//! The simulator headless, on a real MuJoCo scene with EGL offscreen rendering.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use fiveshot_bus::Camera;
use fiveshot_motion::Command;
use fiveshot_robot::{HOME_JOINTS, RobotModel};
use fiveshot_sim::{Sim, SimConfig, SimError};

fn config(width: u32, height: u32, cameras: bool) -> SimConfig {
    SimConfig {
        image_width: width,
        image_height: height,
        cameras,
        ..SimConfig::default()
    }
}

fn pixel_std(rgb: &[u8]) -> f64 {
    let n = rgb.len() as f64;
    let mean = rgb.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    (rgb.iter()
        .map(|&v| (f64::from(v) - mean).powi(2))
        .sum::<f64>()
        / n)
        .sqrt()
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs())
        .sum::<f64>()
        / a.len() as f64
}

/// Streams `target` at 20 Hz (the watchdog stops the arm after 100 ms without one).
fn track(sim: &mut Sim, target: [f64; 6], gripper: Option<f64>, seconds: f64) {
    let cycles = (seconds / sim.dt_s()).round() as usize;
    let every = (0.05 / sim.dt_s()).round() as usize;
    for c in 0..cycles {
        if c % every == 0 {
            sim.set_target(Command::Joints(target), gripper).unwrap();
        }
        sim.step_cycle().unwrap();
    }
}

/// Both cameras render non-blank images, and the front camera sees the arm move.
#[test]
fn headless_cameras_render_the_arm() {
    let mut sim = Sim::new(config(160, 120, true)).unwrap();
    let front = sim.render(Camera::Front, 0.0).unwrap();
    let wrist = sim.render(Camera::Wrist, 0.0).unwrap();
    assert_eq!(front.rgb.len(), 160 * 120 * 3);
    assert!(
        pixel_std(&front.rgb) > 15.0,
        "front image nearly blank: std {}",
        pixel_std(&front.rgb)
    );
    assert!(
        pixel_std(&wrist.rgb) > 5.0,
        "wrist image nearly blank: std {}",
        pixel_std(&wrist.rgb)
    );

    // Swing the shoulder by 0.8 rad: the front view must change where the arm was.
    let mut q = HOME_JOINTS;
    q[0] += 0.8;
    track(&mut sim, q, None, 2.5);
    let moved = sim.render(Camera::Front, sim.time_s()).unwrap();
    let diff = mean_abs_diff(&front.rgb, &moved.rgb);
    assert!(
        diff > 2.0,
        "front view did not change when the arm moved (mean |diff| {diff})"
    );
}

/// Joint targets are tracked to within 2 mrad after the jerk-limited motion settles.
#[test]
fn joint_targets_are_tracked() {
    for model in [RobotModel::Ur3, RobotModel::Ur3e] {
        let mut sim = Sim::new(SimConfig {
            model,
            ..config(64, 48, false)
        })
        .unwrap();
        let target = [0.4, -1.3, 1.2, -1.5, -1.4, 0.3];
        track(&mut sim, target, Some(0.02), 4.0);
        let state = sim.state();
        for (i, (got, want)) in state.position_rad.iter().zip(target).enumerate() {
            assert!(
                (got - want).abs() < 2e-3,
                "{model} joint {i}: {got} vs {want}"
            );
        }
        assert!(
            (state.gripper_opening_m - 0.02).abs() < 2e-3,
            "gripper at {}",
            state.gripper_opening_m
        );
        let tcp_err = (state.base_link_from_tcp.translation.vector
            - sim.robot().fk_tcp(&target).translation.vector)
            .norm();
        assert!(tcp_err < 2e-3, "{model} TCP off by {tcp_err} m");
    }
}

/// Same configuration and target stream: bit-identical joint states and identical images.
#[test]
fn same_targets_give_identical_runs() {
    let run = || {
        let mut sim = Sim::new(config(64, 48, true)).unwrap();
        let mut trace = Vec::new();
        let mut hashes = Vec::new();
        for cycle in 0..250u32 {
            if cycle % 10 == 0 {
                let phase = f64::from(cycle) * 0.01;
                let mut q = HOME_JOINTS;
                q[0] += 0.3 * phase.sin();
                q[2] -= 0.2 * phase;
                let _ = sim.set_target(Command::Joints(q), Some(0.085 - 0.0002 * f64::from(cycle)));
            }
            for frame in sim.step_cycle().unwrap() {
                hashes.push(fnv1a(&frame.rgb));
            }
            let s = sim.state();
            trace.push(s.position_rad.map(f64::to_bits));
        }
        (trace, hashes)
    };
    let (trace_a, hashes_a) = run();
    let (trace_b, hashes_b) = run();
    assert!(!hashes_a.is_empty());
    assert_eq!(
        trace_a, trace_b,
        "joint states differ between identical runs"
    );
    assert_eq!(hashes_a, hashes_b, "images differ between identical runs");
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

#[test]
fn bad_scenes_are_clear_errors() {
    let err = Sim::new(SimConfig {
        mjcf_override: Some("<mujoco><worldbody>".into()),
        ..config(64, 48, false)
    })
    .unwrap_err();
    assert!(matches!(err, SimError::Load(_)), "{err}");
    let err = Sim::new(SimConfig {
        mjcf_override: Some("<mujoco><worldbody><body name=\"b\"><joint name=\"j\"/><geom size=\"0.1\"/></body></worldbody></mujoco>".into()),
        ..config(64, 48, false)
    })
    .unwrap_err();
    assert!(err.to_string().contains("shoulder_pan_joint"), "{err}");
    // The bare robot model loads but has no front camera.
    let robot = fiveshot_robot::RobotDescription::new(RobotModel::Ur3);
    let err = Sim::new(SimConfig {
        mjcf_override: Some(robot.mjcf()),
        ..config(64, 48, true)
    })
    .unwrap_err();
    assert!(err.to_string().contains("camera named \"front\""), "{err}");
}

/// A bad target is refused and the arm keeps tracking the previous one.
#[test]
fn bad_targets_are_rejected_and_the_sim_keeps_running() {
    let mut sim = Sim::new(config(64, 48, false)).unwrap();
    let good = [0.2, -1.4, 1.4, -1.6, -1.5, 0.0];
    track(&mut sim, good, None, 0.5);
    let mut bad = good;
    bad[1] = f64::NAN;
    assert!(sim.set_target(Command::Joints(bad), None).is_err());
    let mut beyond = good;
    beyond[2] = 4.0; // elbow limit is pi
    assert!(sim.set_target(Command::Joints(beyond), None).is_err());
    assert!(sim.set_gripper(0.5).is_err());
    let events = sim.drain_events();
    assert!(
        events.iter().filter_map(|e| e.to_safety_msg()).count() >= 3,
        "{events:?}"
    );
    track(&mut sim, good, None, 3.0);
    let q = sim.state().position_rad;
    assert!(
        q.iter().zip(good).all(|(a, b)| (a - b).abs() < 2e-3),
        "{q:?}"
    );
}

/// The lean render settings (2 stacks, a coarse floor grid) must not change what the cameras
/// see: the same scene at MuJoCo's defaults gives the same frames within a few levels.
#[test]
fn lean_render_settings_leave_frames_unchanged() {
    let robot = fiveshot_robot::RobotDescription::new(RobotModel::Ur3);
    let registry = fiveshot_tasks::Registry::embedded().unwrap();
    let objects = registry
        .get("bowl_red_block")
        .unwrap()
        .layout(0)
        .unwrap()
        .objects;
    let mjcf = |objects: Vec<fiveshot_tasks::ObjectSpec>| {
        fiveshot_sim::scene::scene_mjcf(
            &robot,
            &fiveshot_sim::scene::SceneSpec {
                objects,
                max_render_width: 128,
                max_render_height: 128,
                quality: fiveshot_sim::scene::Quality::Fast,
            },
        )
    };
    let lean = mjcf(objects.clone());
    assert!(lean.contains(r#"numstacks="2""#), "{lean}");
    let defaults = lean
        .replace(r#" numstacks="2""#, "")
        .replace(r#"size="3 3 1""#, r#"size="3 3 0.05""#);
    assert_ne!(lean, defaults);
    let frames = |xml: String| {
        let mut sim = Sim::new(SimConfig {
            mjcf_override: Some(xml),
            objects: objects.clone(),
            ..config(128, 128, true)
        })
        .unwrap();
        Camera::ALL.map(|camera| sim.render(camera, 0.0).unwrap().rgb)
    };
    for (a, b) in frames(lean).iter().zip(&frames(defaults)) {
        let max = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap();
        assert!(mean_abs_diff(a, b) < 0.2 && max <= 4, "max {max}");
    }

    // A sphere's silhouette is made of stacks: a scene with a ball keeps MuJoCo's default.
    let mut ball = objects[0].clone();
    ball.kind = fiveshot_tasks::ObjectKind::Ball { diameter_m: 0.04 };
    let with_ball = mjcf(vec![ball]);
    assert!(with_ball.contains(r#"numstacks="16""#));
}
