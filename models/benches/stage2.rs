//! Stage II training throughput and batch-1 inference latency on the CPU, side by side with the
//! same model in PyTorch (`models/scripts/stage2_torch.py`) when a Python with torch is given:
//!
//!     FIVESHOT_TORCH_PYTHON=/tmp/refenv/bin/python3 \
//!         cargo bench --profile dev -p fiveshot-models --bench stage2
//!
//! Writes the `models` section of docs/BENCHMARKS.md. Backbone token shapes default to the
//! embedded EfficientNet-Lite0 at its default 96 px (`FIVESHOT_VISION_TOKENS`, `FIVESHOT_VISION_DIM`).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use fiveshot_integration::report;
use fiveshot_models::stage1::{Stage1Config, Stage1Trainer};
use fiveshot_models::stage2::{Observation, PolicyBatch, Stage2, Stage2Config, Stage2Trainer};
use fiveshot_models::train::OptimConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The same allocator as the `fiveshot` binary, so the figures are the ones users get.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn batch(c: &Stage2Config, b: usize, dev: &Device) -> PolicyBatch {
    let obs = Observation {
        vision: Tensor::randn(
            0f32,
            1.0,
            (b, c.history, c.cameras, c.vision_tokens, c.vision_dim),
            dev,
        )
        .unwrap(),
        text: Tensor::randn(0f32, 1.0, (b, c.text_dim), dev).unwrap(),
        proprio: Tensor::randn(0f32, 1.0, (b, c.history, c.proprio_dim), dev).unwrap(),
        task: (c.task_tokens > 0).then(|| {
            Tensor::randn(0f32, 1.0, (b, c.history, c.task_tokens, c.task_dim), dev).unwrap()
        }),
    };
    let labels: Vec<u32> = (0..2 * b as u32).map(|i| (i * 7) % 16).collect();
    PolicyBatch {
        obs,
        actions: Tensor::randn(0f32, 1.0, (b, c.horizon, c.action_dim), dev).unwrap(),
        labels: Tensor::from_vec(labels, (b, 2), dev).unwrap(),
    }
}

struct Figures {
    train: f64,
    p50: f64,
    p99: f64,
    params: usize,
}

fn measure(c: &Stage2Config, batch_size: usize, train_steps: usize, infer_steps: usize) -> Figures {
    let dev = Device::Cpu;
    let cb = Tensor::randn(0f32, 1.0, (c.levels, c.codes, c.code_dim), &dev).unwrap();
    let mut trainer =
        Stage2Trainer::new(c, Some(&cb), &OptimConfig::default(), 1000, 0, &dev).unwrap();
    let data = batch(c, batch_size, &dev);
    for _ in 0..3 {
        trainer.step(&data).unwrap();
    }
    let t0 = Instant::now();
    for _ in 0..train_steps {
        trainer.step(&data).unwrap();
    }
    let train = (train_steps * batch_size) as f64 / t0.elapsed().as_secs_f64();
    let dir = tempfile::tempdir().unwrap();
    trainer.save(dir.path()).unwrap();
    let model = Stage2::load(dir.path(), &dev).unwrap();
    let one = batch(c, 1, &dev).obs;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut lat = Vec::new();
    for i in 0..infer_steps + 10 {
        let s = Instant::now();
        let (a, _) = model.act(&one, &mut rng).unwrap();
        a.to_dtype(DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        if i >= 10 {
            lat.push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    lat.sort_by(f64::total_cmp);
    Figures {
        train,
        p50: report::percentile(&lat, 50.0),
        p99: report::percentile(&lat, 99.0),
        params: trainer.parameter_count(),
    }
}

fn torch(
    c: &Stage2Config,
    batch_size: usize,
    train_steps: usize,
    infer_steps: usize,
) -> Option<(Figures, String)> {
    let python = std::env::var("FIVESHOT_TORCH_PYTHON").ok()?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/stage2_torch.py");
    let args = [
        ("--vision-tokens", c.vision_tokens),
        ("--vision-dim", c.vision_dim),
        ("--text-dim", c.text_dim),
        ("--proprio-dim", c.proprio_dim),
        ("--action-dim", c.action_dim),
        ("--code-dim", c.code_dim),
        ("--history", c.history),
        ("--horizon", c.horizon),
        ("--width", c.width),
        ("--heads", c.heads),
        ("--pool-queries", c.pool_queries),
        ("--task-tokens", c.task_tokens),
        ("--task-dim", c.task_dim.max(1)),
        ("--prior-layers", c.prior_layers),
        ("--policy-layers", c.policy_layers),
        ("--batch", batch_size),
        ("--train-steps", train_steps),
        ("--infer-steps", infer_steps),
    ];
    let mut cmd = std::process::Command::new(&python);
    cmd.arg(script);
    for (k, v) in args {
        cmd.arg(k).arg(v.to_string());
    }
    let out = cmd.output().map_err(|e| eprintln!("{python}: {e}")).ok()?;
    if !out.status.success() {
        eprintln!(
            "torch reference failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        return None;
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
    let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    Some((
        Figures {
            train: f("train_samples_per_s"),
            p50: f("infer_ms_p50"),
            p99: f("infer_ms_p99"),
            params: f("params") as usize,
        },
        v["torch"].as_str().unwrap_or("?").to_string(),
    ))
}

fn main() -> anyhow::Result<()> {
    let tokens = env("FIVESHOT_VISION_TOKENS", 9);
    let dim = env("FIVESHOT_VISION_DIM", 1280);
    // `cargo test --all-targets` runs this without `--bench`: a short smoke that writes nothing.
    let full = std::env::args().any(|a| a == "--bench");
    let (batch_size, train_steps, infer_steps) = if full {
        (32, env("FIVESHOT_TRAIN_STEPS", 20), 200)
    } else {
        (4, 1, 2)
    };
    // What `fiveshot adapt` trains: BooST with the shipped Stage I's task tokens (4 x 128), BC
    // without.
    let c = Stage2Config {
        task_tokens: 4,
        task_dim: 128,
        ..Stage2Config::new(tokens, dim, 384, 15, 8, 64)
    };
    let bc = Stage2Config {
        use_skills: false,
        task_tokens: 0,
        task_dim: 0,
        ..c.clone()
    };
    println!("measuring candle Stage II ({tokens} x {dim} tokens per camera)...");
    let ours = measure(&c, batch_size, train_steps, infer_steps);
    let ours_bc = measure(&bc, batch_size, train_steps, infer_steps);
    println!("measuring the PyTorch twin...");
    let theirs = if full {
        torch(&c, batch_size, train_steps, infer_steps)
    } else {
        None
    };
    let s1 = Stage1Config::new(dim, 2 * tokens, 384, 8);
    let s1_params =
        Stage1Trainer::new(&s1, &OptimConfig::default(), 1, 0, &Device::Cpu)?.parameter_count();

    let mut body = format!(
        "## Models (Stage II, CPU)\n\n`FIVESHOT_TORCH_PYTHON=... cargo bench --profile dev -p fiveshot-models --bench stage2` on {}.\n\
         Default config: 2 cameras x {tokens} tokens x {dim} (EfficientNet-Lite0 at its default 96 px), MiniLM 384, history 2, chunk 10, width 128, prior 2 + policy 3 layers. \
         Training: batch {batch_size}, AdamW + clip; inference: batch 1, prior + policy (`Stage2::act`), backbone features given.\n\n\
         | | candle | PyTorch | ratio (candle/PyTorch time) |\n|---|---|---|---|\n",
        report::machine()
    );
    match &theirs {
        Some((t, version)) => {
            body += &format!(
                "| training samples/s | {:.0} | {:.0} | {:.2}x |\n| inference p50 | {:.2} ms | {:.2} ms | {:.2}x |\n| inference p99 | {:.2} ms | {:.2} ms | {:.2}x |\n| parameters | {} | {} | |\n\nPyTorch {version}, 2 threads.\n",
                ours.train,
                t.train,
                t.train / ours.train,
                ours.p50,
                t.p50,
                ours.p50 / t.p50,
                ours.p99,
                t.p99,
                ours.p99 / t.p99,
                ours.params,
                t.params
            );
        }
        None => {
            body += &format!(
                "| training samples/s | {:.0} | not run | |\n| inference p50 | {:.2} ms | | |\n| inference p99 | {:.2} ms | | |\n| parameters | {} | | |\n\n(Set FIVESHOT_TORCH_PYTHON to a Python with torch for the side-by-side.)\n",
                ours.train, ours.p50, ours.p99, ours.params
            );
        }
    }
    body += &format!(
        "\nBehaviour-cloning baseline (same policy, no prior, no skill token): {:.0} samples/s, inference p50 {:.2} ms, {} parameters.\n\
         Stage I default (2 cameras x {tokens} tokens per frame): {} trainable parameters.\n",
        ours_bc.train, ours_bc.p50, ours_bc.params, s1_params
    );
    println!("{body}");
    if full {
        report::write_section(&report::benchmarks_md(), "models", &body)?;
    }
    Ok(())
}
