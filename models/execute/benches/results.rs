//! Five-shot results: for each evaluation task, five expert demonstrations, BooST (the shipped
//! Stage I skills) and plain behaviour cloning (the same policy network without the skill prior),
//! each adapted with the same step budget for several training seeds and evaluated in lockstep
//! on seeds disjoint from the demonstrations'.
//!
//!     cargo bench --profile dev -p fiveshot-execute --bench results -- \
//!         [--tasks bowl_red_block,...] [--seeds 3] [--rollouts 20] [--steps 600] [--methods boost,bc] \
//!         [--jobs 2] [--first-seed 0] [--tier wide|paper]
//!
//! `--tier` lays out the demonstrations and the evaluation scenes in that layout tier
//! (docs/TASKS.md, "Layout tiers"; default `wide`); each tier has its own folder of runs and its
//! own section.
//!
//! Training seeds `--first-seed` .. `--seeds` (exclusive) run; `--first-seed 1 --seeds 3` adds
//! seeds 1 and 2 to a seed 0 measured before (the section then covers those seeds only).
//!
//! `--jobs N` runs N (seed, method) runs at once, each in a child process on one thread
//! (`RAYON_NUM_THREADS=1`). A Stage II step on this 2-core machine is as fast on one thread as
//! on two (small ops, synchronisation), so two jobs nearly double the throughput; each run's
//! wall time is then measured beside the other's. (Two runs as threads of one process share
//! one thread pool and were slower than one run at a time.)
//!
//! Methods: `boost` (the default `fiveshot adapt`: the shipped Stage II pretrained on the
//! corpus, when the skills ship one, fine-tuned; the policy refines Stage I's decoder),
//! `boost-scratch-stage2` (`--from-scratch`: Stage II from the demonstrations alone),
//! `boost-no-decoder` (`--no-skill-decoder`, the paper's policy head alone), `bc` (`--bc`),
//! `bc-pretrained` (`--bc --init <skills>/stage2-bc`: behaviour cloning pretrained on the same
//! corpus with the same network and budget, the control for "is it just pretraining?") and
//! `boost-no-task-tokens` (`--no-task-tokens`, the ablation, which has no decoder either) and
//! `boost-scratch` (`--backbone scratch`, the paper's scratch-backbone ablation: a CNN trained
//! from the demonstrations with the prior and the policy, no task tokens, no decoder).
//! `boost-multitask` and `bc-multitask` train one policy per training seed on the five
//! demonstrations of every `--tasks` task together and evaluate it on each task, conditioned on
//! the task's instruction (`fiveshot adapt` with demonstrations of several tasks).
//!
//! Demonstrations: `fiveshot corpus --split eval --episodes-per-task 5` (corpus seeds from
//! 1,000,000; the expert as `fiveshot teleop --device expert` would record them). Writes the
//! `results-<tasks>` section of docs/RESULTS.md (stamped with the commit), one row per (task,
//! tier, method, training seed) under `success_rates` in docs/results.json, and every report as
//! JSON under `$CARGO_TARGET_DIR/fiveshot-results/`. Under `cargo test --all-targets` (no
//! `--bench`) it only checks that docs/results.json's `success_rates` rows parse.
//!
//! A finished run is reused only when its `run.json` names the same commit (with `+dirty` when
//! the checkout has uncommitted changes to tracked files outside docs/), step budget, tier and demonstrations,
//! and its evaluation only with the same rollout count: results never mix code versions. The
//! commit is read once when the invocation starts (its child runs are handed the same one).
//! The bench binary does not check that it was built from that commit: run it through `cargo
//! bench`, which rebuilds it from the checkout, not as a copied binary.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use fiveshot_adapt::adapt::AdaptArgs;
use fiveshot_corpus::{CorpusArgs, generate};
use fiveshot_execute::eval::{EVAL_SEED_BASE, EvalArgs, EvalReport, wilson95};
use fiveshot_integration::report;

/// The same allocator as the `fiveshot` binary, so the figures are the ones users get.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

const METHODS: [&str; 9] = [
    "boost",
    "boost-scratch-stage2",
    "boost-no-decoder",
    "bc",
    "bc-pretrained",
    "boost-no-task-tokens",
    "boost-scratch",
    "boost-multitask",
    "bc-multitask",
];

/// A method that trains one policy on the demonstrations of every `--tasks` task (the paper's
/// real-robot study) and evaluates it on each, following that task's instruction.
fn is_multitask(method: &str) -> bool {
    method.ends_with("-multitask")
}

struct Options {
    tasks: Vec<String>,
    seeds: u64,
    /// The first training seed run (seeds `first_seed..seeds`).
    first_seed: u64,
    rollouts: u64,
    steps: usize,
    methods: Vec<String>,
    jobs: usize,
    tier: fiveshot_tasks::Tier,
    /// The commit this invocation's runs are keyed on: read once at the start (a child run
    /// gets its parent's, `--run-commit`), so committing while the bench runs does not make the
    /// parent disown its children's runs.
    commit: String,
}

fn options() -> Options {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let list = |name: &str, default: &str| -> Vec<String> {
        value(name)
            .unwrap_or_else(|| default.to_owned())
            .split(',')
            .map(str::to_owned)
            .collect()
    };
    Options {
        tasks: list(
            "--tasks",
            "bowl_red_block,stack_blue_on_red,press_red_button,push_yellow_to_zone",
        ),
        seeds: value("--seeds").map_or(3, |s| s.parse().unwrap()),
        first_seed: value("--first-seed").map_or(0, |s| s.parse().unwrap()),
        rollouts: value("--rollouts").map_or(20, |s| s.parse().unwrap()),
        steps: value("--steps").map_or(600, |s| s.parse().unwrap()),
        methods: list("--methods", "boost,bc"),
        jobs: value("--jobs").map_or(1, |v| v.parse().expect("--jobs: a number")),
        tier: value("--tier").map_or(fiveshot_tasks::Tier::Wide, |v| {
            v.parse().unwrap_or_else(|e| panic!("--tier: {e}"))
        }),
        commit: value("--run-commit").unwrap_or_else(commit),
    }
}

/// The runs of one tier (the wide tier's where they were before tiers).
fn target_dir(tier: fiveshot_tasks::Tier) -> PathBuf {
    let dir = std::env::var_os("CARGO_TARGET_DIR")
        .map_or_else(|| PathBuf::from("target"), PathBuf::from)
        .join("fiveshot-results");
    match tier {
        fiveshot_tasks::Tier::Wide => dir,
        tier => dir.join(tier.name()),
    }
}

fn tasks_args(tier: fiveshot_tasks::Tier) -> fiveshot_tasks::cli::TasksArgs {
    fiveshot_tasks::cli::TasksArgs {
        tasks_dir: None,
        tier,
    }
}

fn demos(dir: &Path, task: &str, tier: fiveshot_tasks::Tier) -> Vec<PathBuf> {
    let out = dir.join("demos");
    let args = CorpusArgs {
        tasks: vec![task.to_owned()],
        episodes_per_task: 5,
        jobs: Some(1),
        tier,
        // Demonstrations of an evaluation task look like its evaluation scenes.
        plain: true,
        ..CorpusArgs::new(&out)
    };
    generate(&args.config().unwrap(), &AtomicBool::new(false)).unwrap();
    demo_files(&out, task)
}

/// The five demonstrations of `task` already in `out` (children read, never write, them: two
/// at once would race on the corpus manifest).
fn demo_files(out: &Path, task: &str) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = fiveshot_recordings::episode_paths(out)
        .unwrap()
        .into_iter()
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(&format!("{task}_")))
        })
        .collect();
    files.sort();
    files.truncate(5);
    files
}

fn main() -> anyhow::Result<()> {
    if !std::env::args().any(|a| a == "--bench") {
        // Under `cargo test`: the rows this bench would extend must stay readable by it.
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results.json");
        let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&file)?)?;
        if let Some(rows) = doc.get("success_rates").and_then(|v| v.get("rows")) {
            let rows: Vec<RateRow> = serde_json::from_value(rows.clone())
                .map_err(|e| anyhow::anyhow!("{}: success_rates.rows: {e}", file.display()))?;
            anyhow::ensure!(
                !rows.is_empty(),
                "{}: no success_rates rows",
                file.display()
            );
        }
        return Ok(());
    }
    let o = options();
    if let Some(i) = std::env::args().position(|a| a == "--child-run") {
        let args: Vec<String> = std::env::args().skip(i + 1).take(3).collect();
        let [task, method, seed] = args.as_slice() else {
            anyhow::bail!("--child-run TASK METHOD SEED");
        };
        let dir = target_dir(o.tier);
        let files = demo_files(&dir.join("demos"), task);
        run_one(&o, &dir, &files, task, method, seed.parse()?)?;
        return Ok(());
    }
    if let Some(m) = o.methods.iter().find(|m| !METHODS.contains(&m.as_str())) {
        anyhow::bail!("--methods: unknown method `{m}` ({})", METHODS.join(", "));
    }
    anyhow::ensure!(
        o.first_seed < o.seeds,
        "--first-seed {} must be below --seeds {} (training seeds first..seeds)",
        o.first_seed,
        o.seeds
    );
    let dir = target_dir(o.tier);
    std::fs::create_dir_all(&dir)?;
    // Every task's demonstrations first: a multi-task policy trains on all of them.
    for task in &o.tasks {
        demos(&dir, task, o.tier);
    }
    let start = Instant::now();
    let mut rows = Vec::new();
    let mut coverage: Vec<String> = Vec::new();
    let mut adapt_s = Vec::new();
    let mut inference_ms = Vec::new();
    let mut rates: Vec<RateRow> = Vec::new();
    for task in &o.tasks {
        let files = demos(&dir, task, o.tier);
        // Seed-major, so an interrupted run still has every method for the seeds it finished;
        // finished runs (same step budget) are reused, so running the same command again
        // continues where it stopped. The section is rewritten whenever a seed completes.
        let queue: Mutex<VecDeque<(u64, usize)>> = Mutex::new(
            (o.first_seed..o.seeds)
                .flat_map(|seed| (0..o.methods.len()).map(move |m| (seed, m)))
                .collect(),
        );
        let done: Mutex<TaskRuns> = Mutex::new(TaskRuns::default());
        let failed = AtomicBool::new(false);
        std::thread::scope(|scope| -> anyhow::Result<()> {
            let workers: Vec<_> = (0..o.jobs.max(1))
                .map(|_| {
                    scope.spawn(|| -> anyhow::Result<()> {
                        while !failed.load(Ordering::Relaxed) {
                            let Some((seed, m)) = queue.lock().unwrap().pop_front() else {
                                break;
                            };
                            let run = if o.jobs > 1 {
                                run_in_child(&o, task, &o.methods[m], seed).and_then(|()| {
                                    // Finished by the child: this only loads its results.
                                    run_one(&o, &dir, &files, task, &o.methods[m], seed)
                                })
                            } else {
                                run_one(&o, &dir, &files, task, &o.methods[m], seed)
                            };
                            let (report, times) = match run {
                                Ok(r) => r,
                                Err(e) => {
                                    failed.store(true, Ordering::Relaxed);
                                    return Err(e);
                                }
                            };
                            let mut done = done.lock().unwrap();
                            let newly_complete =
                                done.record((seed, m), (report, times), &o, o.methods.len());
                            if let Some(complete) = newly_complete {
                                let (current, times, inference, task_rates) = done.summary(
                                    task,
                                    &o.methods,
                                    complete,
                                    &o.commit,
                                    &rows,
                                    &adapt_s,
                                    &inference_ms,
                                );
                                let mut all_rates = rates.clone();
                                all_rates.extend(task_rates);
                                let mut cov = coverage.clone();
                                cov.extend(done.coverage(task, o.tier, &o.methods, complete)?);
                                write_results(
                                    &o,
                                    &Progress {
                                        rows: &current,
                                        coverage: &cov,
                                        task,
                                        seeds_done: complete,
                                        adapt_s: &times,
                                        inference_ms: &inference,
                                        rates: &all_rates,
                                        minutes: start.elapsed().as_secs_f64() / 60.0,
                                    },
                                )?;
                            }
                        }
                        Ok(())
                    })
                })
                .collect();
            for w in workers {
                w.join().expect("a results job panicked")?;
            }
            Ok(())
        })?;
        let done = done.into_inner().unwrap();
        let (current, times, inference, task_rates) = done.summary(
            task,
            &o.methods,
            o.seeds,
            &o.commit,
            &rows,
            &adapt_s,
            &inference_ms,
        );
        rows = current;
        rates.extend(task_rates);
        coverage.extend(done.coverage(task, o.tier, &o.methods, o.seeds)?);
        adapt_s = times;
        inference_ms = inference;
    }
    Ok(())
}

/// Adapts and evaluates one run in a child process on one thread.
fn run_in_child(o: &Options, task: &str, method: &str, seed: u64) -> anyhow::Result<()> {
    let status = std::process::Command::new(std::env::current_exe()?)
        .args(["--bench", "--steps", &o.steps.to_string()])
        .args(["--rollouts", &o.rollouts.to_string()])
        .args(["--jobs", &o.jobs.to_string()])
        .args(["--tier", o.tier.name()])
        // A multi-task run trains on the demonstrations of these tasks.
        .args(["--tasks", &o.tasks.join(",")])
        .args(["--run-commit", &o.commit])
        .args(["--child-run", task, method, &seed.to_string()])
        .env("RAYON_NUM_THREADS", "1")
        .status()?;
    anyhow::ensure!(
        status.success(),
        "{task} {method} seed {seed}: the child run failed ({status})"
    );
    Ok(())
}

/// (method, training, whole adapt) wall time of one run, s.
type AdaptTimes = (String, f64, f64);

/// One row of `success_rates` in docs/results.json: one training seed of one method.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct RateRow {
    task: String,
    tier: fiveshot_tasks::Tier,
    method: String,
    training_seed: u64,
    successes: usize,
    rollouts: usize,
    /// Wilson 95% interval of this seed's rollouts.
    ci_low: f64,
    ci_high: f64,
    /// The whole `fiveshot adapt`, encoding included, s (null in rows from before the bench
    /// wrote rows, which kept only medians).
    adapt_s: Option<f64>,
    /// Policy steps per second the inference allows (median of the rollouts' medians).
    policy_hz: f64,
    /// The commit of the run (null in rows from before the bench stamped commits).
    commit: Option<String>,
}

impl RateRow {
    fn of(r: &EvalReport, method: &str, training_seed: u64, adapt_s: f64, commit: &str) -> Self {
        let ci = wilson95(r.successes, r.rollouts.len());
        Self {
            task: r.task.clone(),
            tier: r.tier,
            method: method.to_owned(),
            training_seed,
            successes: r.successes,
            rollouts: r.rollouts.len(),
            ci_low: ci[0],
            ci_high: ci[1],
            adapt_s: Some(adapt_s),
            policy_hz: r.inference_hz_p50,
            commit: Some(commit.to_owned()),
        }
    }

    fn key(&self) -> (&str, fiveshot_tasks::Tier, &str, u64) {
        (&self.task, self.tier, &self.method, self.training_seed)
    }
}

/// Puts `rows` into `success_rates` of docs/results.json, replacing the rows of the same
/// (task, tier, method, training seed) and keeping the rest.
fn write_rates(rows: &[RateRow], command: &str) -> anyhow::Result<()> {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results.json");
    let text = std::fs::read_to_string(&file).unwrap_or_else(|_| "{}".into());
    let mut doc: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not a JSON object: {e}", file.display()))?;
    let mut kept: Vec<RateRow> = match doc.get("success_rates").and_then(|v| v.get("rows")) {
        Some(v) => serde_json::from_value(v.clone())
            .map_err(|e| anyhow::anyhow!("{}: success_rates.rows: {e}", file.display()))?,
        None => Vec::new(),
    };
    kept.retain(|old| rows.iter().all(|new| new.key() != old.key()));
    kept.extend(rows.iter().cloned());
    kept.sort_by(|a, b| {
        (a.tier.name(), &a.task, &a.method, a.training_seed).cmp(&(
            b.tier.name(),
            &b.task,
            &b.method,
            b.training_seed,
        ))
    });
    doc.insert(
        "success_rates".into(),
        serde_json::json!({
            "what": "Five-shot success per (task, layout tier, method, training seed): five \
                     expert demonstrations (corpus seeds 1,000,000-1,000,004), evaluation \
                     rollouts from seed 100,000, Wilson 95% interval of the seed's rollouts; \
                     written by the results bench, each row with the commit that produced it.",
            "command": command,
            "rows": kept,
        }),
    );
    std::fs::write(&file, serde_json::to_string_pretty(&doc)? + "\n")
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", file.display()))
}

/// The finished runs of one task, by (training seed, method index).
#[derive(Default)]
struct TaskRuns {
    runs: BTreeMap<(u64, usize), (EvalReport, AdaptTimes)>,
    /// The end (exclusive) of the training seeds already written to the results section.
    written: u64,
}

impl TaskRuns {
    /// Adds a finished run. When the leading training seeds (from `--first-seed`) with every
    /// method finished grew, returns the end of that range (exclusive; the results section is
    /// then rewritten).
    fn record(
        &mut self,
        key: (u64, usize),
        run: (EvalReport, AdaptTimes),
        o: &Options,
        methods: usize,
    ) -> Option<u64> {
        self.runs.insert(key, run);
        let complete = o.first_seed
            + (o.first_seed..o.seeds)
                .take_while(|&s| (0..methods).all(|m| self.runs.contains_key(&(s, m))))
                .count() as u64;
        (complete > self.written.max(o.first_seed)).then(|| {
            self.written = complete;
            complete
        })
    }

    /// The table rows, adaptation times and inference medians of the earlier tasks plus this
    /// task's training seeds below `seeds`.
    #[allow(clippy::too_many_arguments)]
    fn summary(
        &self,
        task: &str,
        methods: &[String],
        seeds: u64,
        commit: &str,
        rows: &[String],
        adapt_s: &[AdaptTimes],
        inference_ms: &[f64],
    ) -> (Vec<String>, Vec<AdaptTimes>, Vec<f64>, Vec<RateRow>) {
        let mut reports: Vec<Vec<EvalReport>> = vec![Vec::new(); methods.len()];
        let mut times = adapt_s.to_vec();
        let mut inference = inference_ms.to_vec();
        let mut rates = Vec::new();
        for ((seed, m), (report, t)) in &self.runs {
            if *seed < seeds {
                reports[*m].push(report.clone());
                times.push(t.clone());
                inference.push(report.inference_ms_p50);
                rates.push(RateRow::of(report, &methods[*m], *seed, t.2, commit));
            }
        }
        let mut current = rows.to_vec();
        current.extend(task_rows(task, methods, &reports));
        (current, times, inference, rates)
    }

    /// The success of every method by how far each evaluation layout is from the nearest
    /// demonstration layout (rows of the coverage table).
    fn coverage(
        &self,
        task: &str,
        tier: fiveshot_tasks::Tier,
        methods: &[String],
        seeds: u64,
    ) -> anyhow::Result<Vec<String>> {
        let eval_seeds: BTreeSet<u64> = self
            .runs
            .values()
            .flat_map(|(r, _)| r.rollouts.iter().map(|ro| ro.seed))
            .collect();
        let distance = nearest_demo_mm(task, tier, &eval_seeds)?;
        // (successes, rollouts) per (bucket, method), and the layouts in each bucket.
        let mut cells = vec![vec![(0usize, 0usize); methods.len()]; COVERAGE_MM.len() + 1];
        let mut layouts = vec![BTreeSet::new(); COVERAGE_MM.len() + 1];
        for ((seed, m), (report, _)) in &self.runs {
            if *seed >= seeds {
                continue;
            }
            for ro in &report.rollouts {
                let b = COVERAGE_MM
                    .iter()
                    .position(|&edge| distance[&ro.seed] < edge)
                    .unwrap_or(COVERAGE_MM.len());
                cells[b][*m].0 += usize::from(ro.success);
                cells[b][*m].1 += 1;
                layouts[b].insert(ro.seed);
            }
        }
        Ok(cells
            .iter()
            .enumerate()
            .filter(|(b, _)| !layouts[*b].is_empty())
            .map(|(b, row)| {
                let range = match (b.checked_sub(1).map(|i| COVERAGE_MM[i]), COVERAGE_MM.get(b)) {
                    (None, Some(hi)) => format!("< {hi:.0} mm"),
                    (Some(lo), Some(hi)) => format!("{lo:.0}-{hi:.0} mm"),
                    (Some(lo), None) => format!(">= {lo:.0} mm"),
                    (None, None) => unreachable!("COVERAGE_MM is not empty"),
                };
                let per_method: Vec<String> = row.iter().map(|(k, n)| format!("{k}/{n}")).collect();
                format!(
                    "| {task} | {range} | {} | {} |",
                    layouts[b].len(),
                    per_method.join(" | ")
                )
            })
            .collect())
    }
}

/// Edges of the coverage table's distance buckets, mm.
const COVERAGE_MM: [f64; 4] = [40.0, 60.0, 80.0, 100.0];

/// For every evaluation seed, the distance (mm) from its layout to the nearest of the five
/// demonstration layouts: against one demonstration, the largest planar displacement of the
/// task's objects (distractors left out); then the smallest over the demonstrations.
fn nearest_demo_mm(
    task: &str,
    tier: fiveshot_tasks::Tier,
    eval_seeds: &BTreeSet<u64>,
) -> anyhow::Result<BTreeMap<u64, f64>> {
    let registry = fiveshot_tasks::Registry::embedded()?.in_tier(tier);
    let task = registry.task(task)?;
    let named: Vec<&str> = task
        .file
        .objects
        .iter()
        .filter(|o| !o.distractor)
        .map(|o| o.name.as_str())
        .collect();
    let planar = |seed: u64| -> anyhow::Result<BTreeMap<String, [f64; 2]>> {
        Ok(task
            .layout(seed)?
            .objects
            .into_iter()
            .filter(|o| named.contains(&o.name.as_str()))
            .map(|o| (o.name, [o.position_m[0], o.position_m[1]]))
            .collect())
    };
    let demos: Vec<_> = (0..5)
        .map(|i| planar(fiveshot_corpus::CORPUS_SEED_BASE + i))
        .collect::<anyhow::Result<_>>()?;
    let mut out = BTreeMap::new();
    for &seed in eval_seeds {
        let layout = planar(seed)?;
        let nearest = demos
            .iter()
            .map(|demo| {
                layout
                    .iter()
                    .map(|(name, p)| {
                        let q = demo[name];
                        (p[0] - q[0]).hypot(p[1] - q[1])
                    })
                    .fold(0.0, f64::max)
            })
            .fold(f64::INFINITY, f64::min);
        out.insert(seed, 1000.0 * nearest);
    }
    Ok(out)
}

/// The checkout's commit, `+dirty` when tracked files outside docs/ (which this bench writes)
/// differ from it.
fn commit() -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .current_dir(&root)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
    };
    let Some(head) = git(&["rev-parse", "HEAD"]) else {
        return "unknown".into();
    };
    let dirty = git(&[
        "status",
        "--porcelain",
        "--untracked-files=no",
        "--",
        ".",
        ":!docs",
    ])
    .is_none_or(|s| !s.is_empty());
    if dirty { format!("{head}+dirty") } else { head }
}

/// What made a finished run: it is reused only by a run with the same key.
#[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct RunKey {
    commit: String,
    task: String,
    tier: fiveshot_tasks::Tier,
    method: String,
    training_seed: u64,
    steps: usize,
    demos: Vec<String>,
}

/// Adapts (unless a finished run with the same key exists) and evaluates one run.
fn run_one(
    o: &Options,
    dir: &Path,
    files: &[PathBuf],
    task: &str,
    method: &str,
    seed: u64,
) -> anyhow::Result<(EvalReport, AdaptTimes)> {
    let eval_json = dir.join(format!("eval-{task}-{method}-{seed}.json"));
    // A multi-task policy is one folder for all the tasks, trained on all their demonstrations.
    let (trained_on, files): (String, Vec<PathBuf>) = if is_multitask(method) {
        let all = o
            .tasks
            .iter()
            .flat_map(|t| demo_files(&dir.join("demos"), t))
            .collect();
        (o.tasks.join("+"), all)
    } else {
        (task.to_owned(), files.to_vec())
    };
    let files = files.as_slice();
    let policy = dir.join(format!("policy-{trained_on}-{method}-{seed}"));
    let key = RunKey {
        commit: o.commit.clone(),
        task: trained_on.clone(),
        tier: o.tier,
        method: method.to_owned(),
        training_seed: seed,
        steps: o.steps,
        demos: files
            .iter()
            .map(|f| {
                f.file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned()
            })
            .collect(),
    };
    let key_file = policy.join("run.json");
    let same_key = std::fs::read_to_string(&key_file)
        .ok()
        .and_then(|t| serde_json::from_str::<RunKey>(&t).ok())
        .is_some_and(|k| k == key);
    let finished = fiveshot_adapt::adapt::PolicyInfo::load(&policy)
        .ok()
        .filter(|info| same_key && info.train_steps == o.steps);
    let info = if let Some(info) = finished {
        info
    } else {
        let _ = std::fs::remove_file(&eval_json);
        let _ = std::fs::remove_file(&key_file);
        let t = Instant::now();
        fiveshot_adapt::adapt::run(&AdaptArgs {
            bc: method.starts_with("bc"),
            minutes: 120.0,
            max_steps: o.steps,
            seed,
            cache: Some(dir.join("cache")),
            no_task_tokens: method == "boost-no-task-tokens",
            no_skill_decoder: method == "boost-no-decoder",
            // Children of `--jobs 2` share the cores: one thread each.
            threads: (o.jobs > 1).then_some(1),
            backbone: (method == "boost-scratch")
                .then_some(fiveshot_backbones::BackboneKind::Scratch),
            // BC pretrained: the same network trained without skills on the same corpus
            // (`<skills>/stage2-bc`, docs/ADAPT.md), fine-tuned like BooST's.
            init: (method == "bc-pretrained").then(|| {
                fiveshot_adapt::adapt::shipped_skills()
                    .join(fiveshot_adapt::adapt::PRETRAINED_BC_DIR)
            }),
            // "boost" fine-tunes the shipped pretrained Stage II when there is one.
            from_scratch: method == "boost-scratch-stage2",
            ..AdaptArgs::new(files.to_vec(), policy.clone())
        })?;
        println!(
            "{trained_on} {method} seed {seed}: adapted in {:.0} s",
            t.elapsed().as_secs_f64()
        );
        std::fs::write(&key_file, serde_json::to_string_pretty(&key)?)?;
        fiveshot_adapt::adapt::PolicyInfo::load(&policy)?
    };
    let times = (method.to_owned(), info.train_wall_s, info.adapt_wall_s);
    // A cached evaluation counts only if it is of this policy, rollout count and tier.
    let r: EvalReport = match std::fs::read_to_string(&eval_json)
        .ok()
        .and_then(|t| serde_json::from_str::<EvalReport>(&t).ok())
        .filter(|r| r.rollouts.len() as u64 == o.rollouts && r.tier == o.tier)
    {
        Some(r) => r,
        None => {
            let eval = EvalArgs {
                policy: policy.clone(),
                task: Some(task.to_owned()),
                rollouts: o.rollouts,
                seed: EVAL_SEED_BASE,
                aggregation: 0.01,
                on_demo_seeds: false,
                json: true,
                out: None,
                tasks: tasks_args(o.tier),
            };
            let r = fiveshot_execute::eval::evaluate(&eval, |_| {})?;
            std::fs::write(&eval_json, serde_json::to_string_pretty(&r)?)?;
            r
        }
    };
    println!(
        "{task} {method} seed {seed}: {}/{} (eval {:.0} s)",
        r.successes,
        r.rollouts.len(),
        r.wall_s
    );
    Ok((r, times))
}

/// One table row per method of `task`.
fn task_rows(task: &str, methods: &[String], reports: &[Vec<EvalReport>]) -> Vec<String> {
    methods
        .iter()
        .zip(reports)
        .map(|(method, reports)| {
            let k: usize = reports.iter().map(|r| r.successes).sum();
            let n: usize = reports.iter().map(|r| r.rollouts.len()).sum();
            let per_seed: Vec<String> = reports
                .iter()
                .map(|r| format!("{}/{}", r.successes, r.rollouts.len()))
                .collect();
            let ci = wilson95(k, n);
            format!(
                "| {task} | {method} | {:.0}% | {:.0}-{:.0}% | {} |",
                100.0 * k as f64 / n.max(1) as f64,
                100.0 * ci[0],
                100.0 * ci[1],
                per_seed.join(", ")
            )
        })
        .collect()
}

struct Progress<'a> {
    rows: &'a [String],
    /// Success by distance to the nearest demonstration layout.
    coverage: &'a [String],
    /// The task in progress and the end (exclusive) of its training seeds done.
    task: &'a str,
    seeds_done: u64,
    /// (method, training, whole adapt) wall time of every run, s.
    adapt_s: &'a [AdaptTimes],
    inference_ms: &'a [f64],
    /// The `success_rates` rows of every finished run so far.
    rates: &'a [RateRow],
    minutes: f64,
}

fn write_results(o: &Options, p: &Progress<'_>) -> anyhow::Result<()> {
    let median = |method: &str, pick: fn(&AdaptTimes) -> f64| {
        let mut v: Vec<f64> = p
            .adapt_s
            .iter()
            .filter(|a| a.0 == method)
            .map(pick)
            .collect();
        v.sort_by(f64::total_cmp);
        report::percentile(&v, 50.0)
    };
    let times: Vec<String> = o
        .methods
        .iter()
        .map(|m| {
            format!(
                "{m} {:.0} s training, {:.0} s in all",
                median(m, |a| a.1),
                median(m, |a| a.2)
            )
        })
        .collect();
    let mut inf_sorted = p.inference_ms.to_vec();
    inf_sorted.sort_by(f64::total_cmp);
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let last_task = o.tasks.last().map(String::as_str) == Some(p.task);
    let progress = if last_task && p.seeds_done == o.seeds {
        String::new()
    } else {
        format!(
            " **In progress**: {} of {} training seeds of `{}` done; the command continues it.",
            p.seeds_done - o.first_seed,
            o.seeds - o.first_seed,
            p.task
        )
    };
    let command = format!(
        "cargo bench --profile dev -p fiveshot-execute --bench results -- {}",
        args.join(" ")
    );
    let body = format!(
        "Command: `{command}`\n\n\
         Commit: `{}`. Machine: {}. Layout tier `{}`. Five demonstrations per task (corpus seeds 1,000,000-1,000,004), \
         {} x {} evaluation rollouts (seeds {EVAL_SEED_BASE}-{}), {} Stage II \
         steps (batch 32) for every method; {:.0} min this invocation (runs already finished are reused).{progress}\n\n\
         | task | method | success | 95% CI (Wilson, pooled) | per training seed |\n|---|---|---|---|---|\n{}\n\n\
         Adaptation wall time per method (median over training seeds; \"in all\" includes \
         encoding the demonstrations and their augmented views{}): {}. \
         Policy inference per step (backbone on both cameras + task tokens + prior + policy, \
         median of rollout medians; the evaluation simulates and renders in the same process): \
         {:.1} ms = {:.0} Hz.",
        o.commit,
        report::machine(),
        o.tier,
        match o.seeds - o.first_seed {
            1 => format!("training seed {}", o.first_seed),
            n if o.first_seed == 0 => format!("{n} training seeds"),
            _ => format!("training seeds {}-{}", o.first_seed, o.seeds - 1),
        },
        o.rollouts,
        EVAL_SEED_BASE + o.rollouts - 1,
        o.steps,
        p.minutes,
        p.rows.join("\n"),
        if o.jobs > 1 {
            format!("; {} runs at a time, so each shared the cores", o.jobs)
        } else {
            String::new()
        },
        times.join("; "),
        report::percentile(&inf_sorted, 50.0),
        1e3 / report::percentile(&inf_sorted, 50.0),
    );
    let body = format!(
        "{body}\n\nSuccess by how far each evaluation layout is from the nearest of the five \
         demonstration layouts (against one demonstration, the largest planar displacement of \
         the task's objects, distractors left out; rollouts pooled over training seeds):\n\n\
         | task | nearest demonstration | layouts | {} |\n|---|---|---|{}\n{}",
        o.methods.join(" | "),
        "---|".repeat(o.methods.len()),
        p.coverage.join("\n")
    );
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/RESULTS.md");
    // One section per task list (and first training seed, and methods other than the
    // default's), so runs over different tasks, seeds added later and other methods sit side
    // by side.
    let mut section = match o.first_seed {
        0 => format!("results-{}", o.tasks.join("+")),
        first => format!("results-{}-from-seed-{first}", o.tasks.join("+")),
    };
    if o.methods.join(",") != "boost,bc" {
        section = format!("{section}-{}", o.methods.join("+"));
    }
    if o.tier != fiveshot_tasks::Tier::Wide {
        section = format!("{section}-{}", o.tier);
    }
    report::write_section(&file, &section, &body)?;
    write_rates(p.rates, &command)?;
    println!("{body}");
    Ok(())
}
