//! Every task's scripted expert solves it in the real MuJoCo scene (a few seeds here; the
//! 100-seed table is the `experts` bench), and no task starts out solved.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use fiveshot_sim::{EpisodeLimits, Sim, SimConfig, run_expert_episode};
use fiveshot_tasks::{Gripper, Registry, evaluate};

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
