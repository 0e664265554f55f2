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
use fiveshot_backbones::{
    DefaultWeights, Fit, RgbFrame, TextEncoder, VisionBackbone, frames_to_tensor,
};
use fiveshot_integration::report;
use fiveshot_models::stage1::SkillEncoder;
use fiveshot_models::stage2::{Observation, Stage2, Stage2Config, Stage2Trainer};
use fiveshot_models::train::OptimConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The same allocator as the `fiveshot` binary, so the figures are the ones users get.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

struct Step<'a> {
    vision: &'a dyn VisionBackbone,
    /// The shipped Stage I encoder, for the task tokens.
    skills: &'a SkillEncoder,
    model: &'a Stage2,
    text: Tensor,
    previous: Option<(Tensor, Tensor)>,
    skill: Option<Tensor>,
    rng: ChaCha8Rng,
    /// The rayon pool of the second camera's thread (None: candle's global pool).
    side_pool: Option<&'a rayon::ThreadPool>,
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

/// Both cameras through the backbone in one B=2 call.
fn encode_pair(vision: &dyn VisionBackbone, frames: &[Vec<u8>; 2]) -> Tensor {
    let x = frames_to_tensor(
        &[frame(&frames[0]), frame(&frames[1])],
        vision.input_size(),
        Fit::Stretch,
        &Device::Cpu,
    )
    .unwrap();
    vision.encode(&x).unwrap()
}

impl<'a> Step<'a> {
    fn new(
        vision: &'a dyn VisionBackbone,
        skills: &'a SkillEncoder,
        model: &'a Stage2,
        text: Tensor,
        side_pool: Option<&'a rayon::ThreadPool>,
    ) -> Self {
        Step {
            vision,
            skills,
            model,
            text,
            previous: None,
            skill: None,
            rng: ChaCha8Rng::seed_from_u64(1),
            side_pool,
            backbone_ms: Vec::new(),
        }
    }

    /// `threads`: encode the two cameras on two threads (B=1 each) instead of one B=2 call.
    /// `prior_every`: run the prior every n-th step and reuse its skill in between.
    fn run(&mut self, frames: &[Vec<u8>; 2], threads: bool, step: usize, prior_every: usize) {
        let dev = Device::Cpu;
        let size = self.vision.input_size();
        let t = Instant::now();
        let tokens = if threads {
            let (a, b) = std::thread::scope(|s| {
                let a = s.spawn(|| {
                    let encode = || {
                        self.vision
                            .encode(
                                &frames_to_tensor(&[frame(&frames[0])], size, Fit::Stretch, &dev)
                                    .unwrap(),
                            )
                            .unwrap()
                    };
                    match self.side_pool {
                        Some(pool) => pool.install(encode),
                        None => encode(),
                    }
                });
                let b = self
                    .vision
                    .encode(
                        &frames_to_tensor(&[frame(&frames[1])], size, Fit::Stretch, &dev).unwrap(),
                    )
                    .unwrap();
                (a.join().unwrap(), b)
            });
            Tensor::cat(&[a, b], 0).unwrap()
        } else {
            encode_pair(self.vision, frames)
        };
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

fn main() -> anyhow::Result<()> {
    let full = std::env::args().any(|a| a == "--bench");
    let Ok(weights) = DefaultWeights::find(None) else {
        println!("policy_step: no embedded weights (run .ci/setup); skipped");
        return Ok(());
    };
    let dev = Device::Cpu;
    let (vision, text) = weights.load(&dev)?;
    let skills = SkillEncoder::load(&fiveshot_adapt::adapt::shipped_skills(), &dev)?;
    let s1 = skills.config();
    let config = Stage2Config {
        task_tokens: s1.queries,
        task_dim: s1.width,
        ..Stage2Config::new(
            vision.num_tokens(),
            vision.token_dim(),
            text.dim(),
            PROPRIO_DIM,
            ACTION_DIM,
            s1.rvq.dim,
        )
    };
    let cb = fiveshot_models::stage2::codebooks(skills.rvq())?;
    let trainer = Stage2Trainer::new(&config, Some(&cb), &OptimConfig::default(), 1, 0, &dev)?;
    let dir = tempfile::tempdir()?;
    trainer.save(dir.path())?;
    let model = Stage2::load(dir.path(), &dev)?;
    let embedding = text.embed(&["put the red block in the bowl"])?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let frames: [Vec<u8>; 2] = std::array::from_fn(|_| {
        (0..128 * 128 * 3)
            .map(|_| rand::Rng::random_range(&mut rng, 0..=255u8))
            .collect()
    });
    let runs = if full { 300 } else { 3 };
    let mut rows = Vec::new();
    let mut best_hz: f64 = 0.0;
    // `one_thread`: candle in a one-thread rayon pool, as `fiveshot eval` and the results bench
    // run it (`RAYON_NUM_THREADS=1`, one rollout per core).
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let side = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    for (name, threads, prior_every, one_thread) in [
        ("B=2 encode, prior every step", false, 1, false),
        ("per-camera threads, prior every step", true, 1, false),
        ("B=2 encode, prior once per chunk", false, 10, false),
        ("per-camera threads, prior once per chunk", true, 10, false),
        ("1 thread, B=2, prior every step", false, 1, true),
        ("1 thread, B=2, prior once per chunk", false, 10, true),
        ("1 thread per camera, prior every step", true, 1, true),
        ("1 thread per camera, prior once per chunk", true, 10, true),
    ] {
        let mut step = Step::new(
            &vision,
            &skills,
            &model,
            embedding.clone(),
            one_thread.then_some(&side),
        );
        let mut measure = || {
            for i in 0..5 {
                step.run(&frames, threads, i, prior_every);
            }
            let mut ms = Vec::with_capacity(runs);
            for i in 0..runs {
                let t = Instant::now();
                step.run(&frames, threads, i, prior_every);
                ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
            ms
        };
        let mut ms = if one_thread {
            one.install(measure)
        } else {
            measure()
        };
        ms.sort_by(f64::total_cmp);
        let p50 = report::percentile(&ms, 50.0);
        let p90 = report::percentile(&ms, 90.0);
        let mut backbone = step.backbone_ms.split_off(5);
        backbone.sort_by(f64::total_cmp);
        let backbone = report::percentile(&backbone, 50.0);
        best_hz = best_hz.max(1e3 / p50);
        let row = format!(
            "| {name} | {p50:.2} | {p90:.2} | {:.0} | {backbone:.2} |",
            1e3 / p50
        );
        println!("{row}");
        rows.push(row);
    }
    // Pipelined: the backbone of the next frames on a second thread while this step's task
    // tokens, prior and policy run (each thread on its own one-thread pool). The rate is set by
    // the slower stage; the latency from frames to chunk is both stages.
    let mut pipelined = Vec::new();
    let mut pipe_hz: f64 = 0.0;
    for (name, prior_every) in [
        ("pipelined, prior every step", 1),
        ("pipelined, prior once per chunk", 10),
    ] {
        let mut step = Step::new(&vision, &skills, &model, embedding.clone(), None);
        let vision: &dyn VisionBackbone = &vision;
        let n = runs + 5;
        let (interval, latency) = std::thread::scope(|s| {
            let (tx, rx) = std::sync::mpsc::sync_channel::<(Instant, Tensor)>(1);
            let frames = &frames;
            let side = &side;
            s.spawn(move || {
                side.install(|| {
                    for _ in 0..n {
                        let t = Instant::now();
                        if tx.send((t, encode_pair(vision, frames))).is_err() {
                            return;
                        }
                    }
                });
            });
            one.install(move || {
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
            })
        });
        let (mut interval, mut latency) = (interval, latency);
        interval.sort_by(f64::total_cmp);
        latency.sort_by(f64::total_cmp);
        let p50 = report::percentile(&interval, 50.0);
        pipe_hz = pipe_hz.max(1e3 / p50);
        let row = format!(
            "| {name} | {p50:.2} | {:.2} | {:.0} | {:.2} |",
            report::percentile(&interval, 90.0),
            1e3 / p50,
            report::percentile(&latency, 50.0)
        );
        println!("{row}");
        pipelined.push(row);
    }
    if full {
        let body = format!(
            "## Policy step, end to end (CPU)\n\n`cargo bench --profile dev -p fiveshot-adapt --bench policy_step` on {}.\n\
             Two 128x128 frames -> {size} px -> EfficientNet-Lite0 ({tokens} tokens x {dim}) -> shipped Stage I task tokens (4 x 128) -> history 2 -> skill prior -> policy chunk (default BooST Stage II shape: 4 pooling queries per camera, random weights), batch 1, {runs} steps per row.\n\n\
             | variant | p50 ms | p90 ms | Hz at p50 | of which backbone, p50 ms |\n|---|---|---|---|---|\n{}\n\nGoal >= 60 Hz with both cameras: {} by the per-step cost (best {best_hz:.0} Hz); pipelined (below), {pipe_hz:.0} Hz. \
             The backbone column is both cameras' resize and EfficientNet-Lite0 alone; the rest of a step is the Stage I task tokens, the prior and the policy. \
             B=2: both cameras in one backbone call; per-camera threads: one call per camera on its own thread (B=1); prior once per chunk: the \
             prior every 10 steps (the chunk length) and its skill reused between; 1 thread: candle in a one-thread rayon pool (as \
             `fiveshot eval` runs with `RAYON_NUM_THREADS=1`), the other rows let candle use both cores; 1 thread per camera: each camera's \
             call on its own thread with its own one-thread pool.\n\n\
             Pipelined: the backbone of the next frames runs on a second thread (its own one-thread pool) while this step's \
             task tokens, prior and policy run on the first, so the rate is set by the slower stage. Columns: time between \
             chunks (p50, p90), the rate, and the latency from the frames to the chunk (p50, ms; the frames wait for the \
             previous step in the channel).\n\n\
             | variant | p50 ms between chunks | p90 ms | Hz at p50 | latency p50 ms |\n|---|---|---|---|---|\n{}\n",
            report::machine(),
            rows.join("\n"),
            if best_hz >= 60.0 { "met" } else { "missed" },
            pipelined.join("\n"),
            size = vision.input_size(),
            tokens = vision.num_tokens(),
            dim = vision.token_dim(),
        );
        report::write_section(&report::benchmarks_md(), "policy-step", &body)?;
    }
    Ok(())
}
