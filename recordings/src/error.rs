//! Errors of the recordings library: every variant names the file it concerns.

use std::path::PathBuf;

/// What went wrong with an episode file.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// Reading, creating, renaming or deleting a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Writing the episode failed (disk full, permissions, device gone). The episode is stopped;
    /// what was flushed before stays recoverable.
    #[error(
        "writing {}: {reason}; the episode was stopped (what was flushed before is recoverable with `fiveshot episodes recover {}`)",
        path.display(), path.display()
    )]
    Write { path: PathBuf, reason: String },
    /// The file is not MCAP at all (wrong magic, too short).
    #[error("{}: not an MCAP file: {reason}", path.display())]
    NotMcap { path: PathBuf, reason: String },
    /// The file is MCAP but damaged (truncated, bad CRC, unparsable record).
    #[error("{}: damaged MCAP: {reason}", path.display())]
    Damaged { path: PathBuf, reason: String },
    /// The file is valid MCAP but not a fiveshot episode (no episode metadata, other profile).
    #[error("{}: not a fiveshot episode: {reason}", path.display())]
    Foreign { path: PathBuf, reason: String },
    /// A metadata record lacks a key or holds a bad value.
    #[error("{}: metadata {record}: {reason}", path.display())]
    Metadata {
        path: PathBuf,
        record: String,
        reason: String,
    },
    /// A camera frame could not be compressed or decompressed.
    #[error("{topic}: {reason}")]
    Image { topic: String, reason: String },
    /// A message decoded but one of its fields cannot be used (a joint state without an arm
    /// joint, say).
    #[error("{}: {topic}: {field}: {reason}", path.display())]
    Field {
        path: PathBuf,
        topic: String,
        field: String,
        reason: String,
    },
    /// `fiveshot episodes verify` finds the file damaged, and it was to be trained on or
    /// reviewed: refused unless the caller allows damaged input (`--allow-damaged`).
    #[error(
        "{}: damaged episode, refused: {}{}; `fiveshot episodes verify {}` lists every problem; recover it (`fiveshot episodes recover`) or pass --allow-damaged to use its intact part",
        path.display(),
        problems.first().map(String::as_str).unwrap_or("unknown problem"),
        if problems.len() > 1 { format!(" (and {} more)", problems.len() - 1) } else { String::new() },
        path.display()
    )]
    Refused {
        path: PathBuf,
        problems: Vec<String>,
    },
    /// A message did not decode as its channel's type.
    #[error("{}: {source}", path.display())]
    Decode {
        path: PathBuf,
        #[source]
        source: fiveshot_msgs::DecodeError,
    },
}

impl RecordingError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// Classifies an MCAP reader error for `path`.
    pub(crate) fn from_mcap(path: impl Into<PathBuf>, err: &mcap::McapError) -> Self {
        let path = path.into();
        match err {
            mcap::McapError::BadMagic => Self::NotMcap {
                path,
                reason: "bad magic bytes".into(),
            },
            mcap::McapError::Io(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                Self::Damaged {
                    path,
                    reason: "file ends in the middle of a record (truncated)".into(),
                }
            }
            other => Self::Damaged {
                path,
                reason: describe_mcap_error(other),
            },
        }
    }

    /// An MCAP writer error while writing `path`.
    pub(crate) fn write(path: impl Into<PathBuf>, err: &mcap::McapError) -> Self {
        Self::Write {
            path: path.into(),
            reason: describe_mcap_error(err),
        }
    }
}

/// The MCAP error with its I/O cause spelled out (`McapError::Io` alone says only "I/O error").
pub(crate) fn describe_mcap_error(err: &mcap::McapError) -> String {
    match err {
        mcap::McapError::Io(e) => e.to_string(),
        mcap::McapError::Parse(e) => format!("record parse failed: {e}"),
        other => other.to_string(),
    }
}
