//! all-MiniLM-L6-v2 against sentence-transformers (fixture written by
//! scripts/make_reference_fixtures.py): every embedding within 1e-4, element-wise.

// Test helpers outside #[test] fns: panicking on failure is the point.
#![allow(clippy::unwrap_used)]

mod common;

use candle_core::Device;
use fiveshot_backbones::{MiniLm, TextEncoder};

#[test]
fn embeddings_match_sentence_transformers() {
    let Some(weights) = common::default_weights("embeddings_match_sentence_transformers") else {
        return;
    };
    let model = MiniLm::load(&weights.minilm_dir, &Device::Cpu).unwrap();
    assert_eq!(model.dim(), 384);
    let reference = common::read_json("minilm_reference.json");
    let sentences: Vec<&str> = reference["sentences"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    let want: Vec<Vec<f32>> = reference["embeddings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|row| {
            row.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect()
        })
        .collect();
    // All at once (padded to the longest) and one by one (no padding) must both match.
    let batch: Vec<Vec<f32>> = model.embed(&sentences).unwrap().to_vec2().unwrap();
    let mut worst = 0f32;
    for (i, s) in sentences.iter().enumerate() {
        let single: Vec<Vec<f32>> = model.embed(&[s]).unwrap().to_vec2().unwrap();
        for (got, how) in [(&batch[i], "batched"), (&single[0], "alone")] {
            let norm: f32 = got.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-5, "{s:?}: norm {norm}");
            for (g, w) in got.iter().zip(&want[i]) {
                let d = (g - w).abs();
                worst = worst.max(d);
                assert!(d < 1e-4, "{s:?} ({how}): {g} vs sentence-transformers {w}");
            }
        }
    }
    println!(
        "max |MiniLM - sentence-transformers| = {worst:.2e} over {} sentences",
        sentences.len()
    );
    assert_eq!(model.embed(&[]).unwrap().dims(), &[0, 384]);
}

#[test]
fn missing_dir_and_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("absent");
    let err = MiniLm::load(&missing, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains(&missing.display().to_string()), "{err}");
    let err = MiniLm::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("config.json"), "{err}");
}
