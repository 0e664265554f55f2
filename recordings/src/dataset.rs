//! The training dataset reader: episodes become aligned samples at a fixed rate.
//!
//! Alignment rule (docs/RECORDING.md), on the capture-stamp timeline (message headers, the
//! driver's clock):
//! - Sample times are `t_k = t0 + k / rate_hz`, from `t0` = the latest first stamp of the front
//!   camera, wrist camera, joint states and TCP pose, to the earliest last stamp of them.
//! - Each camera contributes the frame whose stamp is nearest to `t_k`; if that frame is more
//!   than `image_tolerance_ms` away (a dropped frame or a stalled camera), the sample is skipped
//!   and counted in [`AlignStats`], never filled with a stale frame.
//! - Proprioception (joints, TCP pose, gripper) is the latest message stamped at or before
//!   `t_k` (what a policy could have known at `t_k`), if no older than `state_tolerance_ms`.
//! - The action chunk is `horizon` steps `t_k + j / rate_hz`, `j = 1..=horizon`: the TCP pose
//!   and gripper opening of the latest `Target` stamped at or before that time (TCP-pose targets
//!   for the pose, targets with a gripper command for the gripper); where the episode has no
//!   such targets, the measured TCP pose / gripper opening at that time. Steps past the end of
//!   the episode repeat the last valid step (or, when none is valid, the hold target at `t_k`:
//!   the latest target at or before it, else the measured pose) and are marked invalid in
//!   `action_valid`.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use fiveshot_msgs::Message;
use fiveshot_msgs::fiveshot_msgs::{GripperState, Target};
use fiveshot_msgs::geometry_msgs::{Pose, PoseStamped};
use fiveshot_msgs::sensor_msgs::{CompressedImage, Image, JointState};
use image::RgbImage;

use crate::read::EpisodeFile;
use crate::sync::{JOINT_STATES_TOPIC, camera_of_topic};
use crate::{EpisodeMeta, RecordingError, images};

/// How samples are made.
#[derive(Clone, Debug)]
pub struct DatasetConfig {
    pub rate_hz: f64,
    /// Action chunk length H.
    pub horizon: usize,
    /// Front image size (width, height); `None` keeps the recorded size.
    pub front_size: Option<(u32, u32)>,
    /// Wrist image size (width, height); `None` keeps the recorded size.
    pub wrist_size: Option<(u32, u32)>,
    /// Largest distance from a sample time to the camera frame used for it.
    pub image_tolerance_ms: f64,
    /// Oldest proprioception used for a sample.
    pub state_tolerance_ms: f64,
    /// [`Dataset::load`] verifies every file first and refuses one that `fiveshot episodes
    /// verify` finds damaged ([`RecordingError::Refused`]); with this set it uses the part that
    /// reads instead, and says so in [`Episode::damage`].
    pub allow_damaged: bool,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self {
            rate_hz: 10.0,
            horizon: 10,
            front_size: Some((128, 128)),
            wrist_size: Some((128, 128)),
            // A 30 Hz camera has a frame within 16.7 ms of any time; 20 ms allows jitter but
            // not a dropped frame (then the nearest is >= 33 ms away).
            image_tolerance_ms: 20.0,
            // Three periods of a 125 Hz CB3 controller.
            state_tolerance_ms: 25.0,
            allow_damaged: false,
        }
    }
}

/// Dimension of one action step: TCP position (3), orientation quaternion x y z w (4), gripper
/// opening in metres (1).
pub const ACTION_DIM: usize = 8;

/// One aligned training sample.
#[derive(Clone, Debug)]
pub struct Sample {
    /// Index of the episode in the [`Dataset`].
    pub episode: usize,
    /// Sample time, ns on the capture clock, and seconds since the episode's `t0`.
    pub stamp_ns: i64,
    pub time_s: f64,
    pub front: RgbImage,
    pub wrist: RgbImage,
    /// The arm's joints in `fiveshot_robot::JOINT_NAMES` order, found by name in the joint
    /// state (a message without one of them is an error when the episode loads).
    pub joint_positions: Vec<f64>,
    /// The same order; empty when the joint states carry no velocities.
    pub joint_velocities: Vec<f64>,
    /// TCP pose in base_link: x y z (m), qx qy qz qw.
    pub tcp: [f64; 7],
    pub gripper_opening_m: f64,
    /// `horizon` rows of [`ACTION_DIM`].
    pub actions: Vec<[f64; ACTION_DIM]>,
    pub action_valid: Vec<bool>,
}

/// Why candidate sample times were skipped.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AlignStats {
    pub candidates: usize,
    pub kept: usize,
    pub no_front_frame: usize,
    pub no_wrist_frame: usize,
    pub stale_state: usize,
}

/// One episode's samples.
#[derive(Clone, Debug)]
pub struct Episode {
    pub path: PathBuf,
    pub meta: EpisodeMeta,
    pub samples: Vec<Sample>,
    pub stats: AlignStats,
    /// A damaged file used under [`DatasetConfig::allow_damaged`]: what is wrong and how much
    /// of it was used.
    pub damage: Option<String>,
}

/// A set of episodes as samples.
#[derive(Clone, Debug, Default)]
pub struct Dataset {
    pub episodes: Vec<Episode>,
}

impl Dataset {
    /// Loads every episode of `paths` (files or folders of episodes). Interrupted `.part` files
    /// are left out: recover them first. Each file is verified first (as `fiveshot episodes
    /// verify`): a damaged one is refused, naming it and its first problem, unless
    /// [`DatasetConfig::allow_damaged`] (then its readable part is used and
    /// [`Episode::damage`] says how much that is).
    pub fn load(paths: &[PathBuf], cfg: &DatasetConfig) -> Result<Self, RecordingError> {
        let files = Self::files(paths)?;
        let mut episodes = Vec::new();
        for (i, f) in files.iter().enumerate() {
            let note = crate::verify(f).admit(cfg.allow_damaged)?;
            let mut episode = load_episode(f, i, cfg)?;
            if let Some(note) = note {
                tracing::warn!("{note}");
                episode.damage = Some(note);
            }
            episodes.push(episode);
        }
        Ok(Self { episodes })
    }

    /// The episode files [`Self::load`] would load, in its order: files as given, folders'
    /// episodes, interrupted `.part` files left out. With [`load_episode`], a caller can load
    /// one episode at a time (a corpus larger than memory).
    pub fn files(paths: &[PathBuf]) -> Result<Vec<PathBuf>, RecordingError> {
        let mut files = Vec::new();
        for p in paths {
            if p.is_dir() {
                files.extend(
                    crate::episode_paths(p)?
                        .into_iter()
                        .filter(|f| crate::format::final_path_of_part(f).is_none()),
                );
            } else {
                files.push(p.clone());
            }
        }
        Ok(files)
    }

    /// Every sample of every episode, in order.
    pub fn samples(&self) -> impl Iterator<Item = &Sample> {
        self.episodes.iter().flat_map(|e| e.samples.iter())
    }

    pub fn len(&self) -> usize {
        self.episodes.iter().map(|e| e.samples.len()).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Stamped values of one stream, sorted by stamp.
struct Series<T> {
    stamps: Vec<i64>,
    values: Vec<T>,
}

impl<T> Default for Series<T> {
    fn default() -> Self {
        Self {
            stamps: Vec::new(),
            values: Vec::new(),
        }
    }
}

impl<T> Series<T> {
    fn push(&mut self, stamp: i64, value: T) {
        self.stamps.push(stamp);
        self.values.push(value);
    }

    fn sort(&mut self) {
        let mut idx: Vec<usize> = (0..self.stamps.len()).collect();
        idx.sort_by_key(|&i| self.stamps[i]);
        let stamps = idx.iter().map(|&i| self.stamps[i]).collect();
        let mut values: Vec<Option<T>> = self.values.drain(..).map(Some).collect();
        self.values = idx.iter().filter_map(|&i| values[i].take()).collect();
        self.stamps = stamps;
    }

    /// Index of the latest entry stamped at or before `t`.
    fn latest_at(&self, t: i64) -> Option<usize> {
        self.stamps.partition_point(|&s| s <= t).checked_sub(1)
    }

    /// Index of the entry nearest to `t`.
    fn nearest(&self, t: i64) -> Option<usize> {
        let i = self.stamps.partition_point(|&s| s < t);
        let after = (i < self.stamps.len()).then_some(i);
        let before = i.checked_sub(1);
        match (before, after) {
            (Some(b), Some(a)) => Some(if t - self.stamps[b] <= self.stamps[a] - t {
                b
            } else {
                a
            }),
            (b, a) => b.or(a),
        }
    }

    fn first(&self) -> Option<i64> {
        self.stamps.first().copied()
    }

    fn last(&self) -> Option<i64> {
        self.stamps.last().copied()
    }
}

fn pose_array(p: &Pose) -> [f64; 7] {
    [
        p.position.x,
        p.position.y,
        p.position.z,
        p.orientation.x,
        p.orientation.y,
        p.orientation.z,
        p.orientation.w,
    ]
}

/// Loads one episode as samples (`index` is its number in the dataset).
pub fn load_episode(
    path: &Path,
    index: usize,
    cfg: &DatasetConfig,
) -> Result<Episode, RecordingError> {
    let file = EpisodeFile::open(path)?;
    let decode_err = |source| RecordingError::Decode {
        path: path.to_owned(),
        source,
    };
    // Pass 1: proprioception and targets decoded, frames only by stamp (their order in the file
    // is their number).
    let mut joints: Series<ArmJoints> = Series::default();
    let mut tcp: Series<[f64; 7]> = Series::default();
    let mut gripper: Series<f64> = Series::default();
    let mut pose_targets: Series<[f64; 7]> = Series::default();
    let mut gripper_targets: Series<f64> = Series::default();
    let mut frames: HashMap<&'static str, Series<usize>> = HashMap::new();
    let mut frame_counts: HashMap<&'static str, usize> = HashMap::new();
    for m in file.messages()? {
        let m = match m {
            Ok(m) => m,
            // The part that reads, for a damaged file the caller accepted.
            Err(_) if cfg.allow_damaged => break,
            Err(e) => return Err(e),
        };
        let topic = m.channel.topic.as_str();
        if let Some(camera) = camera_of_topic(topic).and_then(camera_key) {
            let stamp = frame_stamp(&m).map_err(decode_err)?;
            let n = frame_counts.entry(camera).or_insert(0);
            frames.entry(camera).or_default().push(stamp, *n);
            *n += 1;
            continue;
        }
        match topic {
            JOINT_STATES_TOPIC => {
                let js: JointState = fiveshot_msgs::decode(&m.data).map_err(decode_err)?;
                let arm = ArmJoints::of(&js).map_err(|(field, e)| RecordingError::Field {
                    path: path.to_owned(),
                    topic: topic.to_owned(),
                    field: field.to_owned(),
                    reason: e.to_string(),
                })?;
                joints.push(js.header.stamp.to_nanos(), arm);
            }
            "/tcp_pose" => {
                let p: PoseStamped = fiveshot_msgs::decode(&m.data).map_err(decode_err)?;
                tcp.push(p.header.stamp.to_nanos(), pose_array(&p.pose));
            }
            "/gripper/state" => {
                let g: GripperState = fiveshot_msgs::decode(&m.data).map_err(decode_err)?;
                gripper.push(g.header.stamp.to_nanos(), g.opening_m);
            }
            "/target" => {
                let t: Target = fiveshot_msgs::decode(&m.data).map_err(decode_err)?;
                let stamp = t.header.stamp.to_nanos();
                if t.mode == Target::MODE_TCP_POSE {
                    pose_targets.push(stamp, pose_array(&t.tcp_pose));
                }
                if t.has_gripper {
                    gripper_targets.push(stamp, t.gripper_opening_m);
                }
            }
            _ => {}
        }
    }
    for s in [&mut tcp, &mut pose_targets] {
        s.sort();
    }
    joints.sort();
    gripper.sort();
    gripper_targets.sort();
    let mut front = frames.remove("front").unwrap_or_default();
    let mut wrist = frames.remove("wrist").unwrap_or_default();
    front.sort();
    wrist.sort();

    let mut stats = AlignStats::default();
    let mut plan = Vec::new();
    let starts = [front.first(), wrist.first(), joints.first(), tcp.first()];
    let ends = [front.last(), wrist.last(), joints.last(), tcp.last()];
    let dt_ns = (1e9 / cfg.rate_hz.max(1e-3)).round() as i64;
    let img_tol = (cfg.image_tolerance_ms * 1e6) as i64;
    let state_tol = (cfg.state_tolerance_ms * 1e6) as i64;
    if let (Some(t0), Some(t_end)) = (
        starts
            .iter()
            .copied()
            .collect::<Option<Vec<_>>>()
            .and_then(|v| v.into_iter().max()),
        ends.iter()
            .copied()
            .collect::<Option<Vec<_>>>()
            .and_then(|v| v.into_iter().min()),
    ) {
        let mut t = t0;
        while t <= t_end {
            stats.candidates += 1;
            let pick = |s: &Series<usize>| {
                s.nearest(t)
                    .filter(|&i| (s.stamps[i] - t).abs() <= img_tol)
                    .map(|i| s.values[i])
            };
            let fresh = |s: &[i64]| {
                s.partition_point(|&x| x <= t)
                    .checked_sub(1)
                    .is_some_and(|i| t - s[i] <= state_tol)
            };
            match (pick(&front), pick(&wrist)) {
                (None, _) => stats.no_front_frame += 1,
                (_, None) => stats.no_wrist_frame += 1,
                (Some(f), Some(w)) => {
                    if fresh(&joints.stamps) && fresh(&tcp.stamps) {
                        plan.push((t, f, w));
                    } else {
                        stats.stale_state += 1;
                    }
                }
            }
            t += dt_ns;
        }
    }

    // Pass 2: decode only the frames the samples use.
    let wanted: [HashSet<usize>; 2] = [
        plan.iter().map(|p| p.1).collect(),
        plan.iter().map(|p| p.2).collect(),
    ];
    let mut decoded: [HashMap<usize, RgbImage>; 2] = [HashMap::new(), HashMap::new()];
    let sizes = [cfg.front_size, cfg.wrist_size];
    let mut counts = [0usize; 2];
    if !plan.is_empty() {
        for m in file.messages()? {
            let m = match m {
                Ok(m) => m,
                Err(_) if cfg.allow_damaged => break,
                Err(e) => return Err(e),
            };
            let Some(c) = camera_of_topic(&m.channel.topic)
                .and_then(camera_key)
                .map(|k| usize::from(k == "wrist"))
            else {
                continue;
            };
            let n = counts[c];
            counts[c] += 1;
            if !wanted[c].contains(&n) {
                continue;
            }
            let rgb = decode_frame(&m).map_err(|reason| RecordingError::Image {
                topic: format!("{}: {}", path.display(), m.channel.topic),
                reason,
            })?;
            let rgb = match sizes[c] {
                Some((w, h)) => images::resize(&rgb, w, h),
                None => rgb,
            };
            decoded[c].insert(n, rgb);
        }
    }

    let state_at = |t: i64| -> Option<([f64; 7], f64)> {
        let pose = match pose_targets.latest_at(t) {
            Some(i) => pose_targets.values[i],
            None => tcp.values[tcp.latest_at(t)?],
        };
        let grip = match gripper_targets.latest_at(t) {
            Some(i) => gripper_targets.values[i],
            None => gripper.latest_at(t).map_or(0.0, |i| gripper.values[i]),
        };
        Some((pose, grip))
    };
    let t_last = ends.iter().flatten().copied().min().unwrap_or(0);
    let t0 = plan.first().map_or(0, |p| p.0);
    let mut samples = Vec::with_capacity(plan.len());
    for (t, f, w) in plan {
        let (Some(front_img), Some(wrist_img)) = (decoded[0].get(&f), decoded[1].get(&w)) else {
            continue;
        };
        let (Some(ji), Some(ti)) = (joints.latest_at(t), tcp.latest_at(t)) else {
            continue;
        };
        let mut actions = Vec::with_capacity(cfg.horizon);
        let mut valid = Vec::with_capacity(cfg.horizon);
        // Padding starts from the hold target at t (the latest target at or before t, else the
        // measured pose): a chunk whose first step is already past the end says "stay", never
        // an all-zero pose (which the relative encoding turns into "dive to the base").
        let mut last = [0.0; ACTION_DIM];
        let (hold_pose, hold_grip) = state_at(t).unwrap_or((
            tcp.values[ti],
            gripper.latest_at(t).map_or(0.0, |i| gripper.values[i]),
        ));
        last[..7].copy_from_slice(&hold_pose);
        last[7] = hold_grip;
        for j in 1..=cfg.horizon {
            let tj = t + j as i64 * dt_ns;
            match state_at(tj).filter(|_| tj <= t_last) {
                Some((pose, grip)) => {
                    last[..7].copy_from_slice(&pose);
                    last[7] = grip;
                    valid.push(true);
                }
                None => valid.push(false),
            }
            actions.push(last);
        }
        let js = &joints.values[ji];
        samples.push(Sample {
            episode: index,
            stamp_ns: t,
            time_s: (t - t0) as f64 * 1e-9,
            front: front_img.clone(),
            wrist: wrist_img.clone(),
            joint_positions: js.position.to_vec(),
            joint_velocities: js.velocity.clone(),
            tcp: tcp.values[ti],
            gripper_opening_m: gripper.latest_at(t).map_or(0.0, |i| gripper.values[i]),
            actions,
            action_valid: valid,
        });
    }
    stats.kept = samples.len();
    Ok(Episode {
        path: path.to_owned(),
        meta: file.meta.clone(),
        samples,
        stats,
        damage: None,
    })
}

/// A joint state's arm joints, found by name ([`fiveshot_robot::joints_by_name`]): a message
/// without an arm joint is an error that names the field, never a 0.
struct ArmJoints {
    position: fiveshot_robot::Joints,
    /// Empty when the message carries no velocities.
    velocity: Vec<f64>,
}

impl ArmJoints {
    fn of(js: &JointState) -> Result<Self, (&'static str, fiveshot_robot::JointNameError)> {
        let position =
            fiveshot_robot::joints_by_name(&js.name, &js.position).map_err(|e| ("position", e))?;
        let velocity = if js.velocity.is_empty() {
            Vec::new()
        } else {
            fiveshot_robot::joints_by_name(&js.name, &js.velocity)
                .map_err(|e| ("velocity", e))?
                .to_vec()
        };
        Ok(Self { position, velocity })
    }
}

fn camera_key(camera: &str) -> Option<&'static str> {
    match camera {
        "front" => Some("front"),
        "wrist" => Some("wrist"),
        _ => None,
    }
}

fn frame_stamp(m: &mcap::Message<'_>) -> Result<i64, fiveshot_msgs::DecodeError> {
    let def = if m.channel.topic.ends_with("/compressed") {
        CompressedImage::DEF
    } else {
        Image::DEF
    };
    crate::format::cdr_stamp_ns(def, &m.data).ok_or(fiveshot_msgs::DecodeError {
        type_name: def.name,
        len: m.data.len(),
        kind: fiveshot_msgs::DecodeErrorKind::NoHeader,
    })
}

fn decode_frame(m: &mcap::Message<'_>) -> Result<RgbImage, String> {
    if m.channel.topic.ends_with("/compressed") {
        let c: CompressedImage = fiveshot_msgs::decode(&m.data).map_err(|e| e.to_string())?;
        images::decompress(&c)
    } else {
        let i: Image = fiveshot_msgs::decode(&m.data).map_err(|e| e.to_string())?;
        images::to_rgb(&i)
    }
}
