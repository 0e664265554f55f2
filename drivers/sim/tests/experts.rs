//! Every task's scripted expert solves it in the real MuJoCo scene (a few seeds here; the
//! 100-seed table is the `experts` bench), and no task starts out solved.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use fiveshot_sim::episode::run_with;
use fiveshot_sim::{EpisodeLimits, Sim, SimConfig, run_expert_episode};
use fiveshot_tasks::{Expert, Gripper, Registry, Style, evaluate};

fn physics_only() -> SimConfig {
    SimConfig {
        cameras: false,
        ..SimConfig::default()
    }
}

#[test]
fn experts_solve_every_task() {
    let registry = Registry::embedded().unwrap();
    let seeds: Vec<u64> = std::env::var("FIVESHOT_EXPERT_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .map_or(vec![0], |n: u64| (0..n).collect());
    let mut failures = Vec::new();
    for task in registry.tasks() {
        for &seed in &seeds {
            let out =
                run_expert_episode(task, seed, &physics_only(), EpisodeLimits::default()).unwrap();
            eprintln!(
                "{:<40} seed {seed:>3}: {} at {:>5.1} s, refused {}, {:?} {:?}",
                task.id(),
                if out.success { "ok  " } else { "FAIL" },
                out.duration_s,
                out.targets_refused,
                out.expert_failure,
                out.verdicts
            );
            if !out.success {
                failures.push(format!("{} seed {seed}", task.id()));
            }
        }
    }
    assert!(failures.is_empty(), "experts failed: {failures:?}");
}

#[test]
fn no_task_starts_solved() {
    let registry = Registry::embedded().unwrap();
    for task in registry.tasks() {
        for seed in 0..20 {
            let layout = task.layout(seed).unwrap();
            let sim = Sim::new(SimConfig {
                objects: layout.objects,
                ..physics_only()
            })
            .unwrap();
            let state = sim.state();
            let gripper = Gripper {
                tcp_m: state.base_link_from_tcp.translation.vector,
                opening_m: state.gripper_opening_m,
            };
            let verdicts = evaluate(task, &sim.world(), &gripper);
            assert!(
                !verdicts.iter().all(|v| v.holds),
                "{} seed {seed} is solved at reset: {verdicts:?}",
                task.id()
            );
        }
    }
}

/// The pads hold a grasped block without slipping: after the lift and a 1 s hold (plus 0.5 s of
/// settling) the block hangs where it was gripped, within 1.5 mm, and the pads sink into it by
/// less than 2 mm.
#[test]
fn grasped_blocks_do_not_slip() {
    let registry = Registry::embedded().unwrap();
    let task = registry.task("lift_green_block").unwrap();
    let layout = task.layout(0).unwrap();
    let mut sim = Sim::new(SimConfig {
        objects: layout.objects.clone(),
        ..physics_only()
    })
    .unwrap();
    let out = run_with(
        &mut sim,
        task,
        &layout,
        Expert::with_style(task, Style::nominal()),
        EpisodeLimits {
            stop_at_success: false,
            settle_s: 0.5,
        },
    )
    .unwrap();
    assert!(out.success, "{out:?}");
    let tcp = sim.state().base_link_from_tcp.translation.vector;
    let block = sim.world().object("green_block").unwrap().position();
    // Nominal grasp: TCP at 24.5 mm over the table, the 40 mm block's centre at 20 mm.
    let slip_m = (tcp.z - block.z) - (0.0245 - 0.02);
    assert!(
        slip_m.abs() < 0.0015,
        "block slipped {:.2} mm",
        slip_m * 1e3
    );
    let opening = sim.state().gripper_opening_m;
    let sink_m = 0.04 - opening;
    assert!(
        (0.0..0.002).contains(&sink_m),
        "pads {:.2} mm into the 40 mm block",
        sink_m * 1e3
    );
    eprintln!(
        "slip {:.2} mm, pad sink {:.2} mm, block {:.1} mm off the TCP axis",
        slip_m * 1e3,
        sink_m * 1e3,
        (tcp.xy() - block.xy()).norm() * 1e3
    );
}
