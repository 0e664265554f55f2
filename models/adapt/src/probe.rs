//! `fiveshot probe`: offline evidence about Stage I skills and adapted policies, scored on
//! expert episodes no model trained or was tuned on (docs/RESULTS.md, "Offline probe").
//!
//! - `probe skills`: the frozen Stage I decoder `D_act(z, (f_vl)_t)` with the skill from the
//!   visuo-linguistic pathway (the label Stage II trains on; it sees `I_{t+H}`), the same skill
//!   with another sample's `(f_vl)_t` (how much the decoder reads the scene), and the action
//!   pathway's skill; codebook use and perplexity per level; and skill consistency: whether the
//!   same sub-behaviour (a grasp, a release, a lift...) gets the same code across tasks.
//! - `probe policy`: an adapted policy with the prior's skill and with the encoder's label,
//!   the frozen decoder's chunk alone, and the prior's accuracy against the labels.
//!
//! R^2 is per action axis (dx, dy, dz; rotation, its three components pooled; gripper) in
//! robot units with position offsets in the base frame, whatever frame the model predicts
//! in, so models with different action frames or normalisations compare on one scale. `1` is
//! exact, `0` no better than the held-out samples' mean. Only chunk steps inside the episode
//! count.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, bail};
use candle_core::{DType, Device, Tensor};
use fiveshot_backbones::BackboneKind;
use fiveshot_models::norm::Normalizer;
use fiveshot_models::stage1::SkillEncoder;
use fiveshot_models::stage2::Stage2;
use fiveshot_msgs::fiveshot_msgs::Attention;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::actions::{ACTION_DIM, ActionFrame, pose_from_array};
use crate::adapt::{PolicyInfo, SKILL_ACTIONS_FILE, SkillBackbone, TASK_ENCODER_DIR};
use crate::data::{Corpus, Stage1Sampler, Stage2Sampler};

/// `fiveshot probe` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ProbeArgs {
    #[command(subcommand)]
    pub target: ProbeTarget,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum ProbeTarget {
    /// Stage I skills: decoder R^2 per axis, codebook use, skill consistency across tasks.
    Skills(SkillsProbeArgs),
    /// An adapted policy: R^2 per axis with the prior's skill and the encoder's label, and the
    /// prior's accuracy.
    Policy(PolicyProbeArgs),
}

/// `fiveshot probe skills` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct SkillsProbeArgs {
    /// The Stage I checkpoint (default: as `adapt` finds it).
    #[arg(long)]
    pub skills: Option<PathBuf>,
    /// Held-out episode folders or files, e.g. `fiveshot corpus --split eval --seed-offset 500
    /// --episodes-per-task 10 --out heldout`.
    #[arg(required = true, num_args = 1..)]
    pub episodes: Vec<PathBuf>,
    #[command(flatten)]
    pub common: ProbeCommon,
}

/// `fiveshot probe policy` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct PolicyProbeArgs {
    /// The policy folder (`fiveshot adapt --out`).
    #[arg(long)]
    pub policy: PathBuf,
    /// Held-out episodes of the policy's task.
    #[arg(required = true, num_args = 1..)]
    pub episodes: Vec<PathBuf>,
    #[command(flatten)]
    pub common: ProbeCommon,
}

#[derive(Debug, Clone, clap::Args)]
pub struct ProbeCommon {
    /// Token cache of the held-out episodes (default: `fiveshot-probe` in the temp folder).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl ProbeCommon {
    fn cache(&self) -> PathBuf {
        self.cache
            .clone()
            .unwrap_or_else(|| std::env::temp_dir().join("fiveshot-probe"))
    }

    fn write_json(&self, report: &impl Serialize) -> anyhow::Result<()> {
        if let Some(path) = &self.json {
            std::fs::write(path, serde_json::to_string_pretty(report)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    }
}

/// The action axes R^2 is reported on, and the action dimensions each pools.
pub const AXES: [(&str, &[usize]); 5] = [
    ("dx", &[0]),
    ("dy", &[1]),
    ("dz", &[2]),
    ("rotation", &[3, 4, 5]),
    ("gripper", &[6]),
];

/// R^2 per axis; `None` where the held-out targets do not vary (the gripper of a pressing
/// task stays closed: there is nothing to explain).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AxisR2 {
    pub dx: Option<f64>,
    pub dy: Option<f64>,
    pub dz: Option<f64>,
    pub rotation: Option<f64>,
    pub gripper: Option<f64>,
}

impl AxisR2 {
    pub fn values(&self) -> [Option<f64>; 5] {
        [self.dx, self.dy, self.dz, self.rotation, self.gripper]
    }
}

/// Below this variance per dimension (0.1 mm or 0.1 mrad standard deviation) an axis has
/// no R^2.
const MIN_VARIANCE: f64 = 1e-8;

/// Sums for `1 - SSE / SST` per action dimension.
#[derive(Debug, Clone, Default)]
struct R2Sums {
    n: f64,
    se: [f64; ACTION_DIM],
    sum: [f64; ACTION_DIM],
    sq: [f64; ACTION_DIM],
}

impl R2Sums {
    fn add(&mut self, pred: &[f64; ACTION_DIM], target: &[f64; ACTION_DIM]) {
        self.n += 1.0;
        for d in 0..ACTION_DIM {
            self.se[d] += (pred[d] - target[d]).powi(2);
            self.sum[d] += target[d];
            self.sq[d] += target[d].powi(2);
        }
    }

    /// Per axis: the summed squared error over the summed variance of its dimensions.
    fn axes(&self) -> AxisR2 {
        let r2 = |dims: &[usize]| {
            let (mut se, mut sst) = (0.0, 0.0);
            for &d in dims {
                se += self.se[d];
                sst += self.sq[d] - self.sum[d].powi(2) / self.n.max(1.0);
            }
            (sst > MIN_VARIANCE * self.n * dims.len() as f64).then(|| 1.0 - se / sst)
        };
        let v: Vec<Option<f64>> = AXES.iter().map(|(_, dims)| r2(dims)).collect();
        AxisR2 {
            dx: v[0],
            dy: v[1],
            dz: v[2],
            rotation: v[3],
            gripper: v[4],
        }
    }
}

/// One predictor's R^2, pooled over all held-out samples and per task.
#[derive(Debug, Clone, Serialize)]
pub struct R2Row {
    pub name: String,
    pub pooled: AxisR2,
    pub per_task: BTreeMap<String, AxisR2>,
}

#[derive(Debug, Default)]
struct RowSums {
    pooled: R2Sums,
    per_task: BTreeMap<String, R2Sums>,
}

impl RowSums {
    fn add(&mut self, task: &str, pred: &[f64; ACTION_DIM], target: &[f64; ACTION_DIM]) {
        self.pooled.add(pred, target);
        self.per_task
            .entry(task.to_string())
            .or_default()
            .add(pred, target);
    }

    fn finish(&self, name: &str) -> R2Row {
        R2Row {
            name: name.to_string(),
            pooled: self.pooled.axes(),
            per_task: self
                .per_task
                .iter()
                .map(|(t, s)| (t.clone(), s.axes()))
                .collect(),
        }
    }
}

/// Codebook use on the held-out samples, per level.
#[derive(Debug, Clone, Serialize)]
pub struct LevelUse {
    pub level: usize,
    pub codes: usize,
    /// Codes given to at least one sample.
    pub used: usize,
    /// `exp(entropy)` of the code histogram: the number of equally used codes it equals.
    pub perplexity: f64,
    /// Fraction of samples whose action-pathway code equals the visuo-linguistic one.
    pub act_agreement: f64,
}

/// A sub-behaviour recognised from the held-out chunk itself (see [`phase_of`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The gripper closes during the chunk.
    Grasp,
    /// The gripper opens during the chunk.
    Release,
    /// It rises at least 3 cm, the gripper unchanged.
    Lift,
    /// It descends at least 3 cm, the gripper unchanged.
    Descend,
    /// It moves at least 3 cm sideways and less than that vertically, the gripper unchanged.
    Move,
}

/// Gripper change (m) that makes a chunk a grasp or a release.
pub const GRIPPER_EVENT_M: f64 = 0.01;
/// Displacement (m) over a chunk that makes it a lift, a descent or a move.
pub const MOTION_M: f64 = 0.03;

/// The phase of a chunk (base-frame steps relative to the TCP at its sample), or None when it
/// is none of them (holding still, small corrections). The gripper change is the chunk's own
/// (last target against first): the measured opening stays wide of a closed target while an
/// object is held, which would read as a grasp all through the carry.
pub fn phase_of(chunk: &[[f64; ACTION_DIM]]) -> Option<Phase> {
    let (first, last) = (chunk.first()?, chunk.last()?);
    let dg = last[6] - first[6];
    if dg < -GRIPPER_EVENT_M {
        return Some(Phase::Grasp);
    }
    if dg > GRIPPER_EVENT_M {
        return Some(Phase::Release);
    }
    let (dxy, dz) = (last[0].hypot(last[1]), last[2]);
    if dz > MOTION_M {
        Some(Phase::Lift)
    } else if dz < -MOTION_M {
        Some(Phase::Descend)
    } else if dxy > MOTION_M {
        Some(Phase::Move)
    } else {
        None
    }
}

/// How consistently one phase is labelled across tasks.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseConsistency {
    pub phase: Phase,
    pub samples: usize,
    /// The most common level-1 code over all tasks and the fraction of the phase's samples
    /// that get it.
    pub top_level1: u32,
    pub level1_share: f64,
    /// The most common code pair and its share.
    pub top_pair: [u32; 2],
    pub pair_share: f64,
    /// Per task: its samples of this phase and the share labelled `top_level1`.
    pub per_task: BTreeMap<String, (usize, f64)>,
}

/// The key with the largest count (the smallest such key on ties).
fn most_common<K: Copy + Ord>(m: &BTreeMap<K, usize>) -> Option<(K, usize)> {
    m.iter()
        .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
        .map(|(k, n)| (*k, *n))
}

fn consistency(phase: Phase, labelled: &[(&str, [u32; 2])]) -> PhaseConsistency {
    let mut l1: BTreeMap<u32, usize> = BTreeMap::new();
    let mut pairs: BTreeMap<[u32; 2], usize> = BTreeMap::new();
    for (_, z) in labelled {
        *l1.entry(z[0]).or_default() += 1;
        *pairs.entry(*z).or_default() += 1;
    }
    let (top_level1, n1) = most_common(&l1).unwrap_or((0, 0));
    let (top_pair, n2) = most_common(&pairs).unwrap_or(([0, 0], 0));
    let n = labelled.len().max(1) as f64;
    let mut per_task: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for (task, z) in labelled {
        let e = per_task.entry(task.to_string()).or_default();
        e.0 += 1;
        e.1 += usize::from(z[0] == top_level1);
    }
    PhaseConsistency {
        phase,
        samples: labelled.len(),
        top_level1,
        level1_share: n1 as f64 / n,
        top_pair,
        pair_share: n2 as f64 / n,
        per_task: per_task
            .into_iter()
            .map(|(t, (all, top))| (t, (all, top as f64 / all.max(1) as f64)))
            .collect(),
    }
}

/// What `probe skills` measured.
#[derive(Debug, Clone, Serialize)]
pub struct SkillsReport {
    pub skills: PathBuf,
    pub inputs: SkillBackbone,
    pub episodes: usize,
    /// Held-out samples (with a whole chunk and a future frame) per task.
    pub samples: BTreeMap<String, usize>,
    pub r2: Vec<R2Row>,
    pub codebook: Vec<LevelUse>,
    pub phases: Vec<PhaseConsistency>,
}

/// What the frozen Stage I encoder makes of one episode, per 10 Hz sample ([`episode_skills`]).
#[derive(Debug, Clone, Default)]
pub struct EpisodeSkills {
    /// `(stamp ns, [level 1, level 2])`: the label Stage II trains on.
    pub labels: Vec<(i64, [u32; 2])>,
    /// Per sample, stamped with it: the task-aware encoder's attention (eq. 3) of each
    /// instruction query over each camera's tokens (front, wrist). Empty when the backbone's
    /// tokens are not a square grid (CLIP's class token).
    pub attention: Vec<Attention>,
}

/// The frozen Stage I encoder's skill label (`[level 1, level 2]`) of every sample of
/// `episode`, with the sample's capture stamp (ns): the label Stage II trains on (the
/// visuo-linguistic pathway on the sample and on the one `H` steps on, clamped to the last);
/// and the task-aware encoder's attention over each camera's tokens at the sample. The skills'
/// own frozen backbone encodes the episode. What `fiveshot review --skills` shows.
pub fn episode_skills(
    skills: &std::path::Path,
    episode: &std::path::Path,
    allow_damaged: bool,
) -> anyhow::Result<EpisodeSkills> {
    let device = Device::Cpu;
    let encoder = SkillEncoder::load(skills, &device)
        .with_context(|| format!("loading the Stage I skills in {}", skills.display()))?;
    let inputs = SkillBackbone::read(skills)?;
    if inputs.backbone == BackboneKind::Scratch {
        bail!(
            "{}: Stage I reads a frozen backbone, not a scratch CNN",
            skills.display()
        );
    }
    let frozen = crate::load::Frozen::load(&inputs, &device)?;
    let dataset =
        crate::load::load_dataset(&[episode.to_path_buf()], "the episode", allow_damaged)?;
    let corpus = crate::load::encode_with(
        &dataset,
        None,
        crate::features::Augment::NONE,
        frozen.vision(),
        frozen.text(),
        &device,
    )?;
    let (actions, proprio) = corpus.fit_normalizers().map_err(anyhow::Error::msg)?;
    let sampler = Stage2Sampler::new(&corpus, Some(&encoder), 1, actions, proprio, &device)?;
    let stamps: Vec<i64> = dataset.episodes[0]
        .samples
        .iter()
        .map(|s| s.stamp_ns)
        .collect();
    let labels = stamps
        .iter()
        .copied()
        .zip(sampler.labels().iter().copied())
        .collect();
    let attention = match corpus.episodes.first() {
        Some(e) => episode_attention(&encoder, e, &corpus.text, &stamps)?,
        None => Vec::new(),
    };
    Ok(EpisodeSkills { labels, attention })
}

/// The task-aware encoder's attention at every sample of `e` (empty when its tokens are not
/// a square grid per camera).
fn episode_attention(
    encoder: &SkillEncoder,
    e: &crate::features::EpisodeFeatures,
    text: &std::collections::HashMap<String, Vec<f32>>,
    stamps: &[i64],
) -> anyhow::Result<Vec<Attention>> {
    let sentence = text
        .get(&e.instruction)
        .with_context(|| format!("no embedding for {:?}", e.instruction))?;
    let text = Tensor::new(sentence.as_slice(), e.vision.device())?;
    let (_, attn) = crate::data::task_tokens_and_attention(encoder, &e.vision, &text)?;
    let attn: Vec<Vec<Vec<f32>>> = attn.to_dtype(DType::F32)?.to_vec3()?;
    let tokens = e.vision.dim(2)?;
    let mut out = Vec::with_capacity(attn.len());
    for (per_query, stamp) in attn.iter().zip(stamps) {
        let header = fiveshot_msgs::std_msgs::Header::new(*stamp, "tcp");
        match crate::runtime::attention_message(header, per_query, tokens)? {
            Some(a) => out.push(a),
            None => return Ok(Vec::new()),
        }
    }
    Ok(out)
}

/// The episodes encoded with `inputs`' frozen backbone, actions in its frame.
fn encode(
    episodes: &[PathBuf],
    inputs: &SkillBackbone,
    cache: &std::path::Path,
    device: &Device,
) -> anyhow::Result<Corpus> {
    if inputs.backbone == BackboneKind::Scratch {
        bail!("the probe reads models on a frozen backbone; this one trained its own CNN");
    }
    let frozen = crate::load::Frozen::load(inputs, device)?;
    let mut corpus = crate::load::encode_streaming(
        episodes,
        "the held-out episodes",
        cache,
        &frozen,
        1,
        false,
        device,
    )?;
    corpus.express_actions(inputs.action_frame);
    Ok(corpus)
}

/// A normalised `[n, horizon, 7]` chunk tensor as base-frame robot units, per sample.
fn to_base(
    t: &Tensor,
    norm: &Normalizer,
    frame: ActionFrame,
    tcp: &[[f64; 7]],
) -> anyhow::Result<Vec<Vec<[f64; ACTION_DIM]>>> {
    let rows: Vec<Vec<Vec<f32>>> = t.to_dtype(DType::F32)?.to_vec3()?;
    Ok(rows
        .iter()
        .zip(tcp)
        .map(|(chunk, tcp)| {
            let pose = pose_from_array(tcp);
            chunk
                .iter()
                .map(|step| frame.to_base(&pose, &norm.denormalize(step)))
                .collect()
        })
        .collect())
}

fn read_normalizer(path: &std::path::Path) -> anyhow::Result<Normalizer> {
    serde_json::from_str(
        &std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))
}

pub fn run(args: &ProbeArgs) -> anyhow::Result<()> {
    match &args.target {
        ProbeTarget::Skills(a) => {
            let report = skills(a)?;
            print_skills(&report);
            a.common.write_json(&report)
        }
        ProbeTarget::Policy(a) => {
            let report = policy(a)?;
            print_policy(&report);
            a.common.write_json(&report)
        }
    }
}

/// `probe skills`.
pub fn skills(args: &SkillsProbeArgs) -> anyhow::Result<SkillsReport> {
    let device = Device::Cpu;
    let dir = args
        .skills
        .clone()
        .unwrap_or_else(crate::adapt::shipped_skills);
    let model = SkillEncoder::load(&dir, &device)
        .with_context(|| format!("loading the Stage I skills in {}", dir.display()))?;
    let stats = read_normalizer(&dir.join(SKILL_ACTIONS_FILE))?;
    let inputs = SkillBackbone::read(&dir)?;
    let corpus = encode(&args.episodes, &inputs, &args.common.cache(), &device)?;
    let sampler = Stage1Sampler::new(&corpus, model.config().horizon, stats.clone());
    if sampler.is_empty() {
        bail!(
            "no held-out sample has a whole {}-step chunk and a future frame",
            model.config().horizon
        );
    }
    let names = ["vl", "vl, shuffled context", "act"];
    let mut rows: Vec<RowSums> = names.iter().map(|_| RowSums::default()).collect();
    let levels = model.config().rvq.levels;
    let codes = model.config().rvq.codes;
    let mut hist = vec![vec![0usize; codes]; levels];
    let mut agree = vec![0usize; levels];
    let mut by_phase: BTreeMap<Phase, Vec<(&str, [u32; 2])>> = BTreeMap::new();
    let mut samples: BTreeMap<String, usize> = BTreeMap::new();
    let picks: Vec<usize> = (0..sampler.len()).collect();
    for part in picks.chunks(256) {
        let batch = sampler.batch_of(part, &device)?;
        let (f_vl, f_now) =
            model.encode_vl(&batch.vision_now, &batch.vision_future, &batch.text, false)?;
        let q = model.rvq().forward(&f_vl)?;
        let n = f_now.dim(0)?;
        let shift = (n / 2).max(1);
        let rolled = if n > 1 {
            Tensor::cat(
                &[
                    f_now.narrow(0, shift, n - shift)?,
                    f_now.narrow(0, 0, shift)?,
                ],
                0,
            )?
        } else {
            f_now.clone()
        };
        let qa = model.rvq().forward(&model.encode_act(&batch.actions)?)?;
        let preds = [
            model.decode(&q.quantized, &f_now)?,
            model.decode(&q.quantized, &rolled)?,
            model.decode(&qa.quantized, &f_now)?,
        ];
        let where_: Vec<(usize, usize)> = part.iter().map(|&i| sampler.sample(i)).collect();
        let tcp: Vec<[f64; 7]> = where_
            .iter()
            .map(|&(e, k)| corpus.episodes[e].tcp[k])
            .collect();
        let target = to_base(&batch.actions, &stats, inputs.action_frame, &tcp)?;
        let z: Vec<Vec<u32>> = q.indices.to_vec2()?;
        let za: Vec<Vec<u32>> = qa.indices.to_vec2()?;
        for (row, pred) in rows.iter_mut().zip(&preds) {
            let pred = to_base(pred, &stats, inputs.action_frame, &tcp)?;
            for (j, &(e, _)) in where_.iter().enumerate() {
                let task = corpus.episodes[e].task_id.as_str();
                for (p, t) in pred[j].iter().zip(&target[j]) {
                    row.add(task, p, t);
                }
            }
        }
        for (j, &(e, _)) in where_.iter().enumerate() {
            let ep = &corpus.episodes[e];
            *samples.entry(ep.task_id.clone()).or_default() += 1;
            for l in 0..levels {
                hist[l][z[j][l] as usize] += 1;
                agree[l] += usize::from(z[j][l] == za[j][l]);
            }
            if let Some(phase) = phase_of(&target[j]) {
                let pair = [z[j][0], z[j].get(1).copied().unwrap_or(0)];
                by_phase
                    .entry(phase)
                    .or_default()
                    .push((ep.task_id.as_str(), pair));
            }
        }
    }
    let total = sampler.len() as f64;
    let codebook = hist
        .iter()
        .enumerate()
        .map(|(level, h)| {
            let entropy: f64 = h
                .iter()
                .filter(|c| **c > 0)
                .map(|&c| {
                    let p = c as f64 / total;
                    -p * p.ln()
                })
                .sum();
            LevelUse {
                level: level + 1,
                codes,
                used: h.iter().filter(|c| **c > 0).count(),
                perplexity: entropy.exp(),
                act_agreement: agree[level] as f64 / total,
            }
        })
        .collect();
    Ok(SkillsReport {
        skills: dir,
        inputs,
        episodes: corpus.episodes.len(),
        samples,
        r2: rows
            .iter()
            .zip(names)
            .map(|(r, name)| r.finish(name))
            .collect(),
        codebook,
        phases: by_phase
            .iter()
            .map(|(phase, labelled)| consistency(*phase, labelled))
            .collect(),
    })
}

fn r2_table(rows: &[R2Row]) {
    println!("| predictor | task | dx | dy | dz | rotation | gripper |");
    println!("|---|---|---|---|---|---|---|");
    for row in rows {
        let cells = |v: &AxisR2| {
            v.values()
                .iter()
                .map(|x| x.map_or_else(|| "-".to_string(), |x| format!("{x:.3}")))
                .collect::<Vec<_>>()
                .join(" | ")
        };
        println!("| {} | all | {} |", row.name, cells(&row.pooled));
        for (task, v) in &row.per_task {
            println!("| {} | {task} | {} |", row.name, cells(v));
        }
    }
}

fn print_skills(r: &SkillsReport) {
    println!(
        "{}: {} held-out episodes, {} samples ({}); inputs {}",
        r.skills.display(),
        r.episodes,
        r.samples.values().sum::<usize>(),
        r.samples
            .iter()
            .map(|(t, n)| format!("{t} {n}"))
            .collect::<Vec<_>>()
            .join(", "),
        serde_json::to_string(&r.inputs).unwrap_or_default()
    );
    println!("\nR^2 per axis (base frame, robot units; vl = the label Stage II trains on)\n");
    r2_table(&r.r2);
    println!("\n| level | codes used | perplexity | act pathway agrees |");
    println!("|---|---|---|---|");
    for l in &r.codebook {
        println!(
            "| {} | {}/{} | {:.2} | {:.2} |",
            l.level, l.used, l.codes, l.perplexity, l.act_agreement
        );
    }
    println!(
        "\n| phase | samples | top level-1 code | share | top pair | share | per task (samples, share of the top level-1 code) |"
    );
    println!("|---|---|---|---|---|---|---|");
    for p in &r.phases {
        let per: Vec<String> = p
            .per_task
            .iter()
            .map(|(t, (n, s))| format!("{t} {n} {s:.2}"))
            .collect();
        println!(
            "| {:?} | {} | {} | {:.2} | {:?} | {:.2} | {} |",
            p.phase,
            p.samples,
            p.top_level1,
            p.level1_share,
            p.top_pair,
            p.pair_share,
            per.join(", ")
        );
    }
}

/// What `probe policy` measured.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyReport {
    pub policy: PathBuf,
    pub episodes: usize,
    pub samples: usize,
    pub r2: Vec<R2Row>,
    /// The prior's argmax against the encoder's labels: level 1, both levels.
    pub prior_accuracy: Option<[f64; 2]>,
}

/// `probe policy`.
pub fn policy(args: &PolicyProbeArgs) -> anyhow::Result<PolicyReport> {
    let device = Device::Cpu;
    let dir = &args.policy;
    let info = PolicyInfo::load(dir)?;
    let model = Stage2::load(dir, &device)
        .with_context(|| format!("loading the policy in {}", dir.display()))?;
    let skills = dir.join(TASK_ENCODER_DIR);
    let encoder = match model.prior() {
        Some(_) => Some(
            SkillEncoder::load(&skills, &device)
                .with_context(|| format!("loading {}", skills.display()))?,
        ),
        None => None,
    };
    let inputs = SkillBackbone {
        backbone: info.backbone,
        clip_dir: info.clip_dir.clone(),
        input_size: info.backbone_input_size,
        tap: info.backbone_tap,
        action_frame: info.action_frame,
    };
    let corpus = encode(&args.episodes, &inputs, &args.common.cache(), &device)?;
    let mut sampler = Stage2Sampler::new(
        &corpus,
        encoder.as_ref(),
        model.config().history,
        info.actions.clone(),
        info.proprio.clone(),
        &device,
    )?;
    if let Some(enc) = encoder.as_ref().filter(|_| model.config().task_tokens > 0) {
        sampler = sampler.with_task_tokens(enc, &device)?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let names = [
        "policy, prior's skill",
        "policy, encoder's label",
        "decoder alone, prior's skill",
    ];
    let mut rows: Vec<RowSums> = names.iter().map(|_| RowSums::default()).collect();
    let (mut hit1, mut hit2, mut n) = (0.0, 0.0, 0.0);
    let picks: Vec<(usize, usize)> = (0..sampler.len()).map(|i| (i, 0)).collect();
    for part in picks.chunks(128) {
        let batch = sampler.batch_of(part, &device)?;
        let (chunk, pick) = model.act(&batch.obs, &mut rng)?;
        let z = pick.map(|p| p.codes);
        let mut preds = vec![Some(chunk)];
        match &z {
            Some(z) => {
                preds.push(Some(model.act_with(&batch.obs, Some(&batch.labels))?));
                preds.push(model.decoder_chunk(&batch.obs, z)?);
                let same = z.eq(&batch.labels)?.to_dtype(DType::F32)?;
                hit1 += same.narrow(1, 0, 1)?.sum_all()?.to_scalar::<f32>()?;
                hit2 += same.min(1)?.sum_all()?.to_scalar::<f32>()?;
                n += part.len() as f32;
            }
            None => preds.extend([None, None]),
        }
        let where_: Vec<(usize, usize)> = part.iter().map(|&(i, _)| sampler.sample(i)).collect();
        let tcp: Vec<[f64; 7]> = where_
            .iter()
            .map(|&(e, k)| corpus.episodes[e].tcp[k])
            .collect();
        let target = to_base(&batch.actions, &info.actions, info.action_frame, &tcp)?;
        for (row, pred) in rows.iter_mut().zip(&preds) {
            let Some(pred) = pred else { continue };
            let pred = to_base(pred, &info.actions, info.action_frame, &tcp)?;
            for (j, &(e, k)) in where_.iter().enumerate() {
                let ep = &corpus.episodes[e];
                for ((p, t), valid) in pred[j].iter().zip(&target[j]).zip(&ep.action_valid[k]) {
                    if *valid {
                        row.add(&ep.task_id, p, t);
                    }
                }
            }
        }
    }
    Ok(PolicyReport {
        policy: dir.clone(),
        episodes: corpus.episodes.len(),
        samples: sampler.len(),
        r2: rows
            .iter()
            .zip(names)
            .filter(|(r, _)| r.pooled.n > 0.0)
            .map(|(r, name)| r.finish(name))
            .collect(),
        prior_accuracy: (n > 0.0).then(|| [f64::from(hit1 / n), f64::from(hit2 / n)]),
    })
}

fn print_policy(r: &PolicyReport) {
    println!(
        "{}: {} held-out episodes, {} samples\n\nR^2 per axis (base frame, robot units)\n",
        r.policy.display(),
        r.episodes,
        r.samples
    );
    r2_table(&r.r2);
    if let Some([l1, both]) = r.prior_accuracy {
        println!("\nprior accuracy vs the encoder's labels: level 1 {l1:.2}, both {both:.2}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn r2_is_one_for_exact_and_zero_for_the_mean() {
        let targets: Vec<[f64; ACTION_DIM]> = (0..10)
            .map(|i| {
                let x = f64::from(i);
                [x, -x, 2.0 * x, x, 0.5 * x, -x, 0.01 * x]
            })
            .collect();
        let mut exact = R2Sums::default();
        let mut mean = R2Sums::default();
        let m: Vec<f64> = (0..ACTION_DIM)
            .map(|d| targets.iter().map(|t| t[d]).sum::<f64>() / 10.0)
            .collect();
        let mut m7 = [0.0; ACTION_DIM];
        m7.copy_from_slice(&m);
        for t in &targets {
            exact.add(t, t);
            mean.add(&m7, t);
        }
        for v in exact.axes().values() {
            assert!((v.unwrap() - 1.0).abs() < 1e-12);
        }
        for v in mean.axes().values() {
            assert!(v.unwrap().abs() < 1e-9, "{v:?}");
        }
        // A constant axis has nothing to explain.
        let mut constant = R2Sums::default();
        for t in &targets {
            let mut t = *t;
            t[6] = 0.04;
            constant.add(&t, &t);
        }
        assert_eq!(constant.axes().gripper, None);
        assert!(constant.axes().dx.is_some());
    }

    #[test]
    fn phases_come_from_the_gripper_then_the_motion() {
        let step = |x: f64, z: f64, g: f64| [x, 0.0, z, 0.0, 0.0, 0.0, g];
        let open = step(0.0, 0.0, 0.08);
        let closed = step(0.0, 0.0, 0.0);
        assert_eq!(phase_of(&[open, step(0.0, 0.0, 0.0)]), Some(Phase::Grasp));
        assert_eq!(
            phase_of(&[closed, step(0.0, 0.05, 0.08)]),
            Some(Phase::Release)
        );
        // Carrying: closed all through, whatever the measured opening.
        assert_eq!(phase_of(&[closed, step(0.0, 0.05, 0.0)]), Some(Phase::Lift));
        assert_eq!(
            phase_of(&[open, step(0.0, -0.05, 0.08)]),
            Some(Phase::Descend)
        );
        assert_eq!(phase_of(&[open, step(0.05, 0.0, 0.08)]), Some(Phase::Move));
        assert_eq!(phase_of(&[open, step(0.01, 0.01, 0.08)]), None);
    }

    #[test]
    fn consistency_counts_the_top_code_per_task() {
        let labelled = [("a", [3, 1]), ("a", [3, 2]), ("b", [3, 1]), ("b", [5, 1])];
        let c = consistency(Phase::Grasp, &labelled);
        assert_eq!(c.top_level1, 3);
        assert!((c.level1_share - 0.75).abs() < 1e-12);
        assert_eq!(c.top_pair, [3, 1]);
        assert!((c.pair_share - 0.5).abs() < 1e-12);
        assert_eq!(c.per_task["a"], (2, 1.0));
        assert_eq!(c.per_task["b"], (2, 0.5));
    }
}
