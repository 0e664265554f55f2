//! EfficientNet-Lite0 against the PyTorch reference (`efficientnet-lite-pytorch`, fixtures
//! written by scripts/make_reference_fixtures.py): ImageNet top-5 on three photos at 224 px,
//! and feature values at 128 px through our resize helper.

// Test helpers outside #[test] fns: panicking on failure is the point.
#![allow(clippy::unwrap_used)]

mod common;

use candle_core::{Device, IndexOp, Tensor};
use fiveshot_backbones::weights::Weights;
use fiveshot_backbones::{EfficientNetLite0, Fit, RgbFrame, VisionBackbone, frames_to_tensor};

fn image_tensor(file: &str, size: usize) -> Tensor {
    let (rgb, w, h) = common::read_png(file);
    let frame = RgbFrame {
        data: &rgb,
        width: w,
        height: h,
    };
    frames_to_tensor(&[frame], size, Fit::Stretch, &Device::Cpu).unwrap()
}

#[test]
fn imagenet_top5_matches_pytorch() {
    let Some(weights) = common::default_weights("imagenet_top5_matches_pytorch") else {
        return;
    };
    let w = Weights::load(&weights.efficientnet, &Device::Cpu).unwrap();
    let model = EfficientNetLite0::from_weights(&w, 224).unwrap();
    let reference = common::read_json("efficientnet_lite0_reference.json");
    let mut worst = 0f32;
    for img in reference["images"].as_array().unwrap() {
        let file = img["file"].as_str().unwrap();
        // The fixtures are 224x224 already: the resize helper is the identity here.
        let logits = model
            .classify(&image_tensor(file, 224))
            .unwrap()
            .i(0)
            .unwrap();
        let logits: Vec<f32> = logits.to_vec1().unwrap();
        let mut order: Vec<usize> = (0..logits.len()).collect();
        order.sort_by(|&a, &b| logits[b].total_cmp(&logits[a]));
        let want_ids: Vec<usize> = img["top5_ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let want_logits: Vec<f32> = img["top5_logits"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(order[..5], want_ids[..], "{file}: top-5 ids");
        for (id, want) in want_ids.iter().zip(&want_logits) {
            let diff = (logits[*id] - want).abs();
            worst = worst.max(diff);
            assert!(
                diff < 1e-3,
                "{file}: logit of class {id}: {} vs PyTorch {want}",
                logits[*id]
            );
        }
        println!("{file}: top-5 {:?} equal to PyTorch", &order[..5]);
    }
    println!("max |logit - PyTorch| over the top-5s: {worst:.2e}");
}

#[test]
fn tokens_at_128_px_match_pytorch_features() {
    let Some(weights) = common::default_weights("tokens_at_128_px_match_pytorch_features") else {
        return;
    };
    let w = Weights::load(&weights.efficientnet, &Device::Cpu).unwrap();
    let model = EfficientNetLite0::from_weights(&w, 128).unwrap();
    assert_eq!(
        (model.input_size(), model.num_tokens(), model.token_dim()),
        (128, 16, 1280)
    );
    let reference = common::read_json("efficientnet_lite0_reference.json");
    let mut worst_input = 0f32;
    let mut worst_feature = 0f32;
    for img in reference["images"].as_array().unwrap() {
        let file = img["file"].as_str().unwrap();
        // Our antialiased resize (224 -> 128) against torch's interpolate(antialias=True).
        let x = image_tensor(file, 128);
        let first_row: Vec<Vec<f32>> = x.i((0, .., 0, ..8)).unwrap().to_vec2().unwrap();
        for (c, row) in img["input128_first_row"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
        {
            for (i, v) in row.as_array().unwrap().iter().enumerate() {
                worst_input = worst_input.max((first_row[c][i] - v.as_f64().unwrap() as f32).abs());
            }
        }
        let tokens = model.encode(&x).unwrap();
        assert_eq!(tokens.dims(), &[1, 16, 1280]);
        let mean = tokens.mean_all().unwrap().to_scalar::<f32>().unwrap();
        let want_mean = img["features128_mean"].as_f64().unwrap() as f32;
        assert!(
            (mean - want_mean).abs() < 1e-3,
            "{file}: feature mean {mean} vs {want_mean}"
        );
        // features128_first16[token][channel]: token = y * 4 + x, channels 0..16.
        let got: Vec<Vec<f32>> = tokens.i((0, .., ..16)).unwrap().to_vec2().unwrap();
        for (t, row) in img["features128_first16"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
        {
            for (c, v) in row.as_array().unwrap().iter().enumerate() {
                let diff = (got[t][c] - v.as_f64().unwrap() as f32).abs();
                worst_feature = worst_feature.max(diff);
            }
        }
    }
    println!(
        "128 px: max |input - torch| {worst_input:.2e}, max |token - PyTorch| {worst_feature:.2e}"
    );
    assert!(
        worst_input < 1e-5,
        "resize differs from torch's antialiased bilinear: {worst_input}"
    );
    assert!(
        worst_feature < 2e-3,
        "tokens differ from PyTorch: {worst_feature}"
    );
}

#[test]
fn batch_of_two_equals_two_single_encodes() {
    let Some(weights) = common::default_weights("batch_of_two_equals_two_single_encodes") else {
        return;
    };
    let model = EfficientNetLite0::load(&weights.efficientnet, &Device::Cpu).unwrap();
    let s = model.input_size();
    assert_eq!(s, fiveshot_backbones::DEFAULT_INPUT_SIZE);
    assert_eq!(model.num_tokens(), (s / 32) * (s / 32));
    let a = image_tensor("chelsea_224.png", s);
    let b = image_tensor("coffee_224.png", s);
    let both = model.encode(&Tensor::cat(&[&a, &b], 0).unwrap()).unwrap();
    let single = Tensor::cat(&[model.encode(&a).unwrap(), model.encode(&b).unwrap()], 0).unwrap();
    let diff = fiveshot_backbones::max_abs_diff(&both, &single).unwrap();
    assert!(diff < 1e-4, "{diff}");
    // Wrong input size is refused rather than giving another number of tokens.
    let err = model
        .encode(&image_tensor("coffee_224.png", s + 32))
        .unwrap_err()
        .to_string();
    assert!(err.contains(&format!("{s}x{s}")), "{err}");
}

#[test]
fn wrong_weights_file_names_the_file_and_the_tensor() {
    let Some(weights) = common::default_weights("wrong_weights_file_names_the_file_and_the_tensor")
    else {
        return;
    };
    // The MiniLM file is a valid safetensors file without any EfficientNet tensor.
    let path = weights.minilm_dir.join("model.safetensors");
    let err = EfficientNetLite0::load(&path, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.safetensors") && err.contains("_conv_stem.weight"),
        "{err}"
    );
}
