//! Session review in Rerun: `fiveshot review EPISODE.mcap|DIR`.
//!
//! - [`review`] is the subcommand: it opens each episode with `fiveshot-recordings`
//!   ([`EpisodeFile`]), logs it into one Rerun recording per episode with [`log_episode`], sends
//!   the [`blueprint::layout`], and saves an `.rrd` (`--save`), spawns a local viewer (`--spawn`,
//!   the default) or streams to a viewer over gRPC (`--connect`).
//! - [`log_episode`] logs the camera streams, joint states, gripper, TCP path (fiveshot-robot
//!   kinematics), commanded targets and policy actions, the URDF model animated per joint
//!   (Rerun's URDF importer tree and joint transforms), events, metadata and the sync report, on
//!   the `capture_time` and `frame` timelines.
//! - [`paths`] names every entity and timeline; docs/REVIEW.md describes the layout.

mod attention;
pub mod blueprint;
pub mod compare;
mod episode;
mod live;
pub mod paths;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use fiveshot_recordings::{EpisodeFile, RecordingError};

pub use episode::{Logged, log_episode};
pub use live::live;

/// Rerun application id of reviewed episodes (one recording per episode).
pub const APPLICATION_ID: &str = "fiveshot_review";

/// The default viewer address for `--connect` without a value.
pub const DEFAULT_CONNECT_URL: &str = "rerun+http://127.0.0.1:9876/proxy";

/// What went wrong reviewing an episode: every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ReviewError {
    /// The episode could not be read (not MCAP, damaged, foreign, unreadable).
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The robot model could not be loaded.
    #[error("{}: robot model: {reason}", path.display())]
    Urdf { path: PathBuf, reason: String },
    /// Rerun refused the data or the sink could not be opened.
    #[error("{}: rerun: {source}", path.display())]
    Rerun {
        path: PathBuf,
        #[source]
        source: rerun::RecordingStreamError,
    },
    /// The recording could not be written out to its sink.
    #[error("{}: rerun: flushing the recording: {reason}", path.display())]
    Flush { path: PathBuf, reason: String },
    /// The command line asked for something inconsistent.
    #[error("{0}")]
    Usage(String),
}

/// `fiveshot review`: episodes into the Rerun viewer or an `.rrd` file.
#[derive(Debug, Clone, clap::Args)]
pub struct ReviewArgs {
    /// Episode files (`.mcap`, interrupted `.mcap.part`) or folders of them.
    #[arg(required_unless_present = "live", value_name = "EPISODE.mcap|DIR")]
    pub inputs: Vec<PathBuf>,
    /// Stream robot ROBOT's running session from the bus instead of reviewing files.
    #[arg(long, value_name = "ROBOT", conflicts_with = "inputs")]
    pub live: Option<String>,
    /// `--live`: zenoh endpoints to connect to (default: the loopback hub, as every fiveshot
    /// process finds it).
    #[arg(long, value_name = "ENDPOINT", requires = "live")]
    pub bus_connect: Vec<String>,
    /// `--live`: a zenoh config file for the bus (the secure setup's `viewer.json5`, say).
    #[arg(long, value_name = "FILE", requires = "live")]
    pub bus_config: Option<PathBuf>,
    /// `--live`: allow a plain, unauthenticated endpoint off loopback (docs/BUS.md).
    #[arg(long, requires = "live")]
    pub insecure_network: bool,
    /// `--live`: the robot model to show (ur3, ur3e).
    #[arg(long, default_value = "ur3", requires = "live")]
    pub robot_model: String,
    /// `--live --spawn`: the viewer drops the oldest data beyond this (Rerun's --memory-limit).
    #[arg(long, default_value = "2GB")]
    pub memory_limit: String,
    /// `--live`: stop after this many seconds (Ctrl-C otherwise).
    #[arg(long, requires = "live")]
    pub duration_s: Option<f64>,
    /// Review damaged episodes (ones `fiveshot episodes verify` rejects: interrupted, cut,
    /// CRC mismatches, foreign schemas) as far as they read, saying how much that is; without
    /// it they are refused.
    #[arg(long, conflicts_with = "live")]
    pub allow_damaged: bool,
    /// Label every sample with this Stage I checkpoint's skill encoder (both code levels, on
    /// the timeline as `policy/skill/encoder/level_N` and a text track). The `fiveshot` binary
    /// labels (this crate does not link the models). A rollout's own codes, the ones its skill
    /// prior chose, show without it (`policy/skill/prior/level_N`).
    #[arg(long, value_name = "SKILLS", conflicts_with = "live")]
    pub skills: Option<PathBuf>,
    /// With `--skills`, instead of reviewing: a contact sheet of where each level-1 skill code
    /// starts across the episodes (one row per code, the front camera at each start, episodes
    /// taking turns), written as this PNG, and its legend printed.
    #[arg(long, value_name = "SHEET.png", requires = "skills")]
    pub compare: Option<PathBuf>,
    /// `--compare`: thumbnails per row.
    #[arg(long, default_value_t = 8, requires = "compare")]
    pub per_code: usize,
    /// Save to an .rrd file instead of showing (one episode), or into this folder as
    /// `<episode>.rrd` (several episodes).
    #[arg(long, value_name = "OUT.rrd", conflicts_with_all = ["spawn", "connect"])]
    pub save: Option<PathBuf>,
    /// Spawn a local viewer (the `rerun` binary on PATH, 0.36) and stream to it (the default).
    #[arg(long, conflicts_with = "connect")]
    pub spawn: bool,
    /// Stream to a running viewer over gRPC: `--connect` for the local default
    /// (rerun+http://127.0.0.1:9876/proxy), `--connect=URL` for another (the `=` keeps a URL
    /// apart from the episode paths).
    #[arg(
        long,
        value_name = "URL",
        num_args = 0..=1,
        require_equals = true,
        default_missing_value = DEFAULT_CONNECT_URL
    )]
    pub connect: Option<String>,
}

/// Where the recordings go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    Save(PathBuf),
    Spawn,
    Connect(String),
}

impl ReviewArgs {
    pub fn output(&self) -> Output {
        match (&self.save, &self.connect) {
            (Some(path), _) => Output::Save(path.clone()),
            (None, Some(url)) => Output::Connect(url.clone()),
            (None, None) => Output::Spawn,
        }
    }
}

/// One reviewed episode: the file, where it went, what was logged.
#[derive(Debug, Clone)]
pub struct Reviewed {
    pub episode: PathBuf,
    /// The .rrd written (for `--save`).
    pub rrd: Option<PathBuf>,
    pub logged: Logged,
    /// A damaged episode reviewed under `--allow-damaged`: what is wrong, how much was used.
    pub damage: Option<String>,
}

/// One episode's skill labels, made outside this crate (the Stage I encoder lives in the
/// models layer): each sample's capture stamp (ns, the episode's own clock) and its
/// residual-VQ codes, coarse first; and where the encoder's instruction queries looked.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SkillTrack {
    /// What labelled them (the Stage I folder), for the text track.
    pub source: String,
    pub samples: Vec<(i64, Vec<u32>)>,
    /// Per sample (stamped in its header): the task-aware encoder's attention over each
    /// camera's tokens, overlaid on the cameras (may be empty).
    pub attention: Vec<fiveshot_msgs::fiveshot_msgs::Attention>,
}

/// The episode files named by `inputs` (folders expanded, sorted by name).
pub fn episode_inputs(inputs: &[PathBuf]) -> Result<Vec<PathBuf>, ReviewError> {
    let mut out = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let found = fiveshot_recordings::episode_paths(input)?;
            if found.is_empty() {
                return Err(ReviewError::Usage(format!(
                    "{}: no episode files (*.mcap, *.mcap.part) in this folder",
                    input.display()
                )));
            }
            out.extend(found);
        } else {
            out.push(input.clone());
        }
    }
    Ok(out)
}

/// Opens and verifies every episode first (so a bad file fails before anything is written or
/// shown: a damaged one unless `--allow-damaged`), then logs each into its own recording.
pub fn review(args: &ReviewArgs) -> Result<Vec<Reviewed>, ReviewError> {
    review_labelled(args, &BTreeMap::new())
}

/// As [`review`], with the skill labels of some episodes (by path, as [`episode_inputs`]
/// lists them) logged beside their messages.
pub fn review_labelled(
    args: &ReviewArgs,
    skills: &BTreeMap<PathBuf, SkillTrack>,
) -> Result<Vec<Reviewed>, ReviewError> {
    let paths = episode_inputs(&args.inputs)?;
    let episodes = paths
        .iter()
        .map(|p| EpisodeFile::open(p))
        .collect::<Result<Vec<_>, _>>()?;
    let damage = paths
        .iter()
        .map(|p| fiveshot_recordings::verify(p).admit(args.allow_damaged))
        .collect::<Result<Vec<_>, _>>()?;
    let output = args.output();
    let save_dir = match &output {
        Output::Save(path) if episodes.len() > 1 || path.is_dir() => {
            std::fs::create_dir_all(path).map_err(|e| RecordingError::Io {
                path: path.clone(),
                source: e,
            })?;
            Some(path.clone())
        }
        _ => None,
    };
    let names = rrd_names(&paths)?;
    let mut out = Vec::new();
    for (((episode, damage), path), name) in episodes.iter().zip(damage).zip(&paths).zip(&names) {
        let rrd = match (&output, &save_dir) {
            (Output::Save(_), Some(dir)) => Some(dir.join(name)),
            (Output::Save(path), None) => Some(path.clone()),
            _ => None,
        };
        let logged = review_one(episode, &output, rrd.as_deref(), skills.get(path))?;
        out.push(Reviewed {
            episode: episode.path.clone(),
            rrd,
            logged,
            damage,
        });
    }
    Ok(out)
}

/// The `.rrd` name of each episode in a `--save` folder: [`rrd_name`], and where two episodes
/// of different folders share a file name (a session's `demos/` and `rollouts/` both start at
/// `_0000`), `<folder>-<name>.rrd` for each, so neither overwrites the other. Still equal:
/// an error naming both, before anything is written.
fn rrd_names(paths: &[PathBuf]) -> Result<Vec<String>, ReviewError> {
    let plain: Vec<String> = paths.iter().map(|p| rrd_name(p)).collect();
    let names: Vec<String> = paths
        .iter()
        .zip(&plain)
        .map(|(p, name)| {
            if plain.iter().filter(|n| *n == name).count() > 1 {
                let folder = p
                    .parent()
                    .and_then(Path::file_name)
                    .map(|f| f.to_string_lossy().into_owned())
                    .unwrap_or_default();
                format!("{folder}-{name}")
            } else {
                name.clone()
            }
        })
        .collect();
    let mut seen: BTreeMap<&str, &Path> = BTreeMap::new();
    for (name, path) in names.iter().zip(paths) {
        if let Some(first) = seen.insert(name, path) {
            return Err(ReviewError::Usage(format!(
                "{} and {} would both be saved as {name}: review them into separate folders",
                first.display(),
                path.display()
            )));
        }
    }
    Ok(names)
}

/// `pick_cube_0003.mcap` (or `.mcap.part`) to `pick_cube_0003.rrd`.
fn rrd_name(episode: &Path) -> String {
    let name = episode
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = name
        .strip_suffix(".mcap.part")
        .or_else(|| name.strip_suffix(".mcap"))
        .unwrap_or(&name);
    format!("{stem}.rrd")
}

fn review_one(
    episode: &EpisodeFile,
    output: &Output,
    rrd: Option<&Path>,
    skills: Option<&SkillTrack>,
) -> Result<Logged, ReviewError> {
    let rerun_err = |source| ReviewError::Rerun {
        path: episode.path.clone(),
        source,
    };
    let name = rrd_name(&episode.path);
    let builder = rerun::RecordingStreamBuilder::new(APPLICATION_ID)
        .recording_name(name.trim_end_matches(".rrd"));
    let rec = match (output, rrd) {
        (Output::Save(_), Some(path)) => builder.save(path),
        (Output::Connect(url), _) => builder.connect_grpc_opts(url.clone()),
        _ => builder.spawn(),
    }
    .map_err(rerun_err)?;
    let cameras: Vec<String> = episode.frames_per_camera().keys().cloned().collect();
    let cameras = if cameras.is_empty() {
        vec!["front".to_owned(), "wrist".to_owned()]
    } else {
        cameras
    };
    blueprint::layout(&cameras, paths::TIMELINE_CAPTURE)
        .send(
            &rec,
            rerun::blueprint::BlueprintActivation {
                make_active: true,
                make_default: true,
            },
        )
        .map_err(rerun_err)?;
    let mut logged = log_episode(&rec, episode)?;
    if let Some(track) = skills {
        let (labels, overlays) =
            episode::log_skill_track(&rec, track, &logged.camera_sizes).map_err(rerun_err)?;
        logged.skill_labels = labels;
        logged.attention_overlays += overlays;
    }
    rec.flush_blocking().map_err(|e| ReviewError::Flush {
        path: episode.path.clone(),
        reason: e.to_string(),
    })?;
    Ok(logged)
}

/// `fiveshot review`: reviews, then prints one line per episode.
pub fn run(args: &ReviewArgs) -> anyhow::Result<()> {
    run_labelled(args, &BTreeMap::new())
}

/// `fiveshot review` with the skill labels of `--skills` (made by the caller).
pub fn run_labelled(
    args: &ReviewArgs,
    skills: &BTreeMap<PathBuf, SkillTrack>,
) -> anyhow::Result<()> {
    if let Some(dir) = &args.skills
        && skills.is_empty()
    {
        anyhow::bail!(
            "--skills {}: the skill labels are made by the `fiveshot` binary (fiveshot review --skills)",
            dir.display()
        );
    }
    if let Some(out) = &args.compare {
        let sheet = compare::compare_sheet(skills, args.per_code, args.allow_damaged)?;
        compare::write_sheet(&sheet, out)?;
        println!(
            "{}\n{}: {} x {} px, {} codes",
            sheet.legend(),
            out.display(),
            sheet.width,
            sheet.height,
            sheet.rows.len()
        );
        return Ok(());
    }
    if let Some(robot) = &args.live {
        let stop = fiveshot_bus::stop_on_signals()?;
        let logged = live(robot, args, &stop)?;
        println!(
            "live {robot}: frames {:?}, {} joint states, {} targets, {} events, {} scene resets",
            logged.camera_frames,
            logged.joint_states,
            logged.targets,
            logged.events,
            logged.segments
        );
        return Ok(());
    }
    for r in review_labelled(args, skills)? {
        if let Some(note) = &r.damage {
            println!("WARNING: {note}");
        }
        let frames: Vec<String> = r
            .logged
            .camera_frames
            .iter()
            .map(|(camera, n)| format!("{camera} {n}"))
            .collect();
        let target = match &r.rrd {
            Some(rrd) => format!("saved {}", rrd.display()),
            None => "sent to the viewer".to_owned(),
        };
        let mut labels = String::new();
        if r.logged.skill_labels > 0 {
            labels += &format!(", {} skill labels", r.logged.skill_labels);
        }
        if r.logged.predicted_paths > 0 {
            labels += &format!(", {} predicted paths", r.logged.predicted_paths);
        }
        if r.logged.attention_overlays > 0 {
            labels += &format!(", {} attention overlays", r.logged.attention_overlays);
        }
        println!(
            "{}: {target}: frames {}, {} joint states, {} targets, {} events{labels}; URDF {}{}",
            r.episode.display(),
            if frames.is_empty() {
                "none".to_owned()
            } else {
                frames.join(", ")
            },
            r.logged.joint_states,
            r.logged.targets,
            r.logged.events,
            r.logged.urdf_source,
            r.logged
                .truncated
                .as_ref()
                .map(|t| format!("; data cut short: {t}"))
                .unwrap_or_default(),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        review: ReviewArgs,
    }

    fn parse(args: &[&str]) -> Result<ReviewArgs, clap::Error> {
        Cli::try_parse_from(std::iter::once("review").chain(args.iter().copied())).map(|c| c.review)
    }

    #[test]
    fn outputs_parse_and_conflict() {
        let a = parse(&["a.mcap"]).unwrap();
        assert_eq!(a.output(), Output::Spawn);
        let a = parse(&["a.mcap", "--connect"]).unwrap();
        assert_eq!(a.output(), Output::Connect(DEFAULT_CONNECT_URL.into()));
        // Without `=`, a following path stays an input, not the URL.
        let a = parse(&["--connect", "a.mcap", "b.mcap"]).unwrap();
        assert_eq!(a.inputs, [PathBuf::from("a.mcap"), PathBuf::from("b.mcap")]);
        assert_eq!(a.output(), Output::Connect(DEFAULT_CONNECT_URL.into()));
        let a = parse(&["--connect=rerun+http://10.0.0.2:9876/proxy", "a.mcap"]).unwrap();
        assert_eq!(
            a.output(),
            Output::Connect("rerun+http://10.0.0.2:9876/proxy".into())
        );
        let a = parse(&["a.mcap", "--save", "out.rrd"]).unwrap();
        assert_eq!(a.output(), Output::Save("out.rrd".into()));
        assert!(parse(&["a.mcap", "--save", "out.rrd", "--spawn"]).is_err());
        assert!(parse(&["a.mcap", "--spawn", "--connect"]).is_err());
        assert!(parse(&[]).is_err());
    }

    #[test]
    fn rrd_names_drop_the_episode_extensions() {
        assert_eq!(rrd_name(Path::new("d/pick_0003.mcap")), "pick_0003.rrd");
        assert_eq!(rrd_name(Path::new("pick_0004.mcap.part")), "pick_0004.rrd");
    }
}
