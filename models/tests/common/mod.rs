//! Small configurations and a synthetic skill problem shared by the tests.
#![allow(dead_code, clippy::unwrap_used)]

use candle_core::{DType, Device, Tensor};
use fiveshot_models::rvq::RvqConfig;
use fiveshot_models::stage1::{SkillBatch, Stage1Config};
use fiveshot_models::stage2::{Observation, PolicyBatch, SkillSampling, SkillSource, Stage2Config};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const MOTIONS: usize = 4;

pub fn stage1_config() -> Stage1Config {
    Stage1Config {
        vision_dim: 16,
        vision_tokens: 4,
        text_dim: 8,
        action_dim: 3,
        horizon: 6,
        width: 32,
        queries: 2,
        heads: 2,
        layers: 1,
        hidden: 64,
        dropout: 0.0,
        tau_init: 0.1,
        rvq: RvqConfig {
            levels: 2,
            codes: 8,
            dim: 16,
            ema_decay: 0.9,
            dead_threshold: 0.5,
            rotation_trick: true,
        },
        weights: Default::default(),
    }
}

pub fn stage2_config(use_skills: bool, source: SkillSource) -> Stage2Config {
    Stage2Config {
        cameras: 2,
        vision_tokens: 4,
        vision_dim: 16,
        pool_queries: 2,
        task_tokens: 2,
        task_dim: 6,
        text_dim: 8,
        proprio_dim: 5,
        action_dim: 3,
        horizon: 6,
        history: 2,
        width: 32,
        heads: 2,
        prior_layers: 1,
        policy_layers: 1,
        dropout: 0.0,
        codes: 8,
        levels: 2,
        code_dim: 16,
        use_skills,
        skill_source: source,
        sampling: SkillSampling::Argmax,
        policy_std: 0.1,
        alpha: 1.0,
        decoder_hidden: 0,
    }
}

/// The synthetic problem: each sample moves a point along one of four directions for H steps.
/// Frames show the point's position through a fixed random projection into visual tokens, so the
/// motion type is visible only in the difference between the current and the future frame.
pub struct Synthetic {
    proj: Vec<f32>,
    rng: ChaCha8Rng,
    cfg: Stage1Config,
}

pub fn direction(kind: usize) -> [f32; 3] {
    match kind {
        0 => [1.0, 0.0, 0.0],
        1 => [-1.0, 0.0, 0.0],
        2 => [0.0, 1.0, 0.0],
        _ => [0.0, 0.0, 1.0],
    }
}

impl Synthetic {
    pub fn new(cfg: &Stage1Config, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = cfg.vision_tokens * cfg.vision_dim * 3;
        let proj = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Self {
            proj,
            rng: ChaCha8Rng::seed_from_u64(seed + 1),
            cfg: cfg.clone(),
        }
    }

    fn frame(&self, p: [f32; 3]) -> Vec<f32> {
        let per = self.cfg.vision_tokens * self.cfg.vision_dim;
        (0..per)
            .map(|i| {
                (0..3)
                    .map(|j| self.proj[i * 3 + j] * p[j])
                    .sum::<f32>()
                    .tanh()
            })
            .collect()
    }

    /// A batch and its motion kinds.
    pub fn batch(&mut self, b: usize) -> (SkillBatch, Vec<usize>) {
        let c = &self.cfg;
        let (mut now, mut fut, mut text, mut act, mut kinds) =
            (vec![], vec![], vec![], vec![], vec![]);
        for _ in 0..b {
            let kind = self.rng.random_range(0..MOTIONS);
            let d = direction(kind);
            let p: [f32; 3] = [
                self.rng.random_range(-0.5..0.5),
                self.rng.random_range(-0.5..0.5),
                self.rng.random_range(-0.5..0.5),
            ];
            let speed = 0.1;
            let q = [
                p[0] + d[0] * speed * c.horizon as f32,
                p[1] + d[1] * speed * c.horizon as f32,
                p[2] + d[2] * speed * c.horizon as f32,
            ];
            now.extend(self.frame(p));
            fut.extend(self.frame(q));
            text.extend((0..c.text_dim).map(|i| if i == 0 { 1.0f32 } else { 0.0 }));
            for _ in 0..c.horizon {
                act.extend(d.iter().map(|x| x + self.rng.random_range(-0.05..0.05)));
            }
            kinds.push(kind);
        }
        let dev = Device::Cpu;
        let batch = SkillBatch {
            vision_now: Tensor::from_vec(now, (b, c.vision_tokens, c.vision_dim), &dev).unwrap(),
            vision_future: Tensor::from_vec(fut, (b, c.vision_tokens, c.vision_dim), &dev).unwrap(),
            text: Tensor::from_vec(text, (b, c.text_dim), &dev).unwrap(),
            actions: Tensor::from_vec(act, (b, c.horizon, c.action_dim), &dev).unwrap(),
        };
        (batch, kinds)
    }
}

/// A random Stage II batch whose labels are a function of the observation: the level-1 label is
/// the sign pattern of two proprio entries, the action chunk a function of the label.
pub fn policy_batch(cfg: &Stage2Config, b: usize, rng: &mut ChaCha8Rng) -> PolicyBatch {
    let dev = Device::Cpu;
    let l = cfg.history;
    let vision: Vec<f32> = (0..b * l * cfg.cameras * cfg.vision_tokens * cfg.vision_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut proprio = vec![];
    let mut labels = vec![];
    let mut actions = vec![];
    for _ in 0..b {
        let a = rng.random_range(-1.0f32..1.0);
        let bb = rng.random_range(-1.0f32..1.0);
        for _ in 0..l {
            proprio.extend([a, bb, 0.0, 0.0, 0.0]);
        }
        let z1 = u32::from(a > 0.0) * 2 + u32::from(bb > 0.0);
        labels.extend([z1, 7 - z1]);
        for _ in 0..cfg.horizon {
            actions.extend(direction(z1 as usize));
        }
    }
    PolicyBatch {
        obs: Observation {
            vision: Tensor::from_vec(
                vision,
                (b, l, cfg.cameras, cfg.vision_tokens, cfg.vision_dim),
                &dev,
            )
            .unwrap(),
            text: Tensor::ones((b, cfg.text_dim), DType::F32, &dev).unwrap(),
            proprio: Tensor::from_vec(proprio, (b, l, cfg.proprio_dim), &dev).unwrap(),
            task: (cfg.task_tokens > 0).then(|| {
                Tensor::randn(0f32, 1.0, (b, l, cfg.task_tokens, cfg.task_dim), &dev).unwrap()
            }),
        },
        actions: Tensor::from_vec(actions, (b, cfg.horizon, cfg.action_dim), &dev).unwrap(),
        labels: Tensor::from_vec(labels, (b, 2), &dev).unwrap(),
    }
}

/// A fixed random codebook `[2, codes, dim]`.
pub fn codebook(cfg: &Stage2Config) -> Tensor {
    Tensor::randn(
        0f32,
        1.0,
        (cfg.levels, cfg.codes, cfg.code_dim),
        &Device::Cpu,
    )
    .unwrap()
}

/// Largest absolute element-wise difference of two same-shape tensors.
pub fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    fiveshot_models::nn::max_abs_diff(a, b).unwrap()
}
