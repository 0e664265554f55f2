//! fiveshot episodes as a LeRobot dataset (format v3.0): `fiveshot export lerobot`.
//!
//! The layout LeRobot's `LeRobotDataset(repo_id, root=DIR)` reads (docs/LEROBOT.md):
//!
//! ```text
//! DIR/meta/info.json                                   fps, features (dtype, shape, names)
//! DIR/meta/stats.json                                  per feature min, max, mean, std, count
//! DIR/meta/tasks.parquet                               task (the instruction) -> task_index
//! DIR/meta/episodes/chunk-000/file-000.parquet         one row per episode: length, data and
//!                                                      video locations, per-episode stats
//! DIR/data/chunk-000/file-000.parquet                  one row per frame
//! DIR/videos/observation.images.<camera>/chunk-000/file-000.mp4
//!                                                      episodes concatenated, one per camera
//! ```
//!
//! Frames are the training dataset reader's samples ([`fiveshot_recordings::dataset`]) at
//! `--fps`: from the recording's real capture stamps, each camera's nearest frame and the
//! latest proprioception at or before the sample time, at the recorded image size. A frame's
//! `action` is the commanded target one period on (the TCP pose and gripper opening of the
//! latest target at or before it), what the operator or policy asked for next.

mod parquet_io;
mod stats;
mod video;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use fiveshot_recordings::dataset::{Dataset, DatasetConfig, Episode};
use fiveshot_robot::JOINT_NAMES;

pub use parquet_io::{DataRow, EpisodeRow};
pub use stats::{ChannelHistogram, Stats};
pub use video::{Codec, VideoWriter};

/// LeRobot's format version this writes.
pub const CODEBASE_VERSION: &str = "v3.0";
/// The cameras, in feature order: `observation.images.<camera>`.
pub const CAMERAS: [&str; 2] = ["front", "wrist"];
/// `action`'s names: the commanded TCP pose in `base_link` (m, quaternion x y z w) and the
/// gripper opening (m).
pub const ACTION_NAMES: [&str; 8] = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"];

/// `fiveshot export lerobot`.
#[derive(Clone, Debug, clap::Args)]
pub struct ExportArgs {
    /// Episode files (`.mcap`) or folders of them.
    #[arg(required = true)]
    pub episodes: Vec<PathBuf>,
    /// The dataset folder to create (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Frame rate of the dataset, Hz (the rate the recording is resampled to; LeRobot's is an
    /// integer). 10 is the rate the policies train at.
    #[arg(long, default_value_t = 10)]
    pub fps: u32,
    /// Video codec.
    #[arg(long, value_enum, default_value_t = Codec::Av1)]
    pub codec: Codec,
    /// `robot_type` in info.json; default: the episodes' robot model (`ur3`, `ur3e`).
    #[arg(long)]
    pub robot_type: Option<String>,
    /// Export the readable part of damaged episodes (`fiveshot episodes verify` finds them)
    /// instead of refusing them.
    #[arg(long)]
    pub allow_damaged: bool,
}

/// What an export wrote.
#[derive(Clone, Debug)]
pub struct Exported {
    pub out: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub tasks: Vec<String>,
    /// Frame size per camera (width, height).
    pub image_sizes: BTreeMap<String, (u32, u32)>,
}

/// `observation.state`'s names: the six arm joints (rad), then the gripper opening (m).
pub fn state_names() -> Vec<String> {
    JOINT_NAMES
        .iter()
        .map(|n| (*n).to_owned())
        .chain(std::iter::once("gripper".to_owned()))
        .collect()
}

/// Writes `args.episodes` as a LeRobot v3.0 dataset in `args.out`. On an error the folder's
/// partial contents are removed (it was new or empty); the episodes are only read.
pub fn export(args: &ExportArgs) -> anyhow::Result<Exported> {
    if args.fps == 0 {
        bail!("--fps 0: a positive rate in Hz");
    }
    let files = Dataset::files(&args.episodes)?;
    if files.is_empty() {
        bail!("no episode files in {:?}", args.episodes);
    }
    prepare_out(&args.out)?;
    let done = write_all(args, &files);
    if done.is_err() {
        let _ = std::fs::remove_dir_all(&args.out);
    }
    done
}

fn write_all(args: &ExportArgs, files: &[PathBuf]) -> anyhow::Result<Exported> {
    let fps = f64::from(args.fps);
    let cfg = DatasetConfig {
        rate_hz: fps,
        horizon: 1,
        front_size: None,
        wrist_size: None,
        allow_damaged: args.allow_damaged,
        ..DatasetConfig::default()
    };
    let bar = indicatif::ProgressBar::new(files.len() as u64);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{bar:30} {pos}/{len} episodes, {elapsed_precise}, ETA {eta}, {msg}",
    ) {
        bar.set_style(style);
    }
    let mut videos: Vec<Option<VideoWriter>> = CAMERAS.iter().map(|_| None).collect();
    let mut tasks: Vec<String> = Vec::new();
    let mut data: Vec<DataRow> = Vec::new();
    let mut episodes: Vec<EpisodeRow> = Vec::new();
    let mut robot_types: Vec<String> = Vec::new();
    for (index, path) in files.iter().enumerate() {
        bar.set_message(
            path.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        );
        let episode = load(path, &cfg)?;
        let task = episode.meta.instruction.clone();
        let task_index = match tasks.iter().position(|t| *t == task) {
            Some(i) => i,
            None => {
                tasks.push(task.clone());
                tasks.len() - 1
            }
        };
        if !robot_types.contains(&episode.meta.robot_model) {
            robot_types.push(episode.meta.robot_model.clone());
        }
        let from_index = data.len();
        let from_timestamp: Vec<f64> = videos
            .iter()
            .map(|v| v.as_ref().map_or(0.0, |v| v.frames() as f64 / fps))
            .collect();
        let mut histograms = vec![ChannelHistogram::default(); CAMERAS.len()];
        for (frame_index, s) in episode.samples.iter().enumerate() {
            for (c, camera) in CAMERAS.iter().enumerate() {
                let img = if c == 0 { &s.front } else { &s.wrist };
                let writer = match &mut videos[c] {
                    Some(w) => w,
                    slot => slot.insert(VideoWriter::create(
                        &video_path(&args.out, camera),
                        img.width(),
                        img.height(),
                        fps,
                        args.codec,
                    )?),
                };
                if writer.size() != img.dimensions() {
                    bail!(
                        "{}: {camera} frames are {}x{}, earlier episodes' {}x{}: one dataset holds one size per camera",
                        path.display(),
                        img.width(),
                        img.height(),
                        writer.size().0,
                        writer.size().1
                    );
                }
                writer
                    .push(img.as_raw())
                    .with_context(|| format!("{}: frame {frame_index}", path.display()))?;
                histograms[c].add_frame(img.as_raw());
            }
            let action = s.actions.first().copied().unwrap_or_default();
            data.push(DataRow {
                timestamp: (frame_index as f64 / fps) as f32,
                frame_index: frame_index as i64,
                episode_index: index as i64,
                index: data.len() as i64,
                task_index: task_index as i64,
                state: s
                    .joint_positions
                    .iter()
                    .copied()
                    .chain(std::iter::once(s.gripper_opening_m))
                    .map(|v| v as f32)
                    .collect(),
                action: action.iter().map(|v| *v as f32).collect(),
            });
        }
        let length = data.len() - from_index;
        episodes.push(EpisodeRow {
            episode_index: index as i64,
            task: task.clone(),
            length: length as i64,
            dataset_from_index: from_index as i64,
            dataset_to_index: data.len() as i64,
            video_from_timestamp: from_timestamp.clone(),
            video_to_timestamp: from_timestamp
                .iter()
                .map(|t| t + length as f64 / fps)
                .collect(),
            image_histograms: histograms,
            source: path.clone(),
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut image_sizes = BTreeMap::new();
    for (camera, writer) in CAMERAS.iter().zip(videos) {
        let Some(writer) = writer else {
            bail!("no {camera} frames in any episode");
        };
        image_sizes.insert((*camera).to_owned(), writer.size());
        writer.finish()?;
    }
    let robot_type = match (&args.robot_type, robot_types.as_slice()) {
        (Some(t), _) => t.clone(),
        (None, [one]) => one.clone(),
        (None, many) => bail!(
            "the episodes come from several robot models ({}): name one with --robot-type",
            many.join(", ")
        ),
    };
    parquet_io::write_dataset(
        &args.out,
        &parquet_io::Meta {
            fps: args.fps,
            robot_type: &robot_type,
            tasks: &tasks,
            image_sizes: &image_sizes,
            codec: args.codec,
        },
        &data,
        &episodes,
    )?;
    Ok(Exported {
        out: args.out.clone(),
        episodes: episodes.len(),
        frames: data.len(),
        tasks,
        image_sizes,
    })
}

/// One episode's samples, refused (naming it) when damaged without `--allow-damaged`, when
/// empty, or when a sample inside it was skipped (a dropped camera frame or stale state): a
/// LeRobot episode is one frame every `1 / fps`, without holes.
fn load(path: &Path, cfg: &DatasetConfig) -> anyhow::Result<Episode> {
    let mut set = Dataset::load(&[path.to_owned()], cfg)
        .with_context(|| format!("{}: reading the episode", path.display()))?;
    let Some(episode) = set.episodes.pop() else {
        bail!("{}: no episode", path.display());
    };
    if episode.samples.is_empty() {
        bail!(
            "{}: no samples at {} Hz (too short, or no camera frames)",
            path.display(),
            cfg.rate_hz
        );
    }
    let skipped = episode.stats.candidates - episode.stats.kept;
    if skipped > 0 {
        bail!(
            "{}: {skipped} of {} samples at {} Hz have no frame or state ({} without a front frame, {} without a wrist frame, {} with stale state): a LeRobot episode has no holes; export at a lower --fps or leave the episode out",
            path.display(),
            episode.stats.candidates,
            cfg.rate_hz,
            episode.stats.no_front_frame,
            episode.stats.no_wrist_frame,
            episode.stats.stale_state
        );
    }
    for (k, s) in episode.samples.iter().enumerate() {
        if s.joint_positions.len() != JOINT_NAMES.len() || s.actions.is_empty() {
            bail!(
                "{}: sample {k} lacks joint positions or an action",
                path.display()
            );
        }
    }
    Ok(episode)
}

/// `out` must not exist or be an empty folder: an export never mixes with other files.
fn prepare_out(out: &Path) -> anyhow::Result<()> {
    if out.exists() {
        let mut entries =
            std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))?;
        if entries.next().is_some() {
            bail!(
                "{}: exists and is not empty; export into a new folder",
                out.display()
            );
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))
}

/// `videos/observation.images.<camera>/chunk-000/file-000.mp4`.
pub fn video_path(out: &Path, camera: &str) -> PathBuf {
    out.join("videos")
        .join(format!("observation.images.{camera}"))
        .join("chunk-000")
        .join("file-000.mp4")
}
