//! `fiveshot eval`: a policy's success rate on the simulated UR3, over seeds the policy never saw.
//!
//! Each rollout lays the task out for one seed in a fresh simulator and runs the policy in
//! lockstep with it, in process (as the corpus and the expert success bench do): the simulator
//! waits for the policy, so the result does not depend on how loaded the machine is. What the
//! policy sees and commands is what `fiveshot execute` sees and commands on the bus: both
//! cameras at the demonstrations' size and the policy's sample rate, proprioception at the frame
//! time, blended targets streamed at 50 Hz through [`Sim::apply_target`] (the driver's path for
//! bus targets, with the motion layer's limits). A rollout ends at success (the task's predicates
//! held 0.3 s), at the task's time limit, or when the policy produces a non-finite action.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use fiveshot_adapt::runtime::{Aggregator, Chunk, LiveObservation, PolicyRunner};
use fiveshot_backbones::RgbFrame;
use fiveshot_bus::Camera;
use fiveshot_motion::{MotionEventKind, StopCause};
use fiveshot_msgs::fiveshot_msgs::Target;
use fiveshot_sim::{Frame, Sim, SimConfig, TargetOutcome};
use fiveshot_tasks::{Gripper, SuccessTracker, Task};
use serde::Serialize;

/// First evaluation seed. Demonstrations use small seeds (`fiveshot demo` and `.ci/main` record
/// seeds 0..5), the Stage I corpus seeds from 1,000,000 on; evaluation seeds are neither.
pub const EVAL_SEED_BASE: u64 = 100_000;

/// Rate targets are streamed at (the driver stops the arm when they are > 100 ms apart).
pub const TARGET_RATE_HZ: f64 = 50.0;

/// `fiveshot eval` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// A policy folder (`fiveshot adapt` output).
    #[arg(long)]
    pub policy: PathBuf,
    /// The task (default: the one the policy was adapted to; a multi-task policy's first).
    /// The policy follows the scene's instruction for it.
    #[arg(long)]
    pub task: Option<String>,
    #[arg(long, default_value_t = 20)]
    pub rollouts: u64,
    /// First seed; rollouts use seed, seed+1, ... (refused if any was a demonstration seed).
    #[arg(long, default_value_t = EVAL_SEED_BASE)]
    pub seed: u64,
    /// ACT temporal-ensemble weight `m` (weights `exp(-m i)`, `i = 0` the oldest chunk).
    #[arg(long, default_value_t = 0.01)]
    pub aggregation: f64,
    /// Diagnostic: roll out on the demonstrations' own seeds instead (training-set success:
    /// a policy that fails here underfits; never a result).
    #[arg(long)]
    pub on_demo_seeds: bool,
    /// Print the report as JSON on stdout (for scripts) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON report to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub tasks: fiveshot_tasks::cli::TasksArgs,
}

/// How one rollout ended.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct Rollout {
    pub seed: u64,
    pub success: bool,
    pub success_at_s: Option<f64>,
    pub duration_s: f64,
    pub policy_steps: usize,
    pub targets_refused: u64,
    /// Refusals and stops by the motion layer's rule (`workspace`, `ik`, `watchdog`, ...).
    pub motion_events: std::collections::BTreeMap<String, u64>,
    /// Why it stopped early (a non-finite action), if it did.
    pub error: Option<String>,
    /// The predicates' last verdicts.
    pub verdicts: Vec<String>,
    /// Inference time per policy step, ms: median and 95th percentile.
    pub inference_ms_p50: f64,
    pub inference_ms_p95: f64,
    /// Level-1 skill codes the prior chose, per code (empty for behaviour cloning).
    pub skills_used: Vec<usize>,
    pub wall_s: f64,
}

/// A whole evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct EvalReport {
    pub policy: PathBuf,
    pub task: String,
    /// The layout tier the rollouts' scenes were laid out in.
    #[serde(default)]
    pub tier: fiveshot_tasks::Tier,
    pub method: String,
    /// Rolled out on the demonstrations' own seeds (a diagnostic, not a result).
    pub on_demo_seeds: bool,
    pub rollouts: Vec<Rollout>,
    pub successes: usize,
    pub success_rate: f64,
    /// Wilson score interval, 95%.
    pub ci95: [f64; 2],
    /// Inference time per step over all rollouts, ms, and the rate it allows, Hz.
    pub inference_ms_p50: f64,
    pub inference_ms_p95: f64,
    pub inference_hz_p50: f64,
    pub wall_s: f64,
}

/// Wilson score interval for `k` successes in `n` trials at 95%.
pub fn wilson95(k: usize, n: usize) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054_f64;
    let n = n as f64;
    let p = k as f64 / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// The `q`-quantile of `xs` (nearest rank; 0 for none).
pub fn quantile(xs: &[f64], q: f64) -> f64 {
    if xs.is_empty() {
        return 0.0;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let i = ((v.len() as f64 - 1.0) * q).round() as usize;
    v[i.min(v.len() - 1)]
}

/// The simulator settings a policy expects: its demonstrations' frame size, cameras at its
/// sample rate.
pub fn sim_config_for(runner: &PolicyRunner) -> SimConfig {
    let info = runner.info();
    let (w, h) = if info.image_width > 0 && info.image_height > 0 {
        (info.image_width, info.image_height)
    } else {
        (128, 128)
    };
    SimConfig {
        image_width: w,
        image_height: h,
        camera_fps: info.sample_rate_hz,
        ..SimConfig::default()
    }
}

/// Keeps a blended target inside the motion layer's workspace box and above its floor (with
/// 2 mm to spare): a policy a few millimetres low at a grasp would otherwise have every target
/// refused there (`below_floor`) and the arm stopped by the watchdog. The motion layer still
/// checks everything else (reach, joint limits, speed, the arm's own points above the floor).
/// A NaN coordinate stays NaN (`f64::max` would have turned a NaN z into the floor), so the
/// motion layer refuses it and the rollout stops on it.
pub fn keep_in_workspace(
    pose: &nalgebra::Isometry3<f64>,
    motion: &fiveshot_motion::MotionConfig,
) -> nalgebra::Isometry3<f64> {
    let mut p = pose.translation.vector;
    for i in 0..3 {
        // `clamp` keeps NaN.
        p[i] = p[i].clamp(motion.workspace.min_m[i], motion.workspace.max_m[i]);
    }
    let floor_m = motion.floor.z_m + motion.floor.margin_m + 0.002;
    if p.z < floor_m {
        p.z = floor_m;
    }
    nalgebra::Isometry3::from_parts(nalgebra::Translation3::from(p), pose.rotation)
}

/// Keeps a blended gripper opening within the gripper's stroke. The policy regresses the
/// opening, and a demonstration that closes the gripper fully (0 m, as every press does) gives
/// predictions a fraction of a millimetre below zero: the motion layer refuses such a target
/// whole (`gripper_range`), pose included, so the arm never moved and the watchdog stopped
/// it. A NaN stays NaN, and the motion layer refuses it.
pub fn keep_in_gripper_range(opening_m: f64, stroke_m: f64) -> f64 {
    opening_m.clamp(0.0, stroke_m)
}

/// What drives a rollout: a policy, or (for checking the execution path) recorded chunks.
pub trait ChunkSource {
    /// A new episode of `task_id` starts; its scene says `instruction`.
    fn reset(&mut self, task_id: &str, instruction: &str) -> anyhow::Result<()>;
    /// Seconds between steps.
    fn period_s(&self) -> f64;
    /// The chunk for the observation at `stamp_s`.
    fn step(&mut self, obs: &LiveObservation<'_>, stamp_s: f64) -> anyhow::Result<Chunk>;
}

impl ChunkSource for PolicyRunner {
    /// Forgets the history and conditions on the scene's task and instruction (a multi-task
    /// policy on that task's; see [`PolicyRunner::condition`]).
    fn reset(&mut self, task_id: &str, instruction: &str) -> anyhow::Result<()> {
        PolicyRunner::reset(self);
        self.condition(task_id, Some(instruction))?;
        Ok(())
    }

    fn period_s(&self) -> f64 {
        PolicyRunner::period_s(self)
    }

    fn step(&mut self, obs: &LiveObservation<'_>, stamp_s: f64) -> anyhow::Result<Chunk> {
        PolicyRunner::step(self, obs, stamp_s)
    }
}

/// A recorded episode's own action chunks as a [`ChunkSource`]: step `k` returns sample `k`'s
/// chunk, relative to the TCP recorded there and re-applied at the live TCP, exactly as a
/// policy's prediction would be. Replaying a demonstration on its own seed checks the whole
/// execution path (ensemble, interpolation, target rate, motion layer) without a model.
#[derive(Debug, Clone)]
pub struct Replay {
    chunks: Vec<Vec<[f64; fiveshot_adapt::actions::ACTION_DIM]>>,
    period_s: f64,
    next: usize,
}

impl Replay {
    pub fn new(episode: &fiveshot_recordings::dataset::Episode, rate_hz: f64) -> Self {
        use fiveshot_adapt::actions::{encode_action, pose_from_array};
        let chunks = episode
            .samples
            .iter()
            .map(|s| {
                let tcp = pose_from_array(&s.tcp);
                s.actions.iter().map(|a| encode_action(&tcp, a)).collect()
            })
            .collect();
        Self {
            chunks,
            period_s: 1.0 / rate_hz,
            next: 0,
        }
    }
}

impl ChunkSource for Replay {
    fn reset(&mut self, _task_id: &str, _instruction: &str) -> anyhow::Result<()> {
        self.next = 0;
        Ok(())
    }

    fn period_s(&self) -> f64 {
        self.period_s
    }

    fn step(&mut self, obs: &LiveObservation<'_>, stamp_s: f64) -> anyhow::Result<Chunk> {
        let k = self.next.min(self.chunks.len().saturating_sub(1));
        self.next += 1;
        let actions = self
            .chunks
            .get(k)
            .cloned()
            .context("the replayed episode has no samples")?;
        let targets = actions
            .iter()
            .map(|a| fiveshot_adapt::actions::decode_action(&obs.tcp, a))
            .collect();
        Ok(Chunk {
            stamp_s,
            dt_s: self.period_s,
            actions,
            targets,
            skill: None,
            attention: None,
            inference_s: 0.0,
        })
    }
}

/// Runs one rollout of `runner` on `task` with scene `seed`. `on_chunk` sees every chunk (for
/// logging); its error stops the rollout.
pub fn rollout(
    runner: &mut dyn ChunkSource,
    task: &Task,
    seed: u64,
    base: &SimConfig,
    aggregation: f64,
    mut on_chunk: impl FnMut(&Sim, &Chunk) -> anyhow::Result<()>,
) -> anyhow::Result<Rollout> {
    let wall = Instant::now();
    let layout = task.layout(seed)?;
    let mut sim = Sim::new(SimConfig {
        objects: layout.objects.clone(),
        ..base.clone()
    })
    .with_context(|| format!("{} seed {seed}: starting the simulator", task.id()))?;
    runner.reset(task.id(), &layout.instruction)?;
    let mut agg = Aggregator::new(aggregation);
    let mut tracker = SuccessTracker::new();
    let send_period = 1.0 / TARGET_RATE_HZ;
    let mut next_send_s = 0.0;
    let mut next_policy_s = 0.0;
    let mut pending: [Option<Frame>; 2] = [None, None];
    let mut inference = Vec::new();
    let mut skills = vec![0usize; 16];
    let mut refused = 0;
    let mut motion_events = std::collections::BTreeMap::new();
    let mut error = None;
    let mut steps = 0;
    let period = runner.period_s();
    loop {
        let now = sim.time_s();
        let state = sim.state();
        let world = sim.world();
        let gripper = Gripper {
            tcp_m: state.base_link_from_tcp.translation.vector,
            opening_m: state.gripper_opening_m,
        };
        if tracker.update(task, &world, &gripper) || now >= task.file.time_limit_s {
            break;
        }
        // Both cameras render on the same cycle; the policy steps on each pair that is at
        // least one sample period after the last (the history is counted in periods).
        if let (Some(front), Some(wrist)) = (&pending[0], &pending[1])
            && front.stamp_s + 1e-6 >= next_policy_s
        {
            let obs = LiveObservation {
                front: rgb(front),
                wrist: rgb(wrist),
                joints: state.position_rad,
                tcp: state.base_link_from_tcp,
                gripper_opening_m: state.gripper_opening_m,
            };
            match runner.step(&obs, front.stamp_s) {
                Ok(chunk) => {
                    inference.push(chunk.inference_s * 1e3);
                    if let Some(skill) = chunk.skill
                        && let Some(slot) = skills.get_mut(skill.codes[0] as usize)
                    {
                        *slot += 1;
                    }
                    on_chunk(&sim, &chunk)?;
                    agg.push(chunk);
                    steps += 1;
                }
                Err(e) => {
                    // Fail safe: no more targets; the motion layer holds, then stops.
                    error = Some(e.to_string());
                    break;
                }
            }
            next_policy_s = front.stamp_s + period - 0.5 * sim.dt_s();
            pending = [None, None];
        }
        if now + 1e-9 >= next_send_s {
            next_send_s += send_period;
            if let Some((pose, g)) = agg.target_at(now) {
                let pose = keep_in_workspace(&pose, &base.motion);
                let g = keep_in_gripper_range(g, sim.robot().gripper.stroke_m);
                let outcome = sim.apply_target(&Target::tcp_pose(&pose, g, now, "policy"));
                if outcome != TargetOutcome::Accepted {
                    refused += 1;
                }
            }
        }
        for frame in sim.step_cycle()? {
            let slot = match frame.camera {
                Camera::Front => 0,
                Camera::Wrist => 1,
            };
            pending[slot] = Some(frame);
        }
        for ev in sim.drain_events() {
            let rule = match &ev.kind {
                MotionEventKind::TargetRejected(v) => format!("rejected: {}", v.rule()),
                MotionEventKind::StopStarted(StopCause::Violation(v)) => {
                    format!("stop: {}", v.rule())
                }
                MotionEventKind::StopStarted(cause) => format!("stop: {cause:?}"),
                MotionEventKind::Holding | MotionEventKind::Resumed => continue,
            };
            *motion_events.entry(rule).or_insert(0) += 1;
        }
    }
    if skills.iter().all(|n| *n == 0) {
        skills.clear();
    }
    Ok(Rollout {
        seed,
        success: tracker.succeeded_at_s().is_some(),
        success_at_s: tracker.succeeded_at_s(),
        duration_s: sim.time_s(),
        policy_steps: steps,
        targets_refused: refused,
        motion_events,
        error,
        verdicts: tracker
            .verdicts()
            .iter()
            .map(|v| v.detail.clone())
            .collect(),
        inference_ms_p50: quantile(&inference, 0.5),
        inference_ms_p95: quantile(&inference, 0.95),
        skills_used: skills,
        wall_s: wall.elapsed().as_secs_f64(),
    })
}

fn rgb(frame: &Frame) -> RgbFrame<'_> {
    RgbFrame {
        data: &frame.rgb,
        width: frame.width as usize,
        height: frame.height as usize,
    }
}

/// The method a policy folder holds, for reports.
pub fn method_of(runner: &PolicyRunner) -> String {
    let info = runner.info();
    let method = match &info.skills {
        Some(_) => format!("boost ({})", info.backbone),
        None => format!("bc ({})", info.backbone),
    };
    match info.task_ids().len() {
        1 => method,
        n => format!("{method}, multi-task ({n} tasks)"),
    }
}

/// Evaluates `args.policy` on `args.rollouts` seeds; `progress` sees each rollout as it ends.
pub fn evaluate(args: &EvalArgs, mut progress: impl FnMut(&Rollout)) -> anyhow::Result<EvalReport> {
    let wall = Instant::now();
    let registry = args.tasks.registry()?;
    let mut runner = PolicyRunner::load(&args.policy, None, args.seed)?;
    let task_id = args
        .task
        .clone()
        .unwrap_or_else(|| runner.info().task_id.clone());
    let task = registry.task(&task_id)?;
    if args.rollouts == 0 {
        bail!("--rollouts is 0");
    }
    let seeds: Vec<u64> = if args.on_demo_seeds {
        runner.info().demo_seeds_of(&task_id)
    } else {
        fiveshot_tasks::seed_range(args.seed, args.rollouts, "--seed")
            .map_err(anyhow::Error::msg)?
            .collect()
    };
    let demo_seeds = runner.info().demo_seeds_of(&task_id);
    if !args.on_demo_seeds
        && let Some(s) = seeds.iter().find(|s| demo_seeds.contains(s))
    {
        bail!(
            "seed {s} is one of the policy's demonstration seeds of {task_id} {demo_seeds:?}: evaluate on seeds it never saw (--seed, default {EVAL_SEED_BASE})"
        );
    }
    // A multi-task policy refuses a task it was not trained on before any rollout.
    runner.condition(&task_id, None)?;
    let base = sim_config_for(&runner);
    let mut rollouts = Vec::with_capacity(seeds.len());
    for seed in seeds {
        let r = rollout(&mut runner, task, seed, &base, args.aggregation, |_, _| {
            Ok(())
        })?;
        progress(&r);
        rollouts.push(r);
    }
    let successes = rollouts.iter().filter(|r| r.success).count();
    let n = rollouts.len();
    let p50s: Vec<f64> = rollouts.iter().map(|r| r.inference_ms_p50).collect();
    let p95s: Vec<f64> = rollouts.iter().map(|r| r.inference_ms_p95).collect();
    let p50 = quantile(&p50s, 0.5);
    Ok(EvalReport {
        policy: args.policy.clone(),
        task: task_id,
        tier: task.tier,
        method: method_of(&runner),
        on_demo_seeds: args.on_demo_seeds,
        successes,
        success_rate: successes as f64 / n as f64,
        ci95: wilson95(successes, n),
        inference_ms_p50: p50,
        inference_ms_p95: quantile(&p95s, 0.5),
        inference_hz_p50: if p50 > 0.0 { 1e3 / p50 } else { 0.0 },
        rollouts,
        wall_s: wall.elapsed().as_secs_f64(),
    })
}

/// The report as a table.
pub fn format_report(r: &EvalReport) -> String {
    let mut s = format!(
        "{} on {} ({} tier, {}): {}/{} successes = {:.0}% (95% CI {:.0}-{:.0}%), inference p50 {:.1} ms ({:.0} Hz), {:.0} s\n",
        r.policy.display(),
        r.task,
        r.tier,
        r.method,
        r.successes,
        r.rollouts.len(),
        100.0 * r.success_rate,
        100.0 * r.ci95[0],
        100.0 * r.ci95[1],
        r.inference_ms_p50,
        r.inference_hz_p50,
        r.wall_s
    );
    s.push_str("seed      result   at_s  steps  refused  verdicts\n");
    for x in &r.rollouts {
        s.push_str(&format!(
            "{:<9} {:<8} {:>5} {:>6} {:>8}  {}\n",
            x.seed,
            if x.success { "success" } else { "failure" },
            x.success_at_s.map_or("-".into(), |t| format!("{t:.1}")),
            x.policy_steps,
            x.targets_refused,
            x.error.clone().unwrap_or_else(|| {
                let events: Vec<String> = x
                    .motion_events
                    .iter()
                    .map(|(k, n)| format!("{k} x{n}"))
                    .collect();
                format!("{} [{}]", x.verdicts.join("; "), events.join(", "))
            })
        ));
    }
    s
}

/// `fiveshot eval`.
pub fn run(args: &EvalArgs) -> anyhow::Result<EvalReport> {
    let report = evaluate(args, |r| {
        if !args.json {
            eprintln!(
                "seed {}: {} ({:.1} s simulated, {} steps, {:.0} s)",
                r.seed,
                if r.success { "success" } else { "failure" },
                r.duration_s,
                r.policy_steps,
                r.wall_s
            );
        }
    })?;
    let json = serde_json::to_string_pretty(&report)?;
    if let Some(out) = &args.out {
        std::fs::write(out, &json).with_context(|| format!("writing {}", out.display()))?;
    }
    if args.json {
        println!("{json}");
    } else {
        print!("{}", format_report(&report));
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_known_values() {
        // 16/20: Wilson 95% = 0.584..0.919.
        let [lo, hi] = wilson95(16, 20);
        assert!(
            (lo - 0.584).abs() < 1e-3 && (hi - 0.919).abs() < 1e-3,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson95(0, 20);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.161).abs() < 1e-3, "{hi}");
        assert_eq!(wilson95(0, 0), [0.0, 1.0]);
    }

    #[test]
    fn gripper_openings_are_kept_in_the_stroke() {
        assert_eq!(keep_in_gripper_range(-3e-4, 0.085), 0.0);
        assert_eq!(keep_in_gripper_range(0.09, 0.085), 0.085);
        assert_eq!(keep_in_gripper_range(0.04, 0.085), 0.04);
        // NaN is left for the motion layer to refuse.
        assert!(keep_in_gripper_range(f64::NAN, 0.085).is_nan());
    }

    #[test]
    fn workspace_clamp_keeps_nan_for_the_motion_layer() {
        let motion = fiveshot_motion::MotionConfig::default();
        let at = |x: f64, y: f64, z: f64| {
            keep_in_workspace(&nalgebra::Isometry3::translation(x, y, z), &motion)
                .translation
                .vector
        };
        let low = at(0.3, 0.0, -0.05);
        assert!((low.z - 0.012).abs() < 1e-12, "{low:?}");
        assert_eq!(at(0.9, 0.0, 0.2).x, 0.6);
        // A NaN z used to come back as the floor: a made-up target the arm would go to.
        assert!(at(0.3, 0.0, f64::NAN).z.is_nan());
        assert!(at(f64::NAN, 0.0, 0.2).x.is_nan());
    }

    #[test]
    fn quantiles() {
        assert_eq!(quantile(&[], 0.5), 0.0);
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 0.5), 2.0);
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 1.0), 3.0);
    }
}
