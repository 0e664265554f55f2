//! Episodes as model inputs: every sample's two camera frames through the frozen vision
//! backbone (once, cached on disk), proprioception and relative action chunks.
//!
//! The CPU path keeps backbones frozen and computes their tokens once per frame: a 2-core machine
//! runs EfficientNet-Lite0 on a frame in milliseconds but would spend most of a training budget
//! re-encoding the same frames every epoch. The cache is one safetensors file per episode and
//! backbone, named by the episode's file name, size and modification time, so a re-recorded or
//! recovered episode is encoded again.
//!
//! Five demonstrations are five exact trajectories, so adaptation also caches a few augmented
//! views of every frame ([`Augment`]: a random shift of a few pixels with edge replication, as
//! DrQ and BAKU do, and a small brightness and contrast change), each encoded once like the
//! plain view. The training sampler picks one view per sample.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use fiveshot_backbones::{Fit, RgbFrame, VisionBackbone, frames_to_tensor};
use fiveshot_recordings::dataset::Episode;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::actions::{
    ACTION_DIM, ActionFrame, PROPRIO_DIM, encode_action, pose_from_array, proprio,
};

/// Augmented views cached beside the plain one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augment {
    /// Number of augmented views (0: none).
    pub views: usize,
    /// Largest shift, in pixels of the backbone's input (edges replicated).
    pub shift_px: usize,
    /// Largest relative change of brightness and of contrast.
    pub color: f32,
}

impl Augment {
    pub const NONE: Augment = Augment {
        views: 0,
        shift_px: 0,
        color: 0.0,
    };

    /// What `fiveshot adapt` uses: 4 views, shifts up to 4 px of the 96 px input (DrQ's 4 of
    /// 84), brightness and contrast within 10%.
    pub const ADAPT: Augment = Augment {
        views: 4,
        shift_px: 4,
        color: 0.1,
    };
}

/// Keeps items 0, `stride`, 2 `stride`, ...
fn keep_every<T>(v: &mut Vec<T>, stride: usize) {
    let mut k = 0;
    v.retain(|_| {
        let kept = k % stride == 0;
        k += 1;
        kept
    });
}

/// One episode, encoded.
#[derive(Debug, Clone)]
pub struct EpisodeFeatures {
    pub path: PathBuf,
    pub task_id: String,
    pub instruction: String,
    pub seed: u64,
    /// `[samples, 2 (front, wrist), tokens, dim]`.
    pub vision: Tensor,
    /// Augmented views, each shaped like `vision` (empty without augmentation).
    pub views: Vec<Tensor>,
    /// Per sample.
    pub proprio: Vec<[f64; PROPRIO_DIM]>,
    /// Per sample: `horizon` relative action steps and whether each is inside the episode.
    /// Encoding writes them in the base frame; [`crate::data::Corpus::express_actions`]
    /// rewrites them in the tool frame.
    pub actions: Vec<Vec<[f64; ACTION_DIM]>>,
    pub action_valid: Vec<Vec<bool>>,
    /// Per sample: the TCP pose (x y z qx qy qz qw), to turn predictions back into targets.
    pub tcp: Vec<[f64; 7]>,
    /// Reader samples per kept sample (1: every 10 Hz sample; 2 after
    /// [`EpisodeFeatures::subsample`]`(2)`). Action chunks keep the reader's rate whatever it is.
    pub sample_stride: usize,
}

impl EpisodeFeatures {
    /// Keeps every `stride`-th sample (from the first): a Stage I corpus at 5 Hz holds half the
    /// tokens, and a sample's future frame `H` reader steps on is still a kept sample when
    /// `stride` divides `H`. Augmented views are dropped (Stage I uses none).
    pub fn subsample(&mut self, stride: usize) -> candle_core::Result<()> {
        if stride <= 1 {
            return Ok(());
        }
        let keep: Vec<u32> = (0..self.len() as u32).step_by(stride).collect();
        let idx = Tensor::new(keep.as_slice(), self.vision.device())?;
        self.vision = self.vision.index_select(&idx, 0)?;
        self.views.clear();
        keep_every(&mut self.proprio, stride);
        keep_every(&mut self.actions, stride);
        keep_every(&mut self.action_valid, stride);
        keep_every(&mut self.tcp, stride);
        self.sample_stride *= stride;
        Ok(())
    }

    /// Stores the tokens in half precision (they are read back as f32 per batch): the
    /// memory a large corpus's tokens take, halved.
    pub fn compact(&mut self) -> candle_core::Result<()> {
        self.vision = self.vision.to_dtype(DType::F16)?;
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.proprio.len()
    }

    pub fn is_empty(&self) -> bool {
        self.proprio.is_empty()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error("{path}: {message}")]
    Episode { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Candle {
        path: PathBuf,
        source: candle_core::Error,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Encodes both cameras of every sample (`batch` frames per backbone call).
pub fn encode_frames(
    episode: &Episode,
    backbone: &dyn VisionBackbone,
    batch: usize,
    device: &Device,
) -> Result<Tensor, FeatureError> {
    encode_view(episode, backbone, batch, None, device)
}

/// Threads to encode batches on: one per core (at most 4) when candle runs each op on one
/// thread (`RAYON_NUM_THREADS=1`, as `fiveshot adapt` does); otherwise candle already spreads
/// every op over the cores, and threads of our own would only contend with it.
pub(crate) fn encode_threads(device: &Device) -> usize {
    if device.is_cpu() && candle_core::utils::get_num_threads() == 1 {
        std::thread::available_parallelism().map_or(1, |n| n.get().min(4))
    } else {
        1
    }
}

/// The backbone's tokens of every batch in `inputs`, in order, on `threads` threads (each
/// taking every n-th batch).
fn encode_batches(
    backbone: &dyn VisionBackbone,
    inputs: &[Tensor],
    threads: usize,
) -> candle_core::Result<Vec<Tensor>> {
    fiveshot_models::threads::map_on_threads(inputs, threads, |x| backbone.encode(x))
        .into_iter()
        .collect()
}

/// One augmented view: `rng` draws every frame's shift and colour change.
fn encode_view(
    episode: &Episode,
    backbone: &dyn VisionBackbone,
    batch: usize,
    augment: Option<(Augment, &mut ChaCha8Rng)>,
    device: &Device,
) -> Result<Tensor, FeatureError> {
    let mut augment = augment;
    let candle = |source| FeatureError::Candle {
        path: episode.path.clone(),
        source,
    };
    let mut frames: Vec<RgbFrame<'_>> = Vec::with_capacity(2 * episode.samples.len());
    for s in &episode.samples {
        for img in [&s.front, &s.wrist] {
            frames.push(RgbFrame {
                data: img.as_raw(),
                width: img.width() as usize,
                height: img.height() as usize,
            });
        }
    }
    if frames.is_empty() {
        return Err(FeatureError::Episode {
            path: episode.path.clone(),
            message: "no aligned samples".into(),
        });
    }
    // The inputs in order (the augmentation draws stay in frame order), then the backbone.
    let mut inputs = Vec::new();
    for chunk in frames.chunks(batch.max(2)) {
        let mut x =
            frames_to_tensor(chunk, backbone.input_size(), Fit::Stretch, device).map_err(candle)?;
        if let Some((aug, rng)) = augment.as_mut() {
            x = augment_images(&x, *aug, rng).map_err(candle)?;
        }
        inputs.push(x);
    }
    let out = encode_batches(backbone, &inputs, encode_threads(device)).map_err(candle)?;
    let tokens = Tensor::cat(&out, 0).map_err(candle)?;
    let (n, t, c) = tokens.dims3().map_err(candle)?;
    tokens.reshape((n / 2, 2, t, c)).map_err(candle)
}

/// Shifts every image of `[B, 3, S, S]` (0..1) by up to `shift_px` with edge replication and
/// scales its brightness and contrast by up to `color`.
pub fn augment_images(
    x: &Tensor,
    aug: Augment,
    rng: &mut ChaCha8Rng,
) -> candle_core::Result<Tensor> {
    let (b, _, h, w) = x.dims4()?;
    let s = aug.shift_px;
    let padded = if s > 0 {
        x.pad_with_same(2, s, s)?.pad_with_same(3, s, s)?
    } else {
        x.clone()
    };
    let mut out = Vec::with_capacity(b);
    for i in 0..b {
        let (dy, dx) = (rng.random_range(0..=2 * s), rng.random_range(0..=2 * s));
        let img = padded.get(i)?.narrow(1, dy, h)?.narrow(2, dx, w)?;
        let (bright, contrast) = if aug.color > 0.0 {
            (
                rng.random_range(-aug.color..aug.color),
                1.0 + rng.random_range(-aug.color..aug.color),
            )
        } else {
            (0.0, 1.0)
        };
        // Contrast about the image mean, then brightness.
        let mean = img.mean_all()?.to_scalar::<f32>()?;
        let img = img.affine(
            f64::from(contrast),
            f64::from(mean * (1.0 - contrast) + bright),
        )?;
        out.push(img.clamp(0f32, 1f32)?);
    }
    Tensor::stack(&out, 0)
}

/// Proprioception, actions and the TCP of every sample.
struct State {
    proprio: Vec<[f64; PROPRIO_DIM]>,
    actions: Vec<Vec<[f64; ACTION_DIM]>>,
    action_valid: Vec<Vec<bool>>,
    tcp: Vec<[f64; 7]>,
}

/// Every sample's action chunk, relative to the TCP at the sample (as training sees it, in
/// `frame`), and which of its steps lie inside the episode.
pub fn action_chunks(
    episode: &Episode,
    frame: ActionFrame,
) -> (Vec<Vec<[f64; ACTION_DIM]>>, Vec<Vec<bool>>) {
    let mut st = state(episode);
    express_actions(&mut st.actions, &st.tcp, frame);
    (st.actions, st.action_valid)
}

/// Rewrites base-frame chunks (one per sample, each relative to that sample's TCP) in `frame`.
pub fn express_actions(
    actions: &mut [Vec<[f64; ACTION_DIM]>],
    tcp: &[[f64; 7]],
    frame: ActionFrame,
) {
    if frame == ActionFrame::Base {
        return;
    }
    for (chunk, tcp) in actions.iter_mut().zip(tcp) {
        let tcp = pose_from_array(tcp);
        for a in chunk.iter_mut() {
            *a = frame.from_base(&tcp, a);
        }
    }
}

fn state(episode: &Episode) -> State {
    let mut st = State {
        proprio: Vec::new(),
        actions: Vec::new(),
        action_valid: Vec::new(),
        tcp: Vec::new(),
    };
    for s in &episode.samples {
        let pose = pose_from_array(&s.tcp);
        st.proprio
            .push(proprio(&s.joint_positions, &pose, s.gripper_opening_m));
        st.actions.push(
            s.actions
                .iter()
                .map(|step| encode_action(&pose, step))
                .collect(),
        );
        st.action_valid.push(s.action_valid.clone());
        st.tcp.push(s.tcp);
    }
    st
}

fn cache_path(
    cache_dir: &Path,
    episode: &Path,
    backbone: &dyn VisionBackbone,
    view: &str,
) -> Result<PathBuf, FeatureError> {
    let meta = std::fs::metadata(episode).map_err(|source| FeatureError::Io {
        path: episode.into(),
        source,
    })?;
    let mtime = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_secs());
    let stem = episode
        .file_name()
        .map_or_else(|| "episode".into(), |n| n.to_string_lossy().into_owned());
    Ok(cache_dir.join(format!(
        "{stem}.{}-{}px.{}-{mtime}{view}.safetensors",
        backbone.name(),
        backbone.input_size(),
        meta.len()
    )))
}

/// Encodes an episode, reading and writing the token cache in `cache_dir` when given, with
/// `augment.views` augmented views besides the plain one (drawn from the episode's seed, so
/// they are the same on every run).
pub fn episode_features(
    episode: &Episode,
    backbone: &dyn VisionBackbone,
    cache_dir: Option<&Path>,
    augment: Augment,
    device: &Device,
) -> Result<EpisodeFeatures, FeatureError> {
    let vision = cached_view(episode, backbone, cache_dir, "", device, |dev| {
        encode_frames(episode, backbone, 32, dev)
    })?;
    let mut rng = ChaCha8Rng::seed_from_u64(episode.meta.seed ^ 0x5eed_a06e);
    let mut views = Vec::with_capacity(augment.views);
    for v in 0..augment.views {
        // Every view's draws are consumed even when it is cached, so view v does not depend on
        // which others were.
        let mut view_rng = ChaCha8Rng::seed_from_u64(rng.random());
        let tag = format!(".view{v}-s{}-c{}", augment.shift_px, augment.color);
        views.push(cached_view(
            episode,
            backbone,
            cache_dir,
            &tag,
            device,
            |dev| encode_view(episode, backbone, 32, Some((augment, &mut view_rng)), dev),
        )?);
    }
    let State {
        proprio,
        actions,
        action_valid,
        tcp,
    } = state(episode);
    Ok(EpisodeFeatures {
        path: episode.path.clone(),
        task_id: episode.meta.task_id.clone(),
        instruction: episode.meta.instruction.clone(),
        seed: episode.meta.seed,
        vision,
        views,
        proprio,
        actions,
        action_valid,
        tcp,
        sample_stride: 1,
    })
}

/// One view's tokens from the cache, or encoded (and cached) by `encode`.
fn cached_view(
    episode: &Episode,
    backbone: &dyn VisionBackbone,
    cache_dir: Option<&Path>,
    view: &str,
    device: &Device,
    encode: impl FnOnce(&Device) -> Result<Tensor, FeatureError>,
) -> Result<Tensor, FeatureError> {
    let expected = (
        episode.samples.len(),
        2,
        backbone.num_tokens(),
        backbone.token_dim(),
    );
    let cached = match cache_dir {
        Some(dir) => Some(cache_path(dir, &episode.path, backbone, view)?),
        None => None,
    };
    let from_cache = cached.as_ref().filter(|p| p.exists()).and_then(|p| {
        candle_core::safetensors::load(p, device)
            .ok()
            .and_then(|mut m| m.remove("vision"))
            .filter(|t| t.dims4().ok() == Some(expected))
    });
    if let Some(t) = from_cache {
        return Ok(t);
    }
    let t = encode(device)?
        .to_dtype(DType::F32)
        .map_err(|source| FeatureError::Candle {
            path: episode.path.clone(),
            source,
        })?;
    if let Some(p) = &cached {
        if let Some(dir) = p.parent() {
            std::fs::create_dir_all(dir).map_err(|source| FeatureError::Io {
                path: dir.into(),
                source,
            })?;
        }
        let tmp = p.with_extension("tmp");
        candle_core::safetensors::save(
            &std::collections::HashMap::from([("vision".to_string(), t.clone())]),
            &tmp,
        )
        .map_err(|source| FeatureError::Candle {
            path: tmp.clone(),
            source,
        })?;
        std::fs::rename(&tmp, p).map_err(|source| FeatureError::Io {
            path: p.clone(),
            source,
        })?;
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tokens that name their input: the mean of every image, as one token.
    struct MeanBackbone;

    impl VisionBackbone for MeanBackbone {
        fn name(&self) -> &str {
            "mean"
        }
        fn input_size(&self) -> usize {
            4
        }
        fn token_dim(&self) -> usize {
            1
        }
        fn num_tokens(&self) -> usize {
            1
        }
        fn encode(&self, images: &Tensor) -> candle_core::Result<Tensor> {
            images.flatten_from(1)?.mean_keepdim(1)?.unsqueeze(2)
        }
    }

    #[test]
    fn batches_on_threads_come_back_in_order() {
        let inputs: Vec<Tensor> = (0..7)
            .map(|i| (ramp(1 + i % 3, 4) + i as f64).unwrap())
            .collect();
        let want = encode_batches(&MeanBackbone, &inputs, 1).unwrap();
        for threads in [2, 3, 4, 9] {
            let got = encode_batches(&MeanBackbone, &inputs, threads).unwrap();
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                assert_eq!(
                    g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    w.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    "{threads} threads"
                );
            }
        }
    }

    fn ramp(b: usize, s: usize) -> Tensor {
        let v: Vec<f32> = (0..b * 3 * s * s)
            .map(|i| (i % (s * s)) as f32 / (s * s) as f32)
            .collect();
        Tensor::from_vec(v, (b, 3, s, s), &Device::Cpu).unwrap()
    }

    #[test]
    fn no_shift_no_colour_is_the_identity() {
        let x = ramp(2, 8);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let y = augment_images(&x, Augment::NONE, &mut rng).unwrap();
        let d = (x - y).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
    }

    #[test]
    fn shifts_move_pixels_and_stay_in_range() {
        let x = ramp(8, 16);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let aug = Augment {
            views: 1,
            shift_px: 3,
            color: 0.0,
        };
        let y = augment_images(&x, aug, &mut rng).unwrap();
        assert_eq!(y.dims4().unwrap(), (8, 3, 16, 16));
        let (lo, hi) = (
            y.min_all().unwrap().to_scalar::<f32>().unwrap(),
            y.max_all().unwrap().to_scalar::<f32>().unwrap(),
        );
        assert!(
            (0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi),
            "{lo} {hi}"
        );
        // At least one of eight images moved (the chance that none did is (1/49)^8).
        let moved = (0..8).any(|i| {
            let d = (x.get(i).unwrap() - y.get(i).unwrap())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            d > 0.0
        });
        assert!(moved);
        // A shifted image is the original moved by whole pixels: its interior holds values of
        // the ramp, row steps of 1/S^2 * S.
        let row = y.get(0).unwrap().get(0).unwrap().to_vec2::<f32>().unwrap();
        let step = row[8][4] - row[7][4];
        assert!(step == 0.0 || (step - 16.0 / 256.0).abs() < 1e-6, "{step}");
    }

    #[test]
    fn colour_changes_keep_the_range() {
        let x = ramp(4, 8);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let aug = Augment {
            views: 1,
            shift_px: 0,
            color: 0.1,
        };
        let y = augment_images(&x, aug, &mut rng).unwrap();
        let d = (&x - &y).unwrap().abs().unwrap().max_all().unwrap();
        let d = d.to_scalar::<f32>().unwrap();
        assert!(d > 0.0 && d < 0.25, "{d}");
    }
}
