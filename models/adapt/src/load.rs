//! What `pretrain` and `adapt` both do first: load episodes as samples, encode them with the
//! frozen backbones (cached), and embed every distinct instruction once.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use candle_core::Device;
use fiveshot_backbones::{
    BackboneKind, Clip, DefaultWeights, EfficientNetLite0, MiniLm, TextEncoder, VisionBackbone,
};
use fiveshot_recordings::dataset::{Dataset, DatasetConfig};
use indicatif::{ProgressBar, ProgressStyle};

use crate::adapt::SkillBackbone;
use crate::data::Corpus;
use crate::features::{Augment, episode_features};

/// Samples at the reader's default rate and horizon, frames at their recorded size (the
/// backbone resizes them).
pub fn dataset_config() -> DatasetConfig {
    DatasetConfig {
        front_size: None,
        wrist_size: None,
        ..DatasetConfig::default()
    }
}

/// Loads `paths` (`what` names them in errors: "the corpus", "the demonstrations"), each
/// verified first: a damaged file is refused unless `allow_damaged`.
pub fn load_dataset(paths: &[PathBuf], what: &str, allow_damaged: bool) -> anyhow::Result<Dataset> {
    let cfg = DatasetConfig {
        allow_damaged,
        ..dataset_config()
    };
    let dataset = Dataset::load(paths, &cfg).with_context(|| format!("loading {what}"))?;
    for e in &dataset.episodes {
        if let Some(note) = &e.damage {
            println!("WARNING: {note}");
        }
    }
    if dataset.episodes.is_empty() {
        bail!("no episodes in {paths:?}");
    }
    Ok(dataset)
}

/// The frozen backbone pair a Stage I checkpoint was pretrained on, loaded.
pub enum Frozen {
    /// The embedded default.
    Default(EfficientNetLite0, MiniLm),
    /// CLIP from a local Hugging Face folder: both towers.
    Clip(Clip),
}

impl std::fmt::Debug for Frozen {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.kind().as_str())
    }
}

impl Frozen {
    /// The pair `record` names (`clip` needs its `clip_dir`), EfficientNet at its input size
    /// and tap; the embedded weights are looked up as [`DefaultWeights::find`] does.
    pub fn load(record: &SkillBackbone, device: &Device) -> anyhow::Result<Self> {
        match record.backbone {
            BackboneKind::EfficientnetMinilm => {
                let (vision, text) = DefaultWeights::find(None)?.load(device)?;
                let vision = vision
                    .with_input_size(record.input_size)?
                    .with_tap(record.tap);
                Ok(Self::Default(vision, text))
            }
            BackboneKind::Clip => {
                let Some(dir) = record.clip_dir.as_deref() else {
                    bail!("the clip backbone needs --clip-dir DIR (a Hugging Face CLIP folder)");
                };
                Ok(Self::Clip(Clip::load(dir, device)?))
            }
            BackboneKind::Scratch => bail!(
                "scratch is not a frozen backbone: it is trained with the policy (adapt --backbone scratch)"
            ),
        }
    }

    pub fn kind(&self) -> BackboneKind {
        match self {
            Self::Default(..) => BackboneKind::EfficientnetMinilm,
            Self::Clip(_) => BackboneKind::Clip,
        }
    }

    pub fn vision(&self) -> &dyn VisionBackbone {
        match self {
            Self::Default(v, _) => v,
            Self::Clip(c) => c,
        }
    }

    pub fn text(&self) -> &dyn TextEncoder {
        match self {
            Self::Default(_, t) => t,
            Self::Clip(c) => c,
        }
    }
}

/// The dataset encoded with `frozen` (and `augment`'s views), cached in `cache`.
pub fn encode(
    dataset: &Dataset,
    cache: &Path,
    augment: Augment,
    frozen: &Frozen,
    device: &Device,
) -> anyhow::Result<Corpus> {
    encode_with(
        dataset,
        Some(cache),
        augment,
        frozen.vision(),
        frozen.text(),
        device,
    )
}

/// The dataset encoded with `vision` (cached in `cache` when given) and `text`.
pub fn encode_with(
    dataset: &Dataset,
    cache: Option<&Path>,
    augment: Augment,
    vision: &dyn VisionBackbone,
    text: &dyn TextEncoder,
    device: &Device,
) -> anyhow::Result<Corpus> {
    let bar = progress(dataset.episodes.len() as u64, "episodes encoded");
    let mut episodes = Vec::with_capacity(dataset.episodes.len());
    for ep in &dataset.episodes {
        episodes.push(episode_features(ep, vision, cache, augment, device)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let text = embed_instructions(&episodes, text)?;
    Ok(Corpus { episodes, text })
}

/// The episodes in `paths` (files or folders; `what` names them in errors) loaded and encoded
/// one at a time, so only one episode's frames are ever in memory: a corpus larger than
/// memory. Each keeps every `stride`-th sample, its tokens in half precision when `compact`.
/// Tokens are cached in `cache` as [`encode`] caches them.
pub fn encode_streaming(
    paths: &[PathBuf],
    what: &str,
    cache: &Path,
    frozen: &Frozen,
    stride: usize,
    compact: bool,
    device: &Device,
) -> anyhow::Result<Corpus> {
    let files = Dataset::files(paths).with_context(|| format!("listing {what}"))?;
    if files.is_empty() {
        bail!("no episodes in {paths:?}");
    }
    let cfg = dataset_config();
    let bar = progress(files.len() as u64, "episodes encoded");
    let mut episodes = Vec::with_capacity(files.len());
    for (i, f) in files.iter().enumerate() {
        let ep = fiveshot_recordings::dataset::load_episode(f, i, &cfg)
            .with_context(|| format!("loading {what}"))?;
        let mut features =
            episode_features(&ep, frozen.vision(), Some(cache), Augment::NONE, device)?;
        drop(ep);
        features.subsample(stride)?;
        if compact {
            features.compact()?;
        }
        episodes.push(features);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let text = embed_instructions(&episodes, frozen.text())?;
    Ok(Corpus { episodes, text })
}

/// Every distinct instruction's sentence embedding.
fn embed_instructions(
    episodes: &[crate::features::EpisodeFeatures],
    text: &dyn TextEncoder,
) -> anyhow::Result<HashMap<String, Vec<f32>>> {
    let mut embeddings = HashMap::new();
    for e in episodes {
        if !embeddings.contains_key(&e.instruction) {
            let v = text
                .embed(&[e.instruction.as_str()])?
                .get(0)?
                .to_vec1::<f32>()?;
            embeddings.insert(e.instruction.clone(), v);
        }
    }
    Ok(embeddings)
}

/// A progress bar (drawn only on a terminal) over `len` units of `what`.
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template(&format!(
        "{{bar:30}} {{pos}}/{{len}} {what}, {{elapsed_precise}}, ETA {{eta}}, {{msg}}"
    )) {
        bar.set_style(style);
    }
    bar
}
