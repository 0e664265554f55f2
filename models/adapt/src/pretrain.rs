//! `fiveshot pretrain`: Stage I on a corpus of episodes.
//!
//! Loads every episode, encodes both cameras with the frozen backbone (cached under
//! `<out>/features/`), embeds each distinct instruction once, then trains the skill encoder with
//! a progress bar and ETA, writing a checkpoint every `--checkpoint-every` steps and at the end,
//! and appending one JSON line per logged step (losses, codebook use) to `<out>/train.jsonl`.
//! `--resume` continues from the checkpoint in `--out`.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use candle_core::Device;
use fiveshot_backbones::{BackboneKind, EfficientNetTap};
use fiveshot_models::stage1::{Stage1Config, Stage1Step, Stage1Trainer};
use fiveshot_models::train::OptimConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::actions::{ACTION_DIM, ActionFrame};
use crate::data::Stage1Sampler;

/// One episode's action chunks and their steps' validity.
type EpisodeChunks = (Vec<Vec<[f64; ACTION_DIM]>>, Vec<Vec<bool>>);

/// The corpus's action statistics (every valid step), as both pretraining paths fit them.
fn fit_actions<'a>(
    chunks: impl Iterator<Item = (&'a [Vec<[f64; ACTION_DIM]>], &'a [Vec<bool>])>,
) -> anyhow::Result<fiveshot_models::norm::Normalizer> {
    crate::data::fit_action_normalizer(chunks)
        .map_err(|e| anyhow::anyhow!("fitting the corpus's action statistics: {e}"))
}

/// `fiveshot pretrain` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct PretrainArgs {
    /// Corpus folders or episode files (`fiveshot corpus` output, or your own episodes).
    #[arg(long, required = true, num_args = 1..)]
    pub corpus: Vec<PathBuf>,
    /// Output folder of the Stage I checkpoint.
    #[arg(long)]
    pub out: PathBuf,
    /// Frozen backbone pair: `efficientnet-minilm` (embedded) or `clip` (with `--clip-dir`).
    /// The checkpoint records it (`backbone.json`), and `adapt` encodes with the same.
    #[arg(long, default_value = "efficientnet-minilm")]
    pub backbone: BackboneKind,
    /// A Hugging Face CLIP folder (`config.json`, `model.safetensors`, `tokenizer.json`), for
    /// `--backbone clip`.
    #[arg(long)]
    pub clip_dir: Option<PathBuf>,
    /// EfficientNet input side (px, a multiple of 32). Frames are resized to it.
    #[arg(long, default_value_t = fiveshot_backbones::DEFAULT_INPUT_SIZE)]
    pub image_size: usize,
    /// EfficientNet feature map of the tokens: `head` (stride 32, 1280 channels) or
    /// `stride16` (the last stride-16 stage, 112 channels, 4x the tokens).
    #[arg(long, default_value_t = EfficientNetTap::Head)]
    pub tap: EfficientNetTap,
    /// Axes of the action steps' position offsets: `base` (the robot's) or `tool` (the TCP's).
    #[arg(long, default_value_t = ActionFrame::Base)]
    pub action_frame: ActionFrame,
    #[arg(long, default_value_t = 4000)]
    pub steps: usize,
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    /// Keep every N-th 10 Hz sample (N divides the 10-step chunk): 2 halves the frames to
    /// encode and the tokens to hold, for corpora of thousands of episodes.
    #[arg(long, default_value_t = 1)]
    pub sample_stride: usize,
    /// Only write the corpus's action statistics (`actions.json`) into --out and stop: for a
    /// checkpoint trained before pretrain wrote them (the statistics depend on the corpus alone).
    #[arg(long)]
    pub stats_only: bool,
}

/// What a pretraining run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PretrainSummary {
    pub episodes: usize,
    pub samples: usize,
    pub steps: usize,
    pub wall_s: f64,
    pub last: Option<Stage1Step>,
}

pub fn run(args: &PretrainArgs) -> anyhow::Result<PretrainSummary> {
    if args.clip_dir.is_some() && args.backbone != BackboneKind::Clip {
        bail!(
            "--clip-dir is for --backbone clip (got --backbone {})",
            args.backbone
        );
    }
    let start = Instant::now();
    let device = Device::Cpu;
    let dataset_cfg = crate::load::dataset_config();
    if args.sample_stride == 0 || !dataset_cfg.horizon.is_multiple_of(args.sample_stride) {
        bail!(
            "--sample-stride {} must divide the chunk's {} steps (1, 2, 5 or 10)",
            args.sample_stride,
            dataset_cfg.horizon
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let stats_path = args.out.join(crate::adapt::SKILL_ACTIONS_FILE);
    let write_stats = |norm: &fiveshot_models::norm::Normalizer| -> anyhow::Result<()> {
        fiveshot_models::checkpoint::write_atomic(
            &stats_path,
            serde_json::to_string_pretty(norm)?.as_bytes(),
        )
        .with_context(|| format!("writing {}", stats_path.display()))
    };
    if args.stats_only {
        // One episode at a time, the samples training would keep.
        let files = fiveshot_recordings::dataset::Dataset::files(&args.corpus)
            .context("listing the corpus")?;
        let mut chunks: Vec<EpisodeChunks> = Vec::with_capacity(files.len());
        for (i, f) in files.iter().enumerate() {
            let ep = fiveshot_recordings::dataset::load_episode(f, i, &dataset_cfg)
                .context("loading the corpus")?;
            let (c, v) = crate::features::action_chunks(&ep, args.action_frame);
            chunks.push((
                c.into_iter().step_by(args.sample_stride).collect(),
                v.into_iter().step_by(args.sample_stride).collect(),
            ));
        }
        if chunks.is_empty() {
            bail!("no episodes in {:?}", args.corpus);
        }
        write_stats(&fit_actions(
            chunks.iter().map(|(c, v)| (c.as_slice(), v.as_slice())),
        )?)?;
        return Ok(PretrainSummary {
            episodes: chunks.len(),
            samples: 0,
            steps: 0,
            wall_s: start.elapsed().as_secs_f64(),
            last: None,
        });
    }
    let record = crate::adapt::SkillBackbone {
        backbone: args.backbone,
        clip_dir: args
            .clip_dir
            .as_ref()
            .map(|d| std::path::absolute(d).unwrap_or_else(|_| d.clone())),
        input_size: args.image_size,
        tap: args.tap,
        action_frame: args.action_frame,
    };
    if args.resume && args.out.join(crate::adapt::SKILL_BACKBONE_FILE).exists() {
        let before = crate::adapt::SkillBackbone::read(&args.out)?;
        if before != record {
            bail!(
                "--resume: {} was pretrained with {}, not {} (backbone, input size, tap, action frame)",
                args.out.display(),
                serde_json::to_string(&before)?,
                serde_json::to_string(&record)?
            );
        }
    }
    let frozen = crate::load::Frozen::load(&record, &device)?;
    record.write(&args.out)?;
    // One episode's frames in memory at a time, the tokens in half precision: a corpus of
    // thousands of episodes fits (docs/CORPUS.md, "Encoding").
    let mut corpus = crate::load::encode_streaming(
        &args.corpus,
        "the corpus",
        &args.out.join("features"),
        &frozen,
        args.sample_stride,
        true,
        &device,
    )?;
    corpus.express_actions(args.action_frame);
    let action_norm = fit_actions(
        corpus
            .episodes
            .iter()
            .map(|e| (e.actions.as_slice(), e.action_valid.as_slice())),
    )?;
    write_stats(&action_norm)?;
    let (vision, text) = (frozen.vision(), frozen.text());
    let mut config = Stage1Config::new(
        vision.token_dim(),
        2 * vision.num_tokens(),
        text.dim(),
        ACTION_DIM,
    );
    config.horizon = dataset_cfg.horizon;
    let sampler = Stage1Sampler::new(&corpus, config.horizon, action_norm);
    if sampler.is_empty() {
        bail!(
            "the corpus has no sample with a full {}-step chunk",
            config.horizon
        );
    }
    let optim = OptimConfig {
        lr: args.lr,
        ..OptimConfig::default()
    };
    let mut trainer = if args.resume
        && args
            .out
            .join(fiveshot_models::checkpoint::CONFIG_FILE)
            .exists()
    {
        Stage1Trainer::resume(&args.out, &optim, args.steps, args.seed, &device)?
    } else {
        Stage1Trainer::new(&config, &optim, args.steps, args.seed, &device)?
    };
    let log_path = args.out.join("train.jsonl");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ trainer.steps_done() as u64);
    let bar = crate::load::progress(args.steps as u64, "steps");
    bar.set_position(trainer.steps_done() as u64);
    let mut last = None;
    while trainer.steps_done() < args.steps {
        let step = trainer.step(&sampler.batch(args.batch, &mut rng, &device)?)?;
        // Both pathways every 10 steps: the visuo-linguistic step and the action step after.
        if step.step % 10 <= 1 {
            writeln!(log, "{}", serde_json::to_string(&step)?)?;
            let used: Vec<String> = step
                .codebook
                .iter()
                .map(|l| format!("{}/{:.1}", l.used, l.perplexity))
                .collect();
            bar.set_message(format!(
                "recon {:.4}, codes used/perplexity {}",
                step.recon,
                used.join(" ")
            ));
        }
        bar.inc(1);
        if trainer.steps_done() % args.checkpoint_every == 0 {
            trainer.save(&args.out)?;
        }
        last = Some(step);
    }
    bar.finish_and_clear();
    trainer.save(&args.out)?;
    Ok(PretrainSummary {
        episodes: corpus.episodes.len(),
        samples: sampler.len(),
        steps: trainer.steps_done(),
        wall_s: start.elapsed().as_secs_f64(),
        last,
    })
}
