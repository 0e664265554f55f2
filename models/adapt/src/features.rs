//! Episodes as model inputs: every sample's two camera frames through the frozen vision
//! backbone (once, cached on disk), proprioception and relative action chunks.
//!
//! The CPU path keeps backbones frozen and computes their tokens once per frame: a 2-core machine
//! runs EfficientNet-Lite0 on a frame in milliseconds but would spend most of a training budget
//! re-encoding the same frames every epoch. The cache is one safetensors file per episode and
//! backbone, named by the episode's file name, size and modification time, so a re-recorded or
//! recovered episode is encoded again.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use fiveshot_backbones::{Fit, RgbFrame, VisionBackbone, frames_to_tensor};
use fiveshot_recordings::dataset::Episode;

use crate::actions::{ACTION_DIM, PROPRIO_DIM, encode_action, pose_from_array, proprio};

/// One episode, encoded.
#[derive(Debug, Clone)]
pub struct EpisodeFeatures {
    pub path: PathBuf,
    pub task_id: String,
    pub instruction: String,
    pub seed: u64,
    /// `[samples, 2 (front, wrist), tokens, dim]`.
    pub vision: Tensor,
    /// Per sample.
    pub proprio: Vec<[f64; PROPRIO_DIM]>,
    /// Per sample: `horizon` relative action steps and whether each is inside the episode.
    pub actions: Vec<Vec<[f64; ACTION_DIM]>>,
    pub action_valid: Vec<Vec<bool>>,
    /// Per sample: the TCP pose (x y z qx qy qz qw), to turn predictions back into targets.
    pub tcp: Vec<[f64; 7]>,
}

impl EpisodeFeatures {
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
    let mut out = Vec::new();
    for chunk in frames.chunks(batch.max(2)) {
        let x =
            frames_to_tensor(chunk, backbone.input_size(), Fit::Stretch, device).map_err(candle)?;
        out.push(backbone.encode(&x).map_err(candle)?);
    }
    let tokens = Tensor::cat(&out, 0).map_err(candle)?;
    let (n, t, c) = tokens.dims3().map_err(candle)?;
    tokens.reshape((n / 2, 2, t, c)).map_err(candle)
}

/// Proprioception, actions and the TCP of every sample.
struct State {
    proprio: Vec<[f64; PROPRIO_DIM]>,
    actions: Vec<Vec<[f64; ACTION_DIM]>>,
    action_valid: Vec<Vec<bool>>,
    tcp: Vec<[f64; 7]>,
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
        "{stem}.{}-{}px.{}-{mtime}.safetensors",
        backbone.name(),
        backbone.input_size(),
        meta.len()
    )))
}

/// Encodes an episode, reading and writing the token cache in `cache_dir` when given.
pub fn episode_features(
    episode: &Episode,
    backbone: &dyn VisionBackbone,
    cache_dir: Option<&Path>,
    device: &Device,
) -> Result<EpisodeFeatures, FeatureError> {
    let expected = (
        episode.samples.len(),
        2,
        backbone.num_tokens(),
        backbone.token_dim(),
    );
    let cached = match cache_dir {
        Some(dir) => Some(cache_path(dir, &episode.path, backbone)?),
        None => None,
    };
    let from_cache = cached.as_ref().filter(|p| p.exists()).and_then(|p| {
        candle_core::safetensors::load(p, device)
            .ok()
            .and_then(|mut m| m.remove("vision"))
            .filter(|t| t.dims4().ok() == Some(expected))
    });
    let vision = match from_cache {
        Some(t) => t,
        None => {
            let t = encode_frames(episode, backbone, 32, device)?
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
            t
        }
    };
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
        proprio,
        actions,
        action_valid,
        tcp,
    })
}
