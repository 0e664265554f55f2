//! Training batches from encoded episodes.
//!
//! - Stage I sample `(episode, k)`: tokens of both cameras at `k` and at `k + H` (the future frame
//!   `I_{t+H}`), the instruction embedding, and the normalised chunk `a_{k:k+H}`; only samples
//!   whose whole chunk lies inside the episode.
//! - Stage II sample `(episode, k)`: an observation history of `L` steps ending at `k` (the first
//!   step repeated before the episode starts), the chunk at `k` (steps past the end repeat the
//!   last target: "hold"), and the frozen Stage I encoder's skill label for `(k, k + H)`, the
//!   future index clamped to the episode's last sample.

use std::collections::HashMap;

use candle_core::{Device, Result, Tensor};
use fiveshot_models::norm::Normalizer;
use fiveshot_models::stage1::{SkillBatch, SkillEncoder};
use fiveshot_models::stage2::{Observation, PolicyBatch};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::features::EpisodeFeatures;

/// Floor of every normalisation standard deviation, in robot units (m, rad, rot6d components,
/// m of gripper opening). Five demonstrations leave some dimensions nearly constant (the
/// UR3's wrist 2 joint varied by 1e-4 rad over five pick-and-place demos; two rotation-offset
/// dimensions by 5e-3 rad): z-scored with their own spread, the small deviations of closed-loop
/// execution became inputs tens of sigmas out, and the rare rotations in the demos made the
/// training loss jump tenfold between batches.
pub const MIN_STD: f64 = 0.01;

/// Encoded episodes and their instructions' embeddings.
#[derive(Debug)]
pub struct Corpus {
    pub episodes: Vec<EpisodeFeatures>,
    /// Instruction -> sentence embedding.
    pub text: HashMap<String, Vec<f32>>,
}

impl Corpus {
    fn text_for(&self, e: usize, device: &Device) -> Result<Tensor> {
        let instruction = &self.episodes[e].instruction;
        let v = self.text.get(instruction).ok_or_else(|| {
            candle_core::Error::Msg(format!("no embedding for instruction {instruction:?}"))
        })?;
        Tensor::new(v.as_slice(), device)
    }

    /// Tokens of both cameras at sample `k` flattened to `[2 * tokens, dim]`.
    fn frame(&self, e: usize, k: usize) -> Result<Tensor> {
        self.episodes[e]
            .vision
            .get(k)?
            .flatten(0, 1)?
            .to_dtype(candle_core::DType::F32)
    }

    /// Rewrites every episode's action chunks, encoded in the base frame, in `frame` (once:
    /// the corpus does not remember which frame its chunks are in).
    pub fn express_actions(&mut self, frame: crate::actions::ActionFrame) {
        for e in &mut self.episodes {
            crate::features::express_actions(&mut e.actions, &e.tcp, frame);
        }
    }

    /// Normalisation statistics of every action step and proprio vector, each standard deviation
    /// at least [`MIN_STD`].
    pub fn fit_normalizers(&self) -> std::result::Result<(Normalizer, Normalizer), String> {
        let actions = fit_action_normalizer(
            self.episodes
                .iter()
                .map(|e| (e.actions.as_slice(), e.action_valid.as_slice())),
        )?;
        let proprio = Normalizer::fit(
            self.episodes
                .iter()
                .flat_map(|e| e.proprio.iter().map(|p| p.as_slice())),
        )?
        .with_min_std(MIN_STD);
        Ok((actions, proprio))
    }
}

/// Normalisation statistics of every valid step of every chunk of `episodes` (each a list of
/// per-sample chunks and their steps' validity), each standard deviation at least [`MIN_STD`].
/// Padding steps (past the episode's end) are left out: they repeat a hold target and would
/// pull the statistics toward "stay". Stage I's are saved with its checkpoint
/// ([`crate::adapt::SKILL_ACTIONS_FILE`]): its decoder speaks in them.
pub fn fit_action_normalizer<'a>(
    episodes: impl IntoIterator<
        Item = (
            &'a [Vec<[f64; crate::actions::ACTION_DIM]>],
            &'a [Vec<bool>],
        ),
    >,
) -> std::result::Result<Normalizer, String> {
    Ok(
        Normalizer::fit(episodes.into_iter().flat_map(|(chunks, valid)| {
            chunks.iter().zip(valid).flat_map(|(chunk, ok)| {
                chunk
                    .iter()
                    .zip(ok)
                    .filter(|(_, ok)| **ok)
                    .map(|(a, _)| a.as_slice())
            })
        }))?
        .with_min_std(MIN_STD),
    )
}

fn chunk_tensor(
    chunk: &[[f64; crate::actions::ACTION_DIM]],
    norm: &Normalizer,
    device: &Device,
) -> Result<Tensor> {
    let flat: Vec<f32> = chunk.iter().flat_map(|a| norm.normalize(a)).collect();
    Tensor::from_vec(flat, (chunk.len(), crate::actions::ACTION_DIM), device)
}

/// Stage I batches.
#[derive(Debug)]
pub struct Stage1Sampler<'a> {
    corpus: &'a Corpus,
    index: Vec<(usize, usize)>,
    horizon: usize,
    actions: Normalizer,
}

impl<'a> Stage1Sampler<'a> {
    pub fn new(corpus: &'a Corpus, horizon: usize, actions: Normalizer) -> Self {
        let mut index = Vec::new();
        for (e, ep) in corpus.episodes.iter().enumerate() {
            // The future frame is `horizon` reader steps on: fewer kept samples when the
            // episode was subsampled (a stride that does not divide the horizon keeps none).
            if !horizon.is_multiple_of(ep.sample_stride) {
                continue;
            }
            let ahead = horizon / ep.sample_stride;
            for k in 0..ep.len() {
                if k + ahead < ep.len()
                    && ep.action_valid[k].iter().all(|v| *v)
                    && ep.actions[k].len() == horizon
                {
                    index.push((e, k));
                }
            }
        }
        Self {
            corpus,
            index,
            horizon,
            actions,
        }
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Sample `i`'s (episode, step) in the corpus.
    pub fn sample(&self, i: usize) -> (usize, usize) {
        self.index[i]
    }

    /// The samples `picks` (indices into this sampler) as one batch.
    pub fn batch_of(&self, picks: &[usize], device: &Device) -> Result<SkillBatch> {
        let (mut now, mut fut, mut text, mut act) = (vec![], vec![], vec![], vec![]);
        for &i in picks {
            let (e, k) = self.index[i];
            // `horizon` reader steps on; fewer kept samples in a subsampled episode.
            let ahead = self.horizon / self.corpus.episodes[e].sample_stride;
            now.push(self.corpus.frame(e, k)?);
            fut.push(self.corpus.frame(e, k + ahead)?);
            text.push(self.corpus.text_for(e, device)?);
            act.push(chunk_tensor(
                &self.corpus.episodes[e].actions[k],
                &self.actions,
                device,
            )?);
        }
        Ok(SkillBatch {
            vision_now: Tensor::stack(&now, 0)?,
            vision_future: Tensor::stack(&fut, 0)?,
            text: Tensor::stack(&text, 0)?,
            actions: Tensor::stack(&act, 0)?,
        })
    }

    /// A random batch of `b` samples.
    pub fn batch(&self, b: usize, rng: &mut ChaCha8Rng, device: &Device) -> Result<SkillBatch> {
        let picks: Vec<usize> = (0..b)
            .map(|_| rng.random_range(0..self.index.len()))
            .collect();
        self.batch_of(&picks, device)
    }
}

/// Stage II batches, with the frozen encoder's labels computed once.
#[derive(Debug)]
pub struct Stage2Sampler<'a> {
    corpus: &'a Corpus,
    index: Vec<(usize, usize)>,
    labels: Vec<[u32; 2]>,
    /// Per episode and view (0 plain): `[samples, queries, width]` Stage I task tokens.
    task: Option<Vec<Vec<Tensor>>>,
    history: usize,
    actions: Normalizer,
    proprio: Normalizer,
}

impl<'a> Stage2Sampler<'a> {
    /// `encoder`: the frozen Stage I encoder (None for the behaviour-cloning baseline: labels 0).
    pub fn new(
        corpus: &'a Corpus,
        encoder: Option<&SkillEncoder>,
        history: usize,
        actions: Normalizer,
        proprio: Normalizer,
        device: &Device,
    ) -> Result<Self> {
        let mut index = Vec::new();
        for (e, ep) in corpus.episodes.iter().enumerate() {
            index.extend((0..ep.len()).map(|k| (e, k)));
        }
        let mut labels = vec![[0u32; 2]; index.len()];
        if let Some(enc) = encoder {
            let horizon = enc.config().horizon;
            for (chunk_no, chunk) in index.chunks(64).enumerate() {
                let (mut now, mut fut, mut text) = (vec![], vec![], vec![]);
                for &(e, k) in chunk {
                    let last = corpus.episodes[e].len() - 1;
                    now.push(corpus.frame(e, k)?);
                    fut.push(corpus.frame(e, (k + horizon).min(last))?);
                    text.push(corpus.text_for(e, device)?);
                }
                let z: Vec<Vec<u32>> = enc
                    .labels(
                        &Tensor::stack(&now, 0)?,
                        &Tensor::stack(&fut, 0)?,
                        &Tensor::stack(&text, 0)?,
                    )?
                    .to_vec2()?;
                for (j, row) in z.iter().enumerate() {
                    labels[chunk_no * 64 + j] = [row[0], row.get(1).copied().unwrap_or(0)];
                }
            }
        }
        Ok(Self {
            corpus,
            index,
            labels,
            task: None,
            history,
            actions,
            proprio,
        })
    }

    /// Every sample's skill label (`[level 1, level 2]`), in sample order.
    pub fn labels(&self) -> &[[u32; 2]] {
        &self.labels
    }

    /// The same samples with `labels` (one per sample, as [`Self::labels`] of a sampler over
    /// the same episodes encoded by another backbone gives them).
    pub fn with_labels(mut self, labels: &[[u32; 2]]) -> Result<Self> {
        if labels.len() != self.labels.len() {
            candle_core::bail!(
                "{} skill labels for {} samples",
                labels.len(),
                self.labels.len()
            );
        }
        self.labels = labels.to_vec();
        Ok(self)
    }

    /// Also gives every observation the frozen Stage I task tokens `(f_vl)_t` of each of its
    /// steps ([`task_tokens`]), in every view.
    pub fn with_task_tokens(mut self, encoder: &SkillEncoder, device: &Device) -> Result<Self> {
        let mut all = Vec::with_capacity(self.corpus.episodes.len());
        for (e, ep) in self.corpus.episodes.iter().enumerate() {
            let text = self.corpus.text_for(e, device)?;
            let mut views = Vec::with_capacity(1 + ep.views.len());
            for tokens in std::iter::once(&ep.vision).chain(&ep.views) {
                views.push(task_tokens(encoder, tokens, &text)?);
            }
            all.push(views);
        }
        self.task = Some(all);
        Ok(self)
    }

    /// Sample `i`'s (episode, step) in the corpus.
    pub fn sample(&self, i: usize) -> (usize, usize) {
        self.index[i]
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Histogram of the labels' level-1 codes (how many skills the demos use).
    pub fn label_histogram(&self, codes: usize) -> Vec<usize> {
        let mut h = vec![0; codes];
        for l in &self.labels {
            if let Some(slot) = h.get_mut(l[0] as usize) {
                *slot += 1;
            }
        }
        h
    }

    /// The observation history ending at sample `k` of episode `e`: `([L, 2, N, C], [L, P])`,
    /// the plain view.
    pub fn history_at(&self, e: usize, k: usize, device: &Device) -> Result<(Tensor, Tensor)> {
        let (v, p, _) = self.history_in_view(e, k, 0, device)?;
        Ok((v, p))
    }

    /// As [`Self::history_at`] in view `view` (0: plain, `v > 0`: augmented view `v - 1`).
    pub fn history_in_view(
        &self,
        e: usize,
        k: usize,
        view: usize,
        device: &Device,
    ) -> Result<(Tensor, Tensor, Option<Tensor>)> {
        let ep = &self.corpus.episodes[e];
        let tokens = match view {
            0 => &ep.vision,
            v => ep.views.get(v - 1).ok_or_else(|| {
                candle_core::Error::Msg(format!(
                    "{}: view {v} of {}",
                    ep.path.display(),
                    ep.views.len()
                ))
            })?,
        };
        let task = self.task.as_ref().map(|t| &t[e][view]);
        let mut vision = Vec::with_capacity(self.history);
        let mut steps = Vec::with_capacity(self.history);
        let mut prop = Vec::with_capacity(self.history * crate::actions::PROPRIO_DIM);
        for j in 0..self.history {
            let idx = (k + j + 1).saturating_sub(self.history);
            // Half-precision tokens (a streamed corpus) train in single precision.
            vision.push(tokens.get(idx)?.to_dtype(candle_core::DType::F32)?);
            if let Some(t) = task {
                steps.push(t.get(idx)?);
            }
            prop.extend(self.proprio.normalize(&ep.proprio[idx]));
        }
        Ok((
            Tensor::stack(&vision, 0)?,
            Tensor::from_vec(prop, (self.history, crate::actions::PROPRIO_DIM), device)?,
            task.map(|_| Tensor::stack(&steps, 0)).transpose()?,
        ))
    }

    /// The samples `picks` (index, view), see [`Self::history_in_view`].
    pub fn batch_of(&self, picks: &[(usize, usize)], device: &Device) -> Result<PolicyBatch> {
        let (mut vis, mut prop, mut text, mut act, mut lab) =
            (vec![], vec![], vec![], vec![], vec![]);
        let mut task = vec![];
        for &(i, view) in picks {
            let (e, k) = self.index[i];
            let (v, p, t) = self.history_in_view(e, k, view, device)?;
            vis.push(v);
            prop.push(p);
            task.extend(t);
            text.push(self.corpus.text_for(e, device)?);
            act.push(chunk_tensor(
                &self.corpus.episodes[e].actions[k],
                &self.actions,
                device,
            )?);
            lab.extend(self.labels[i]);
        }
        Ok(PolicyBatch {
            obs: Observation {
                vision: Tensor::stack(&vis, 0)?,
                text: Tensor::stack(&text, 0)?,
                proprio: Tensor::stack(&prop, 0)?,
                task: self
                    .task
                    .is_some()
                    .then(|| Tensor::stack(&task, 0))
                    .transpose()?,
            },
            actions: Tensor::stack(&act, 0)?,
            labels: Tensor::from_vec(lab, (picks.len(), 2), device)?,
        })
    }

    /// `b` random samples, each in a random one of its episode's views (the whole history in
    /// the same view).
    pub fn batch(&self, b: usize, rng: &mut ChaCha8Rng, device: &Device) -> Result<PolicyBatch> {
        let picks: Vec<(usize, usize)> = (0..b)
            .map(|_| {
                let i = rng.random_range(0..self.index.len());
                let views = self.corpus.episodes[self.index[i].0].views.len();
                (i, rng.random_range(0..=views))
            })
            .collect();
        self.batch_of(&picks, device)
    }
}

/// The frozen Stage I task-aware encoder's `(f_vl)_t` for frames `[n, 2, tokens, dim]` (both
/// cameras, as in pretraining) and one instruction embedding `[text_dim]`:
/// `[n, queries, width]`. Training and execution both call this.
pub fn task_tokens(encoder: &SkillEncoder, vision: &Tensor, text: &Tensor) -> Result<Tensor> {
    Ok(task_tokens_and_attention(encoder, vision, text)?.0)
}

/// [`task_tokens`] and the attention that made them: `[n, queries, 2 * tokens]`, each
/// query's softmax over both cameras' tokens (front first). Execution publishes it and
/// `fiveshot review --skills` draws it.
pub fn task_tokens_and_attention(
    encoder: &SkillEncoder,
    vision: &Tensor,
    text: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (n, cams, t, d) = vision.dims4()?;
    let (mut fused, mut attention) = (Vec::new(), Vec::new());
    for start in (0..n).step_by(256) {
        let len = (n - start).min(256);
        let frames = vision
            .narrow(0, start, len)?
            .reshape((len, cams * t, d))?
            .to_dtype(candle_core::DType::F32)?;
        let text = text.unsqueeze(0)?.broadcast_as((len, text.dim(0)?))?;
        let (f, a) = encoder
            .task_encoder()
            .forward(&frames, &text.contiguous()?)?;
        fused.push(f);
        attention.push(a);
    }
    Ok((Tensor::cat(&fused, 0)?, Tensor::cat(&attention, 0)?))
}
