//! `fiveshot corpus`: the Stage I pretraining corpus, generated headless and faster than real
//! time: the task family's scripted experts drive the simulated UR3 and every episode is
//! recorded as an ordinary episode file, indistinguishable in format from one that
//! `fiveshot sim` + `fiveshot record` would write (docs/CORPUS.md). A user's own episodes (real
//! robot, teleoperated) join a corpus by being copied into its folder.
//!
//! - [`plan`]: which tasks ([`select_tasks`]), which seeds ([`CORPUS_SEED_BASE`] and up, never
//!   a demonstration's or an evaluation's), which files ([`Job`]).
//! - [`record`]: one episode, in lockstep with a fresh [`fiveshot_sim::Sim`], written through
//!   the recorder's [`fiveshot_recordings::EpisodeWriter`] with the driver's own message
//!   builders ([`fiveshot_sim::messages`]), stamped with simulation time.
//! - [`generate()`]: resume (complete episodes are skipped, interrupted parts regenerated),
//!   parallel workers, progress line, `manifest.json`.
//! - [`CorpusArgs`] / [`run`]: the command line.

mod error;
pub mod generate;
pub mod plan;
pub mod record;
pub mod vary;

use std::path::PathBuf;

use fiveshot_recordings::ImageFormat;
use fiveshot_robot::RobotModel;
use fiveshot_sim::SimConfig;
use fiveshot_tasks::Registry;

pub use error::CorpusError;
pub use generate::{CorpusConfig, MANIFEST, Manifest, RunTotals, generate};
pub use plan::{CORPUS_SEED_BASE, Job, SplitChoice, plan, select_tasks};
pub use record::{EpisodeReport, EpisodeSettings, record_episode};
pub use vary::{Variation, VariationPool};

/// Flags of `fiveshot corpus`.
#[derive(Clone, Debug, clap::Args)]
pub struct CorpusArgs {
    /// Corpus folder (created if missing; complete episodes already in it are kept).
    #[arg(long)]
    pub out: PathBuf,
    /// Which part of the task family.
    #[arg(long, value_enum, default_value_t = SplitChoice::Pretrain)]
    pub split: SplitChoice,
    /// Only these task ids (comma-separated, any split) instead of a split.
    #[arg(long, value_delimiter = ',', conflicts_with = "split")]
    pub tasks: Vec<String>,
    /// Also load the task files in this folder (ids must not clash with the shipped ones).
    #[arg(long)]
    pub tasks_dir: Option<PathBuf>,
    /// Layout tier of every task: `wide` (the task files' ranges) or `paper` (5 x 5 cm squares,
    /// yaw within 10 degrees; docs/TASKS.md). Recorded in each episode.
    #[arg(long, default_value_t = fiveshot_tasks::Tier::Wide)]
    pub tier: fiveshot_tasks::Tier,
    /// Episodes per task: seeds 1,000,000 + seed offset + 0..N (docs/CORPUS.md).
    #[arg(long, default_value_t = DEFAULT_EPISODES_PER_TASK)]
    pub episodes_per_task: u32,
    /// First episode index; seeds are 1,000,000 + this + i. Grow a corpus with a new offset.
    #[arg(long, default_value_t = 0)]
    pub seed_offset: u32,
    /// Parallel workers, one simulator each (default: the available cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Robot model.
    #[arg(long, default_value = "ur3")]
    pub model: RobotModel,
    /// Camera images are this many pixels square (the Stage I input size).
    #[arg(long, default_value_t = 128)]
    pub image_size: u32,
    /// Camera rate, Hz of simulation time. The dataset samples at 10 Hz with a 20 ms frame
    /// tolerance: 10, 20 or 30 Hz give every sample a frame; 15 Hz loses about half.
    #[arg(long, default_value_t = 10.0)]
    pub camera_hz: f64,
    /// How frames are stored: raw is exact, costs no CPU, and zstd shrinks rendered frames.
    #[arg(long, value_enum, default_value_t = ImageFormat::Raw)]
    pub image_format: ImageFormat,
    /// JPEG quality (1-100) for `--image-format jpeg`.
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    /// zstd level of the chunks.
    #[arg(long, default_value_t = 1)]
    pub zstd_level: u32,
    /// Keep failed expert episodes (labelled failure) instead of discarding them.
    #[arg(long)]
    pub keep_failures: bool,
    /// No variation beyond each task's file and seed: no added or recoloured distractors, the
    /// file's instructions only, the home start pose, no DART noise (corpora before 0.2).
    #[arg(long)]
    pub plain: bool,
    /// DART noise: the executed targets' horizontal offset has a standard deviation drawn
    /// per episode in 0..this (m); the recorded targets stay the expert's. 0 turns it off.
    #[arg(long, default_value_t = Variation::DEFAULT.dart_noise_m)]
    pub dart_noise_m: f64,
    /// Each joint of the start pose is offset uniformly by up to this (rad). 0: home pose.
    #[arg(long, default_value_t = Variation::DEFAULT.start_jitter_rad)]
    pub start_jitter_rad: f64,
}

/// Episodes per task of the default corpus (22 pretraining tasks: 4,400 episodes).
pub const DEFAULT_EPISODES_PER_TASK: u32 = 200;

impl CorpusArgs {
    /// Defaults for everything but the folder.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            split: SplitChoice::Pretrain,
            tasks: Vec::new(),
            tasks_dir: None,
            tier: fiveshot_tasks::Tier::Wide,
            episodes_per_task: DEFAULT_EPISODES_PER_TASK,
            seed_offset: 0,
            jobs: None,
            model: RobotModel::Ur3,
            image_size: 128,
            camera_hz: 10.0,
            image_format: ImageFormat::Raw,
            jpeg_quality: 90,
            zstd_level: 1,
            keep_failures: false,
            plain: false,
            dart_noise_m: Variation::DEFAULT.dart_noise_m,
            start_jitter_rad: Variation::DEFAULT.start_jitter_rad,
        }
    }

    /// The variation these flags ask for.
    pub fn variation(&self) -> Result<Variation, CorpusError> {
        if self.plain {
            return Ok(Variation::NONE);
        }
        if !(self.dart_noise_m.is_finite() && (0.0..=0.05).contains(&self.dart_noise_m)) {
            return Err(CorpusError::Config(format!(
                "--dart-noise-m {} is outside 0..=0.05",
                self.dart_noise_m
            )));
        }
        if !(self.start_jitter_rad.is_finite() && (0.0..=0.5).contains(&self.start_jitter_rad)) {
            return Err(CorpusError::Config(format!(
                "--start-jitter-rad {} is outside 0..=0.5",
                self.start_jitter_rad
            )));
        }
        Ok(Variation {
            dart_noise_m: self.dart_noise_m,
            start_jitter_rad: self.start_jitter_rad,
            ..Variation::DEFAULT
        })
    }

    /// The run these flags describe; errors name the bad flag, task id or task file.
    pub fn config(&self) -> Result<CorpusConfig, CorpusError> {
        let mut registry = Registry::embedded()?;
        if let Some(dir) = &self.tasks_dir {
            registry.load_dir(dir)?;
        }
        let registry = registry.in_tier(self.tier);
        let tasks = select_tasks(&registry, self.split, &self.tasks)?;
        // No corpus sentence may be an evaluation task's, paraphrased or not.
        let forbidden = registry
            .split(fiveshot_tasks::Split::Eval)
            .into_iter()
            .flat_map(|t| t.file.instructions.iter().cloned())
            .collect();
        let variation = VariationPool::new(
            self.variation()?,
            &tasks.iter().collect::<Vec<_>>(),
            forbidden,
        );
        if !(8..=2048).contains(&self.image_size) {
            return Err(CorpusError::Config(format!(
                "--image-size {} is outside 8..=2048",
                self.image_size
            )));
        }
        if !(self.camera_hz.is_finite() && self.camera_hz > 0.0 && self.camera_hz <= 60.0) {
            return Err(CorpusError::Config(format!(
                "--camera-hz {} is outside (0, 60]",
                self.camera_hz
            )));
        }
        if (self.camera_hz / 10.0 - (self.camera_hz / 10.0).round()).abs() > 1e-9 {
            tracing::warn!(
                "--camera-hz {}: the dataset reader samples at 10 Hz and skips samples without a frame within 20 ms; 10, 20 or 30 Hz give every sample one",
                self.camera_hz
            );
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return Err(CorpusError::Config(format!(
                "--jpeg-quality {} is outside 1..=100",
                self.jpeg_quality
            )));
        }
        if self.episodes_per_task == 0 {
            return Err(CorpusError::Config("--episodes-per-task is 0".into()));
        }
        let jobs = match self.jobs {
            Some(0) => return Err(CorpusError::Config("--jobs is 0".into())),
            Some(j) => j,
            None => std::thread::available_parallelism().map_or(1, usize::from),
        };
        Ok(CorpusConfig {
            out: self.out.clone(),
            split: self.split,
            tasks,
            episodes_per_task: self.episodes_per_task,
            seed_offset: self.seed_offset,
            tier: self.tier,
            jobs,
            episode: EpisodeSettings {
                sim: SimConfig {
                    model: self.model,
                    image_width: self.image_size,
                    image_height: self.image_size,
                    camera_fps: self.camera_hz,
                    ..SimConfig::default()
                },
                image_format: self.image_format,
                jpeg_quality: self.jpeg_quality,
                zstd_level: self.zstd_level,
                keep_failures: self.keep_failures,
                robot: self.model.name().to_owned(),
                variation,
            },
        })
    }
}

/// Runs `fiveshot corpus` until done or Ctrl-C, printing a summary.
pub fn run(args: &CorpusArgs) -> Result<Manifest, CorpusError> {
    let config = args.config()?;
    let stop = fiveshot_bus::stop_on_signals().map_err(|e| CorpusError::Io {
        path: config.out.clone(),
        reason: format!("installing signal handlers: {e}"),
    })?;
    println!(
        "corpus: {} tasks x {} episodes (seeds {}..{}), {s}x{s} px @ {} Hz {}, {} workers -> {}",
        config.tasks.len(),
        config.episodes_per_task,
        CORPUS_SEED_BASE + u64::from(config.seed_offset),
        CORPUS_SEED_BASE + u64::from(config.seed_offset) + u64::from(config.episodes_per_task),
        config.episode.sim.camera_fps,
        config.episode.image_format,
        config.jobs,
        config.out.display(),
        s = config.episode.sim.image_width,
    );
    let manifest = generate(&config, &stop)?;
    let t = &manifest.totals;
    println!(
        "corpus: {} generated, {} already there, {} failed ({} kept), {} not run; {:.0} s simulated in {:.0} s ({:.1}x real time, {:.1} episodes/min); {}",
        t.generated,
        t.existing,
        t.failures,
        t.failures_kept,
        t.not_run,
        t.sim_s,
        t.wall_s,
        t.real_time_factor,
        t.episodes_per_minute,
        config.out.join(MANIFEST).display()
    );
    if t.interrupted {
        println!("interrupted: run the same command again to finish the corpus");
    }
    Ok(manifest)
}
