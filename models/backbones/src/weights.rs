//! A safetensors file held in memory, with lookups whose errors name the file and the tensor.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::error::{Error, Result};

/// All tensors of one safetensors file, loaded onto a device.
#[derive(Debug)]
pub struct Weights {
    path: PathBuf,
    device: Device,
    tensors: HashMap<String, Tensor>,
}

impl Weights {
    /// Reads every tensor of `path` onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::NotFound {
                what: "weights file",
                path: path.to_path_buf(),
                hint: String::new(),
            });
        }
        let tensors =
            candle_core::safetensors::load(path, device).map_err(|e| Error::read(path, &e))?;
        Ok(Self {
            path: path.to_path_buf(),
            device: device.clone(),
            tensors,
        })
    }

    /// The file these weights came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The device the tensors were loaded onto.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Whether the file has a tensor of this name.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// The tensor `name` as f32, checked to have shape `expected`.
    pub fn get(&self, name: &str, expected: &[usize]) -> Result<Tensor> {
        let t = self.tensors.get(name).ok_or_else(|| Error::MissingTensor {
            path: self.path.clone(),
            tensor: name.to_string(),
        })?;
        if t.dims() != expected {
            return Err(Error::WrongShape {
                path: self.path.clone(),
                tensor: name.to_string(),
                expected: expected.to_vec(),
                got: t.dims().to_vec(),
            });
        }
        Ok(t.to_dtype(DType::F32)?)
    }

    /// Checks that every tensor in `expected` is present with its shape, so that a model built
    /// through a [`VarBuilder`] (whose own errors do not name the file) fails with our error.
    pub fn check(&self, expected: &[(String, Vec<usize>)]) -> Result<()> {
        for (name, shape) in expected {
            self.get(name, shape)?;
        }
        Ok(())
    }

    /// A frozen VarBuilder over these tensors (no gradient graph is recorded for inference).
    pub fn var_builder(&self, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_tensors(self.tensors.clone(), DType::F32, device)
    }
}

/// Turns the errors of a candle [`VarBuilder`] (which name the tensor but not the file) into
/// ours, which name both.
pub(crate) fn candle_to_weights_error(path: &Path, e: &candle_core::Error) -> Error {
    let mut inner = e;
    while let candle_core::Error::WithBacktrace { inner: i, .. }
    | candle_core::Error::Context { inner: i, .. }
    | candle_core::Error::WithPath { inner: i, .. } = inner
    {
        inner = i;
    }
    match inner {
        candle_core::Error::CannotFindTensor { path: tensor } => Error::MissingTensor {
            path: path.to_path_buf(),
            tensor: tensor.clone(),
        },
        candle_core::Error::UnexpectedShape { msg, expected, got }
            if msg.starts_with("shape mismatch for ") =>
        {
            Error::WrongShape {
                path: path.to_path_buf(),
                tensor: msg.trim_start_matches("shape mismatch for ").to_string(),
                expected: expected.dims().to_vec(),
                got: got.dims().to_vec(),
            }
        }
        _ => Error::read(path, e),
    }
}
