//! Running an adapted policy: a policy folder (`fiveshot adapt` output) turned into action
//! chunks from live observations, and overlapping chunks blended into one target stream.
//!
//! - [`PolicyRunner`] keeps the observation history exactly as training built it (`L` samples
//!   `1 / rate` apart, the first repeated before there are `L`), encodes both cameras with the
//!   frozen backbone (one camera per core, [`encode_cameras`]), asks the prior for a skill and
//!   the policy for a chunk, and maps the chunk
//!   back to absolute TCP targets with the policy's own normalisation statistics.
//! - [`Aggregator`] is ACT's temporal ensemble: every chunk that covers a time votes for the
//!   target there, weighted `exp(-m * i)` with `i = 0` the oldest chunk (ACT, BAKU), so the
//!   commanded path is smooth across chunk boundaries. Between chunk steps the target is
//!   interpolated, so it can be streamed faster than the policy runs (the driver stops the arm
//!   when targets are more than 100 ms apart).

use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, bail};
use candle_core::{DType, Device, Tensor};
use fiveshot_backbones::{
    BackboneKind, Clip, DefaultWeights, EfficientNetLite0, Fit, RgbFrame, ScratchCnn,
    VisionBackbone, frames_to_tensor,
};
use fiveshot_models::stage1::SkillEncoder;
use fiveshot_models::stage2::{Observation, Stage2};
use fiveshot_msgs::fiveshot_msgs::Attention;
use fiveshot_msgs::std_msgs::Header;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::actions::{ACTION_DIM, decode_action, proprio};
use crate::adapt::PolicyInfo;

/// What the policy sees at one sample time.
#[derive(Debug, Clone, Copy)]
pub struct LiveObservation<'a> {
    pub front: RgbFrame<'a>,
    pub wrist: RgbFrame<'a>,
    pub joints: [f64; 6],
    /// `base_link_from_tcp`.
    pub tcp: Isometry3<f64>,
    pub gripper_opening_m: f64,
}

/// The cameras of a policy's observation, in token order.
pub const CAMERA_NAMES: [&str; 2] = ["front", "wrist"];

/// An [`Attention`] message from the task-aware encoder's map of one observation:
/// `per_query[q]` holds query `q`'s weights over every camera's `tokens_per_camera` tokens,
/// cameras in [`CAMERA_NAMES`] order. `None` when a camera's tokens are not a square grid
/// (CLIP's class token), which no image overlay can show.
pub fn attention_message(
    header: Header,
    per_query: &[Vec<f32>],
    tokens_per_camera: usize,
) -> anyhow::Result<Option<Attention>> {
    let side = (tokens_per_camera as f64).sqrt().round() as usize;
    if side * side != tokens_per_camera {
        return Ok(None);
    }
    let cells = side * side;
    let total = per_query.first().map_or(0, Vec::len);
    if cells == 0
        || total == 0
        || !total.is_multiple_of(cells)
        || per_query.iter().any(|q| q.len() != total)
    {
        bail!(
            "an attention map of {} queries x {total} tokens is not whole {side} x {side} grids per camera",
            per_query.len()
        );
    }
    let cams = total / cells;
    let cameras = (0..cams)
        .map(|c| {
            CAMERA_NAMES
                .get(c)
                .map_or_else(|| format!("camera{c}"), |n| (*n).to_owned())
        })
        .collect();
    let weights = (0..cams)
        .flat_map(|c| {
            per_query
                .iter()
                .flat_map(move |q| q[c * cells..(c + 1) * cells].iter().copied())
        })
        .collect();
    Ok(Some(Attention {
        header,
        cameras,
        queries: per_query.len() as u32,
        rows: side as u32,
        cols: side as u32,
        weights,
    }))
}

/// The skill a prior chose for one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChosenSkill {
    /// Residual-VQ indices, coarse first.
    pub codes: [u32; 2],
    /// The prior's probability of each (level 2 given level 1; [`fiveshot_models::stage2::SkillPick`]).
    pub probabilities: [f32; 2],
}

/// One predicted chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// The sample time it was predicted at, s.
    pub stamp_s: f64,
    /// Time between steps, s; step `j` (0-based) is the target for `stamp_s + (j + 1) * dt_s`.
    pub dt_s: f64,
    /// The steps in robot units, relative to the TCP at `stamp_s`, position offsets in the
    /// base frame whatever frame the policy predicts in (docs/MODELS.md).
    pub actions: Vec<[f64; ACTION_DIM]>,
    /// The same steps as absolute TCP targets and gripper openings.
    pub targets: Vec<(Isometry3<f64>, f64)>,
    /// The skill the prior chose (None for behaviour cloning).
    pub skill: Option<ChosenSkill>,
    /// Where the task-aware encoder's instruction queries looked (policies with task tokens
    /// on a square token grid; None otherwise).
    pub attention: Option<Attention>,
    /// Backbone + prior + policy, s.
    pub inference_s: f64,
}

/// A policy folder, loaded.
pub struct PolicyRunner {
    info: PolicyInfo,
    model: Stage2,
    /// The frozen backbone, or the policy's own trained CNN (`--backbone scratch`).
    vision: Box<dyn VisionBackbone>,
    /// The frozen Stage I encoder of the policy's task tokens (the folder's `skills/`).
    task_encoder: Option<SkillEncoder>,
    text: Tensor,
    /// Backbone tokens, task tokens (if any) and normalised proprio of the last `L` samples.
    history: VecDeque<(Tensor, Option<Tensor>, Vec<f32>)>,
    rng: ChaCha8Rng,
    device: Device,
    /// Encode the two cameras on two threads (see [`encode_cameras`]): only when candle runs
    /// each op on one thread, as for the demonstrations' encoding; with candle splitting ops
    /// over the cores, two camera threads contend inside every op (0.86x in the policy-step
    /// bench).
    camera_threads: bool,
}

impl std::fmt::Debug for PolicyRunner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyRunner")
            .field("task", &self.info.task_id)
            .field("history", &self.history.len())
            .finish_non_exhaustive()
    }
}

impl PolicyRunner {
    /// Loads `dir` (`policy.json`, the Stage II checkpoint) and the frozen vision backbone
    /// (`models_dir`: where the embedded weights are, default [`fiveshot_backbones::models_dir`]).
    pub fn load(dir: &Path, models_dir: Option<&Path>, seed: u64) -> anyhow::Result<Self> {
        let device = Device::Cpu;
        let info = PolicyInfo::load(dir)?;
        let (model, trained_vision) = Stage2::load_with_vision(dir, &device)
            .with_context(|| format!("loading the policy in {}", dir.display()))?;
        let vision = load_vision(dir, &info, trained_vision, models_dir, &device)?;
        let c = model.config();
        if c.vision_tokens != vision.num_tokens() || c.vision_dim != vision.token_dim() {
            bail!(
                "{}: the policy expects {} tokens of width {} per camera, the backbone at {} px gives {} of {}",
                dir.display(),
                c.vision_tokens,
                c.vision_dim,
                info.backbone_input_size,
                vision.num_tokens(),
                vision.token_dim()
            );
        }
        for i in info.trained_instructions() {
            if i.embedding.len() != c.text_dim {
                bail!(
                    "{}: the embedding of {:?} ({}) has {} values, the policy expects {}",
                    dir.join(crate::adapt::POLICY_INFO_FILE).display(),
                    i.instruction,
                    i.task_id,
                    i.embedding.len(),
                    c.text_dim
                );
            }
        }
        let task_encoder = if c.task_tokens > 0 {
            let skills = dir.join(crate::adapt::TASK_ENCODER_DIR);
            let enc = SkillEncoder::load(&skills, &device).with_context(|| {
                format!(
                    "loading the policy's Stage I task encoder from {}",
                    skills.display()
                )
            })?;
            let e = enc.config();
            if e.queries != c.task_tokens || e.width != c.task_dim {
                bail!(
                    "{}: the policy expects {} task tokens of width {}, the encoder gives {} of {}",
                    skills.display(),
                    c.task_tokens,
                    c.task_dim,
                    e.queries,
                    e.width
                );
            }
            Some(enc)
        } else {
            None
        };
        let text = Tensor::new(info.instruction_embedding.as_slice(), &device)?.unsqueeze(0)?;
        Ok(Self {
            info,
            model,
            vision,
            task_encoder,
            text,
            history: VecDeque::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            camera_threads: crate::features::encode_threads(&device) >= 2,
            device,
        })
    }

    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// Conditions the next steps on `task_id` with the scene's `instruction`
    /// ([`PolicyInfo::conditioning`]: a sentence it was trained on for the task, else the task's
    /// first); returns the instruction used. Until called, a policy runs its first
    /// demonstration's instruction.
    pub fn condition(
        &mut self,
        task_id: &str,
        instruction: Option<&str>,
    ) -> anyhow::Result<String> {
        let chosen = self.info.conditioning(task_id, instruction)?;
        self.text = Tensor::new(chosen.embedding.as_slice(), &self.device)?.unsqueeze(0)?;
        Ok(chosen.instruction)
    }

    /// Seconds between the samples the policy was trained on (its step period).
    pub fn period_s(&self) -> f64 {
        1.0 / self.info.sample_rate_hz
    }

    pub fn horizon(&self) -> usize {
        self.model.config().horizon
    }

    /// Forgets the observation history (a new episode).
    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// One policy step at sample time `stamp_s`. Call it every [`Self::period_s`]: the history
    /// is counted in steps. A chunk with a non-finite value is an error (the caller holds).
    pub fn step(&mut self, obs: &LiveObservation<'_>, stamp_s: f64) -> anyhow::Result<Chunk> {
        let start = Instant::now();
        let tokens = encode_cameras(
            self.vision.as_ref(),
            [obs.front, obs.wrist],
            &self.device,
            self.camera_threads,
        )?;
        // The task tokens, as training computes them, and where the instruction's queries
        // looked.
        let (task, attention) = match &self.task_encoder {
            Some(enc) => {
                let (fused, attn) = crate::data::task_tokens_and_attention(
                    enc,
                    &tokens.unsqueeze(0)?,
                    &self.text.squeeze(0)?,
                )?;
                let per_query: Vec<Vec<f32>> = attn.squeeze(0)?.to_dtype(DType::F32)?.to_vec2()?;
                let attention =
                    attention_message(Header::at_secs(stamp_s, "tcp"), &per_query, tokens.dim(1)?)?;
                (Some(fused.squeeze(0)?), attention)
            }
            None => (None, None),
        };
        let p = self
            .info
            .proprio
            .normalize(&proprio(&obs.joints, &obs.tcp, obs.gripper_opening_m));
        let history = self.model.config().history;
        while self.history.len() < history {
            // Before the episode has `L` samples the first one repeats, as in training.
            self.history
                .push_back((tokens.clone(), task.clone(), p.clone()));
        }
        self.history.push_back((tokens, task, p));
        while self.history.len() > history {
            self.history.pop_front();
        }
        let vision: Vec<Tensor> = self.history.iter().map(|(t, _, _)| t.clone()).collect();
        let task: Option<Vec<Tensor>> = self.history.iter().map(|(_, t, _)| t.clone()).collect();
        let prop: Vec<f32> = self
            .history
            .iter()
            .flat_map(|(_, _, p)| p.clone())
            .collect();
        let pdim = self.model.config().proprio_dim;
        let observation = Observation {
            vision: Tensor::stack(&vision, 0)?.unsqueeze(0)?,
            text: self.text.clone(),
            proprio: Tensor::from_vec(prop, (1, history, pdim), &self.device)?,
            task: task
                .map(|t| Tensor::stack(&t, 0)?.unsqueeze(0))
                .transpose()?,
        };
        let (chunk, pick) = self.model.act(&observation, &mut self.rng)?;
        let rows: Vec<Vec<f32>> = chunk.squeeze(0)?.to_vec2()?;
        let skill = match pick {
            Some(pick) => {
                let z: Vec<u32> = pick.codes.flatten_all()?.to_vec1()?;
                let p: Vec<f32> = pick.probabilities.flatten_all()?.to_vec1()?;
                Some(ChosenSkill {
                    codes: [z[0], z.get(1).copied().unwrap_or(0)],
                    probabilities: [p[0], p.get(1).copied().unwrap_or(1.0)],
                })
            }
            None => None,
        };
        let mut actions = Vec::with_capacity(rows.len());
        let mut targets = Vec::with_capacity(rows.len());
        for (j, row) in rows.iter().enumerate() {
            let a = self.info.actions.denormalize(row);
            if let Some(i) = a.iter().position(|v| !v.is_finite()) {
                bail!(
                    "the policy predicted a non-finite action (step {j}, value {i}) at {stamp_s:.3} s"
                );
            }
            let step = self.info.action_frame.to_base(&obs.tcp, &a);
            targets.push(decode_action(&obs.tcp, &step));
            actions.push(step);
        }
        Ok(Chunk {
            stamp_s,
            dt_s: self.period_s(),
            actions,
            targets,
            skill,
            attention,
            inference_s: start.elapsed().as_secs_f64(),
        })
    }
}

/// The image encoder a policy was trained with: the embedded EfficientNet-Lite0 at the
/// policy's input size, CLIP from the folder `policy.json` names, or (`backbone: scratch`) its
/// own CNN from the checkpoint's `vision.*` (`trained`).
fn load_vision(
    dir: &Path,
    info: &PolicyInfo,
    trained: HashMap<String, Tensor>,
    models_dir: Option<&Path>,
    device: &Device,
) -> anyhow::Result<Box<dyn VisionBackbone>> {
    let info_path = dir.join(crate::adapt::POLICY_INFO_FILE);
    match info.backbone {
        BackboneKind::EfficientnetMinilm => {
            let weights = DefaultWeights::find(models_dir)?;
            Ok(Box::new(
                EfficientNetLite0::load(&weights.efficientnet, device)?
                    .with_input_size(info.backbone_input_size)?
                    .with_tap(info.backbone_tap),
            ))
        }
        BackboneKind::Scratch => {
            let Some(cfg) = info.scratch_cnn.clone() else {
                bail!(
                    "{}: backbone is scratch but there is no scratch_cnn",
                    info_path.display()
                );
            };
            let weights = dir.join(fiveshot_models::checkpoint::WEIGHTS_FILE);
            let vb = fiveshot_models::checkpoint::inference_builder(trained, device)
                .pp(fiveshot_models::stage2::groups::VISION);
            let cnn = ScratchCnn::new(vb, cfg).with_context(|| {
                format!(
                    "{}: the scratch CNN's weights (vision.*) do not fit {}",
                    weights.display(),
                    info_path.display()
                )
            })?;
            Ok(Box::new(cnn))
        }
        BackboneKind::Clip => {
            let Some(clip_dir) = &info.clip_dir else {
                bail!(
                    "{}: backbone is clip but there is no clip_dir",
                    info_path.display()
                );
            };
            let clip = Clip::load(clip_dir, device).with_context(|| {
                format!(
                    "loading the CLIP folder {} that {} names",
                    clip_dir.display(),
                    info_path.display()
                )
            })?;
            Ok(Box::new(clip))
        }
    }
}

/// Both cameras' backbone tokens, `[2, N, D]` (front, wrist), for one policy step.
///
/// With `threads`, the wrist frame is encoded on a second thread while the calling thread
/// encodes the front one (B=1 each). With candle on one thread per op (`RAYON_NUM_THREADS=1`,
/// the default of `fiveshot execute`, `eval` and `demo`) each camera then has a core to itself,
/// and the backbone takes 0.6x the time of one B=2 call on a 2-core machine
/// (docs/BENCHMARKS.md, policy step). With candle splitting every op over all cores the two
/// threads contend inside each op and gain nothing. Without `threads`, one B=2 call.
pub fn encode_cameras(
    vision: &dyn VisionBackbone,
    frames: [RgbFrame<'_>; 2],
    device: &Device,
    threads: bool,
) -> anyhow::Result<Tensor> {
    let size = vision.input_size();
    let encode = |f: &[RgbFrame<'_>]| -> anyhow::Result<Tensor> {
        let x = frames_to_tensor(f, size, Fit::Stretch, device)?;
        Ok(vision.encode(&x)?)
    };
    if !threads {
        return encode(&frames);
    }
    let cameras = [&frames[..1], &frames[1..]];
    let tokens = fiveshot_models::threads::map_on_threads(&cameras, 2, |f| encode(f))
        .into_iter()
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(Tensor::cat(&tokens, 0)?)
}

/// Temporal ensemble of overlapping chunks.
#[derive(Debug, Clone)]
pub struct Aggregator {
    chunks: VecDeque<Chunk>,
    /// ACT's `m`: weight `exp(-m * i)`, `i = 0` the oldest chunk covering the time.
    pub m: f64,
}

impl Aggregator {
    /// ACT's and BAKU's default `m = 0.01` (nearly uniform over the covering chunks).
    pub fn new(m: f64) -> Self {
        Self {
            chunks: VecDeque::new(),
            m,
        }
    }

    pub fn clear(&mut self) {
        self.chunks.clear();
    }

    pub fn push(&mut self, chunk: Chunk) {
        self.chunks.push_back(chunk);
    }

    /// Drops chunks that end before `t`.
    fn prune(&mut self, t: f64) {
        while self
            .chunks
            .front()
            .is_some_and(|c| c.stamp_s + c.dt_s * c.targets.len() as f64 <= t)
        {
            self.chunks.pop_front();
        }
    }

    /// The blended target for time `t`: None when no chunk covers it (the caller holds).
    pub fn target_at(&mut self, t: f64) -> Option<(Isometry3<f64>, f64)> {
        self.prune(t);
        let mut votes = Vec::new();
        for c in &self.chunks {
            if c.stamp_s > t + 1e-9 || c.targets.is_empty() {
                continue;
            }
            votes.push(chunk_value(c, t));
        }
        if votes.is_empty() {
            return None;
        }
        let weights: Vec<f64> = (0..votes.len())
            .map(|i| (-self.m * i as f64).exp())
            .collect();
        let total: f64 = weights.iter().sum();
        let mut p = Vector3::zeros();
        let mut grip = 0.0;
        let reference = votes[0].0.rotation;
        let mut q = nalgebra::Vector4::zeros();
        for ((pose, g), w) in votes.iter().zip(&weights) {
            p += pose.translation.vector * (*w / total);
            grip += g * (*w / total);
            let mut c = pose.rotation.coords;
            // q and -q are the same rotation: align before averaging.
            if c.dot(&reference.coords) < 0.0 {
                c = -c;
            }
            q += c * (*w / total);
        }
        let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q));
        Some((Isometry3::from_parts(Translation3::from(p), rotation), grip))
    }

    /// The most recent chunk.
    pub fn latest(&self) -> Option<&Chunk> {
        self.chunks.back()
    }
}

/// A chunk's target at `t`: its steps sit at `stamp + (j + 1) dt`; before the first step the
/// first step (the policy's next target), between steps linear (positions, gripper) and slerp
/// (rotations), after the last the last.
fn chunk_value(c: &Chunk, t: f64) -> (Isometry3<f64>, f64) {
    let u = (t - c.stamp_s) / c.dt_s - 1.0;
    let last = c.targets.len() - 1;
    if u <= 0.0 {
        return c.targets[0];
    }
    let j = (u.floor() as usize).min(last);
    if j >= last {
        return c.targets[last];
    }
    let f = u - j as f64;
    let (a, ga) = c.targets[j];
    let (b, gb) = c.targets[j + 1];
    let p = a.translation.vector.lerp(&b.translation.vector, f);
    let r = a.rotation.slerp(&b.rotation, f);
    (
        Isometry3::from_parts(Translation3::from(p), r),
        ga + (gb - ga) * f,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_on_two_threads_give_the_tokens_of_one_batch() {
        use fiveshot_models::nn::max_abs_diff;
        let weights = DefaultWeights::find(None).expect("embedded weights: run .ci/setup");
        let dev = Device::Cpu;
        let vision = EfficientNetLite0::load(&weights.efficientnet, &dev).unwrap();
        // Two different frames (a gradient and its mirror), so a swapped camera would show.
        let data: Vec<Vec<u8>> = (0..2)
            .map(|cam| {
                (0..128 * 128 * 3)
                    .map(|i: usize| {
                        let (p, ch) = (i / 3, i % 3);
                        let (y, x) = (p / 128, p % 128);
                        let x = if cam == 0 { x } else { 127 - x };
                        ((x * 2 + y * ch) % 256) as u8
                    })
                    .collect()
            })
            .collect();
        let frames = [0, 1].map(|k| RgbFrame {
            data: &data[k],
            width: 128,
            height: 128,
        });
        let want = encode_cameras(&vision, frames, &dev, false).unwrap();
        assert_eq!(want.dims(), &[2, vision.num_tokens(), vision.token_dim()]);
        let front_wrist_differ =
            max_abs_diff(&want.get(0).unwrap(), &want.get(1).unwrap()).unwrap();
        assert!(front_wrist_differ > 1e-2, "{front_wrist_differ}");
        let got = encode_cameras(&vision, frames, &dev, true).unwrap();
        let diff = max_abs_diff(&got, &want).unwrap();
        assert!(diff < 1e-3, "{diff}");
    }

    fn chunk(stamp_s: f64, xs: &[f64]) -> Chunk {
        Chunk {
            stamp_s,
            dt_s: 0.1,
            actions: vec![[0.0; ACTION_DIM]; xs.len()],
            targets: xs
                .iter()
                .map(|x| {
                    (
                        Isometry3::from_parts(
                            Translation3::new(*x, 0.0, 0.2),
                            UnitQuaternion::identity(),
                        ),
                        0.04,
                    )
                })
                .collect(),
            skill: None,
            attention: None,
            inference_s: 0.0,
        }
    }

    #[test]
    fn one_chunk_is_interpolated_between_its_steps_and_held_at_the_ends() {
        let mut agg = Aggregator::new(0.01);
        assert!(agg.target_at(0.0).is_none());
        agg.push(chunk(1.0, &[0.1, 0.2, 0.3]));
        // Before the first step: the first step.
        assert!((agg.target_at(1.0).unwrap().0.translation.x - 0.1).abs() < 1e-12);
        // Halfway between steps 1 (t = 1.2) and 2 (t = 1.3).
        assert!((agg.target_at(1.25).unwrap().0.translation.x - 0.25).abs() < 1e-12);
        assert!((agg.target_at(1.29).unwrap().0.translation.x - 0.29).abs() < 1e-9);
        // Past the chunk's end nothing covers the time: hold.
        assert!(agg.target_at(1.31).is_none());
    }

    #[test]
    fn overlapping_chunks_are_blended_with_act_weights() {
        let m = 0.5;
        let mut agg = Aggregator::new(m);
        agg.push(chunk(0.0, &[0.0, 0.0, 0.0, 0.0]));
        agg.push(chunk(0.1, &[1.0, 1.0, 1.0, 1.0]));
        // Only the older chunk is out yet at 0.05.
        assert_eq!(agg.target_at(0.05).unwrap().0.translation.x, 0.0);
        // Both cover 0.2: weights 1 (oldest) and exp(-m).
        let w = (-m).exp();
        let x = agg.target_at(0.2).unwrap().0.translation.x;
        assert!((x - w / (1.0 + w)).abs() < 1e-12, "{x}");
        // Rotations of opposite quaternion sign average to the same rotation.
        let mut c = chunk(0.2, &[0.0]);
        let r = UnitQuaternion::from_euler_angles(0.1, 0.0, 0.0);
        c.targets[0].0.rotation = UnitQuaternion::new_unchecked(-r.into_inner());
        let mut agg = Aggregator::new(0.0);
        let mut d = chunk(0.2, &[0.0]);
        d.targets[0].0.rotation = r;
        agg.push(c);
        agg.push(d);
        assert!(agg.target_at(0.25).unwrap().0.rotation.angle_to(&r) < 1e-9);
    }
}
