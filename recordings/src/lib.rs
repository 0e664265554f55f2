//! fiveshot episodes: one crash-safe MCAP file per demonstration, the tools around them, and the
//! dataset reader that turns them into training samples. No bus and no async runtime: the
//! recorder process that writes episodes from the bus is `fiveshot-recorder`.
//!
//! - [`EpisodeWriter`] writes one episode in the ROS 2 MCAP profile (`cdr` messages, `ros2msg`
//!   schemas, zstd chunks flushed at a bounded interval) as `NAME.mcap.part` and renames it to
//!   `NAME.mcap` when finished, with [`EpisodeMeta`] / [`EpisodeResult`] metadata, a
//!   [`SyncReport`], and the URDF and camera calibration as attachments.
//! - [`EpisodeFile`] reads what a file says about itself (summary, metadata) without reading
//!   the data; [`verify`] checks everything; [`recover`] rebuilds an interrupted file.
//! - [`dataset`] aligns episodes into fixed-rate samples (images, proprioception, action chunk).
//! - [`episodes`] is `fiveshot episodes list|info|verify|recover`.
//!
//! docs/RECORDING.md describes the file layout, the metadata keys and the crash-safety scheme.

mod cli;
pub mod dataset;
mod error;
pub mod format;
pub mod images;
mod read;
mod recover;
pub mod sync;
mod writer;

pub use cli::{
    EpisodesArgs, EpisodesCommand, episodes, info as info_text, list as list_table, verify_dir,
};
pub use error::RecordingError;
pub(crate) use error::describe_mcap_error;
pub use format::{EpisodeMeta, EpisodeResult, Label};
pub use images::ImageFormat;
pub use read::{
    AttachmentInfo, ChannelInfo, EpisodeFile, Verification, episode_paths, read_messages, verify,
};
pub use recover::{Recovered, default_output, recover};
pub use sync::{LeftOut, LeftOutReason, SyncConfig, SyncReport, SyncTracker};
pub use writer::{Attachment, EpisodeWriter, FinishedEpisode, WriterOptions};

/// The MCAP topic of a camera's frames: `/camera/<name>/image`, or `.../image/compressed`.
pub fn camera_topic(camera: &str, compressed: bool) -> String {
    if compressed {
        format!("/camera/{camera}/image/compressed")
    } else {
        format!("/camera/{camera}/image")
    }
}
