//! `fiveshot adapt`: BooST Stage II from a handful of demonstrations.
//!
//! Encodes the demos with the frozen backbone (cached), labels every sample with the frozen
//! Stage I encoder, and trains the skill prior and the policy within a wall-clock budget
//! (`--minutes`) or a step count, whichever ends first. The output folder is self-contained:
//! the Stage II `config.json` + `weights.safetensors` (with the Stage I codebooks copied in),
//! `policy.json` (backbone, normalisation statistics, the instruction and its embedding, rates)
//! and the training curve `train.jsonl`. `--bc` trains the same policy network without skills
//! (the behaviour-cloning baseline).
//!
//! Demonstrations of several tasks train one multi-task policy, conditioned on each sample's
//! instruction as in the paper's real-robot study; `policy.json` then lists every (task,
//! instruction) it saw ([`PolicyInfo::instructions`]) and execution picks the instruction of
//! the task it is told to do ([`PolicyInfo::conditioning`]).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use candle_core::Device;
use fiveshot_backbones::{
    BackboneKind, EfficientNetTap, PixelInput, ScratchCnn, ScratchCnnConfig, VisionBackbone,
};
use fiveshot_models::norm::Normalizer;
use fiveshot_models::stage1::SkillEncoder;
use fiveshot_models::stage2::{SkillSource, Stage2Config, Stage2Step, Stage2Trainer, codebooks};
use fiveshot_models::train::OptimConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::actions::{ACTION_DIM, ActionFrame, PROPRIO_DIM};
use crate::data::Stage2Sampler;
use crate::features::Augment;

/// `fiveshot adapt` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct AdaptArgs {
    /// Demonstration folders or episode files.
    #[arg(long, required = true, num_args = 1..)]
    pub demos: Vec<PathBuf>,
    /// Output policy folder.
    #[arg(long)]
    pub out: PathBuf,
    /// The frozen Stage I checkpoint (`fiveshot pretrain` output; default: the shipped one,
    /// `models/skills/boost-stage1`, or `$FIVESHOT_SKILLS`).
    #[arg(long)]
    pub skills: Option<PathBuf>,
    /// Plain behaviour cloning: the same policy network without the skill prior.
    #[arg(long)]
    pub bc: bool,
    /// Wall-clock training budget. The default keeps the whole `adapt` within 10 minutes on a
    /// 2-core machine, where 2,000 steps train in about 8.6 (docs/RESULTS.md).
    #[arg(long, default_value_t = 9.0)]
    pub minutes: f64,
    /// Training steps (the results in docs/RESULTS.md use 2,000; fewer underfit).
    #[arg(long, default_value_t = 2000)]
    pub max_steps: usize,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f64,
    /// Skills the policy trains on: `encoder`, the frozen encoder's labels (teacher forcing;
    /// the default, chosen on validation seeds: docs/RESULTS.md, "Teacher forcing"); `prior`
    /// samples the prior's distribution (the paper's eq. 7); `prior-pick` takes the prior's
    /// pick as execution makes it (its argmax). A training choice only: any of them can
    /// fine-tune the pretrained Stage II.
    #[arg(long, default_value = "encoder", value_parser = parse_source)]
    pub skill_source: SkillSource,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Backbone token cache (default `<out>/features`).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// BooST without the Stage I task tokens: the policy and prior see only the backbone's
    /// tokens (an ablation; behaviour cloning never has them).
    #[arg(long)]
    pub no_task_tokens: bool,
    /// Augmented views of every demonstration frame (random shifts of up to 4 px, brightness
    /// and contrast within 10%), encoded once into the cache; 0 trains on the plain frames only.
    #[arg(long, default_value_t = Augment::ADAPT.views)]
    pub views: usize,
    /// BooST's policy predicts the chunk alone, as in the paper, instead of refining the frozen
    /// Stage I action decoder's chunk `D_act(z, (f_vl)_t)` (the default, which needs the
    /// Stage I checkpoint's action statistics `actions.json`; docs/MODELS.md). Without task
    /// tokens there is no decoder either.
    #[arg(long)]
    pub no_skill_decoder: bool,
    /// Standard deviation of Gaussian noise added to the normalised proprioception of every
    /// training sample (0: none). With five demonstrations the proprioception alone tells the
    /// demonstrations apart, and a policy can follow it instead of looking; noise makes it look.
    #[arg(long, default_value_t = 0.0)]
    pub proprio_noise: f64,
    /// Training threads: every batch is split into this many shards, trained at the same time
    /// and their gradients summed, so the step is the whole batch's (default: one per core, at
    /// most [`MAX_THREADS`]; the CPU only).
    #[arg(long)]
    pub threads: Option<usize>,
    /// The policy's image encoder. By default the frozen backbone the Stage I skills were
    /// pretrained on (their `backbone.json`: the embedded `efficientnet-minilm`, or `clip`),
    /// for BooST and BC alike. `scratch`: a small CNN trained with the prior and the policy
    /// from these demonstrations alone (the paper's scratch-backbone ablation;
    /// [`ScratchCnnConfig::adapt`]). With `scratch` the policy sees no pretrained visual
    /// features: no Stage I task tokens and no Stage I decoder, which read them. Its skill
    /// labels still come from the frozen Stage I encoder (training only).
    #[arg(long)]
    pub backbone: Option<BackboneKind>,
    /// Train on damaged demonstrations (ones `fiveshot episodes verify` rejects) as far as
    /// they read, saying for each how much that is; without it they are refused.
    #[arg(long)]
    pub allow_damaged: bool,
    /// Fine-tune this policy folder (a Stage II trained by `fiveshot adapt`, e.g. on a corpus
    /// of many tasks) instead of starting from random weights: its weights, its action and
    /// proprioception normalisation and its Stage I skills are kept; the method flags must be
    /// the ones it was trained with (a differing config field is named).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Load and encode the demonstrations one episode at a time, their tokens held in half
    /// precision: a corpus of thousands of episodes fits in memory, as in `fiveshot pretrain`.
    /// This is how the multi-task Stage II is pretrained on the Stage I corpus
    /// (docs/ADAPT.md, "A pretrained Stage II"). Needs `--views 0`; no coverage report.
    #[arg(long)]
    pub stream: bool,
    /// Train Stage II from random weights even when the Stage I skills ship a pretrained one
    /// (`<skills>/stage2`, which BooST otherwise fine-tunes): the from-scratch ablation, and
    /// how that pretrained Stage II is itself trained. The other ablations (`--no-task-tokens`,
    /// `--no-skill-decoder`, `--backbone scratch`) train from random weights anyway: their
    /// networks differ from the pretrained one.
    #[arg(long)]
    pub from_scratch: bool,
}

impl AdaptArgs {
    /// What `fiveshot adapt --demos DEMOS --out OUT` runs: the command line's defaults for
    /// every other flag (BooST, fine-tuning the shipped Stage II when the skills ship one).
    /// Callers set the fields they change; a test keeps this equal to the parsed defaults.
    pub fn new(demos: Vec<PathBuf>, out: impl Into<PathBuf>) -> Self {
        Self {
            demos,
            out: out.into(),
            skills: None,
            bc: false,
            minutes: 9.0,
            max_steps: 2000,
            batch: 32,
            lr: 3e-4,
            skill_source: SkillSource::Encoder,
            seed: 0,
            cache: None,
            no_task_tokens: false,
            views: Augment::ADAPT.views,
            no_skill_decoder: false,
            proprio_noise: 0.0,
            threads: None,
            backbone: None,
            allow_damaged: false,
            init: None,
            stream: false,
            from_scratch: false,
        }
    }
}

/// At most this many data-parallel shards by default: batches of 32 split further only add
/// merging.
pub const MAX_THREADS: usize = 4;

fn parse_source(s: &str) -> Result<SkillSource, String> {
    match s {
        "prior" => Ok(SkillSource::Prior),
        "prior-pick" => Ok(SkillSource::PriorPick),
        "encoder" => Ok(SkillSource::Encoder),
        _ => Err(format!(
            "unknown skill source `{s}` (prior, prior-pick, encoder)"
        )),
    }
}

/// What `execute` needs beside the Stage II weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyInfo {
    pub format_version: u32,
    pub backbone: BackboneKind,
    pub backbone_input_size: usize,
    /// The EfficientNet feature map the tokens come from (policies from before: the head).
    #[serde(default)]
    pub backbone_tap: EfficientNetTap,
    /// The axes of the predicted position offsets (policies from before: the base's).
    #[serde(default)]
    pub action_frame: ActionFrame,
    /// The first demonstration's task, instruction and its embedding: what a policy runs on
    /// when it is told nothing else (and all a policy from before multi-task adaptation has).
    pub instruction: String,
    pub instruction_embedding: Vec<f32>,
    pub task_id: String,
    /// Every (task, instruction) of the demonstrations, in the order first seen (policies
    /// from before: empty, meaning the three fields above).
    #[serde(default)]
    pub instructions: Vec<TrainedInstruction>,
    pub sample_rate_hz: f64,
    /// Camera frame size of the demonstrations: execution and evaluation render at it, so the
    /// backbone sees frames resized the same way as in training.
    #[serde(default)]
    pub image_width: u32,
    #[serde(default)]
    pub image_height: u32,
    pub actions: Normalizer,
    pub proprio: Normalizer,
    /// The Stage I checkpoint the skills came from (None for behaviour cloning).
    pub skills: Option<PathBuf>,
    pub demos: Vec<String>,
    /// Scene seeds of the demonstrations (evaluation refuses them).
    #[serde(default)]
    pub demo_seeds: Vec<u64>,
    /// The task of each demonstration, beside `demo_seeds` (policies from before: empty, all
    /// of `task_id`).
    #[serde(default)]
    pub demo_task_ids: Vec<String>,
    /// Augmented views per frame it trained on (`--views`).
    #[serde(default)]
    pub augment_views: usize,
    /// Proprioception noise it trained with (`--proprio-noise`).
    #[serde(default)]
    pub proprio_noise: f64,
    pub train_steps: usize,
    /// Data-parallel training threads (`--threads`).
    #[serde(default)]
    pub train_threads: usize,
    pub train_wall_s: f64,
    /// The whole `adapt`, loading and encoding included, s.
    #[serde(default)]
    pub adapt_wall_s: f64,
    /// The trained CNN's shape when `backbone` is `scratch` (its weights are the checkpoint's
    /// `vision.*`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scratch_cnn: Option<ScratchCnnConfig>,
    /// The Hugging Face CLIP folder when `backbone` is `clip` (execution loads it from there).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_dir: Option<PathBuf>,
    /// The policy it was fine-tuned from (`--init`), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
}

pub const POLICY_INFO_FILE: &str = "policy.json";

/// Sub-folder of a Stage I checkpoint with the multi-task Stage II pretrained on its corpus (a
/// policy folder), which `fiveshot adapt` fine-tunes unless told `--from-scratch`.
pub const PRETRAINED_STAGE2_DIR: &str = "stage2";

/// Sub-folder of a Stage I checkpoint with behaviour cloning pretrained on the same corpus with
/// the same network and budget (no skills): the `bc-pretrained` control, fine-tuned only when
/// asked (`--bc --init <skills>/stage2-bc`).
pub const PRETRAINED_BC_DIR: &str = "stage2-bc";

/// One instruction a policy was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedInstruction {
    pub task_id: String,
    pub instruction: String,
    /// The frozen text encoder's embedding of `instruction`.
    pub embedding: Vec<f32>,
}

/// Sub-folder of a policy with the frozen Stage I checkpoint its task tokens come from.
pub const TASK_ENCODER_DIR: &str = "skills";

/// File of a Stage I checkpoint with the corpus's action normalisation statistics
/// ([`fiveshot_models::norm::Normalizer`] as JSON): the space its action decoder `D_act` works
/// in. `fiveshot pretrain` writes it.
pub const SKILL_ACTIONS_FILE: &str = "actions.json";

/// Copies a Stage I checkpoint's config and weights (not its logs) into `to`.
fn copy_skills(from: &Path, to: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for name in ["config.json", "weights.safetensors"] {
        std::fs::copy(from.join(name), to.join(name)).with_context(|| {
            format!("copying {} to {}", from.join(name).display(), to.display())
        })?;
    }
    for name in [SKILL_ACTIONS_FILE, SKILL_BACKBONE_FILE] {
        let file = from.join(name);
        if file.exists() {
            std::fs::copy(&file, to.join(name))
                .with_context(|| format!("copying {} to {}", file.display(), to.display()))?;
        }
    }
    Ok(())
}

/// Stage I's action decoder tensors (`decoder.*`, the prefix stripped) and the per-dimension
/// affine map from its normalised actions (`stage1`: the corpus's statistics, the checkpoint's
/// `actions.json`) into `policy`'s: `a_policy = a_stage1 * scale + shift`.
#[allow(clippy::type_complexity)]
pub fn stage1_decoder(
    skills: &Path,
    stage1: &Normalizer,
    policy: &Normalizer,
    device: &Device,
) -> anyhow::Result<(
    std::collections::HashMap<String, candle_core::Tensor>,
    candle_core::Tensor,
    candle_core::Tensor,
)> {
    let stats_path = skills.join(SKILL_ACTIONS_FILE);
    if stage1.mean.len() != policy.mean.len() || stage1.std.len() != policy.std.len() {
        bail!(
            "{}: {} action dimensions, the policy has {}",
            stats_path.display(),
            stage1.mean.len(),
            policy.mean.len()
        );
    }
    let scale: Vec<f32> = stage1
        .std
        .iter()
        .zip(&policy.std)
        .map(|(s1, s2)| (s1 / s2) as f32)
        .collect();
    let shift: Vec<f32> = stage1
        .mean
        .iter()
        .zip(&policy.mean)
        .zip(&policy.std)
        .map(|((m1, m2), s2)| ((m1 - m2) / s2) as f32)
        .collect();
    let weights = skills.join(fiveshot_models::checkpoint::WEIGHTS_FILE);
    let tensors = candle_core::safetensors::load(&weights, device)
        .with_context(|| format!("reading {}", weights.display()))?;
    let prefix = format!("{}.", fiveshot_models::stage1::groups::DECODER);
    let decoder = tensors
        .into_iter()
        .filter_map(|(k, v)| k.strip_prefix(&prefix).map(|k| (k.to_string(), v)))
        .collect();
    Ok((
        decoder,
        candle_core::Tensor::new(scale, device)?,
        candle_core::Tensor::new(shift, device)?,
    ))
}

/// File of a Stage I checkpoint naming the frozen backbone pair it was pretrained on and the
/// inputs it saw ([`SkillBackbone`] as JSON; `fiveshot pretrain` writes it). A checkpoint
/// without one was pretrained on the embedded `efficientnet-minilm` at 96 px (head tokens,
/// base-frame actions).
pub const SKILL_BACKBONE_FILE: &str = "backbone.json";

/// The frozen backbone pair of a Stage I checkpoint and how its inputs were made: `adapt`
/// encodes demonstrations and writes actions the same way. Fields added after the first
/// version default to what checkpoints before them used.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillBackbone {
    pub backbone: BackboneKind,
    /// The Hugging Face CLIP folder (absolute) for `clip`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip_dir: Option<PathBuf>,
    /// Square input side of the vision backbone (px). For CLIP its own config decides.
    #[serde(default = "default_input_size")]
    pub input_size: usize,
    /// Which EfficientNet feature map gives the tokens (`efficientnet-minilm` only).
    #[serde(default)]
    pub tap: EfficientNetTap,
    /// The axes of the action steps' position offsets.
    #[serde(default)]
    pub action_frame: ActionFrame,
}

fn default_input_size() -> usize {
    fiveshot_backbones::DEFAULT_INPUT_SIZE
}

impl SkillBackbone {
    /// The embedded default as checkpoints before `backbone.json` used it.
    pub fn embedded() -> Self {
        Self {
            backbone: BackboneKind::EfficientnetMinilm,
            clip_dir: None,
            input_size: default_input_size(),
            tap: EfficientNetTap::Head,
            action_frame: ActionFrame::Base,
        }
    }

    /// `<skills>/backbone.json`, or the embedded default when there is none.
    pub fn read(skills: &Path) -> anyhow::Result<Self> {
        let path = skills.join(SKILL_BACKBONE_FILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => {
                serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Self::embedded()),
            Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
        }
    }

    pub fn write(&self, skills: &Path) -> anyhow::Result<()> {
        let path = skills.join(SKILL_BACKBONE_FILE);
        fiveshot_models::checkpoint::write_atomic(
            &path,
            serde_json::to_string_pretty(self)?.as_bytes(),
        )
        .with_context(|| format!("writing {}", path.display()))
    }
}

/// Environment variable naming the default Stage I checkpoint.
pub const SKILLS_ENV: &str = "FIVESHOT_SKILLS";

/// The Stage I corpus's action statistics (`<skills>/actions.json`).
fn read_skill_actions(skills: &Path) -> anyhow::Result<Normalizer> {
    let path = skills.join(SKILL_ACTIONS_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {} (a Stage I checkpoint from before pretrain saved its action statistics: \
             `fiveshot pretrain --corpus CORPUS --out {} --stats-only` writes them; \
             `--no-skill-decoder` adapts without Stage I's decoder)",
            path.display(),
            skills.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// The Stage I checkpoint `adapt` uses without `--skills`: `$FIVESHOT_SKILLS`, else the one
/// shipped in the repository (`models/skills/boost-stage1`, docs/RESULTS.md says how it was
/// made).
pub fn shipped_skills() -> PathBuf {
    match std::env::var_os(SKILLS_ENV) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => {
            // The working directory's checkout first (a binary built elsewhere), then the one
            // this binary was built from.
            let here = Path::new("models/skills/boost-stage1");
            if here.is_dir() {
                here.to_path_buf()
            } else {
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../skills/boost-stage1")
            }
        }
    }
}

impl PolicyInfo {
    pub fn load(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(POLICY_INFO_FILE);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}", path.display()))
    }

    /// Every (task, instruction) it was trained on (one for a policy from before multi-task
    /// adaptation).
    pub fn trained_instructions(&self) -> Vec<TrainedInstruction> {
        if self.instructions.is_empty() {
            vec![TrainedInstruction {
                task_id: self.task_id.clone(),
                instruction: self.instruction.clone(),
                embedding: self.instruction_embedding.clone(),
            }]
        } else {
            self.instructions.clone()
        }
    }

    /// The tasks it was trained on, in the order of their first demonstration.
    pub fn task_ids(&self) -> Vec<String> {
        let mut ids: Vec<String> = Vec::new();
        for i in self.trained_instructions() {
            if !ids.contains(&i.task_id) {
                ids.push(i.task_id);
            }
        }
        ids
    }

    /// The scene seeds of `task_id`'s demonstrations.
    pub fn demo_seeds_of(&self, task_id: &str) -> Vec<u64> {
        if self.demo_task_ids.len() == self.demo_seeds.len() && !self.demo_task_ids.is_empty() {
            self.demo_seeds
                .iter()
                .zip(&self.demo_task_ids)
                .filter(|(_, t)| *t == task_id)
                .map(|(s, _)| *s)
                .collect()
        } else if task_id == self.task_id {
            self.demo_seeds.clone()
        } else {
            Vec::new()
        }
    }

    /// What to condition on for `task_id` when the scene says `instruction`: that sentence's
    /// embedding if the policy was trained on it for this task, else the task's first
    /// instruction. A single-task policy runs its own instruction whatever the task (a
    /// cross-task check); a multi-task policy refuses a task it was not trained on, naming the
    /// ones it was.
    pub fn conditioning(
        &self,
        task_id: &str,
        instruction: Option<&str>,
    ) -> anyhow::Result<TrainedInstruction> {
        let all = self.trained_instructions();
        let of_task = || all.iter().filter(|i| i.task_id == task_id);
        if let Some(sentence) = instruction
            && let Some(exact) = of_task().find(|i| i.instruction == sentence)
        {
            return Ok(exact.clone());
        }
        if let Some(first) = of_task().next() {
            return Ok(first.clone());
        }
        let tasks = self.task_ids();
        if tasks.len() == 1 {
            return Ok(all[0].clone());
        }
        bail!(
            "the policy was trained on tasks {}, not on {task_id:?}",
            tasks.join(", ")
        )
    }
}

/// Every distinct (task, instruction) of `episodes`, in the order first seen, with its
/// embedding from `text`.
pub fn trained_instructions(
    episodes: &[crate::features::EpisodeFeatures],
    text: &std::collections::HashMap<String, Vec<f32>>,
) -> anyhow::Result<Vec<TrainedInstruction>> {
    let mut out: Vec<TrainedInstruction> = Vec::new();
    for e in episodes {
        if out
            .iter()
            .any(|i| i.task_id == e.task_id && i.instruction == e.instruction)
        {
            continue;
        }
        let embedding = text.get(&e.instruction).with_context(|| {
            format!(
                "internal: no embedding of {:?} ({})",
                e.instruction,
                e.path.display()
            )
        })?;
        out.push(TrainedInstruction {
            task_id: e.task_id.clone(),
            instruction: e.instruction.clone(),
            embedding: embedding.clone(),
        });
    }
    Ok(out)
}

/// What an adaptation run did.
#[derive(Debug, Clone, Serialize)]
pub struct AdaptSummary {
    pub demos: usize,
    pub samples: usize,
    pub steps: usize,
    pub wall_s: f64,
    pub parameters: usize,
    pub label_histogram: Vec<usize>,
    pub last: Option<Stage2Step>,
}

/// Says so when the demonstrations are of several tasks (one policy for all of them).
fn print_tasks(dataset: &fiveshot_recordings::dataset::Dataset) {
    let tasks: std::collections::BTreeSet<&str> = dataset
        .episodes
        .iter()
        .map(|e| e.meta.task_id.as_str())
        .collect();
    if tasks.len() > 1 {
        let counts: Vec<String> = tasks
            .iter()
            .map(|t| {
                let n = dataset
                    .episodes
                    .iter()
                    .filter(|e| e.meta.task_id == *t)
                    .count();
                format!("{t} ({n})")
            })
            .collect();
        println!(
            "one multi-task policy for {} tasks, conditioned on each demonstration's instruction: {}",
            tasks.len(),
            counts.join(", ")
        );
    }
}

/// What the simulated demonstrations cover of their task's layout space, with a warning when
/// under half of it lies within 40 mm of one (docs/TASKS.md, "Planned demonstrations"). Real
/// robot episodes (no seeded layout) and tasks this build does not know are left out.
fn print_coverage(dataset: &fiveshot_recordings::dataset::Dataset) {
    let Ok(registry) = fiveshot_tasks::Registry::embedded() else {
        return;
    };
    // Per task and the tier its scenes were laid out in (the metadata's; files from before
    // tiers were laid out in the task files' ranges, the wide tier).
    let mut seeds: std::collections::BTreeMap<(&str, &str), Vec<u64>> = Default::default();
    for e in &dataset.episodes {
        if e.meta.driver == "sim" {
            seeds
                .entry((e.meta.task_id.as_str(), e.meta.tier.as_str()))
                .or_default()
                .push(e.meta.seed);
        }
    }
    for ((task_id, tier), seeds) in seeds {
        let tier = match tier {
            "" => fiveshot_tasks::Tier::Wide,
            name => match name.parse() {
                Ok(t) => t,
                Err(e) => {
                    eprintln!("WARNING: coverage of {task_id}: {e}");
                    continue;
                }
            },
        };
        let Some(task) = registry.get(task_id) else {
            continue;
        };
        match fiveshot_tasks::plan::coverage_summary(&task.in_tier(tier), &seeds) {
            Ok((text, warning)) => {
                println!("coverage ({tier} tier): {text}");
                if let Some(w) = warning {
                    println!("WARNING: {w}");
                }
            }
            Err(e) => eprintln!("WARNING: coverage of {task_id}: {e}"),
        }
    }
}

/// Refuses to fine-tune `dir` (`--init`) with another method or other skills than it was
/// trained with; the Stage II config itself is compared field by field when its weights load.
fn check_init(
    dir: &Path,
    info: &PolicyInfo,
    args: &AdaptArgs,
    skills: &Path,
) -> anyhow::Result<()> {
    let what = format!("--init {}", dir.display());
    if info.skills.is_none() != args.bc {
        bail!(
            "{what} is {}, this run {}: fine-tune with the same method",
            if info.skills.is_none() {
                "behaviour cloning"
            } else {
                "BooST"
            },
            if args.bc {
                "behaviour cloning (--bc)"
            } else {
                "BooST"
            }
        );
    }
    if (info.backbone == BackboneKind::Scratch) != (args.backbone == Some(BackboneKind::Scratch)) {
        bail!(
            "{what}: its backbone is {}; pass the same --backbone",
            info.backbone
        );
    }
    // Same Stage I checkpoint: the codes, task tokens and decoder the weights learned with.
    if !args.bc {
        let theirs = dir.join(TASK_ENCODER_DIR).join("weights.safetensors");
        let ours = skills.join("weights.safetensors");
        let same = match (std::fs::read(&theirs), std::fs::read(&ours)) {
            (Ok(a), Ok(b)) => a == b,
            // No copy in the policy (no task tokens): the path it names.
            _ => info.skills.as_deref() == Some(skills),
        };
        if !same {
            bail!(
                "{what} was trained with the Stage I skills {}, not {}: fine-tune with the same skills (or leave --skills out)",
                info.skills
                    .as_deref()
                    .map_or_else(|| "?".into(), |p| p.display().to_string()),
                skills.display()
            );
        }
    }
    Ok(())
}

pub fn run(args: &AdaptArgs) -> anyhow::Result<AdaptSummary> {
    let start = Instant::now();
    let device = Device::Cpu;
    let dataset = load_demos(args)?;
    let method = Method::resolve(args)?;
    let frozen = crate::load::Frozen::load(&method.backbone, &device)
        .with_context(|| format!("the frozen backbone of {}", method.skills.display()))?;
    let encoded = encode_demos(args, &method, dataset.as_ref(), &frozen, &device)?;
    let corpus = encoded.corpus();
    // Fine-tuning keeps the normalisation the weights were trained in.
    let (action_norm, proprio_norm) = match &method.init {
        Some((_, info)) => (info.actions.clone(), info.proprio.clone()),
        None => corpus.fit_normalizers().map_err(anyhow::Error::msg)?,
    };
    let config = stage2_config(&method, &frozen, args.skill_source)?;
    let sampler = build_sampler(
        &encoded,
        &method,
        &config,
        (&action_norm, &proprio_norm),
        &device,
    )?;
    let mut trainer = build_trainer(args, &method, &config, &action_norm, &device)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let train_start = Instant::now();
    let (steps, last) = train(args, &mut trainer, &sampler, &device)?;
    let train_wall_s = train_start.elapsed().as_secs_f64();
    trainer.save(&args.out)?;
    if config.task_tokens > 0 {
        // Execution computes the task tokens with the same frozen encoder: the policy folder
        // carries its own copy (3.8 MB for the shipped one), so it needs nothing else.
        copy_skills(&method.skills, &args.out.join(TASK_ENCODER_DIR))?;
    }
    // Seeds vary the wording and demonstrations may be of several tasks: the policy keeps
    // every (task, instruction) and, as its default, the first demo's.
    let instructions = trained_instructions(&corpus.episodes, &corpus.text)?;
    let instruction = corpus.episodes[0].instruction.clone();
    let (image_width, image_height) = frame_size(args, dataset.as_ref())?;
    let info = PolicyInfo {
        format_version: 1,
        backbone: if method.scratch.is_some() {
            BackboneKind::Scratch
        } else {
            frozen.kind()
        },
        backbone_input_size: match &method.scratch {
            Some(cfg) => cfg.input_size,
            None => frozen.vision().input_size(),
        },
        backbone_tap: method.backbone.tap,
        action_frame: method.backbone.action_frame,
        instruction_embedding: corpus.text[&instruction].clone(),
        instruction,
        task_id: corpus.episodes[0].task_id.clone(),
        instructions,
        sample_rate_hz: crate::load::dataset_config().rate_hz,
        image_width,
        image_height,
        actions: action_norm,
        proprio: proprio_norm,
        skills: (!args.bc).then(|| method.skills.clone()),
        demos: corpus
            .episodes
            .iter()
            .map(|e| e.path.display().to_string())
            .collect(),
        demo_seeds: corpus.episodes.iter().map(|e| e.seed).collect(),
        demo_task_ids: corpus.episodes.iter().map(|e| e.task_id.clone()).collect(),
        augment_views: args.views,
        proprio_noise: args.proprio_noise,
        train_steps: steps,
        train_threads: trainer.shard_count(),
        train_wall_s,
        adapt_wall_s: start.elapsed().as_secs_f64(),
        clip_dir: if method.scratch.is_none() {
            method.backbone.clip_dir.clone()
        } else {
            None
        },
        scratch_cnn: method.scratch.clone(),
        init: method.init.as_ref().map(|(dir, _)| dir.clone()),
    };
    fiveshot_models::checkpoint::write_atomic(
        &args.out.join(POLICY_INFO_FILE),
        serde_json::to_string_pretty(&info)?.as_bytes(),
    )?;
    Ok(AdaptSummary {
        demos: corpus.episodes.len(),
        samples: sampler.len(),
        steps,
        wall_s: start.elapsed().as_secs_f64(),
        parameters: trainer.parameter_count(),
        label_histogram: sampler.label_histogram(config.codes),
        last,
    })
}

/// The demonstrations loaded whole (with their damage and coverage reported), or None when
/// `--stream` loads them one at a time while encoding.
fn load_demos(args: &AdaptArgs) -> anyhow::Result<Option<fiveshot_recordings::dataset::Dataset>> {
    if !args.stream {
        let dataset =
            crate::load::load_dataset(&args.demos, "the demonstrations", args.allow_damaged)?;
        print_tasks(&dataset);
        print_coverage(&dataset);
        return Ok(Some(dataset));
    }
    if args.views > 0 {
        bail!("--stream holds no augmented views: pass --views 0");
    }
    if args.backbone == Some(BackboneKind::Scratch) {
        bail!(
            "--stream holds the frozen backbone's tokens, not frames: not with --backbone scratch"
        );
    }
    if args.allow_damaged {
        bail!("--stream refuses damaged episodes: leave out --allow-damaged (or --stream)");
    }
    Ok(None)
}

/// What the flags ask for, resolved and checked before anything is encoded (minutes), so a
/// wrong folder or flag costs nothing.
struct Method {
    /// The Stage I checkpoint and the frozen backbone it was pretrained on (behaviour cloning
    /// uses the same backbone, so the two compare on the same features).
    skills: PathBuf,
    backbone: SkillBackbone,
    /// The policy to fine-tune and its `policy.json`.
    init: Option<(PathBuf, PolicyInfo)>,
    /// The scratch CNN the policy trains instead of reading the frozen backbone.
    scratch: Option<ScratchCnnConfig>,
    /// The frozen Stage I encoder (None for behaviour cloning).
    encoder: Option<SkillEncoder>,
    /// Stage I's action statistics, when the policy refines its decoder's chunk.
    skill_actions: Option<Normalizer>,
    no_task_tokens: bool,
}

impl Method {
    fn resolve(args: &AdaptArgs) -> anyhow::Result<Self> {
        if args.from_scratch && args.init.is_some() {
            bail!("--from-scratch and --init ask for opposite starts: give one");
        }
        let mut init = match &args.init {
            Some(dir) => Some((
                dir.clone(),
                PolicyInfo::load(dir)
                    .with_context(|| format!("--init {}: not a policy folder", dir.display()))?,
            )),
            None => None,
        };
        let skills = args
            .skills
            .clone()
            .or_else(|| init.as_ref().and_then(|(_, i)| i.skills.clone()))
            .unwrap_or_else(shipped_skills);
        // BooST's default start: the Stage II pretrained on the skills' corpus, if they ship one.
        // It was trained as the default method; an ablation's networks differ from it, so an
        // ablation trains from random weights (and says so).
        let pretrained = skills.join(PRETRAINED_STAGE2_DIR);
        let ablation = [
            (args.no_task_tokens, "--no-task-tokens"),
            (args.no_skill_decoder, "--no-skill-decoder"),
            (
                args.backbone == Some(BackboneKind::Scratch),
                "--backbone scratch",
            ),
        ]
        .into_iter()
        .find_map(|(on, flag)| on.then_some(flag));
        let shipped = pretrained.join(POLICY_INFO_FILE).exists();
        if let (true, None, false, false, Some(flag)) =
            (shipped, &init, args.from_scratch, args.bc, ablation)
        {
            println!(
                "{flag}: Stage II from random weights (the pretrained {} is the default method's)",
                pretrained.display()
            );
        }
        if init.is_none() && !args.from_scratch && !args.bc && ablation.is_none() && shipped {
            let info = PolicyInfo::load(&pretrained).with_context(|| {
                format!(
                    "the pretrained Stage II {} (--from-scratch trains without it)",
                    pretrained.display()
                )
            })?;
            init = Some((pretrained, info));
        }
        if let Some((dir, info)) = &init {
            check_init(dir, info, args, &skills)?;
        }
        let backbone = SkillBackbone::read(&skills)?;
        let scratch = match args.backbone {
            None => None,
            Some(BackboneKind::Scratch) => Some(ScratchCnnConfig::adapt()),
            Some(kind) if kind == backbone.backbone => None,
            Some(kind) => bail!(
                "--backbone {kind}: the Stage I skills in {} were pretrained on {}; adapt encodes \
                 with their backbone (or trains a scratch CNN: --backbone scratch)",
                skills.display(),
                backbone.backbone
            ),
        };
        // The task tokens and the decoder read the frozen backbone's tokens: a policy that
        // sees only its own CNN has neither.
        let no_task_tokens = args.no_task_tokens || scratch.is_some();
        let encoder = if args.bc {
            None
        } else {
            Some(SkillEncoder::load(&skills, &Device::Cpu).with_context(|| {
                format!(
                    "loading the Stage I skills from {} (--skills DIR, or --bc for behaviour cloning)",
                    skills.display()
                )
            })?)
        };
        let skill_actions = if !args.bc && !no_task_tokens && !args.no_skill_decoder {
            Some(read_skill_actions(&skills)?)
        } else {
            None
        };
        Ok(Self {
            skills,
            backbone,
            init,
            scratch,
            encoder,
            skill_actions,
            no_task_tokens,
        })
    }
}

/// The demonstrations encoded: the frozen backbone's tokens (cached), and with the scratch
/// CNN the frames themselves.
struct Encoded {
    /// None only for behaviour cloning on the scratch CNN (nothing to label).
    frozen: Option<crate::data::Corpus>,
    /// The scratch CNN's input frames (and their views), kept in memory.
    pixels: Option<crate::data::Corpus>,
}

impl Encoded {
    /// What the policy trains on.
    fn corpus(&self) -> &crate::data::Corpus {
        match (&self.frozen, &self.pixels) {
            (_, Some(c)) | (Some(c), None) => c,
            (None, None) => unreachable!("encode_demos encodes one of the two"),
        }
    }
}

fn encode_demos(
    args: &AdaptArgs,
    method: &Method,
    dataset: Option<&fiveshot_recordings::dataset::Dataset>,
    frozen: &crate::load::Frozen,
    device: &Device,
) -> anyhow::Result<Encoded> {
    let cache = args
        .cache
        .clone()
        .unwrap_or_else(|| args.out.join("features"));
    let augment = Augment {
        views: args.views,
        ..Augment::ADAPT
    };
    // With the scratch CNN the frozen backbone's tokens of the plain frames only label skills
    // (so behaviour cloning on it encodes none).
    let frozen_corpus = if method.scratch.is_some() && method.encoder.is_none() {
        None
    } else {
        let views = if method.scratch.is_some() {
            Augment::NONE
        } else {
            augment
        };
        let mut c = match dataset {
            Some(dataset) => crate::load::encode(dataset, &cache, views, frozen, device)?,
            None => crate::load::encode_streaming(
                &args.demos,
                "the demonstrations",
                &cache,
                frozen,
                1,
                true,
                device,
            )?,
        };
        // The skills' action frame, so the labels, the decoder and the policy speak alike.
        c.express_actions(method.backbone.action_frame);
        Some(c)
    };
    let pixels = match (&method.scratch, dataset) {
        (Some(cfg), Some(dataset)) => {
            let mut c = crate::load::encode_with(
                dataset,
                None,
                augment,
                &PixelInput {
                    input_size: cfg.input_size,
                },
                frozen.text(),
                device,
            )?;
            c.express_actions(method.backbone.action_frame);
            Some(c)
        }
        _ => None,
    };
    if frozen_corpus.is_none() && pixels.is_none() {
        bail!("internal: neither the frozen tokens nor the pixels were encoded");
    }
    Ok(Encoded {
        frozen: frozen_corpus,
        pixels,
    })
}

/// The Stage II networks for these tokens and skills.
fn stage2_config(
    method: &Method,
    frozen: &crate::load::Frozen,
    skill_source: SkillSource,
) -> anyhow::Result<Stage2Config> {
    let (vision, text) = (frozen.vision(), frozen.text());
    // The policy's tokens: the scratch CNN's shape, or the frozen backbone's.
    let (obs_tokens, obs_dim) = match &method.scratch {
        Some(cfg) => (cfg.num_tokens(), cfg.token_dim()),
        None => (vision.num_tokens(), vision.token_dim()),
    };
    let code_dim = method.encoder.as_ref().map_or(64, |e| e.config().rvq.dim);
    let mut config = Stage2Config::new(
        obs_tokens,
        obs_dim,
        text.dim(),
        PROPRIO_DIM,
        ACTION_DIM,
        code_dim,
    );
    config.horizon = crate::load::dataset_config().horizon;
    config.use_skills = method.encoder.is_some();
    config.skill_source = skill_source;
    if let Some(enc) = &method.encoder {
        let c = enc.config();
        if c.horizon != config.horizon
            || c.vision_dim != vision.token_dim()
            || c.text_dim != text.dim()
        {
            bail!(
                "the Stage I checkpoint was trained for horizon {}, {}-wide tokens and {}-wide text; these demos give {}, {}, {}",
                c.horizon,
                c.vision_dim,
                c.text_dim,
                config.horizon,
                vision.token_dim(),
                text.dim()
            );
        }
        config.codes = c.rvq.codes;
        config.levels = c.rvq.levels;
        if !method.no_task_tokens {
            config.task_tokens = c.queries;
            config.task_dim = c.width;
        }
        // The decoder reads the task tokens, so the no-task-tokens ablation has none.
        if method.skill_actions.is_some() {
            config.decoder_hidden = c.hidden;
        }
    }
    Ok(config)
}

/// Training batches: every sample labelled once by the frozen Stage I encoder (on the frozen
/// tokens, also when the policy trains on the frames), with the task tokens when the policy
/// reads them.
fn build_sampler<'a>(
    encoded: &'a Encoded,
    method: &Method,
    config: &Stage2Config,
    (actions, proprio): (&Normalizer, &Normalizer),
    device: &Device,
) -> anyhow::Result<Stage2Sampler<'a>> {
    let new = |corpus, encoder| {
        Stage2Sampler::new(
            corpus,
            encoder,
            config.history,
            actions.clone(),
            proprio.clone(),
            device,
        )
    };
    let mut sampler = match (&encoded.frozen, &encoded.pixels) {
        // The labels of the frozen tokens, on the samples of the frames.
        (Some(frozen), Some(pixels)) => {
            let labelled = new(frozen, method.encoder.as_ref())?;
            new(pixels, None)?.with_labels(labelled.labels())?
        }
        _ => new(encoded.corpus(), method.encoder.as_ref())?,
    };
    if let Some(enc) = method.encoder.as_ref().filter(|_| config.task_tokens > 0) {
        sampler = sampler.with_task_tokens(enc, device)?;
    }
    Ok(sampler)
}

fn build_trainer(
    args: &AdaptArgs,
    method: &Method,
    config: &Stage2Config,
    action_norm: &Normalizer,
    device: &Device,
) -> anyhow::Result<Stage2Trainer> {
    let codebook = match &method.encoder {
        Some(enc) => Some(codebooks(enc.rvq())?),
        None => None,
    };
    let optim = OptimConfig {
        lr: args.lr,
        ..OptimConfig::default()
    };
    let mut trainer = Stage2Trainer::new(
        config,
        codebook.as_ref(),
        &optim,
        args.max_steps,
        args.seed,
        device,
    )?;
    if let Some(cfg) = &method.scratch {
        trainer = trainer.with_image_encoder(cfg.input_size, device, |vb| {
            let cnn = ScratchCnn::new(vb, cfg.clone())?;
            Ok(Box::new(move |x: &candle_core::Tensor| cnn.encode(x)))
        })?;
    }
    let threads = if device.is_cpu() {
        args.threads
            .unwrap_or_else(|| {
                std::thread::available_parallelism().map_or(1, |n| n.get().min(MAX_THREADS))
            })
            .clamp(1, args.batch.max(1))
    } else {
        1
    };
    // A step does not get faster on a second core by itself (small ops); two shards of the
    // batch on two threads do (docs/MODELS.md).
    trainer.set_shards(threads);
    if let Some(stage1) = &method.skill_actions {
        let (decoder, scale, shift) = stage1_decoder(&method.skills, stage1, action_norm, device)?;
        trainer.set_decoder(&decoder, &scale, &shift)?;
    }
    if let Some((dir, _)) = &method.init {
        trainer
            .init_from(dir, device)
            .with_context(|| format!("--init {}", dir.display()))?;
        println!("fine-tuning {} ({} steps)", dir.display(), args.max_steps);
    }
    Ok(trainer)
}

/// The training loop: `--max-steps` steps or `--minutes`, whichever ends first, with a
/// progress bar and one `train.jsonl` line every 10 steps. Returns the steps done and the last.
fn train(
    args: &AdaptArgs,
    trainer: &mut Stage2Trainer,
    sampler: &Stage2Sampler<'_>,
    device: &Device,
) -> anyhow::Result<(usize, Option<Stage2Step>)> {
    let log_path = args.out.join("train.jsonl");
    let mut log = std::fs::File::create(&log_path)
        .with_context(|| format!("creating {}", log_path.display()))?;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let budget_s = args.minutes * 60.0;
    let train_start = Instant::now();
    let bar = crate::load::progress(args.max_steps as u64, "steps");
    let mut last = None;
    let mut steps = 0;
    while steps < args.max_steps && train_start.elapsed().as_secs_f64() < budget_s {
        let mut batch = sampler.batch(args.batch, &mut rng, device)?;
        if args.proprio_noise > 0.0 {
            batch.obs.proprio = add_noise(&batch.obs.proprio, args.proprio_noise, &mut rng)?;
        }
        let step = trainer.step(&batch)?;
        if step.step % 10 == 0 {
            writeln!(log, "{}", serde_json::to_string(&step)?)?;
            bar.set_message(format!(
                "action mse {:.4}, prior acc {:.2}",
                step.action_mse, step.prior_accuracy
            ));
        }
        bar.inc(1);
        steps += 1;
        last = Some(step);
    }
    bar.finish_and_clear();
    Ok((steps, last))
}

/// The demonstrations' camera frame size (streamed: the first episode's front camera_info, or
/// its first frame; a corpus's episodes share one).
fn frame_size(
    args: &AdaptArgs,
    dataset: Option<&fiveshot_recordings::dataset::Dataset>,
) -> anyhow::Result<(u32, u32)> {
    let first = |d: &fiveshot_recordings::dataset::Dataset| {
        d.episodes
            .iter()
            .find_map(|e| e.samples.first())
            .map_or((0, 0), |s| s.front.dimensions())
    };
    Ok(match dataset {
        Some(dataset) => first(dataset),
        None => {
            let files = fiveshot_recordings::dataset::Dataset::files(&args.demos)?;
            let Some(file) = files.first() else {
                return Ok((0, 0));
            };
            // Streamed: the front camera's calibration says its size (written at each START,
            // near the file's beginning); decoding the whole first episode is the fallback.
            if let Some(info) =
                fiveshot_recordings::EpisodeFile::open(file)?
                    .first::<fiveshot_msgs::sensor_msgs::CameraInfo>("/camera/front/camera_info")?
                && info.width > 0
                && info.height > 0
            {
                return Ok((info.width, info.height));
            }
            let ep = fiveshot_recordings::dataset::load_episode(
                file,
                0,
                &crate::load::dataset_config(),
            )?;
            ep.samples.first().map_or((0, 0), |s| s.front.dimensions())
        }
    })
}

/// `x` plus Gaussian noise of standard deviation `sigma`, drawn from `rng` (Box-Muller), so a
/// training run stays reproducible from its seed.
fn add_noise(
    x: &candle_core::Tensor,
    sigma: f64,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<candle_core::Tensor> {
    use rand::Rng as _;
    let n = x.elem_count();
    let mut noise = Vec::with_capacity(n + 1);
    while noise.len() < n {
        let u: f64 = 1.0 - rng.random::<f64>();
        let v: f64 = rng.random();
        let r = sigma * (-2.0 * u.ln()).sqrt();
        let t = std::f64::consts::TAU * v;
        noise.push((r * t.cos()) as f32);
        noise.push((r * t.sin()) as f32);
    }
    noise.truncate(n);
    let noise = candle_core::Tensor::from_vec(noise, x.shape(), x.device())?.to_dtype(x.dtype())?;
    Ok((x + noise)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_holds_the_command_lines_defaults() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: AdaptArgs,
        }
        let parsed = <Cli as clap::Parser>::try_parse_from(["adapt", "--demos", "d", "--out", "o"])
            .unwrap()
            .args;
        let made = AdaptArgs::new(vec![PathBuf::from("d")], "o");
        assert_eq!(format!("{made:?}"), format!("{parsed:?}"));
    }

    #[test]
    fn proprio_noise_has_the_asked_spread_and_follows_the_seed() {
        let x =
            candle_core::Tensor::ones((64, 2, 16), candle_core::DType::F32, &Device::Cpu).unwrap();
        let noisy = |seed| {
            add_noise(&x, 0.5, &mut ChaCha8Rng::seed_from_u64(seed))
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let a = noisy(3);
        assert_eq!(a, noisy(3));
        assert_ne!(a, noisy(4));
        let n = a.len() as f64;
        let mean = a.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = a
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / n;
        // 2,048 draws: the mean within 4 standard errors of 1, the spread within 10% of 0.5.
        assert!((mean - 1.0).abs() < 4.0 * 0.5 / n.sqrt(), "mean {mean}");
        assert!((var.sqrt() - 0.5).abs() < 0.05, "std {}", var.sqrt());
    }
}
