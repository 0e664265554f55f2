//! Errors of corpus generation: each names the task, seed, file or folder it concerns.

use std::path::PathBuf;

use fiveshot_recordings::RecordingError;
use fiveshot_sim::SimError;
use fiveshot_tasks::TaskError;

/// Why a corpus could not be (fully) generated.
#[derive(Debug, thiserror::Error)]
pub enum CorpusError {
    /// A task id, task file or task folder that cannot be used.
    #[error(transparent)]
    Task(#[from] TaskError),
    /// Flags that do not describe a corpus (image size, camera rate, seed range, no tasks).
    #[error("invalid corpus settings: {0}")]
    Config(String),
    /// The output folder or a file in it.
    #[error("{}: {reason}", path.display())]
    Io { path: PathBuf, reason: String },
    /// A file in the output folder has the name of a planned episode but is not that episode.
    #[error(
        "{}: {reason}; move it out of the corpus folder (or delete it) and run again",
        path.display()
    )]
    Clash { path: PathBuf, reason: String },
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("simulator: {0}")]
    Sim(#[from] SimError),
    /// A message or frame that could not be encoded.
    #[error("encoding {what}: {reason}")]
    Encode { what: String, reason: String },
    /// One episode failed; `source` says how.
    #[error("task {task} seed {seed}: {source}")]
    Episode {
        task: String,
        seed: u64,
        #[source]
        source: Box<CorpusError>,
    },
    /// Stopped by Ctrl-C / SIGTERM (the episode in progress was discarded).
    #[error("interrupted")]
    Interrupted,
}

impl CorpusError {
    pub(crate) fn io(path: impl Into<PathBuf>, e: &std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            reason: e.to_string(),
        }
    }
}
