//! CLIP (the BooST paper's backbone): candle-transformers' vision and text towers, loaded from a
//! local Hugging Face model directory (`config.json`, `model.safetensors`, `tokenizer.json`),
//! e.g. a download of `openai/clip-vit-base-patch16`. Nothing is fetched at run time.
//!
//! Vision tokens are the patch tokens of the last encoder layer (the class token dropped), put
//! through the tower's `post_layernorm` so they are on the scale CLIP's projection expects:
//! `[B, (image_size / patch_size)^2, hidden_size]`, row-major over the patch grid. Text
//! embeddings are the final-layer-normed hidden state at the end-of-text token (the last token,
//! since texts are encoded one at a time without padding), through `text_projection`,
//! L2-normalised: the `get_text_features` of Hugging Face, normalised.

use std::fmt;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, IndexOp, Module, Tensor};
use candle_nn::{LayerNorm, Linear};
use candle_transformers::models::clip::text_model::{
    Activation, ClipTextConfig, ClipTextTransformer,
};
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};
use serde::Deserialize;
use tokenizers::Tokenizer;

use crate::error::{Error, Result};
use crate::minilm::{l2_normalise, load_tokenizer, read_json};
use crate::weights::{Weights, candle_to_weights_error};
use crate::{TextEncoder, VisionBackbone};

/// CLIP's image normalisation (OpenAI's `preprocess`).
pub const CLIP_MEAN: [f32; 3] = [0.481_454_7, 0.457_827_5, 0.408_210_7];
/// CLIP's image normalisation (OpenAI's `preprocess`).
pub const CLIP_STD: [f32; 3] = [0.268_629_5, 0.261_302_6, 0.275_777_1];

/// The part of a Hugging Face `CLIPConfig` (`config.json`) this port reads. Unknown fields are
/// allowed: the file is Hugging Face's, with many fields that do not concern inference.
/// Defaults are Hugging Face's `CLIPTextConfig` / `CLIPVisionConfig` defaults.
#[derive(Debug, Clone, Deserialize)]
pub struct ClipConfig {
    #[serde(default = "default_projection_dim")]
    pub projection_dim: usize,
    pub text_config: ClipTextJson,
    pub vision_config: ClipVisionJson,
}

/// `text_config` of a Hugging Face CLIP `config.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct ClipTextJson {
    #[serde(default = "d_text_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_text_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_text_intermediate")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_text_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_text_positions")]
    pub max_position_embeddings: usize,
    #[serde(default = "d_act")]
    pub hidden_act: String,
}

/// `vision_config` of a Hugging Face CLIP `config.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct ClipVisionJson {
    #[serde(default = "d_vision_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_vision_intermediate")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_vision_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_image_size")]
    pub image_size: usize,
    #[serde(default = "d_patch_size")]
    pub patch_size: usize,
    #[serde(default = "d_channels")]
    pub num_channels: usize,
    #[serde(default = "d_act")]
    pub hidden_act: String,
}

fn default_projection_dim() -> usize {
    512
}
fn d_text_vocab() -> usize {
    49408
}
fn d_text_hidden() -> usize {
    512
}
fn d_text_intermediate() -> usize {
    2048
}
fn d_layers() -> usize {
    12
}
fn d_text_heads() -> usize {
    8
}
fn d_text_positions() -> usize {
    77
}
fn d_act() -> String {
    "quick_gelu".to_string()
}
fn d_vision_hidden() -> usize {
    768
}
fn d_vision_intermediate() -> usize {
    3072
}
fn d_vision_heads() -> usize {
    12
}
fn d_image_size() -> usize {
    224
}
fn d_patch_size() -> usize {
    32
}
fn d_channels() -> usize {
    3
}

impl ClipConfig {
    fn check(&self, path: &Path) -> Result<()> {
        let unsupported = |reason: String| Error::Unsupported {
            path: path.to_path_buf(),
            reason,
        };
        for (tower, act) in [
            ("text", &self.text_config.hidden_act),
            ("vision", &self.vision_config.hidden_act),
        ] {
            if act != "quick_gelu" {
                return Err(unsupported(format!(
                    "{tower}_config.hidden_act is `{act}`; candle's CLIP supports quick_gelu only"
                )));
            }
        }
        let v = &self.vision_config;
        if v.patch_size == 0 || !v.image_size.is_multiple_of(v.patch_size) {
            return Err(unsupported(format!(
                "vision image_size {} is not a multiple of patch_size {}",
                v.image_size, v.patch_size
            )));
        }
        if v.num_channels != 3 {
            return Err(unsupported(format!(
                "vision num_channels {} (RGB needs 3)",
                v.num_channels
            )));
        }
        Ok(())
    }

    fn text(&self) -> ClipTextConfig {
        let t = &self.text_config;
        ClipTextConfig {
            vocab_size: t.vocab_size,
            embed_dim: t.hidden_size,
            activation: Activation::QuickGelu,
            intermediate_size: t.intermediate_size,
            max_position_embeddings: t.max_position_embeddings,
            pad_with: None,
            num_hidden_layers: t.num_hidden_layers,
            num_attention_heads: t.num_attention_heads,
            projection_dim: self.projection_dim,
        }
    }

    fn vision(&self) -> ClipVisionConfig {
        let v = &self.vision_config;
        ClipVisionConfig {
            embed_dim: v.hidden_size,
            activation: Activation::QuickGelu,
            intermediate_size: v.intermediate_size,
            num_hidden_layers: v.num_hidden_layers,
            num_attention_heads: v.num_attention_heads,
            projection_dim: self.projection_dim,
            num_channels: v.num_channels,
            image_size: v.image_size,
            patch_size: v.patch_size,
        }
    }

    /// Tensors whose absence candle would not notice (it invents `class_embedding`) or that we
    /// read ourselves, with their shapes.
    fn required_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let v = &self.vision_config;
        let t = &self.text_config;
        let patches = (v.image_size / v.patch_size).pow(2);
        vec![
            (
                "vision_model.embeddings.class_embedding".into(),
                vec![v.hidden_size],
            ),
            (
                "vision_model.embeddings.patch_embedding.weight".into(),
                vec![v.hidden_size, v.num_channels, v.patch_size, v.patch_size],
            ),
            (
                "vision_model.embeddings.position_embedding.weight".into(),
                vec![patches + 1, v.hidden_size],
            ),
            (
                "vision_model.post_layernorm.weight".into(),
                vec![v.hidden_size],
            ),
            (
                "vision_model.post_layernorm.bias".into(),
                vec![v.hidden_size],
            ),
            (
                "text_model.embeddings.token_embedding.weight".into(),
                vec![t.vocab_size, t.hidden_size],
            ),
            (
                "text_model.embeddings.position_embedding.weight".into(),
                vec![t.max_position_embeddings, t.hidden_size],
            ),
            (
                "text_projection.weight".into(),
                vec![self.projection_dim, t.hidden_size],
            ),
        ]
    }
}

/// Frozen CLIP: a [`VisionBackbone`] (patch tokens) and a [`TextEncoder`] (projected text).
pub struct Clip {
    vision: ClipVisionTransformer,
    post_layernorm: LayerNorm,
    text: ClipTextTransformer,
    text_projection: Linear,
    tokenizer: Tokenizer,
    config: ClipConfig,
    mean: Tensor,
    std: Tensor,
    device: Device,
    dir: PathBuf,
}

impl fmt::Debug for Clip {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Clip")
            .field("dir", &self.dir)
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

impl Clip {
    /// Loads a Hugging Face CLIP directory: `config.json`, `model.safetensors`, `tokenizer.json`.
    pub fn load(hf_dir: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let dir = hf_dir.as_ref();
        if !dir.is_dir() {
            return Err(Error::NotFound {
                what: "CLIP model directory",
                path: dir.to_path_buf(),
                hint: " (a Hugging Face CLIP download: config.json, model.safetensors, tokenizer.json)".into(),
            });
        }
        let config_path = dir.join("config.json");
        let config: ClipConfig = read_json(&config_path, "CLIP config.json")?;
        config.check(&config_path)?;
        let weights = Weights::load(&dir.join("model.safetensors"), device)?;
        weights.check(&config.required_tensors())?;
        let vb = weights.var_builder(device);
        let err = |e: candle_core::Error| candle_to_weights_error(weights.path(), &e);
        let vision =
            ClipVisionTransformer::new(vb.pp("vision_model"), &config.vision()).map_err(err)?;
        let text = ClipTextTransformer::new(vb.pp("text_model"), &config.text()).map_err(err)?;
        let post_layernorm = candle_nn::layer_norm(
            config.vision_config.hidden_size,
            1e-5,
            vb.pp("vision_model.post_layernorm"),
        )
        .map_err(err)?;
        let text_projection = candle_nn::linear_no_bias(
            config.text_config.hidden_size,
            config.projection_dim,
            vb.pp("text_projection"),
        )
        .map_err(err)?;
        let tokenizer = load_tokenizer(
            &dir.join("tokenizer.json"),
            config.text_config.max_position_embeddings,
        )?;
        let mean = Tensor::new(&CLIP_MEAN, device)?.reshape((1, 3, 1, 1))?;
        let std = Tensor::new(&CLIP_STD, device)?.reshape((1, 3, 1, 1))?;
        Ok(Self {
            vision,
            post_layernorm,
            text,
            text_projection,
            tokenizer,
            config,
            mean,
            std,
            device: device.clone(),
            dir: dir.to_path_buf(),
        })
    }

    /// The parsed `config.json`.
    pub fn config(&self) -> &ClipConfig {
        &self.config
    }
}

impl VisionBackbone for Clip {
    fn name(&self) -> &str {
        "clip"
    }

    fn input_size(&self) -> usize {
        self.config.vision_config.image_size
    }

    fn token_dim(&self) -> usize {
        self.config.vision_config.hidden_size
    }

    fn num_tokens(&self) -> usize {
        let v = &self.config.vision_config;
        (v.image_size / v.patch_size).pow(2)
    }

    fn encode(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let (_, c, h, w) = images.dims4()?;
        let s = self.input_size();
        if c != 3 || h != s || w != s {
            candle_core::bail!(
                "CLIP expects [B, 3, {s}, {s}] images, got {:?}",
                images.dims()
            );
        }
        let x = images.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        let states = self.vision.output_hidden_states(&x)?;
        // `states` holds one entry per layer, then the pooled output: take the last layer.
        let Some(last) = states.len().checked_sub(2).and_then(|i| states.get(i)) else {
            candle_core::bail!("CLIP vision tower has no encoder layers");
        };
        let patches = last.i((.., 1.., ..))?;
        self.post_layernorm.forward(&patches)
    }
}

impl TextEncoder for Clip {
    fn name(&self) -> &str {
        "clip"
    }

    fn dim(&self) -> usize {
        self.config.projection_dim
    }

    fn embed(&self, texts: &[&str]) -> candle_core::Result<Tensor> {
        if texts.is_empty() {
            return Tensor::zeros((0, self.dim()), DType::F32, &self.device);
        }
        let mut rows = Vec::with_capacity(texts.len());
        for text in texts {
            let enc = self.tokenizer.encode(*text, true).map_err(|e| {
                candle_core::Error::from(Error::Tokenizer {
                    path: self.dir.join("tokenizer.json"),
                    reason: e.to_string(),
                })
            })?;
            let ids = enc.get_ids();
            if ids.is_empty() {
                candle_core::bail!("CLIP tokenizer gave no tokens for {text:?}");
            }
            let ids = Tensor::new(ids, &self.device)?.unsqueeze(0)?;
            let hidden = self.text.forward_with_mask(&ids, usize::MAX)?;
            let last = hidden.dim(1)? - 1;
            rows.push(hidden.i((.., last, ..))?);
        }
        let pooled = Tensor::cat(&rows, 0)?;
        l2_normalise(&self.text_projection.forward(&pooled)?)
    }
}
