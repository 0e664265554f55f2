//! One execution step of the default BooST policy on the CPU, end to end: two 128x128 camera
//! frames resized to the backbone input, EfficientNet-Lite0 tokens, the observation history, the
//! shipped Stage I encoder's task tokens, the prior's skill and the policy's chunk (`Stage2`
//! with random weights of the default shape).
//!
//!     cargo bench --profile dev -p fiveshot-adapt --bench policy_step
//!
//! Writes the `policy-step` section of docs/BENCHMARKS.md. Under `cargo test --all-targets`
//! (no `--bench`) it runs a few steps and writes nothing.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use fiveshot_adapt::actions::{ACTION_DIM, PROPRIO_DIM};
use fiveshot_adapt::data::task_tokens;
use fiveshot_adapt::runtime::encode_cameras;
use fiveshot_backbones::{
    DefaultWeights, EfficientNetLite0, EfficientNetTap, RgbFrame, TextEncoder, VisionBackbone,
};
use fiveshot_integration::report;
use fiveshot_models::stage1::{SkillEncoder, Stage1Config, Stage1Trainer};
use fiveshot_models::stage2::{Observation, Stage2, Stage2Config, Stage2Trainer};
use fiveshot_models::train::OptimConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The same allocator as the `fiveshot` binary, so the figures are the ones users get.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

struct Step<'a> {
    vision: &'a EfficientNetLite0,
    /// The shipped Stage I encoder, for the task tokens.
    skills: &'a SkillEncoder,
    model: &'a Stage2,
    text: Tensor,
    previous: Option<(Tensor, Tensor)>,
    skill: Option<Tensor>,
    rng: ChaCha8Rng,
    /// Backbone time of every step (both cameras), ms.
    backbone_ms: Vec<f64>,
}

fn frame(f: &[u8]) -> RgbFrame<'_> {
    RgbFrame {
        data: f,
        width: 128,
        height: 128,
    }
}

impl<'a> Step<'a> {
    fn new(
        vision: &'a EfficientNetLite0,
        skills: &'a SkillEncoder,
        model: &'a Stage2,
        text: Tensor,
    ) -> Self {
        Step {
            vision,
            skills,
            model,
            text,
            previous: None,
            skill: None,
            rng: ChaCha8Rng::seed_from_u64(1),
            backbone_ms: Vec::new(),
        }
    }

    /// `threads`: encode the two cameras on two threads (B=1 each) instead of one B=2 call,
    /// as [`encode_cameras`] does in the runtime. `prior_every`: run the prior every n-th step
    /// and reuse its skill in between.
    fn run(&mut self, frames: &[Vec<u8>; 2], threads: bool, step: usize, prior_every: usize) {
        let t = Instant::now();
        let tokens = encode_cameras(
            self.vision,
            [frame(&frames[0]), frame(&frames[1])],
            &Device::Cpu,
            threads,
        )
        .unwrap();
        self.backbone_ms.push(t.elapsed().as_secs_f64() * 1e3);
        self.finish(tokens, step, prior_every);
    }

    /// The rest of a step after the backbone: task tokens, history, prior, policy chunk.
    fn finish(&mut self, tokens: Tensor, step: usize, prior_every: usize) {
        let dev = Device::Cpu;
        let task = task_tokens(
            self.skills,
            &tokens.unsqueeze(0).unwrap(),
            &self.text.squeeze(0).unwrap(),
        )
        .unwrap()
        .squeeze(0)
        .unwrap();
        let (prev, prev_task) = self
            .previous
            .replace((tokens.clone(), task.clone()))
            .unwrap_or_else(|| (tokens.clone(), task.clone()));
        let stack = |a: Tensor, b: Tensor| Tensor::stack(&[a, b], 0).unwrap().unsqueeze(0).unwrap();
        let obs = Observation {
            vision: stack(prev, tokens),
            text: self.text.clone(),
            proprio: Tensor::zeros((1, 2, PROPRIO_DIM), DType::F32, &dev).unwrap(),
            task: Some(stack(prev_task, task)),
        };
        if step.is_multiple_of(prior_every) || self.skill.is_none() {
            self.skill = self.model.pick_skill(&obs, &mut self.rng).unwrap();
        }
        let chunk = self.model.act_with(&obs, self.skill.as_ref()).unwrap();
        chunk.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    }
}

/// One variant of a step: (name, per-camera threads, prior every n steps, finer tokens: 128 px
/// stride-16 EfficientNet tokens, 8 x 8 x 112 per camera, with a Stage I encoder and a policy
/// of that shape).
type Variant = (&'static str, bool, usize, bool);

/// Variants run with candle splitting every op over all cores (`RAYON_NUM_THREADS` unset).
const ALL_CORES: [Variant; 3] = [
    ("before: B=2, ops on all cores", false, 1, false),
    ("per-camera threads, ops on all cores", true, 1, false),
    (
        "B=2, ops on all cores, prior once per chunk",
        false,
        10,
        false,
    ),
];
/// Variants run with one thread per op (`RAYON_NUM_THREADS=1`, as `fiveshot execute`, `eval`
/// and `demo` run).
const ONE_THREAD: [Variant; 4] = [
    ("B=2, one thread per op", false, 1, false),
    (
        "**now: per-camera threads, one thread per op**",
        true,
        1,
        false,
    ),
    (
        "per-camera threads, one thread per op, prior once per chunk",
        true,
        10,
        false,
    ),
    (
        "per-camera threads, one thread per op, 128 px stride-16 tokens",
        true,
        1,
        true,
    ),
];
const PIPELINED: [(&str, usize); 2] = [
    ("pipelined, prior every step", 1),
    ("pipelined, prior once per chunk", 10),
];
/// Child processes per group, alternating groups, their samples pooled.
const ROUNDS: usize = 2;

/// Per-variant samples of one child: step ms and backbone ms (or, for the pipelined rows,
/// ms between chunks and frames-to-chunk latency).
type Samples = Vec<(String, Vec<f64>, Vec<f64>)>;

fn main() -> anyhow::Result<()> {
    let full = std::env::args().any(|a| a == "--bench");
    if DefaultWeights::find(None).is_err() {
        println!("policy_step: no embedded weights (run .ci/setup); skipped");
        return Ok(());
    }
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--group") {
        let runs: usize = args[i + 2].parse()?;
        let samples = measure(&args[i + 1], runs)?;
        println!("samples {}", serde_json::to_string(&samples)?);
        return Ok(());
    }
    // The two settings of candle's threads cannot share a process: candle reads
    // `RAYON_NUM_THREADS` at every op, and rayon's workers, woken by one variant, still spin
    // while the next runs. So each group runs in its own child process, the groups alternate,
    // and within a child the variants take one step each in turn, round after round, so a noisy
    // neighbour slows them all alike.
    let runs = if full { 150 } else { 3 };
    let rounds = if full { ROUNDS } else { 1 };
    let mut pooled: Vec<(String, Vec<f64>, Vec<f64>)> = Vec::new();
    for _ in 0..rounds {
        for group in ["all-cores", "one-thread"] {
            let mut cmd = std::process::Command::new(std::env::current_exe()?);
            cmd.args(["--group", group, &runs.to_string()]);
            if group == "one-thread" {
                cmd.env("RAYON_NUM_THREADS", "1");
            } else {
                cmd.env_remove("RAYON_NUM_THREADS");
            }
            let out = cmd.output()?;
            anyhow::ensure!(
                out.status.success(),
                "policy_step group {group}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            let text = String::from_utf8(out.stdout)?;
            let line = text
                .lines()
                .find_map(|l| l.strip_prefix("samples "))
                .ok_or_else(|| anyhow::anyhow!("policy_step group {group}: no samples"))?;
            let samples: Samples = serde_json::from_str(line)?;
            for (name, a, b) in samples {
                match pooled.iter_mut().find(|(n, _, _)| *n == name) {
                    Some((_, pa, pb)) => {
                        pa.extend(a);
                        pb.extend(b);
                    }
                    None => pooled.push((name, a, b)),
                }
            }
        }
    }
    let stat = |v: &[f64], p: f64| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        report::percentile(&v, p)
    };
    let order: Vec<&str> = ALL_CORES.iter().chain(&ONE_THREAD).map(|v| v.0).collect();
    let mut rows = Vec::new();
    let mut p50s = Vec::new();
    for name in &order {
        let (_, ms, backbone) = pooled.iter().find(|(n, _, _)| n == name).unwrap();
        let p50 = stat(ms, 50.0);
        p50s.push(p50);
        let row = format!(
            "| {name} | {p50:.2} | {:.2} | {:.0} | {:.2} | {:.2}x |",
            stat(ms, 90.0),
            1e3 / p50,
            stat(backbone, 50.0),
            p50s[0] / p50
        );
        println!("{row}");
        rows.push(row);
    }
    let runtime = order.iter().position(|n| n.starts_with("**now")).unwrap();
    let runtime_hz = 1e3 / p50s[runtime];
    let fine = order.iter().position(|n| n.contains("stride-16")).unwrap();
    let fine_hz = 1e3 / p50s[fine];
    let best_hz = p50s.iter().map(|p| 1e3 / p).fold(0.0, f64::max);
    let mut pipelined = Vec::new();
    let mut pipe_hz: f64 = 0.0;
    for (name, _) in PIPELINED {
        let (_, interval, latency) = pooled.iter().find(|(n, _, _)| n == name).unwrap();
        let p50 = stat(interval, 50.0);
        pipe_hz = pipe_hz.max(1e3 / p50);
        let row = format!(
            "| {name} | {p50:.2} | {:.2} | {:.0} | {:.2} |",
            stat(interval, 90.0),
            1e3 / p50,
            stat(latency, 50.0)
        );
        println!("{row}");
        pipelined.push(row);
    }
    if full {
        let vision = DefaultWeights::find(None)?.load(&Device::Cpu)?.0;
        let body = format!(
            "## Policy step, end to end (CPU)\n\n`cargo bench --profile dev -p fiveshot-adapt --bench policy_step` on {}.\n\
             Two 128x128 frames -> {size} px -> EfficientNet-Lite0 ({tokens} tokens x {dim}) -> shipped Stage I task tokens (4 x 128) -> history 2 -> skill prior -> policy chunk (default BooST Stage II shape: 4 pooling queries per camera, random weights), batch 1, {n} steps per row. \
             The stride-16 row: the same step on 128 px stride-16 tokens (64 x 112 per camera), with a Stage I encoder (random weights) and a policy of that shape.\n\n\
             Each setting of candle's threads runs in its own child process ({rounds} each, alternating, {runs} steps per variant each); within one, the variants take one step each in turn, so the machine's noise falls on all of them alike.\n\n\
             | variant | p50 ms | p90 ms | Hz at p50 | of which backbone, p50 ms | speed vs the first row |\n|---|---|---|---|---|---|\n{}\n\n\
             Goal >= 60 Hz with both cameras, per step, as `fiveshot execute`, `eval` and `demo` run it (`PolicyRunner`, the bold row: \
             per-camera threads, one thread per op, the prior every step): {} ({runtime_hz:.0} Hz; best row {best_hz:.0} Hz; \
             pipelined, below, {pipe_hz:.0} Hz); with 128 px stride-16 tokens {fine_hz:.0} Hz ({}). The first row is how the runtime ran before. \
             The backbone column is both cameras' resize and EfficientNet-Lite0 alone; the rest of a step is the Stage I task tokens, the prior and the policy. \
             Ops on all cores: candle splits each op (`gemm` with `Parallelism::Rayon`, \
             element-wise maps) over both cores; one thread per op: `RAYON_NUM_THREADS=1`, which candle reads at every op. \
             B=2: both cameras in one backbone call; per-camera threads: the wrist camera on a second thread, B=1 each (`runtime::encode_cameras`); \
             prior once per chunk: the prior every 10 steps (the chunk length) and its skill reused between.\n\n\
             Pipelined (one thread per op): the backbone of the next frames (B=2) runs on a second thread while this step's \
             task tokens, prior and policy run on the first, so the rate is set by the slower stage. Columns: time between \
             chunks (p50, p90), the rate, and the latency from the frames to the chunk (p50, ms; the frames wait for the \
             previous step in the channel).\n\n\
             | variant | p50 ms between chunks | p90 ms | Hz at p50 | latency p50 ms |\n|---|---|---|---|---|\n{}\n",
            report::machine(),
            rows.join("\n"),
            if runtime_hz >= 60.0 { "met" } else { "missed" },
            if fine_hz >= 60.0 { "met" } else { "missed" },
            pipelined.join("\n"),
            n = runs * rounds,
            size = vision.input_size(),
            tokens = vision.num_tokens(),
            dim = vision.token_dim(),
        );
        report::write_section(&report::benchmarks_md(), "policy-step", &body)?;
    }
    Ok(())
}

/// A policy of the default BooST shape (random weights) on `vision`'s tokens, with `skills`'
/// task tokens and codebook, saved in `dir` and loaded for inference.
fn policy_for(
    vision: &EfficientNetLite0,
    skills: &SkillEncoder,
    text_dim: usize,
    dir: &std::path::Path,
) -> anyhow::Result<Stage2> {
    let dev = Device::Cpu;
    let s1 = skills.config();
    let config = Stage2Config {
        task_tokens: s1.queries,
        task_dim: s1.width,
        ..Stage2Config::new(
            vision.num_tokens(),
            vision.token_dim(),
            text_dim,
            PROPRIO_DIM,
            ACTION_DIM,
            s1.rvq.dim,
        )
    };
    let cb = fiveshot_models::stage2::codebooks(skills.rvq())?;
    let trainer = Stage2Trainer::new(&config, Some(&cb), &OptimConfig::default(), 1, 0, &dev)?;
    trainer.save(dir)?;
    Ok(Stage2::load(dir, &dev)?)
}

/// Runs one group's variants (and, for `one-thread`, the pipelined rows) for `runs` steps each.
fn measure(group: &str, runs: usize) -> anyhow::Result<Samples> {
    let weights = DefaultWeights::find(None)?;
    let dev = Device::Cpu;
    let (vision, text) = weights.load(&dev)?;
    let skills = SkillEncoder::load(&fiveshot_adapt::adapt::shipped_skills(), &dev)?;
    let dir = tempfile::tempdir()?;
    let model = policy_for(&vision, &skills, text.dim(), &dir.path().join("policy"))?;
    // The finer tokens, with a Stage I encoder (random weights) and a policy of their shape.
    let fine_vision = vision
        .clone()
        .with_input_size(128)?
        .with_tap(EfficientNetTap::Stride16);
    let fine_skills = {
        let cfg = Stage1Config::new(
            fine_vision.token_dim(),
            2 * fine_vision.num_tokens(),
            text.dim(),
            ACTION_DIM,
        );
        let path = dir.path().join("fine-skills");
        Stage1Trainer::new(&cfg, &OptimConfig::default(), 1, 0, &dev)?.save(&path)?;
        SkillEncoder::load(&path, &dev)?
    };
    let fine_model = policy_for(
        &fine_vision,
        &fine_skills,
        text.dim(),
        &dir.path().join("fine-policy"),
    )?;
    let embedding = text.embed(&["put the red block in the bowl"])?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let frames: [Vec<u8>; 2] = std::array::from_fn(|_| {
        (0..128 * 128 * 3)
            .map(|_| rand::Rng::random_range(&mut rng, 0..=255u8))
            .collect()
    });
    let variants: &[Variant] = if group == "one-thread" {
        &ONE_THREAD
    } else {
        &ALL_CORES
    };
    let mut steps: Vec<Step<'_>> = variants
        .iter()
        .map(|v| {
            if v.3 {
                Step::new(&fine_vision, &fine_skills, &fine_model, embedding.clone())
            } else {
                Step::new(&vision, &skills, &model, embedding.clone())
            }
        })
        .collect();
    let mut ms = vec![Vec::with_capacity(runs); variants.len()];
    for i in 0..runs + 5 {
        for (k, &(_, threads, prior_every, _)) in variants.iter().enumerate() {
            let t = Instant::now();
            steps[k].run(&frames, threads, i, prior_every);
            if i >= 5 {
                ms[k].push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    let mut out: Samples = variants
        .iter()
        .zip(ms)
        .zip(&mut steps)
        .map(|((v, ms), step)| (v.0.to_owned(), ms, step.backbone_ms.split_off(5)))
        .collect();
    if group != "one-thread" {
        return Ok(out);
    }
    // Pipelined: the backbone of the next frames (B=2) on a second thread
    // while this step's task tokens, prior and policy run. The rate is set by the slower stage;
    // the latency from frames to chunk is both stages.
    for (name, prior_every) in PIPELINED {
        let mut step = Step::new(&vision, &skills, &model, embedding.clone());
        let vision = &vision;
        let n = runs + 5;
        let (interval, latency) = std::thread::scope(|s| {
            let (tx, rx) = std::sync::mpsc::sync_channel::<(Instant, Tensor)>(1);
            let frames = &frames;
            s.spawn(move || {
                for _ in 0..n {
                    let t = Instant::now();
                    let pair = [frame(&frames[0]), frame(&frames[1])];
                    let tokens = encode_cameras(vision, pair, &Device::Cpu, false).unwrap();
                    if tx.send((t, tokens)).is_err() {
                        return;
                    }
                }
            });
            let (mut interval, mut latency): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
            let mut last: Option<Instant> = None;
            for (i, (t0, tokens)) in rx.iter().enumerate() {
                step.finish(tokens, i, prior_every);
                let done = Instant::now();
                if i >= 5 {
                    latency.push((done - t0).as_secs_f64() * 1e3);
                    if let Some(prev) = last {
                        interval.push((done - prev).as_secs_f64() * 1e3);
                    }
                }
                last = Some(done);
            }
            (interval, latency)
        });
        out.push((name.to_owned(), interval, latency));
    }
    Ok(out)
}
