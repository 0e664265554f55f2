//! Stage I: the cross-modal VQ-VAE skill encoder (paper Sec. III-B).
//!
//! Two pathways share one residual codebook and one action decoder:
//!
//! - visuo-linguistic, the skill encoder `q_phi = E_trans(E_task(I_t, I_{t+H}, l))`: frozen
//!   backbone patch tokens of both frames and the instruction embedding, fused by
//!   temperature-scaled cross-attention (eq. 3), then a transformer over the two frames' fused
//!   tokens;
//! - action, `E_act(a_{t:t+H})`.
//!
//! `D_act(z, (f_vl)_t)` reconstructs the action chunk from the quantised skill and the current
//! frame's task-aware feature. Training alternates the pathways (see [`Pathway`] and
//! docs/MODELS.md); Stage II labels come from the visuo-linguistic pathway alone
//! ([`SkillEncoder::labels`]).

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use serde::{Deserialize, Serialize};

use crate::nn::{LayerNorm, Mlp, Transformer, l2_normalize, mse, param};
use crate::rvq::{Quantized, ResidualVq, RvqConfig};

/// Loss weights of the pretraining objective (paper: 3, 1, 0.5) and the commitment weight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage1Weights {
    pub recon_vl: f64,
    pub recon_act: f64,
    pub align: f64,
    pub commitment: f64,
}

impl Default for Stage1Weights {
    fn default() -> Self {
        Self {
            recon_vl: 3.0,
            recon_act: 1.0,
            align: 0.5,
            commitment: 0.25,
        }
    }
}

/// Stage I model shape and loss settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage1Config {
    /// Width of the frozen backbone's visual tokens.
    pub vision_dim: usize,
    /// Visual tokens per frame (all cameras of the frame concatenated).
    pub vision_tokens: usize,
    /// Width of the frozen text encoder's instruction embedding.
    pub text_dim: usize,
    /// Action width (one step).
    pub action_dim: usize,
    /// Skill horizon H: the chunk `a_{t:t+H}` and the future frame `I_{t+H}`.
    pub horizon: usize,
    /// Model width.
    pub width: usize,
    /// Instruction queries of the cross-attention: fused tokens per frame.
    pub queries: usize,
    pub heads: usize,
    /// Layers of `E_trans`.
    pub layers: usize,
    /// Hidden width of `E_act` and `D_act`.
    pub hidden: usize,
    pub dropout: f32,
    /// Initial cross-attention temperature tau.
    pub tau_init: f64,
    pub rvq: RvqConfig,
    pub weights: Stage1Weights,
}

impl Stage1Config {
    /// The default for the embedded backbones (EfficientNet-Lite0 tokens + MiniLM) and the
    /// fiveshot action space; `vision_*`/`text_dim` come from the backbone.
    pub fn new(
        vision_dim: usize,
        vision_tokens: usize,
        text_dim: usize,
        action_dim: usize,
    ) -> Self {
        Self {
            vision_dim,
            vision_tokens,
            text_dim,
            action_dim,
            horizon: 10,
            width: 128,
            queries: 4,
            heads: 4,
            layers: 2,
            hidden: 256,
            dropout: 0.1,
            tau_init: 0.07,
            rvq: RvqConfig {
                dim: 64,
                ..RvqConfig::default()
            },
            weights: Stage1Weights::default(),
        }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("vision_dim", self.vision_dim),
            ("vision_tokens", self.vision_tokens),
            ("text_dim", self.text_dim),
            ("action_dim", self.action_dim),
            ("horizon", self.horizon),
            ("width", self.width),
            ("queries", self.queries),
            ("heads", self.heads),
            ("hidden", self.hidden),
            ("rvq.dim", self.rvq.dim),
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
        if self.tau_init.is_nan() || self.tau_init <= 0.0 {
            return Err(format!("tau_init must be > 0, got {}", self.tau_init));
        }
        Ok(())
    }
}

/// One Stage I training batch.
#[derive(Debug, Clone)]
pub struct SkillBatch {
    /// `[b, vision_tokens, vision_dim]` tokens of `I_t`.
    pub vision_now: Tensor,
    /// `[b, vision_tokens, vision_dim]` tokens of `I_{t+H}`.
    pub vision_future: Tensor,
    /// `[b, text_dim]` instruction embeddings.
    pub text: Tensor,
    /// `[b, horizon, action_dim]` normalised actions `a_{t:t+H}`.
    pub actions: Tensor,
}

/// Which pathway a training step optimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pathway {
    /// `E_task`, `E_trans` (and `D_act`): `3 |a - a_vl|^2 + 0.5 |f_vl - sg(f_act)|^2`.
    VisuoLinguistic,
    /// `E_act` (and `D_act`): `1 |a - a_act|^2 + 0.5 |f_act - sg(f_vl)|^2`.
    Action,
}

/// The task-aware encoder `E_task` (eq. 3).
#[derive(Debug, Clone)]
pub struct TaskAwareEncoder {
    vision_proj: Linear,
    text_proj: Linear,
    pos: Tensor,
    log_tau: Tensor,
    queries: usize,
    width: usize,
}

impl TaskAwareEncoder {
    fn new(c: &Stage1Config, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            vision_proj: linear(c.vision_dim, c.width, vb.pp("vision_proj"))?,
            text_proj: linear(c.text_dim, c.queries * c.width, vb.pp("text_proj"))?,
            pos: param(&vb, (c.vision_tokens, c.width), "pos")?,
            log_tau: vb.get_with_hints(1, "log_tau", candle_nn::Init::Const(c.tau_init.ln()))?,
            queries: c.queries,
            width: c.width,
        })
    }

    /// `f_vl = softmax(f_l f_v^T / tau) (f_v + PE)`: `[b, queries, width]`, and the attention
    /// map `[b, queries, vision_tokens]` (which visual tokens the instruction picked).
    pub fn forward(&self, vision: &Tensor, text: &Tensor) -> Result<(Tensor, Tensor)> {
        let b = text.dim(0)?;
        let f_v = l2_normalize(&self.vision_proj.forward(vision)?)?;
        let f_l = l2_normalize(&self.text_proj.forward(text)?.reshape((
            b,
            self.queries,
            self.width,
        ))?)?;
        let tau = self.log_tau.exp()?;
        let logits = f_l.matmul(&f_v.t()?)?.broadcast_div(&tau)?;
        let attn = candle_nn::ops::softmax(&logits, D::Minus1)?;
        let fused = attn.matmul(&f_v.broadcast_add(&self.pos)?)?;
        Ok((fused, attn))
    }

    /// The learned temperature tau.
    pub fn tau(&self) -> Result<f32> {
        self.log_tau
            .exp()?
            .flatten_all()?
            .to_vec1::<f32>()
            .map(|v| v[0])
    }
}

/// `E_trans`: a transformer over `[cls, (f_vl)_t, (f_vl)_{t+H}]`.
#[derive(Debug, Clone)]
struct TemporalEncoder {
    cls: Tensor,
    frame: Tensor,
    ln_in: LayerNorm,
    transformer: Transformer,
    out: Linear,
}

impl TemporalEncoder {
    fn new(c: &Stage1Config, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            cls: param(&vb, (1, 1, c.width), "cls")?,
            frame: param(&vb, (2, 1, c.width), "frame")?,
            ln_in: LayerNorm::new(c.width, vb.pp("ln_in"))?,
            transformer: Transformer::new(
                c.width,
                c.layers,
                c.heads,
                c.dropout,
                false,
                vb.pp("transformer"),
            )?,
            out: linear(c.width, c.rvq.dim, vb.pp("out"))?,
        })
    }

    fn forward(&self, now: &Tensor, future: &Tensor, train: bool) -> Result<Tensor> {
        let b = now.dim(0)?;
        let now = now.broadcast_add(&self.frame.get(0)?)?;
        let future = future.broadcast_add(&self.frame.get(1)?)?;
        let cls = self.cls.broadcast_as((b, 1, self.cls.dim(2)?))?;
        let xs = self
            .ln_in
            .forward(&Tensor::cat(&[&cls, &now, &future], 1)?)?;
        let ys = self.transformer.forward(&xs, train)?;
        self.out.forward(&ys.narrow(1, 0, 1)?.squeeze(1)?)
    }
}

/// `D_act(z, (f_vl)_t)`. Stage II may carry a frozen copy (`Stage2Config::decoder_hidden`).
#[derive(Debug, Clone)]
pub struct ActionDecoder {
    context: Linear,
    mlp: Mlp,
    horizon: usize,
    action_dim: usize,
}

/// The shape of an [`ActionDecoder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecoderShape {
    /// Task-aware queries in `(f_vl)_t` and their width.
    pub queries: usize,
    pub width: usize,
    pub code_dim: usize,
    pub hidden: usize,
    pub horizon: usize,
    pub action_dim: usize,
}

impl Stage1Config {
    pub fn decoder_shape(&self) -> DecoderShape {
        DecoderShape {
            queries: self.queries,
            width: self.width,
            code_dim: self.rvq.dim,
            hidden: self.hidden,
            horizon: self.horizon,
            action_dim: self.action_dim,
        }
    }
}

impl ActionDecoder {
    pub fn new(s: DecoderShape, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            context: linear(s.queries * s.width, s.width, vb.pp("context"))?,
            mlp: Mlp::new(
                s.code_dim + s.width,
                s.hidden,
                s.horizon * s.action_dim,
                vb.pp("mlp"),
            )?,
            horizon: s.horizon,
            action_dim: s.action_dim,
        })
    }

    /// `[b, code_dim]` skill and `[b, queries, width]` context -> `[b, horizon, action_dim]`.
    pub fn forward(&self, z: &Tensor, f_vl_now: &Tensor) -> Result<Tensor> {
        let b = z.dim(0)?;
        let ctx = crate::nn::gelu(&self.context.forward(&f_vl_now.flatten_from(1)?)?)?;
        self.mlp
            .forward(&Tensor::cat(&[z, &ctx], 1)?)?
            .reshape((b, self.horizon, self.action_dim))
    }
}

/// Loss terms of one Stage I step (`total` is what the step optimises).
#[derive(Debug, Clone)]
pub struct Stage1Losses {
    pub pathway: Pathway,
    pub total: Tensor,
    /// Reconstruction MSE of the optimised pathway.
    pub recon: Tensor,
    pub align: Tensor,
    pub commitment: Tensor,
    /// The quantisation of the optimised pathway (for the EMA codebook update).
    pub quantized: Quantized,
}

/// The Stage I model.
#[derive(Debug, Clone)]
pub struct SkillEncoder {
    config: Stage1Config,
    task: TaskAwareEncoder,
    trans: TemporalEncoder,
    act: Mlp,
    decoder: ActionDecoder,
    rvq: ResidualVq,
}

/// VarMap prefixes of the parameter groups.
pub mod groups {
    pub const TASK: &str = "task";
    pub const TRANS: &str = "trans";
    pub const ACT: &str = "act";
    pub const DECODER: &str = "decoder";
    pub const RVQ: &str = "rvq";
}

impl SkillEncoder {
    pub fn new(config: &Stage1Config, vb: VarBuilder<'_>) -> Result<Self> {
        config
            .validate()
            .map_err(|e| candle_core::Error::Msg(format!("stage I config: {e}")))?;
        let c = config;
        Ok(Self {
            config: c.clone(),
            task: TaskAwareEncoder::new(c, vb.pp(groups::TASK))?,
            trans: TemporalEncoder::new(c, vb.pp(groups::TRANS))?,
            act: Mlp::new(
                c.horizon * c.action_dim,
                c.hidden,
                c.rvq.dim,
                vb.pp(groups::ACT),
            )?,
            decoder: ActionDecoder::new(c.decoder_shape(), vb.pp(groups::DECODER))?,
            rvq: ResidualVq::new(&c.rvq, vb.pp(groups::RVQ))?,
        })
    }

    pub fn config(&self) -> &Stage1Config {
        &self.config
    }

    pub fn rvq(&self) -> &ResidualVq {
        &self.rvq
    }

    pub fn task_encoder(&self) -> &TaskAwareEncoder {
        &self.task
    }

    /// `f_enc,vl` `[b, code_dim]` and `(f_vl)_t` `[b, queries, width]`.
    pub fn encode_vl(
        &self,
        now: &Tensor,
        future: &Tensor,
        text: &Tensor,
        train: bool,
    ) -> Result<(Tensor, Tensor)> {
        let (f_now, _) = self.task.forward(now, text)?;
        let (f_future, _) = self.task.forward(future, text)?;
        Ok((self.trans.forward(&f_now, &f_future, train)?, f_now))
    }

    /// `f_enc,act` `[b, code_dim]` from `[b, horizon, action_dim]`.
    pub fn encode_act(&self, actions: &Tensor) -> Result<Tensor> {
        self.act.forward(&actions.flatten_from(1)?)
    }

    /// `D_act`: `[b, code_dim]` skill and `[b, queries, width]` context -> `[b, horizon, action_dim]`.
    pub fn decode(&self, z: &Tensor, f_vl_now: &Tensor) -> Result<Tensor> {
        self.decoder.forward(z, f_vl_now)
    }

    /// Skill labels for Stage II from the visuo-linguistic pathway alone: `[b, levels]` u32.
    pub fn labels(&self, now: &Tensor, future: &Tensor, text: &Tensor) -> Result<Tensor> {
        let (f_vl, _) = self.encode_vl(now, future, text, false)?;
        Ok(self.rvq.forward(&f_vl)?.indices)
    }

    /// Reconstruction of `a_{t:t+H}` through either pathway (evaluation).
    pub fn reconstruct(&self, batch: &SkillBatch, pathway: Pathway) -> Result<Tensor> {
        let (f_vl, f_now) =
            self.encode_vl(&batch.vision_now, &batch.vision_future, &batch.text, false)?;
        let f = match pathway {
            Pathway::VisuoLinguistic => f_vl,
            Pathway::Action => self.encode_act(&batch.actions)?,
        };
        self.decode(&self.rvq.forward(&f)?.quantized, &f_now)
    }

    /// The loss of one alternating step.
    pub fn losses(
        &self,
        batch: &SkillBatch,
        pathway: Pathway,
        train: bool,
    ) -> Result<Stage1Losses> {
        let w = &self.config.weights;
        let (f_vl, f_now) =
            self.encode_vl(&batch.vision_now, &batch.vision_future, &batch.text, train)?;
        let f_act = self.encode_act(&batch.actions)?;
        let (f, target, ctx, weight) = match pathway {
            Pathway::VisuoLinguistic => (f_vl, f_act.detach(), f_now, w.recon_vl),
            Pathway::Action => (f_act, f_vl.detach(), f_now.detach(), w.recon_act),
        };
        let quantized = self.rvq.forward(&f)?;
        let recon = mse(&self.decode(&quantized.quantized, &ctx)?, &batch.actions)?;
        let align = mse(&f, &target)?;
        let commitment = quantized.commitment.clone();
        let total = (((&recon * weight)? + (&align * w.align)?)? + (&commitment * w.commitment)?)?;
        Ok(Stage1Losses {
            pathway,
            total,
            recon,
            align,
            commitment,
            quantized,
        })
    }
}

/// What one Stage I training step did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stage1Step {
    pub step: usize,
    pub pathway: Pathway,
    pub total: f32,
    pub recon: f32,
    pub align: f32,
    pub commitment: f32,
    pub grad_norm: f64,
    pub lr: f64,
    pub codebook: Vec<crate::rvq::LevelStats>,
}

/// Kind tag of Stage I checkpoints.
pub const CHECKPOINT_KIND: &str = "boost-stage1";

/// Stage I training: alternating pathway steps, one AdamW per parameter group (the
/// visuo-linguistic encoders, the action encoder, the shared decoder), EMA codebooks.
pub struct Stage1Trainer {
    varmap: candle_nn::VarMap,
    model: SkillEncoder,
    vl: crate::train::Group,
    act: crate::train::Group,
    decoder: crate::train::Group,
    rvq: crate::rvq::RvqTrainer,
    optim: crate::train::OptimConfig,
    total_steps: usize,
    step: usize,
}

impl Stage1Trainer {
    pub fn new(
        config: &Stage1Config,
        optim: &crate::train::OptimConfig,
        total_steps: usize,
        seed: u64,
        device: &candle_core::Device,
    ) -> Result<Self> {
        let varmap = candle_nn::VarMap::new();
        let vb = crate::init::seeded_builder(&varmap, seed, candle_core::DType::F32, device);
        let model = SkillEncoder::new(config, vb)?;
        Self::from_parts(varmap, model, optim, total_steps, seed, 0)
    }

    fn from_parts(
        varmap: candle_nn::VarMap,
        model: SkillEncoder,
        optim: &crate::train::OptimConfig,
        total_steps: usize,
        seed: u64,
        step: usize,
    ) -> Result<Self> {
        use crate::train::Group;
        Ok(Self {
            vl: Group::new(&varmap, &[groups::TASK, groups::TRANS], optim)?,
            act: Group::new(&varmap, &[groups::ACT], optim)?,
            decoder: Group::new(&varmap, &[groups::DECODER], optim)?,
            rvq: crate::rvq::RvqTrainer::new(&varmap, groups::RVQ, &model.config.rvq, seed)?,
            varmap,
            model,
            optim: optim.clone(),
            total_steps,
            step,
        })
    }

    /// Resumes from a checkpoint folder written by [`Stage1Trainer::save`] (weights, codebooks and
    /// the step counter; AdamW moments restart, as candle cannot save them).
    pub fn resume(
        dir: &std::path::Path,
        optim: &crate::train::OptimConfig,
        total_steps: usize,
        seed: u64,
        device: &candle_core::Device,
    ) -> std::result::Result<Self, crate::checkpoint::CheckpointError> {
        use crate::checkpoint::CheckpointError;
        let candle = |source| CheckpointError::Candle {
            path: dir.into(),
            source,
        };
        let config: Stage1Config = crate::checkpoint::load_config(dir, CHECKPOINT_KIND)?;
        let varmap = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device);
        let model = SkillEncoder::new(&config, vb).map_err(candle)?;
        let tensors = crate::checkpoint::load_weights(dir, &varmap, device)?;
        crate::checkpoint::fill_varmap(&varmap, &tensors).map_err(candle)?;
        let step = read_step(dir);
        Self::from_parts(varmap, model, optim, total_steps, seed, step).map_err(candle)
    }

    pub fn model(&self) -> &SkillEncoder {
        &self.model
    }

    pub fn varmap(&self) -> &candle_nn::VarMap {
        &self.varmap
    }

    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// Trainable parameters (codebooks and EMA state excluded).
    pub fn parameter_count(&self) -> usize {
        crate::train::parameter_count(
            &self.varmap,
            &[groups::TASK, groups::TRANS, groups::ACT, groups::DECODER],
        )
    }

    /// One step: even steps optimise the visuo-linguistic pathway, odd steps the action pathway;
    /// the decoder learns in both. The first step seeds the codebooks from both pathways'
    /// encodings of the batch.
    pub fn step(&mut self, batch: &SkillBatch) -> Result<Stage1Step> {
        if self.step == 0 {
            let (f_vl, _) = self.model.encode_vl(
                &batch.vision_now,
                &batch.vision_future,
                &batch.text,
                false,
            )?;
            let f_act = self.model.encode_act(&batch.actions)?;
            let both = Tensor::cat(&[f_vl.detach(), f_act.detach()], 0)?;
            self.rvq.init_from(&self.model.rvq, &both)?;
        }
        let pathway = if self.step.is_multiple_of(2) {
            Pathway::VisuoLinguistic
        } else {
            Pathway::Action
        };
        let losses = self.model.losses(batch, pathway, true)?;
        let mut grads = losses.total.backward()?;
        let lr = self.optim.lr_at(self.step, self.total_steps);
        let clip = self.optim.clip_norm;
        let grad_norm = match pathway {
            Pathway::VisuoLinguistic => self.vl.step(&mut grads, lr, clip)?,
            Pathway::Action => self.act.step(&mut grads, lr, clip)?,
        };
        self.decoder.step(&mut grads, lr, clip)?;
        let codebook = self.rvq.update(&losses.quantized)?;
        let report = Stage1Step {
            step: self.step,
            pathway,
            total: crate::nn::scalar(&losses.total)?,
            recon: crate::nn::scalar(&losses.recon)?,
            align: crate::nn::scalar(&losses.align)?,
            commitment: crate::nn::scalar(&losses.commitment)?,
            grad_norm,
            lr,
            codebook,
        };
        self.step += 1;
        Ok(report)
    }

    /// Writes a checkpoint (config, weights incl. codebooks, step counter) into `dir`.
    pub fn save(
        &self,
        dir: &std::path::Path,
    ) -> std::result::Result<(), crate::checkpoint::CheckpointError> {
        crate::checkpoint::save(dir, CHECKPOINT_KIND, &self.model.config, &self.varmap)?;
        let state = serde_json::json!({ "step": self.step });
        crate::checkpoint::write_atomic(&dir.join(TRAINER_STATE_FILE), state.to_string().as_bytes())
    }
}

/// Training progress beside a checkpoint (for `--resume`).
pub const TRAINER_STATE_FILE: &str = "trainer.json";

fn read_step(dir: &std::path::Path) -> usize {
    std::fs::read_to_string(dir.join(TRAINER_STATE_FILE))
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .and_then(|v| v.get("step").and_then(serde_json::Value::as_u64))
        .map_or(0, |s| s as usize)
}

impl SkillEncoder {
    /// Loads a Stage I checkpoint for inference (plain tensors, no autograd).
    pub fn load(
        dir: &std::path::Path,
        device: &candle_core::Device,
    ) -> std::result::Result<Self, crate::checkpoint::CheckpointError> {
        use crate::checkpoint::CheckpointError;
        let candle = |source| CheckpointError::Candle {
            path: dir.into(),
            source,
        };
        let config: Stage1Config = crate::checkpoint::load_config(dir, CHECKPOINT_KIND)?;
        let expected = candle_nn::VarMap::new();
        SkillEncoder::new(
            &config,
            VarBuilder::from_varmap(&expected, candle_core::DType::F32, device),
        )
        .map_err(candle)?;
        let tensors = crate::checkpoint::load_weights(dir, &expected, device)?;
        SkillEncoder::new(
            &config,
            crate::checkpoint::inference_builder(tensors, device),
        )
        .map_err(candle)
    }
}

impl std::fmt::Debug for Stage1Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Stage1Trainer")
            .field("step", &self.step)
            .field("total_steps", &self.total_steps)
            .finish_non_exhaustive()
    }
}
