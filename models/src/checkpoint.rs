//! Checkpoints: a folder with `config.json` (kind, format version, model config) and
//! `weights.safetensors`. Loading checks every tensor against the model the config describes and
//! names the file and tensor on any mismatch.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// Format version written into `config.json`.
pub const FORMAT_VERSION: u32 = 1;
pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "weights.safetensors";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Config { path: PathBuf, message: String },
    #[error("{path}: missing tensor `{name}` (the model expects shape {expected:?})")]
    MissingTensor {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
    },
    #[error("{path}: tensor `{name}` has shape {found:?}, the model expects {expected:?}")]
    WrongShape {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("{path}: unexpected tensor `{name}`: the checkpoint does not match its config.json")]
    UnexpectedTensor { path: PathBuf, name: String },
    #[error("{path}: {source}")]
    Candle {
        path: PathBuf,
        source: candle_core::Error,
    },
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Envelope<C> {
    kind: String,
    version: u32,
    config: C,
}

/// Writes `config.json` and `weights.safetensors` into `dir` (created if needed). Each file is
/// written to a temporary name and renamed, so a crash never leaves a half-written checkpoint.
pub fn save<C: Serialize>(
    dir: &Path,
    kind: &str,
    config: &C,
    varmap: &VarMap,
) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(dir).map_err(|source| CheckpointError::Io {
        path: dir.into(),
        source,
    })?;
    let envelope = Envelope {
        kind: kind.to_string(),
        version: FORMAT_VERSION,
        config,
    };
    let json = serde_json::to_string_pretty(&envelope).map_err(|e| CheckpointError::Config {
        path: dir.join(CONFIG_FILE),
        message: e.to_string(),
    })?;
    write_atomic(&dir.join(CONFIG_FILE), json.as_bytes())?;
    let weights = dir.join(WEIGHTS_FILE);
    let tmp = dir.join(format!("{WEIGHTS_FILE}.tmp"));
    varmap
        .save(&tmp)
        .map_err(|source| CheckpointError::Candle {
            path: tmp.clone(),
            source,
        })?;
    std::fs::rename(&tmp, &weights).map_err(|source| CheckpointError::Io {
        path: weights,
        source,
    })
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|source| CheckpointError::Io {
        path: tmp.clone(),
        source,
    })?;
    std::fs::rename(&tmp, path).map_err(|source| CheckpointError::Io {
        path: path.into(),
        source,
    })
}

/// Reads the config of a checkpoint of the given kind.
pub fn load_config<C: DeserializeOwned>(dir: &Path, kind: &str) -> Result<C, CheckpointError> {
    let path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| CheckpointError::Io {
        path: path.clone(),
        source,
    })?;
    let envelope: Envelope<C> =
        serde_json::from_str(&text).map_err(|e| CheckpointError::Config {
            path: path.clone(),
            message: e.to_string(),
        })?;
    if envelope.kind != kind {
        return Err(CheckpointError::Config {
            path,
            message: format!(
                "this is a `{}` checkpoint, expected `{kind}`",
                envelope.kind
            ),
        });
    }
    if envelope.version != FORMAT_VERSION {
        return Err(CheckpointError::Config {
            path,
            message: format!(
                "format version {} is not supported (this build reads {FORMAT_VERSION})",
                envelope.version
            ),
        });
    }
    Ok(envelope.config)
}

/// Loads `dir/weights.safetensors` and checks it against `expected`, a VarMap of the model built
/// from the checkpoint's config: every expected tensor present with the same shape, nothing
/// extra. Returns the tensors, ready for [`VarBuilder::from_tensors`] or [`fill_varmap`].
pub fn load_weights(
    dir: &Path,
    expected: &VarMap,
    device: &Device,
) -> Result<HashMap<String, Tensor>, CheckpointError> {
    load_weights_skipping(dir, expected, &[], device)
}

/// [`load_weights`], with the tensors under the groups `other` (`"vision"` for `vision.*`)
/// allowed beside `expected`: another model reads them (they are returned too).
pub fn load_weights_skipping(
    dir: &Path,
    expected: &VarMap,
    other: &[&str],
    device: &Device,
) -> Result<HashMap<String, Tensor>, CheckpointError> {
    let path = dir.join(WEIGHTS_FILE);
    if !path.exists() {
        return Err(CheckpointError::Io {
            path,
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        });
    }
    let tensors = candle_core::safetensors::load(&path, device).map_err(|source| {
        CheckpointError::Candle {
            path: path.clone(),
            source,
        }
    })?;
    let data = expected
        .data()
        .lock()
        .map_err(|_| CheckpointError::Config {
            path: path.clone(),
            message: "model variables are poisoned".into(),
        })?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let want = data[name].dims().to_vec();
        match tensors.get(name) {
            None => {
                return Err(CheckpointError::MissingTensor {
                    path,
                    name: name.clone(),
                    expected: want,
                });
            }
            Some(t) if t.dims() != want.as_slice() => {
                return Err(CheckpointError::WrongShape {
                    path,
                    name: name.clone(),
                    expected: want,
                    found: t.dims().to_vec(),
                });
            }
            Some(_) => {}
        }
    }
    let mut extra: Vec<&String> = tensors
        .keys()
        .filter(|k| !data.contains_key(*k))
        .filter(|k| !other.iter().any(|g| k.starts_with(&format!("{g}."))))
        .collect();
    extra.sort();
    if let Some(name) = extra.first() {
        return Err(CheckpointError::UnexpectedTensor {
            path,
            name: (*name).clone(),
        });
    }
    Ok(tensors)
}

/// Copies loaded tensors into a VarMap's variables (to resume training).
pub fn fill_varmap(varmap: &VarMap, tensors: &HashMap<String, Tensor>) -> candle_core::Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap poisoned".into()))?;
    for (name, var) in data.iter() {
        if let Some(t) = tensors.get(name) {
            var.set(&t.to_dtype(var.dtype())?)?;
        }
    }
    Ok(())
}

/// A VarBuilder over plain tensors (no autograd tracking): for inference.
pub fn inference_builder(tensors: HashMap<String, Tensor>, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_tensors(tensors, DType::F32, device)
}
