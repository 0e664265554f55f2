//! Shared by the integration tests: where the embedded weights are, and the fixtures.

#![allow(dead_code, clippy::unwrap_used)]

use std::path::PathBuf;

use fiveshot_backbones::DefaultWeights;

/// The embedded default weights, or `None` (with a message) when the models directory is
/// absent on a developer machine. Under CI (`CI` set) absence is a failure: `.ci/setup` always
/// puts them there.
pub fn default_weights(test: &str) -> Option<DefaultWeights> {
    match DefaultWeights::find(None) {
        Ok(w) => Some(w),
        Err(e) if std::env::var_os("CI").is_none() => {
            eprintln!("SKIPPED {test}: {e}");
            None
        }
        Err(e) => panic!("{test}: the weights must be present under CI: {e}"),
    }
}

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

pub fn read_json(name: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(fixture(name)).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// A fixture PNG as (RGB bytes, width, height).
pub fn read_png(name: &str) -> (Vec<u8>, usize, usize) {
    let img = image::open(fixture(name)).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w as usize, h as usize)
}
