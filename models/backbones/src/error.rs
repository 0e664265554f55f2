//! One error type for every loader: what went wrong, with the file and the tensor it concerns.

use std::path::PathBuf;

/// Why a backbone could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A weights or config file (or a models directory) is not there.
    #[error("{what} not found at {path}{hint}")]
    NotFound {
        what: &'static str,
        path: PathBuf,
        /// Extra advice, e.g. "; run .ci/setup".
        hint: String,
    },
    /// A file exists but could not be read or parsed.
    #[error("reading {path}: {reason}")]
    Read { path: PathBuf, reason: String },
    /// A tensor the architecture needs is absent from the weights file.
    #[error("{path}: missing tensor `{tensor}`")]
    MissingTensor { path: PathBuf, tensor: String },
    /// A tensor is present with another shape than the architecture needs.
    #[error("{path}: tensor `{tensor}` has shape {got:?}, expected {expected:?}")]
    WrongShape {
        path: PathBuf,
        tensor: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    /// A config value this port does not support (e.g. a CLIP activation other than quick_gelu).
    #[error("{path}: unsupported config: {reason}")]
    Unsupported { path: PathBuf, reason: String },
    /// Tokenisation failed.
    #[error("tokenizer {path}: {reason}")]
    Tokenizer { path: PathBuf, reason: String },
    /// An unknown `BackboneKind` name.
    #[error("unknown backbone `{0}`: expected one of efficientnet-minilm, clip, scratch")]
    UnknownKind(String),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl Error {
    pub(crate) fn read(path: impl Into<PathBuf>, reason: &dyn std::fmt::Display) -> Self {
        Self::Read {
            path: path.into(),
            reason: reason.to_string(),
        }
    }
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl From<Error> for candle_core::Error {
    fn from(e: Error) -> Self {
        match e {
            Error::Candle(c) => c,
            other => candle_core::Error::Msg(other.to_string()),
        }
    }
}
