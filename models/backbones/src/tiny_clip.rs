//! A small randomly initialised CLIP in the Hugging Face layout (`config.json`,
//! `model.safetensors` under Hugging Face's tensor names, a word-level `tokenizer.json`): 2 + 2
//! layers, 32 px images in 8 px patches (16 tokens of 48), 24-d text embeddings.
//!
//! No CLIP weights can be had on our machines, so this is what the tests (and anyone trying
//! `fiveshot pretrain --backbone clip` without a download) load through [`crate::Clip::load`],
//! the code a real `openai/clip-vit-base-patch16` download goes through.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use candle_transformers::models::clip::text_model::{
    Activation, ClipTextConfig, ClipTextTransformer,
};
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};

/// Image side, px.
pub const IMAGE: usize = 32;
/// Patch side, px.
pub const PATCH: usize = 8;
/// Vision token width.
pub const VISION_WIDTH: usize = 48;
/// Text tower width.
pub const TEXT_WIDTH: usize = 32;
/// Text embedding width.
pub const PROJECTION: usize = 24;
/// The tokenizer's words (any other word is `<unk>`).
pub const WORDS: [&str; 8] = ["pick", "up", "the", "red", "cube", "open", "drawer", "blue"];

/// `config.json`: a subset of a real Hugging Face `CLIPConfig`.
pub fn config_json() -> String {
    // A subset of a real HF CLIPConfig, plus fields we do not read (they must be ignored).
    serde_json::json!({
        "architectures": ["CLIPModel"],
        "model_type": "clip",
        "projection_dim": PROJECTION,
        "logit_scale_init_value": 2.6592,
        "text_config": {
            "vocab_size": WORDS.len() + 3,
            "hidden_size": TEXT_WIDTH,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "max_position_embeddings": 16,
            "hidden_act": "quick_gelu",
            "bos_token_id": 0,
            "eos_token_id": 1
        },
        "vision_config": {
            "hidden_size": VISION_WIDTH,
            "intermediate_size": 96,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "image_size": IMAGE,
            "patch_size": PATCH,
            "hidden_act": "quick_gelu",
            "layer_norm_eps": 1e-5
        }
    })
    .to_string()
}

/// A word-level tokenizer in tokenizer.json form: `<bos> words <eos>`, lower-cased.
pub fn tokenizer_json() -> String {
    let mut vocab = serde_json::Map::new();
    for (i, t) in ["<bos>", "<eos>", "<unk>"]
        .iter()
        .chain(WORDS.iter())
        .enumerate()
    {
        vocab.insert(t.to_string(), i.into());
    }
    serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [],
        "normalizer": {"type": "Lowercase"},
        "pre_tokenizer": {"type": "Whitespace"},
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<bos>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                       {"SpecialToken": {"id": "<eos>", "type_id": 0}}],
            "pair": [{"Sequence": {"id": "A", "type_id": 0}}, {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {
                "<bos>": {"id": "<bos>", "ids": [0], "tokens": ["<bos>"]},
                "<eos>": {"id": "<eos>", "ids": [1], "tokens": ["<eos>"]}
            }
        },
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<unk>"}
    })
    .to_string()
}

/// Random CLIP weights under Hugging Face's tensor names.
pub fn random_weights() -> candle_core::Result<HashMap<String, Tensor>> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let vision = ClipVisionConfig {
        embed_dim: VISION_WIDTH,
        activation: Activation::QuickGelu,
        intermediate_size: 96,
        num_hidden_layers: 2,
        num_attention_heads: 4,
        projection_dim: PROJECTION,
        num_channels: 3,
        image_size: IMAGE,
        patch_size: PATCH,
    };
    let text = ClipTextConfig {
        vocab_size: WORDS.len() + 3,
        embed_dim: TEXT_WIDTH,
        activation: Activation::QuickGelu,
        intermediate_size: 64,
        max_position_embeddings: 16,
        pad_with: None,
        num_hidden_layers: 2,
        num_attention_heads: 4,
        projection_dim: PROJECTION,
    };
    // candle only reads class_embedding when present: create it first so it is saved.
    vb.pp("vision_model.embeddings").get_with_hints(
        VISION_WIDTH,
        "class_embedding",
        candle_nn::init::DEFAULT_KAIMING_NORMAL,
    )?;
    ClipVisionTransformer::new(vb.pp("vision_model"), &vision)?;
    ClipTextTransformer::new(vb.pp("text_model"), &text)?;
    candle_nn::linear_no_bias(VISION_WIDTH, PROJECTION, vb.pp("visual_projection"))?;
    candle_nn::linear_no_bias(TEXT_WIDTH, PROJECTION, vb.pp("text_projection"))?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap poisoned".into()))?;
    Ok(data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect())
}

/// Writes the three files into `dir` (which must exist) with `weights`.
pub fn write(dir: &Path, weights: &HashMap<String, Tensor>) -> std::io::Result<()> {
    std::fs::write(dir.join("config.json"), config_json())?;
    std::fs::write(dir.join("tokenizer.json"), tokenizer_json())?;
    candle_core::safetensors::save(weights, dir.join("model.safetensors"))
        .map_err(std::io::Error::other)
}

/// A random tiny CLIP written into `dir` (created if missing).
pub fn write_random(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let weights = random_weights().map_err(std::io::Error::other)?;
    write(dir, &weights)
}
