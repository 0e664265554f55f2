//! Scripted-expert success over 100 seeds per task, in the real MuJoCo scene in lockstep (the
//! expert's targets go through `Sim::apply_target`, as the driver's do). Writes the table into
//! docs/TASKS.md. Two worker threads (one simulator each).
//!
//! `cargo bench --profile dev -p fiveshot-integration --bench experts`
//! (`FIVESHOT_EXPERT_SEEDS=N` for another seed count.)

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench binary: failures should be loud

use std::path::Path;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::Result;
use fiveshot_integration::report;
use fiveshot_sim::{EpisodeLimits, EpisodeOutcome, SimConfig, run_expert_episode};
use fiveshot_tasks::{Registry, Split};

fn main() -> Result<()> {
    let full = std::env::args().any(|a| a == "--bench");
    let seeds: u64 = std::env::var("FIVESHOT_EXPERT_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(if full { 100 } else { 1 });
    let registry = Registry::embedded()?;
    let tasks: Vec<_> = if full {
        registry.tasks()
    } else {
        // Smoke run under `cargo test`: one evaluation task.
        registry.split(Split::Eval).into_iter().take(1).collect()
    };
    let jobs: Vec<(usize, u64)> = (0..tasks.len())
        .flat_map(|t| (0..seeds).map(move |s| (t, s)))
        .collect();
    let next = Mutex::new(0usize);
    let results: Mutex<Vec<(usize, EpisodeOutcome)>> = Mutex::new(Vec::new());
    let config = SimConfig {
        cameras: false,
        ..SimConfig::default()
    };
    let t0 = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..2 {
            scope.spawn(|| {
                loop {
                    let job = {
                        let mut n = next.lock().unwrap();
                        let job = jobs.get(*n).copied();
                        *n += 1;
                        job
                    };
                    let Some((t, seed)) = job else { break };
                    let out = run_expert_episode(tasks[t], seed, &config, EpisodeLimits::default())
                        .unwrap();
                    if !out.success {
                        eprintln!(
                            "{} seed {seed} failed: {:?} {:?}",
                            out.task_id, out.expert_failure, out.verdicts
                        );
                    }
                    results.lock().unwrap().push((t, out));
                }
            });
        }
    });
    let wall_s = t0.elapsed().as_secs_f64();
    let results = results.into_inner().unwrap();
    let mut rows = String::new();
    let mut worst = 1.0_f64;
    let mut sim_s = 0.0;
    for (t, task) in tasks.iter().enumerate() {
        let mine: Vec<&EpisodeOutcome> = results
            .iter()
            .filter(|(i, _)| *i == t)
            .map(|(_, o)| o)
            .collect();
        let ok: Vec<&&EpisodeOutcome> = mine.iter().filter(|o| o.success).collect();
        let rate = ok.len() as f64 / mine.len().max(1) as f64;
        worst = worst.min(rate);
        sim_s += mine.iter().map(|o| o.duration_s).sum::<f64>();
        let mean_s = ok.iter().filter_map(|o| o.success_at_s).sum::<f64>() / ok.len().max(1) as f64;
        let mut failed: Vec<u64> = mine.iter().filter(|o| !o.success).map(|o| o.seed).collect();
        failed.sort_unstable();
        rows.push_str(&format!(
            "| {} | {} | {}/{} | {:.0}% | {mean_s:.1} | {} |\n",
            task.id(),
            task.split(),
            ok.len(),
            mine.len(),
            rate * 100.0,
            if failed.is_empty() {
                "-".into()
            } else {
                format!("{failed:?}")
            }
        ));
    }
    println!("{rows}");
    println!(
        "lowest success {:.0}%, {sim_s:.0} s simulated in {wall_s:.0} s",
        worst * 100.0
    );
    if full {
        let body = format!(
            "## Scripted-expert success\n\n\
             `cargo bench --profile dev -p fiveshot-integration --bench experts` — {}; {seeds} seeds\n\
             per task (scene layout and expert style both from the seed), physics only, UR3 at\n\
             125 Hz, success as defined by each task's predicates (held {} s) within its time limit;\n\
             {sim_s:.0} s simulated in {wall_s:.0} s on 2 threads. Goal: >= 95% for every task; lowest: {:.0}%.\n\n\
             | task | split | successes | rate | mean time to success (s) | failed seeds |\n\
             |---|---|---|---|---|---|\n{rows}",
            report::machine(),
            fiveshot_tasks::HOLD_S,
            worst * 100.0
        );
        let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/TASKS.md");
        report::write_section(&docs, "experts", &body)?;
        println!("wrote {}", docs.display());
    }
    Ok(())
}
