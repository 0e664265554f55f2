//! CLIP loading, tested on a tiny randomly initialised CLIP that the test writes in the Hugging
//! Face layout (config.json, model.safetensors with HF tensor names, tokenizer.json): no real
//! CLIP weights can be had on our machines, but the loading code is the one a real
//! `openai/clip-vit-base-patch16` download goes through.

// Test helpers outside #[test] fns: panicking on failure is the point.
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use candle_transformers::models::clip::text_model::{
    Activation, ClipTextConfig, ClipTextTransformer,
};
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};
use fiveshot_backbones::{Clip, Error, TextEncoder, VisionBackbone};

const IMAGE: usize = 32;
const PATCH: usize = 8;
const VISION_WIDTH: usize = 48;
const TEXT_WIDTH: usize = 32;
const PROJECTION: usize = 24;
const WORDS: [&str; 8] = ["pick", "up", "the", "red", "cube", "open", "drawer", "blue"];

fn config_json() -> String {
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
fn tokenizer_json() -> String {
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
fn random_weights() -> HashMap<String, Tensor> {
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
    vb.pp("vision_model.embeddings")
        .get_with_hints(
            VISION_WIDTH,
            "class_embedding",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )
        .unwrap();
    ClipVisionTransformer::new(vb.pp("vision_model"), &vision).unwrap();
    ClipTextTransformer::new(vb.pp("text_model"), &text).unwrap();
    candle_nn::linear_no_bias(VISION_WIDTH, PROJECTION, vb.pp("visual_projection")).unwrap();
    candle_nn::linear_no_bias(TEXT_WIDTH, PROJECTION, vb.pp("text_projection")).unwrap();
    let data = varmap.data().lock().unwrap();
    data.iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}

fn write_clip(dir: &Path, weights: &HashMap<String, Tensor>) {
    std::fs::write(dir.join("config.json"), config_json()).unwrap();
    std::fs::write(dir.join("tokenizer.json"), tokenizer_json()).unwrap();
    candle_core::safetensors::save(weights, dir.join("model.safetensors")).unwrap();
}

#[test]
fn tiny_clip_loads_and_gives_patch_tokens_and_text_embeddings() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_weights();
    assert!(weights.contains_key("vision_model.embeddings.class_embedding"));
    write_clip(dir.path(), &weights);
    let clip = Clip::load(dir.path(), &Device::Cpu).unwrap();

    let n = (IMAGE / PATCH).pow(2);
    assert_eq!(
        (clip.input_size(), clip.num_tokens(), clip.token_dim()),
        (IMAGE, n, VISION_WIDTH)
    );
    let images = Tensor::rand(0f32, 1f32, (2, 3, IMAGE, IMAGE), &Device::Cpu).unwrap();
    let tokens = clip.encode(&images).unwrap();
    assert_eq!(tokens.dims(), &[2, n, VISION_WIDTH]);
    // post_layernorm (weight 1, bias 0 here) was applied: every token has mean 0, variance 1.
    let mean = tokens
        .mean_keepdim(2)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let var = tokens.sqr().unwrap().mean_keepdim(2).unwrap();
    let var_err = (var - 1.0)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        mean < 1e-4 && var_err < 1e-3,
        "mean {mean}, variance error {var_err}"
    );
    // Deterministic (class_embedding came from the file, not from a fresh random draw).
    let again = Clip::load(dir.path(), &Device::Cpu)
        .unwrap()
        .encode(&images)
        .unwrap();
    let diff = (&tokens - again)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff < 1e-6, "two loads differ by {diff}");
    // Wrong input size is refused.
    assert!(
        clip.encode(&Tensor::zeros((1, 3, 64, 64), DType::F32, &Device::Cpu).unwrap())
            .is_err()
    );

    assert_eq!(TextEncoder::dim(&clip), PROJECTION);
    let texts = [
        "pick up the red cube",
        "open the drawer",
        "Pick up the red cube",
    ];
    let emb: Vec<Vec<f32>> = clip.embed(&texts).unwrap().to_vec2().unwrap();
    assert_eq!((emb.len(), emb[0].len()), (3, PROJECTION));
    for row in &emb {
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "norm {norm}");
    }
    let same: f32 = emb[0]
        .iter()
        .zip(&emb[2])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    let other: f32 = emb[0]
        .iter()
        .zip(&emb[1])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        same < 1e-6 && other > 1e-3,
        "same text {same}, other text {other}"
    );
}

fn load_err(weights: &HashMap<String, Tensor>) -> (String, Error) {
    let dir = tempfile::tempdir().unwrap();
    write_clip(dir.path(), weights);
    let err = Clip::load(dir.path(), &Device::Cpu).unwrap_err();
    (
        dir.path().join("model.safetensors").display().to_string(),
        err,
    )
}

#[test]
fn missing_class_embedding_is_an_error_not_a_random_draw() {
    let mut w = random_weights();
    w.remove("vision_model.embeddings.class_embedding");
    let (file, err) = load_err(&w);
    assert!(matches!(err, Error::MissingTensor { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains(&file) && msg.contains("vision_model.embeddings.class_embedding"),
        "{msg}"
    );
}

#[test]
fn missing_encoder_tensor_names_file_and_tensor() {
    let mut w = random_weights();
    let name = "text_model.encoder.layers.1.self_attn.q_proj.bias";
    assert!(w.remove(name).is_some());
    let (file, err) = load_err(&w);
    assert!(matches!(err, Error::MissingTensor { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains(&file) && msg.contains(name), "{msg}");
}

#[test]
fn wrong_shape_names_file_tensor_and_both_shapes() {
    let mut w = random_weights();
    let name = "vision_model.encoder.layers.0.mlp.fc1.weight";
    w.insert(
        name.to_string(),
        Tensor::zeros((95, VISION_WIDTH), DType::F32, &Device::Cpu).unwrap(),
    );
    let (file, err) = load_err(&w);
    assert!(matches!(err, Error::WrongShape { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains(&file) && msg.contains(name) && msg.contains("95") && msg.contains("96"),
        "{msg}"
    );
}

#[test]
fn bad_directories_and_configs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("clip-vit-base-patch16");
    let msg = Clip::load(&missing, &Device::Cpu).unwrap_err().to_string();
    assert!(msg.contains("clip-vit-base-patch16"), "{msg}");
    let msg = Clip::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("config.json"), "{msg}");
    // An activation candle's CLIP does not have.
    std::fs::write(
        dir.path().join("config.json"),
        config_json().replace("quick_gelu", "gelu"),
    )
    .unwrap();
    let msg = Clip::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("config.json") && msg.contains("gelu"), "{msg}");
}
