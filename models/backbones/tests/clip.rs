//! CLIP loading, tested on a tiny randomly initialised CLIP that the test writes in the Hugging
//! Face layout (config.json, model.safetensors with HF tensor names, tokenizer.json): no real
//! CLIP weights can be had on our machines, but the loading code is the one a real
//! `openai/clip-vit-base-patch16` download goes through.

// Test helpers outside #[test] fns: panicking on failure is the point.
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use fiveshot_backbones::tiny_clip::{
    IMAGE, PATCH, PROJECTION, VISION_WIDTH, config_json, random_weights, write as write_clip,
};
use fiveshot_backbones::{Clip, Error, TextEncoder, VisionBackbone, max_abs, max_abs_diff};

#[test]
fn tiny_clip_loads_and_gives_patch_tokens_and_text_embeddings() {
    let dir = tempfile::tempdir().unwrap();
    let weights = random_weights().unwrap();
    assert!(weights.contains_key("vision_model.embeddings.class_embedding"));
    write_clip(dir.path(), &weights).unwrap();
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
    let mean = max_abs(&tokens.mean_keepdim(2).unwrap()).unwrap();
    let var = tokens.sqr().unwrap().mean_keepdim(2).unwrap();
    let var_err = max_abs(&(var - 1.0).unwrap()).unwrap();
    assert!(
        mean < 1e-4 && var_err < 1e-3,
        "mean {mean}, variance error {var_err}"
    );
    // Deterministic (class_embedding came from the file, not from a fresh random draw).
    let again = Clip::load(dir.path(), &Device::Cpu)
        .unwrap()
        .encode(&images)
        .unwrap();
    let diff = max_abs_diff(&tokens, &again).unwrap();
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
    write_clip(dir.path(), weights).unwrap();
    let err = Clip::load(dir.path(), &Device::Cpu).unwrap_err();
    (
        dir.path().join("model.safetensors").display().to_string(),
        err,
    )
}

#[test]
fn missing_class_embedding_is_an_error_not_a_random_draw() {
    let mut w = random_weights().unwrap();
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
    let mut w = random_weights().unwrap();
    let name = "text_model.encoder.layers.1.self_attn.q_proj.bias";
    assert!(w.remove(name).is_some());
    let (file, err) = load_err(&w);
    assert!(matches!(err, Error::MissingTensor { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains(&file) && msg.contains(name), "{msg}");
}

#[test]
fn wrong_shape_names_file_tensor_and_both_shapes() {
    let mut w = random_weights().unwrap();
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
