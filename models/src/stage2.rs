//! Stage II: the skill prior and the low-level policy (paper Sec. III-C, eq. 7).
//!
//! Both are small causal transformers over the same observation tokens, each with its own
//! weights (the stop-gradient between them is then structural):
//!
//! `[instruction, (skill), (front, wrist, proprio, readout)_{t-L+1}, ..., (.., readout)_t]`
//!
//! - Prior `p_psi(z | O_{t-L:t}, l)`: the last readout predicts the level-1 code; the level-2
//!   code is predicted from the readout and the level-1 code's embedding, i.e. the factorisation
//!   `p(z1 | O, l) p(z2 | z1, O, l)` (teacher-forced with the encoder's z1 in training).
//! - Policy `pi_theta(a_{t:t+H} | sg(z), O_{t-L:t})`: a skill token (the frozen codebook vectors of
//!   z, projected) after the instruction; the last readout goes through an MLP head to the mean
//!   of an isotropic Gaussian over the action chunk with a fixed std (BAKU).
//!
//! Loss: `CE(prior, z^q) + alpha * NLL(policy | sg(z))`, where z is sampled from the prior
//! ([`SkillSource::Prior`], the paper's choice), the prior's pick as execution makes it
//! ([`SkillSource::PriorPick`]), or the encoder's label ([`SkillSource::Encoder`], teacher
//! forcing). `use_skills = false` gives plain behaviour cloning with the same network.
//!
//! With `decoder_hidden > 0` the model also carries a frozen copy of the Stage I action decoder
//! `D_act`, and the policy's mean chunk is `D_act(z, (f_vl)_t)` (mapped from the corpus's action
//! statistics into the demonstrations') plus the head's output: the policy learns a residual on
//! what the pretrained decoder already makes of the skill and the scene (docs/MODELS.md).

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, Linear, VarBuilder, embedding, linear};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::nn::{LayerNorm, Mlp, Transformer, mse, param};
use crate::stage1::{ActionDecoder, DecoderShape};

/// Where the policy's skill comes from during training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkillSource {
    /// Sampled from the prior under stop-gradient (paper eq. 7).
    Prior,
    /// The prior's pick as execution makes it ([`Stage2Config::sampling`]: its argmax by
    /// default), under stop-gradient: the policy trains on the skills it will be given.
    PriorPick,
    /// The frozen encoder's label (teacher forcing).
    Encoder,
}

/// How execution picks a skill from the prior.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkillSampling {
    Argmax,
    /// Top-k sampling (QueST uses k = 5).
    TopK {
        k: usize,
        temperature: f64,
    },
}

/// Stage II model shape and loss settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2Config {
    pub cameras: usize,
    /// Visual tokens per camera and their width (from the frozen backbone).
    pub vision_tokens: usize,
    pub vision_dim: usize,
    /// Attention-pooling queries per camera: each is a learned softmax over the camera's spatial
    /// tokens, which carry a learned position embedding, so a query reads *where* as well as
    /// *what* (a soft keypoint, as spatial-softmax policies do). Policy folders from before
    /// this field pooled once without positions; loading one fails naming the field.
    pub pool_queries: usize,
    /// Task tokens per step: the frozen Stage I task-aware encoder's `(f_vl)_t` (its
    /// instruction queries over both cameras' tokens, eq. 3), given as [`Observation::task`];
    /// 0 = none (behaviour cloning, the `--no-task-tokens` ablation).
    pub task_tokens: usize,
    /// Width of a task token (the Stage I width).
    pub task_dim: usize,
    pub text_dim: usize,
    pub proprio_dim: usize,
    pub action_dim: usize,
    /// Action chunk length H.
    pub horizon: usize,
    /// Observation history L (steps, including the current one).
    pub history: usize,
    pub width: usize,
    pub heads: usize,
    pub prior_layers: usize,
    pub policy_layers: usize,
    pub dropout: f32,
    /// Skill codebook: codes per level, levels, code width (must match the Stage I encoder).
    pub codes: usize,
    pub levels: usize,
    pub code_dim: usize,
    /// Condition the policy on skills (false = plain behaviour cloning baseline).
    pub use_skills: bool,
    pub skill_source: SkillSource,
    pub sampling: SkillSampling,
    /// Fixed std of the Gaussian action head.
    pub policy_std: f64,
    /// Weight alpha of the policy NLL.
    pub alpha: f64,
    /// Hidden width of the frozen copy of Stage I's action decoder `D_act` whose chunk the
    /// policy head refines (0 = none: the head predicts the chunk alone). Needs skills and the
    /// task tokens (the decoder reads the current step's `(f_vl)_t`); policy folders from
    /// before this field have none.
    #[serde(default)]
    pub decoder_hidden: usize,
}

impl Stage2Config {
    /// The default shape: width 128, 4 heads, a 2-layer prior and a 3-layer policy, two cameras,
    /// history 2, chunk 10, the paper's codebook (16 codes x 2 levels).
    pub fn new(
        vision_tokens: usize,
        vision_dim: usize,
        text_dim: usize,
        proprio_dim: usize,
        action_dim: usize,
        code_dim: usize,
    ) -> Self {
        Self {
            cameras: 2,
            vision_tokens,
            vision_dim,
            pool_queries: 4,
            task_tokens: 0,
            task_dim: 0,
            text_dim,
            proprio_dim,
            action_dim,
            horizon: 10,
            history: 2,
            width: 128,
            heads: 4,
            prior_layers: 2,
            policy_layers: 3,
            dropout: 0.1,
            codes: 16,
            levels: 2,
            code_dim,
            use_skills: true,
            skill_source: SkillSource::Prior,
            sampling: SkillSampling::Argmax,
            policy_std: 0.1,
            alpha: 1.0,
            decoder_hidden: 0,
        }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("cameras", self.cameras),
            ("vision_tokens", self.vision_tokens),
            ("vision_dim", self.vision_dim),
            ("pool_queries", self.pool_queries),
            ("text_dim", self.text_dim),
            ("proprio_dim", self.proprio_dim),
            ("action_dim", self.action_dim),
            ("horizon", self.horizon),
            ("history", self.history),
            ("width", self.width),
            ("heads", self.heads),
            ("codes", self.codes),
            ("levels", self.levels),
            ("code_dim", self.code_dim),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(format!("{name} must be > 0"));
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(format!(
                "width {} is not divisible by heads {}",
                self.width, self.heads
            ));
        }
        if self.levels != 2 && self.use_skills {
            return Err(format!(
                "the prior factorises 2 code levels, got levels = {}",
                self.levels
            ));
        }
        if self.task_tokens > 0 && self.task_dim == 0 {
            return Err(format!(
                "task_tokens = {} needs task_dim > 0",
                self.task_tokens
            ));
        }
        if self.decoder_hidden > 0 && (!self.use_skills || self.task_tokens == 0) {
            return Err(format!(
                "decoder_hidden = {} needs skills and task tokens (use_skills = {}, task_tokens = {})",
                self.decoder_hidden, self.use_skills, self.task_tokens
            ));
        }
        if self.policy_std.is_nan() || self.policy_std <= 0.0 {
            return Err(format!("policy_std must be > 0, got {}", self.policy_std));
        }
        if let SkillSampling::TopK { k, temperature } = self.sampling
            && (k == 0 || temperature.is_nan() || temperature <= 0.0)
        {
            return Err(format!(
                "sampling top_k needs k > 0 and temperature > 0, got {k}, {temperature}"
            ));
        }
        Ok(())
    }

    /// Tokens per observation step: `pool_queries` per camera, the task tokens, proprio,
    /// readout.
    fn step_tokens(&self) -> usize {
        self.cameras * self.pool_queries + self.task_tokens + 2
    }
}

/// A batch of observation histories.
#[derive(Debug, Clone)]
pub struct Observation {
    /// `[b, history, cameras, vision_tokens, vision_dim]` frozen backbone tokens.
    pub vision: Tensor,
    /// `[b, text_dim]` instruction embeddings.
    pub text: Tensor,
    /// `[b, history, proprio_dim]` normalised proprioception.
    pub proprio: Tensor,
    /// `[b, history, task_tokens, task_dim]`: the frozen Stage I `(f_vl)_t` of every step
    /// (None when the model has no task tokens).
    pub task: Option<Tensor>,
}

/// A Stage II training batch.
#[derive(Debug, Clone)]
pub struct PolicyBatch {
    pub obs: Observation,
    /// `[b, horizon, action_dim]` normalised actions.
    pub actions: Tensor,
    /// `[b, levels]` u32 skill labels from the frozen encoder (ignored when `use_skills` is off).
    pub labels: Tensor,
}

impl PolicyBatch {
    /// Samples in the batch.
    pub fn samples(&self) -> Result<usize> {
        self.actions.dim(0)
    }

    /// Samples `start..start + len` of the batch.
    pub fn narrow(&self, start: usize, len: usize) -> Result<Self> {
        let o = &self.obs;
        Ok(Self {
            obs: Observation {
                vision: o.vision.narrow(0, start, len)?,
                text: o.text.narrow(0, start, len)?,
                proprio: o.proprio.narrow(0, start, len)?,
                task: o
                    .task
                    .as_ref()
                    .map(|t| t.narrow(0, start, len))
                    .transpose()?,
            },
            actions: self.actions.narrow(0, start, len)?,
            labels: self.labels.narrow(0, start, len)?,
        })
    }

    /// `n` consecutive shards whose sizes differ by at most one (fewer when the batch is
    /// smaller than `n`).
    pub fn shards(&self, n: usize) -> Result<Vec<Self>> {
        let b = self.samples()?;
        let n = n.clamp(1, b.max(1));
        let mut start = 0;
        (0..n)
            .map(|i| {
                let len = b / n + usize::from(i < b % n);
                let shard = self.narrow(start, len);
                start += len;
                shard
            })
            .collect()
    }
}

/// Observation tokens for one transformer.
#[derive(Debug, Clone)]
struct ObsTokens {
    vision_proj: Linear,
    vision_pos: Tensor,
    pool_score: Linear,
    camera: Tensor,
    /// Projection and per-token embedding of the task tokens.
    task: Option<(Linear, Tensor)>,
    proprio: Mlp,
    text: Linear,
    readout: Tensor,
    time: Tensor,
    cfg: Stage2Config,
}

impl ObsTokens {
    fn new(c: &Stage2Config, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            vision_proj: linear(c.vision_dim, c.width, vb.pp("vision_proj"))?,
            vision_pos: param(&vb, (c.cameras, c.vision_tokens, c.width), "vision_pos")?,
            // No bias: a softmax over tokens is invariant to it (it would never get a gradient).
            pool_score: candle_nn::linear_no_bias(c.width, c.pool_queries, vb.pp("pool_score"))?,
            // One embedding per (camera, query) token.
            camera: param(&vb, (c.cameras * c.pool_queries, c.width), "camera")?,
            task: if c.task_tokens > 0 {
                Some((
                    linear(c.task_dim, c.width, vb.pp("task_proj"))?,
                    param(&vb, (c.task_tokens, c.width), "task_embed")?,
                ))
            } else {
                None
            },
            proprio: Mlp::new(c.proprio_dim, c.width, c.width, vb.pp("proprio"))?,
            text: linear(c.text_dim, c.width, vb.pp("text"))?,
            readout: param(&vb, (1, 1, c.width), "readout")?,
            time: param(&vb, (c.history, 1, c.width), "time")?,
            cfg: c.clone(),
        })
    }

    /// `(prefix [b, 1, w], steps [b, history * step_tokens, w])`.
    fn forward(&self, obs: &Observation) -> Result<(Tensor, Tensor)> {
        let c = &self.cfg;
        let (b, l, cams, n, dv) = obs.vision.dims5()?;
        if l != c.history || cams != c.cameras || n != c.vision_tokens || dv != c.vision_dim {
            candle_core::bail!(
                "observation vision is [{b}, {l}, {cams}, {n}, {dv}], the model expects [b, {}, {}, {}, {}]",
                c.history,
                c.cameras,
                c.vision_tokens,
                c.vision_dim
            );
        }
        // Attention pooling per camera: `pool_queries` learned scores per spatial token, each
        // a softmax over the tokens. The position embedding goes in before pooling, so the
        // pooled vector carries the expected position of what the query attends to.
        let q = c.pool_queries;
        let v = self
            .vision_proj
            .forward(&obs.vision.reshape((b * l, cams, n, dv))?)?
            .broadcast_add(&self.vision_pos.unsqueeze(0)?)?
            .reshape((b * l * cams, n, c.width))?;
        let score = candle_nn::ops::softmax(&self.pool_score.forward(&crate::nn::gelu(&v)?)?, 1)?;
        let pooled =
            score
                .transpose(1, 2)?
                .contiguous()?
                .matmul(&v)?
                .reshape((b, l, cams * q, c.width))?;
        let mut cams_tok = pooled.broadcast_add(&self.camera.unsqueeze(0)?.unsqueeze(0)?)?;
        match (&self.task, &obs.task) {
            (None, None) => {}
            (Some((proj, embed)), Some(task)) => {
                let dims = task.dims4()?;
                if dims != (b, l, c.task_tokens, c.task_dim) {
                    candle_core::bail!(
                        "observation task tokens are {dims:?}, the model expects [{b}, {l}, {}, {}]",
                        c.task_tokens,
                        c.task_dim
                    );
                }
                let t = proj
                    .forward(task)?
                    .broadcast_add(&embed.unsqueeze(0)?.unsqueeze(0)?)?;
                cams_tok = Tensor::cat(&[&cams_tok, &t], 2)?;
            }
            (Some(_), None) => {
                candle_core::bail!("the model expects task tokens; the observation has none")
            }
            (None, Some(_)) => {
                candle_core::bail!("the observation has task tokens; the model takes none")
            }
        }
        let proprio = self.proprio.forward(&obs.proprio)?.unsqueeze(2)?;
        let readout = self
            .readout
            .unsqueeze(0)?
            .broadcast_as((b, l, 1, c.width))?;
        let step = Tensor::cat(&[&cams_tok, &proprio, &readout], 2)?;
        let step = step.broadcast_add(&self.time.unsqueeze(0)?)?;
        let steps = step.reshape((b, l * c.step_tokens(), c.width))?;
        let prefix = self.text.forward(&obs.text)?.unsqueeze(1)?;
        Ok((prefix, steps))
    }
}

/// The skill prior.
#[derive(Debug, Clone)]
pub struct SkillPrior {
    obs: ObsTokens,
    ln_in: LayerNorm,
    trunk: Transformer,
    head1: Linear,
    z1_embed: Embedding,
    head2: Mlp,
    cfg: Stage2Config,
}

impl SkillPrior {
    fn new(c: &Stage2Config, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            obs: ObsTokens::new(c, vb.pp("obs"))?,
            ln_in: LayerNorm::new(c.width, vb.pp("ln_in"))?,
            trunk: Transformer::new(
                c.width,
                c.prior_layers,
                c.heads,
                c.dropout,
                true,
                vb.pp("trunk"),
            )?,
            head1: linear(c.width, c.codes, vb.pp("head1"))?,
            z1_embed: embedding(c.codes, c.width, vb.pp("z1_embed"))?,
            head2: Mlp::new(2 * c.width, c.width, c.codes, vb.pp("head2"))?,
            cfg: c.clone(),
        })
    }

    /// The last readout feature `[b, width]`.
    fn feature(&self, obs: &Observation, train: bool) -> Result<Tensor> {
        let (prefix, steps) = self.obs.forward(obs)?;
        let xs = self.ln_in.forward(&Tensor::cat(&[&prefix, &steps], 1)?)?;
        let ys = self.trunk.forward(&xs, train)?;
        let last = ys.dim(1)? - 1;
        ys.narrow(1, last, 1)?.squeeze(1)
    }

    fn logits2(&self, h: &Tensor, z1: &Tensor) -> Result<Tensor> {
        self.head2
            .forward(&Tensor::cat(&[h, &self.z1_embed.forward(z1)?], 1)?)
    }

    /// Level-1 logits `[b, codes]` and level-2 logits given `z1` (`[b]` u32).
    pub fn logits(&self, obs: &Observation, z1: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let h = self.feature(obs, train)?;
        Ok((self.head1.forward(&h)?, self.logits2(&h, z1)?))
    }

    /// Picks skills `[b, 2]` u32 level by level.
    pub fn sample(
        &self,
        obs: &Observation,
        sampling: SkillSampling,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor> {
        Ok(self.pick(obs, sampling, rng)?.codes)
    }

    /// Picks skills level by level, with the prior's probability of each pick.
    pub fn pick(
        &self,
        obs: &Observation,
        sampling: SkillSampling,
        rng: &mut ChaCha8Rng,
    ) -> Result<SkillPick> {
        let h = self.feature(obs, false)?;
        let logits1 = self.head1.forward(&h)?;
        let z1 = pick(&logits1, sampling, rng)?;
        let logits2 = self.logits2(&h, &z1)?;
        let z2 = pick(&logits2, sampling, rng)?;
        let probability = |logits: &Tensor, z: &Tensor| -> Result<Tensor> {
            candle_nn::ops::softmax_last_dim(&logits.to_dtype(DType::F32)?)?
                .gather(&z.unsqueeze(1)?, 1)?
                .squeeze(1)
        };
        Ok(SkillPick {
            probabilities: Tensor::stack(
                &[&probability(&logits1, &z1)?, &probability(&logits2, &z2)?],
                1,
            )?,
            codes: Tensor::stack(&[&z1, &z2], 1)?,
        })
    }

    pub fn config(&self) -> &Stage2Config {
        &self.cfg
    }
}

/// The prior's choice for a batch of observations.
#[derive(Debug, Clone)]
pub struct SkillPick {
    /// Residual-VQ codes `[b, 2]` u32, coarse first.
    pub codes: Tensor,
    /// The prior's probability of each code `[b, 2]` f32 (level 2 given level 1): its softmax
    /// at the pick, before any top-k truncation or temperature, so how sure the prior itself
    /// was whatever the sampling.
    pub probabilities: Tensor,
}

/// Argmax or top-k sampling over `[b, k]` logits -> `[b]` u32.
pub fn pick(logits: &Tensor, sampling: SkillSampling, rng: &mut ChaCha8Rng) -> Result<Tensor> {
    match sampling {
        SkillSampling::Argmax => logits.argmax(D::Minus1),
        SkillSampling::TopK { k, temperature } => {
            let rows: Vec<Vec<f32>> = logits.to_dtype(DType::F32)?.to_vec2()?;
            let picks: Vec<u32> = rows
                .iter()
                .map(|row| sample_top_k(row, k, temperature, rng))
                .collect();
            Tensor::new(picks, logits.device())
        }
    }
}

fn sample_top_k(row: &[f32], k: usize, temperature: f64, rng: &mut ChaCha8Rng) -> u32 {
    let mut order: Vec<usize> = (0..row.len()).collect();
    order.sort_by(|&a, &b| row[b].total_cmp(&row[a]));
    order.truncate(k.max(1));
    let max = f64::from(row[order[0]]);
    let weights: Vec<f64> = order
        .iter()
        .map(|&i| ((f64::from(row[i]) - max) / temperature).exp())
        .collect();
    let total: f64 = weights.iter().sum();
    let mut u = rng.random::<f64>() * total;
    for (&i, w) in order.iter().zip(&weights) {
        if u < *w {
            return i as u32;
        }
        u -= w;
    }
    order[order.len() - 1] as u32
}

/// The low-level policy.
#[derive(Debug, Clone)]
pub struct Policy {
    obs: ObsTokens,
    skill: Option<Linear>,
    ln_in: LayerNorm,
    trunk: Transformer,
    head: Mlp,
    cfg: Stage2Config,
}

impl Policy {
    fn new(c: &Stage2Config, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            obs: ObsTokens::new(c, vb.pp("obs"))?,
            skill: if c.use_skills {
                Some(linear(c.code_dim, c.width, vb.pp("skill"))?)
            } else {
                None
            },
            ln_in: LayerNorm::new(c.width, vb.pp("ln_in"))?,
            trunk: Transformer::new(
                c.width,
                c.policy_layers,
                c.heads,
                c.dropout,
                true,
                vb.pp("trunk"),
            )?,
            head: Mlp::new(
                c.width,
                2 * c.width,
                c.horizon * c.action_dim,
                vb.pp("head"),
            )?,
            cfg: c.clone(),
        })
    }

    /// Mean action chunk `[b, horizon, action_dim]`; `skill` is `[b, code_dim]` (the sum of the
    /// chosen codes), required when the policy uses skills.
    pub fn forward(
        &self,
        obs: &Observation,
        skill: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let (prefix, steps) = self.obs.forward(obs)?;
        let mut parts = vec![prefix];
        match (&self.skill, skill) {
            (Some(proj), Some(z)) => parts.push(proj.forward(&z.detach())?.unsqueeze(1)?),
            (Some(_), None) => candle_core::bail!("this policy is skill-conditioned: pass a skill"),
            (None, _) => {}
        }
        parts.push(steps);
        let xs = self.ln_in.forward(&Tensor::cat(&parts, 1)?)?;
        let ys = self.trunk.forward(&xs, train)?;
        let last = ys.dim(1)? - 1;
        let b = ys.dim(0)?;
        self.head
            .forward(&ys.narrow(1, last, 1)?.squeeze(1)?)?
            .reshape((b, self.cfg.horizon, self.cfg.action_dim))
    }
}

/// VarMap prefixes.
pub mod groups {
    pub const PRIOR: &str = "prior";
    pub const POLICY: &str = "policy";
    /// The frozen Stage I codebooks, copied in so the policy folder is self-contained.
    pub const CODEBOOK: &str = "codebook";
    /// The frozen copy of Stage I's action decoder (`context.*`, `mlp.*`, as in Stage I's
    /// `decoder.*`) and the affine map `scale`, `shift` from its normalised action space into
    /// the policy's.
    pub const DECODER: &str = "skill_decoder";
    /// An image encoder trained with the prior and the policy (the scratch-backbone ablation,
    /// [`super::Stage2Trainer::with_image_encoder`]). Its variables are saved with the
    /// checkpoint; [`super::Stage2::load`] leaves them to the backbone that reads them.
    pub const VISION: &str = "vision";
}

/// Stage I's `D_act`, frozen, with the map between the two action normalisations.
#[derive(Debug, Clone)]
struct SkillDecoder {
    decoder: ActionDecoder,
    /// `[action_dim]`: `a_policy = a_stage1 * scale + shift` per dimension.
    scale: Tensor,
    shift: Tensor,
}

impl SkillDecoder {
    fn new(c: &Stage2Config, vb: VarBuilder<'_>) -> Result<Self> {
        let shape = DecoderShape {
            queries: c.task_tokens,
            width: c.task_dim,
            code_dim: c.code_dim,
            hidden: c.decoder_hidden,
            horizon: c.horizon,
            action_dim: c.action_dim,
        };
        Ok(Self {
            decoder: ActionDecoder::new(shape, vb.clone())?,
            scale: vb.get_with_hints(c.action_dim, "scale", candle_nn::Init::Const(1.0))?,
            shift: vb.get_with_hints(c.action_dim, "shift", candle_nn::Init::Const(0.0))?,
        })
    }

    /// `[b, horizon, action_dim]` in the policy's normalisation, no gradient.
    fn forward(&self, obs: &Observation, skill: &Tensor) -> Result<Tensor> {
        let Some(task) = &obs.task else {
            candle_core::bail!("the skill decoder reads the task tokens; the observation has none")
        };
        let last = task.dim(1)? - 1;
        let now = task.narrow(1, last, 1)?.squeeze(1)?;
        let chunk = self.decoder.forward(&skill.detach(), &now)?;
        Ok(chunk
            .broadcast_mul(&self.scale)?
            .broadcast_add(&self.shift)?
            .detach())
    }
}

/// Loss terms of one Stage II step.
#[derive(Debug, Clone)]
pub struct Stage2Losses {
    pub total: Tensor,
    /// Prior cross-entropy (z1 + z2 | z1); zero without skills.
    pub prior_ce: Tensor,
    /// Policy Gaussian NLL (up to the constant).
    pub policy_nll: Tensor,
    /// Action MSE (for logs).
    pub action_mse: Tensor,
    /// Fraction of samples whose argmax prior skill equals the label (both levels).
    pub prior_accuracy: f32,
}

/// The Stage II models and the frozen codebooks they read skills from.
#[derive(Debug, Clone)]
pub struct Stage2 {
    cfg: Stage2Config,
    prior: Option<SkillPrior>,
    policy: Policy,
    /// `[levels, codes, code_dim]`.
    codebook: Tensor,
    decoder: Option<SkillDecoder>,
}

impl Stage2 {
    pub fn new(c: &Stage2Config, vb: VarBuilder<'_>) -> Result<Self> {
        c.validate()
            .map_err(|e| candle_core::Error::Msg(format!("stage II config: {e}")))?;
        let codebook = vb.pp(groups::CODEBOOK).get_with_hints(
            (c.levels, c.codes, c.code_dim),
            "codes",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )?;
        Ok(Self {
            cfg: c.clone(),
            prior: if c.use_skills {
                Some(SkillPrior::new(c, vb.pp(groups::PRIOR))?)
            } else {
                None
            },
            policy: Policy::new(c, vb.pp(groups::POLICY))?,
            codebook,
            decoder: if c.decoder_hidden > 0 {
                Some(SkillDecoder::new(c, vb.pp(groups::DECODER))?)
            } else {
                None
            },
        })
    }

    pub fn config(&self) -> &Stage2Config {
        &self.cfg
    }

    pub fn prior(&self) -> Option<&SkillPrior> {
        self.prior.as_ref()
    }

    /// Code vector sum for `[b, levels]` indices -> `[b, code_dim]` (no gradient).
    pub fn skill_vector(&self, indices: &Tensor) -> Result<Tensor> {
        let levels = (0..self.cfg.levels)
            .map(|l| self.codebook.get(l))
            .collect::<Result<Vec<_>>>()?;
        crate::rvq::sum_codes(levels, indices)
    }

    /// The policy's mean chunk: the head's output, plus the frozen decoder's chunk for the same
    /// skill when the model has one.
    fn policy_mean(
        &self,
        obs: &Observation,
        skill: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor> {
        let head = self.policy.forward(obs, skill, train)?;
        match (&self.decoder, skill) {
            (Some(d), Some(z)) => head + d.forward(obs, z)?,
            (Some(_), None) => candle_core::bail!("the skill decoder needs a skill"),
            (None, _) => Ok(head),
        }
    }

    /// The frozen decoder's chunk alone for skills `[b, 2]` (None without a decoder): what the
    /// policy head refines.
    pub fn decoder_chunk(&self, obs: &Observation, skills: &Tensor) -> Result<Option<Tensor>> {
        match &self.decoder {
            None => Ok(None),
            Some(d) => d.forward(obs, &self.skill_vector(skills)?).map(Some),
        }
    }

    /// The training loss (eq. 7).
    pub fn losses(
        &self,
        batch: &PolicyBatch,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Stage2Losses> {
        let c = &self.cfg;
        let device = batch.actions.device();
        let zero = Tensor::zeros((), DType::F32, device)?;
        let (prior_ce, skill, accuracy) = match &self.prior {
            None => (zero, None, 0.0),
            Some(prior) => {
                let z1 = batch.labels.narrow(1, 0, 1)?.squeeze(1)?.contiguous()?;
                let z2 = batch.labels.narrow(1, 1, 1)?.squeeze(1)?.contiguous()?;
                let h = prior.feature(&batch.obs, train)?;
                let l1 = prior.head1.forward(&h)?;
                let l2 = prior.logits2(&h, &z1)?;
                let ce = (candle_nn::loss::cross_entropy(&l1, &z1)?
                    + candle_nn::loss::cross_entropy(&l2, &z2)?)?;
                let p1 = l1.argmax(D::Minus1)?;
                let p2 = prior.logits2(&h, &p1)?.argmax(D::Minus1)?;
                let hit =
                    (p1.eq(&z1)?.to_dtype(DType::F32)? * p2.eq(&z2)?.to_dtype(DType::F32)?)?;
                let accuracy = hit.mean_all()?.to_scalar::<f32>()?;
                let indices = match c.skill_source {
                    SkillSource::Encoder => batch.labels.clone(),
                    SkillSource::Prior | SkillSource::PriorPick => {
                        let sampling = match c.skill_source {
                            SkillSource::PriorPick => c.sampling,
                            _ => SkillSampling::TopK {
                                k: c.codes,
                                temperature: 1.0,
                            },
                        };
                        let s1 = pick(&l1.detach(), sampling, rng)?;
                        let s2 = pick(&prior.logits2(&h.detach(), &s1)?.detach(), sampling, rng)?;
                        Tensor::stack(&[&s1, &s2], 1)?
                    }
                };
                (ce, Some(self.skill_vector(&indices)?), accuracy)
            }
        };
        let mean = self.policy_mean(&batch.obs, skill.as_ref(), train)?;
        let action_mse = mse(&mean, &batch.actions)?;
        let policy_nll = (&action_mse * (0.5 / (c.policy_std * c.policy_std)))?;
        let total = (&prior_ce + (&policy_nll * c.alpha)?)?;
        Ok(Stage2Losses {
            total,
            prior_ce,
            policy_nll,
            action_mse,
            prior_accuracy: accuracy,
        })
    }

    /// The prior's pick alone, `[b, 2]` (None for the BC baseline). Execution may call it once per
    /// chunk and reuse the skill in between ([`Stage2::act_with`]).
    pub fn pick_skill(&self, obs: &Observation, rng: &mut ChaCha8Rng) -> Result<Option<Tensor>> {
        match &self.prior {
            None => Ok(None),
            Some(prior) => prior.sample(obs, self.cfg.sampling, rng).map(Some),
        }
    }

    /// The policy's mean chunk for given skills `[b, 2]` (ignored by the BC baseline).
    pub fn act_with(&self, obs: &Observation, skills: Option<&Tensor>) -> Result<Tensor> {
        match (&self.prior, skills) {
            (None, _) => self.policy_mean(obs, None, false),
            (Some(_), Some(z)) => self.policy_mean(obs, Some(&self.skill_vector(z)?), false),
            (Some(_), None) => candle_core::bail!("this policy is skill-conditioned: pass skills"),
        }
    }

    /// Execution: the prior picks a skill, the policy its action chunk. Returns the mean chunk
    /// `[b, horizon, action_dim]` and the prior's pick (None for the BC baseline).
    pub fn act(
        &self,
        obs: &Observation,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, Option<SkillPick>)> {
        match &self.prior {
            None => Ok((self.policy_mean(obs, None, false)?, None)),
            Some(prior) => {
                let pick = prior.pick(obs, self.cfg.sampling, rng)?;
                let skill = self.skill_vector(&pick.codes)?;
                Ok((self.policy_mean(obs, Some(&skill), false)?, Some(pick)))
            }
        }
    }
}

/// Sets the variable `key` of `varmap` to `value` (same shape; converted to f32).
fn set_var(varmap: &candle_nn::VarMap, key: &str, value: &Tensor) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap poisoned".into()))?;
    let var = data
        .get(key)
        .ok_or_else(|| candle_core::Error::Msg(format!("the model has no tensor {key}")))?;
    if var.dims() != value.dims() {
        candle_core::bail!(
            "{key}: shape {:?} does not match the config's {:?}",
            value.dims(),
            var.dims()
        );
    }
    var.set(&value.to_dtype(DType::F32)?.to_device(var.device())?)
}

/// Pixels `[b, l, cams, 3, side * side]` through `encoder` to tokens `[b, l, cams, n, d]`.
fn encode_pixels(encoder: &ImageEncoder, pixels: &Tensor, side: usize) -> Result<Tensor> {
    let (b, l, cams, c, hw) = pixels.dims5()?;
    if c != 3 || hw != side * side {
        candle_core::bail!(
            "the trained image encoder takes pixels [b, l, cams, 3, {}], the batch has [{b}, {l}, {cams}, {c}, {hw}]",
            side * side
        );
    }
    let tokens = encoder(&pixels.reshape((b * l * cams, 3, side, side))?)?;
    let (_, n, d) = tokens.dims3()?;
    tokens.reshape((b, l, cams, n, d))
}

/// Kind tag of Stage II checkpoints.
pub const CHECKPOINT_KIND: &str = "boost-stage2";

/// An image encoder trained with the policy: `[n, 3, s, s]` images in 0..1 to `[n, tokens,
/// dim]` ([`Stage2Trainer::with_image_encoder`]).
pub type ImageEncoder = Box<dyn Fn(&Tensor) -> Result<Tensor> + Send + Sync>;

/// Stage II training: one AdamW over the prior and the policy (disjoint weights), and the
/// image encoder when one is trained with them.
pub struct Stage2Trainer {
    varmap: candle_nn::VarMap,
    model: Stage2,
    group: crate::train::Group,
    optim: crate::train::OptimConfig,
    total_steps: usize,
    step: usize,
    rng: ChaCha8Rng,
    shards: usize,
    seed: u64,
    /// The trained image encoder and its input side.
    images: Option<(ImageEncoder, usize)>,
}

/// A batch's losses, summed over its shards weighted by their share of the batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShardLosses {
    pub total: f32,
    pub prior_ce: f32,
    pub action_mse: f32,
    pub prior_accuracy: f32,
}

/// What one Stage II training step did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stage2Step {
    pub step: usize,
    pub total: f32,
    pub prior_ce: f32,
    pub action_mse: f32,
    pub prior_accuracy: f32,
    pub grad_norm: f64,
    pub lr: f64,
}

impl Stage2Trainer {
    /// `codebook`: the frozen Stage I codebooks `[levels, codes, code_dim]` (ignored without skills).
    pub fn new(
        config: &Stage2Config,
        codebook: Option<&Tensor>,
        optim: &crate::train::OptimConfig,
        total_steps: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let varmap = candle_nn::VarMap::new();
        let model = Stage2::new(
            config,
            crate::init::seeded_builder(&varmap, seed, DType::F32, device),
        )?;
        if let Some(cb) = codebook {
            set_var(&varmap, &format!("{}.codes", groups::CODEBOOK), cb)?;
        } else if config.use_skills {
            candle_core::bail!("a skill-conditioned policy needs the Stage I codebooks");
        }
        let group = crate::train::Group::new(&varmap, &[groups::PRIOR, groups::POLICY], optim)?;
        Ok(Self {
            varmap,
            model,
            group,
            optim: optim.clone(),
            total_steps,
            step: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            shards: 1,
            seed,
            images: None,
        })
    }

    /// Trains an image encoder with the prior and the policy. `build` makes it from a
    /// VarBuilder over the trainer's variables under [`groups::VISION`] (drawn from the
    /// trainer's seed like the rest). Batches then carry pixels in `obs.vision`, `[b, history,
    /// cameras, 3, side * side]` in 0..1, which every step turns into the config's
    /// `vision_tokens x vision_dim` tokens with the encoder, so its weights learn from the
    /// prior's and the policy's losses. The checkpoint [`Self::save`] writes holds the encoder's
    /// variables under `vision.`.
    pub fn with_image_encoder(
        mut self,
        side: usize,
        device: &Device,
        build: impl FnOnce(VarBuilder<'_>) -> Result<ImageEncoder>,
    ) -> Result<Self> {
        let vb = crate::init::seeded_builder(&self.varmap, self.seed, DType::F32, device);
        let encoder = build(vb.pp(groups::VISION))?;
        self.group = crate::train::Group::new(
            &self.varmap,
            &[groups::PRIOR, groups::POLICY, groups::VISION],
            &self.optim,
        )?;
        self.images = Some((encoder, side));
        Ok(self)
    }

    /// Data-parallel steps: every batch is split into `shards` parts whose losses and
    /// gradients are computed at the same time, one thread each, then summed (each part's loss
    /// weighted by its share of the batch, so the step is the full batch's). A step of the
    /// default config does not get faster on a second thread by itself (small ops), but two
    /// shards do when candle runs each op on one thread (`RAYON_NUM_THREADS=1`; otherwise the
    /// shards contend inside every op). With 1 (the default) steps run as one batch. Each
    /// shard draws its own sampled skills and dropout, so runs with different shard counts
    /// differ like runs with different seeds.
    pub fn set_shards(&mut self, shards: usize) {
        self.shards = shards.max(1);
    }

    /// The data-parallel shards of every step ([`Self::set_shards`]).
    pub fn shard_count(&self) -> usize {
        self.shards
    }

    pub fn model(&self) -> &Stage2 {
        &self.model
    }

    /// Copies the frozen Stage I decoder in: `decoder` maps Stage I's `decoder.*` names without
    /// that prefix (`context.weight`, `mlp.fc1.bias`, ...) to their tensors; `scale` and `shift`
    /// (`[action_dim]`) map its normalised actions into the policy's. Every decoder tensor must
    /// be given, with the config's shapes.
    pub fn set_decoder(
        &mut self,
        decoder: &HashMap<String, Tensor>,
        scale: &Tensor,
        shift: &Tensor,
    ) -> Result<()> {
        if self.model.decoder.is_none() {
            candle_core::bail!("this Stage II config has no skill decoder (decoder_hidden = 0)");
        }
        let prefix = format!("{}.", groups::DECODER);
        let names: Vec<String> = {
            let data = self
                .varmap
                .data()
                .lock()
                .map_err(|_| candle_core::Error::Msg("varmap poisoned".into()))?;
            data.keys()
                .filter_map(|k| k.strip_prefix(&prefix).map(str::to_string))
                .collect()
        };
        for name in names {
            let t = match name.as_str() {
                "scale" => scale,
                "shift" => shift,
                n => decoder.get(n).ok_or_else(|| {
                    candle_core::Error::Msg(format!(
                        "the Stage I decoder has no tensor decoder.{n}"
                    ))
                })?,
            };
            set_var(&self.varmap, &format!("{prefix}{name}"), t)?;
        }
        Ok(())
    }

    pub fn varmap(&self) -> &candle_nn::VarMap {
        &self.varmap
    }

    pub fn parameter_count(&self) -> usize {
        crate::train::parameter_count(
            &self.varmap,
            &[groups::PRIOR, groups::POLICY, groups::VISION],
        )
    }

    /// The batch's training losses and the gradients of the trained variables, computed in
    /// [`Self::set_shards`] parts; does not change the weights.
    pub fn gradients(&mut self, batch: &PolicyBatch) -> Result<(GradStore, ShardLosses)> {
        let b = batch.samples()?;
        let shards = batch.shards(self.shards)?;
        let seeds: Vec<u64> = shards.iter().map(|_| self.rng.random()).collect();
        let model = &self.model;
        let images = &self.images;
        let run = |(shard, seed): (&PolicyBatch, u64)| -> Result<(GradStore, ShardLosses)> {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let encoded;
            let shard = match images {
                Some((encoder, side)) => {
                    encoded = PolicyBatch {
                        obs: Observation {
                            vision: encode_pixels(encoder, &shard.obs.vision, *side)?,
                            ..shard.obs.clone()
                        },
                        ..shard.clone()
                    };
                    &encoded
                }
                None => shard,
            };
            let losses = model.losses(shard, true, &mut rng)?;
            let w = shard.samples()? as f64 / b as f64;
            let grads = (&losses.total * w)?.backward()?;
            let scalars = ShardLosses {
                total: crate::nn::scalar(&losses.total)? * w as f32,
                prior_ce: crate::nn::scalar(&losses.prior_ce)? * w as f32,
                action_mse: crate::nn::scalar(&losses.action_mse)? * w as f32,
                prior_accuracy: losses.prior_accuracy * w as f32,
            };
            Ok((grads, scalars))
        };
        // One thread per shard, the first on this one.
        let work: Vec<(&PolicyBatch, u64)> = shards.iter().zip(seeds).collect();
        let mut parts = crate::threads::map_on_threads(&work, work.len(), |&w| run(w))
            .into_iter()
            .collect::<Result<Vec<_>>>()?;
        let (mut grads, mut sum) = parts.remove(0);
        for (other, losses) in parts {
            for var in &self.group.vars {
                let Some(g) = other.get(var.as_tensor()) else {
                    continue;
                };
                let merged = match grads.remove(var.as_tensor()) {
                    Some(mine) => (mine + g)?,
                    None => g.clone(),
                };
                grads.insert(var.as_tensor(), merged);
            }
            sum.total += losses.total;
            sum.prior_ce += losses.prior_ce;
            sum.action_mse += losses.action_mse;
            sum.prior_accuracy += losses.prior_accuracy;
        }
        Ok((grads, sum))
    }

    pub fn step(&mut self, batch: &PolicyBatch) -> Result<Stage2Step> {
        let (mut grads, losses) = self.gradients(batch)?;
        let lr = self.optim.lr_at(self.step, self.total_steps);
        let grad_norm = self.group.step(&mut grads, lr, self.optim.clip_norm)?;
        let report = Stage2Step {
            step: self.step,
            total: losses.total,
            prior_ce: losses.prior_ce,
            action_mse: losses.action_mse,
            prior_accuracy: losses.prior_accuracy,
            grad_norm,
            lr,
        };
        self.step += 1;
        Ok(report)
    }

    pub fn save(
        &self,
        dir: &std::path::Path,
    ) -> std::result::Result<(), crate::checkpoint::CheckpointError> {
        crate::checkpoint::save(dir, CHECKPOINT_KIND, &self.model.cfg, &self.varmap)
    }

    /// Fine-tuning: every variable takes its value in the Stage II checkpoint `dir`, which must
    /// have been trained with this trainer's config (a differing field is named). The step
    /// count, the learning-rate schedule and the optimiser's moments start afresh.
    pub fn init_from(
        &mut self,
        dir: &std::path::Path,
        device: &Device,
    ) -> std::result::Result<(), crate::checkpoint::CheckpointError> {
        use crate::checkpoint::CheckpointError;
        let mut theirs: Stage2Config = crate::checkpoint::load_config(dir, CHECKPOINT_KIND)?;
        // Where the policy's training skill comes from shapes no weight: fine-tuning may change it.
        theirs.skill_source = self.model.cfg.skill_source;
        if theirs != self.model.cfg {
            let (a, b) = (
                serde_json::to_value(&theirs).unwrap_or_default(),
                serde_json::to_value(&self.model.cfg).unwrap_or_default(),
            );
            let differ: Vec<String> = a
                .as_object()
                .into_iter()
                .flatten()
                .filter(|(k, v)| b.get(k.as_str()) != Some(v))
                .map(|(k, v)| format!("{k} = {v} (here {})", b.get(k.as_str()).unwrap_or_default()))
                .collect();
            return Err(CheckpointError::Config {
                path: dir.join("config.json"),
                message: format!(
                    "trained with another Stage II config: {}",
                    differ.join(", ")
                ),
            });
        }
        let tensors = crate::checkpoint::load_weights(dir, &self.varmap, device)?;
        crate::checkpoint::fill_varmap(&self.varmap, &tensors).map_err(|source| {
            CheckpointError::Candle {
                path: dir.into(),
                source,
            }
        })
    }
}

impl Stage2 {
    /// Loads a Stage II checkpoint for inference.
    pub fn load(
        dir: &std::path::Path,
        device: &Device,
    ) -> std::result::Result<Self, crate::checkpoint::CheckpointError> {
        Self::load_with_vision(dir, device).map(|(model, _)| model)
    }

    /// [`Self::load`], also giving the checkpoint's `vision.*` tensors (a trained image
    /// encoder's, [`Stage2Trainer::with_image_encoder`]; empty for a frozen backbone), so the
    /// file is read once.
    pub fn load_with_vision(
        dir: &std::path::Path,
        device: &Device,
    ) -> std::result::Result<(Self, HashMap<String, Tensor>), crate::checkpoint::CheckpointError>
    {
        use crate::checkpoint::CheckpointError;
        let candle = |source| CheckpointError::Candle {
            path: dir.into(),
            source,
        };
        let config: Stage2Config = crate::checkpoint::load_config(dir, CHECKPOINT_KIND)?;
        let expected = candle_nn::VarMap::new();
        Stage2::new(
            &config,
            VarBuilder::from_varmap(&expected, DType::F32, device),
        )
        .map_err(candle)?;
        let tensors =
            crate::checkpoint::load_weights_skipping(dir, &expected, &[groups::VISION], device)?;
        let prefix = format!("{}.", groups::VISION);
        let (vision, tensors): (HashMap<_, _>, HashMap<_, _>) = tensors
            .into_iter()
            .partition(|(name, _)| name.starts_with(&prefix));
        let model = Stage2::new(
            &config,
            crate::checkpoint::inference_builder(tensors, device),
        )
        .map_err(candle)?;
        Ok((model, vision))
    }
}

/// The Stage I codebooks as one `[levels, codes, code_dim]` tensor, for [`Stage2Trainer::new`].
pub fn codebooks(rvq: &crate::rvq::ResidualVq) -> Result<Tensor> {
    let levels: Vec<Tensor> = (0..rvq.config().levels)
        .map(|l| rvq.codebook(l).detach())
        .collect();
    Tensor::stack(&levels, 0)
}

impl std::fmt::Debug for Stage2Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stage2Trainer")
            .field("step", &self.step)
            .field("total_steps", &self.total_steps)
            .finish_non_exhaustive()
    }
}
