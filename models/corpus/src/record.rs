//! One corpus episode: the task's expert drives a fresh simulator in lockstep
//! ([`fiveshot_sim::episode::run_observed`]) and everything the live driver would publish is
//! written, as `fiveshot record` writes it, to one episode file.
//!
//! What a live `fiveshot sim` + `fiveshot teleop --device expert` + `fiveshot record` session
//! writes, and what is written here in the same order and from the same message builders
//! ([`fiveshot_sim::messages`]):
//! - at the start: the latched camera infos and driver status, then the `START` event;
//! - per target: `/target` (the expert's, stamped when it is handed to the simulator);
//! - per controller cycle: `/clock`, `/joint_states`, `/gripper/state`, `/tcp_pose`, motion
//!   events as `/safety/events`; when the cameras are due `/tf` and, per camera,
//!   `/camera/<name>/camera_info` and the frame (raw, or compressed as the recorder does);
//!   `/status` every 0.5 s of simulation time;
//! - at the end: `END_SUCCESS` / `END_FAILURE`, the result and sync records, the calibrations.
//!
//! Capture stamps are simulation time exactly as the driver stamps them. The MCAP log time
//! (the recorder's receive time) is the episode's wall-clock start plus the simulation time:
//! the episode reads as if it had been recorded live in real time.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use fiveshot_bus::{Camera, topics};
use fiveshot_motion::MotionEvent;
use fiveshot_msgs::Message;
use fiveshot_msgs::fiveshot_msgs::{EpisodeEvent, Target};
use fiveshot_msgs::sensor_msgs::CameraInfo;
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::format::{self, EpisodeMeta, Label};
use fiveshot_recordings::{Attachment, EpisodeWriter, ImageFormat, WriterOptions, camera_topic};
use fiveshot_sim::episode::run_observed;
use fiveshot_sim::messages::{self, STATUS_PERIOD_S};
use fiveshot_sim::{EpisodeLimits, EpisodeObserver, Frame, Sim, SimConfig, TargetOutcome};
use fiveshot_tasks::{Expert, Task};

use crate::CorpusError;
use crate::plan::Job;
use crate::vary::{DartNoise, VariationPool};

/// `operator` of corpus episodes, and the note of their END event (as the expert device's).
pub const OPERATOR: &str = "expert";

/// How episodes are simulated and stored.
#[derive(Clone, Debug)]
pub struct EpisodeSettings {
    /// Robot model, image size and camera rate (objects are replaced by each seed's layout).
    pub sim: SimConfig,
    pub image_format: ImageFormat,
    pub jpeg_quality: u8,
    pub zstd_level: u32,
    /// Save failed expert episodes (labelled failure) instead of discarding them.
    pub keep_failures: bool,
    /// The bus robot name written into the metadata (`robot`), as the recorder would.
    pub robot: String,
    /// Per-episode variation (distractors, paraphrases, start pose, DART noise).
    pub variation: VariationPool,
}

/// What became of one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeReport {
    pub task_id: String,
    pub seed: u64,
    pub episode_index: u32,
    pub instruction: String,
    pub success: bool,
    /// The saved file, or `None` for a discarded failure.
    pub path: Option<PathBuf>,
    /// Simulated seconds.
    pub sim_s: f64,
    pub wall_s: f64,
    pub messages: u64,
    pub bytes: u64,
    /// Why the expert failed, if it did.
    pub failure: Option<String>,
    /// The DART offset's standard deviation this episode drew, m (0: none).
    pub dart_sigma_m: f64,
}

/// Simulates and records `job` of `task`. `stop` aborts it (the part file is deleted).
pub fn record_episode(
    task: &Task,
    job: &Job,
    settings: &EpisodeSettings,
    stop: &AtomicBool,
) -> Result<EpisodeReport, CorpusError> {
    let in_episode = |e: CorpusError| match e {
        CorpusError::Interrupted => e,
        e => CorpusError::Episode {
            task: job.task_id.clone(),
            seed: job.seed,
            source: Box::new(e),
        },
    };
    record(task, job, settings, stop).map_err(in_episode)
}

fn record(
    task: &Task,
    job: &Job,
    settings: &EpisodeSettings,
    stop: &AtomicBool,
) -> Result<EpisodeReport, CorpusError> {
    let wall_start = Instant::now();
    let varied = settings
        .variation
        .episode(task, job.seed, settings.sim.initial_joints)?;
    let layout = varied.layout;
    let mut sim = Sim::new(SimConfig {
        objects: layout.objects.clone(),
        initial_joints: varied.initial_joints,
        ..settings.sim.clone()
    })?;
    let model = sim.config().model;
    let start_ns = format::unix_now_ns();
    let meta = EpisodeMeta {
        task_id: task.id().to_owned(),
        instruction: layout.instruction.clone(),
        episode_index: job.episode_index,
        robot: settings.robot.clone(),
        robot_model: model.name().to_owned(),
        robot_serial: "sim".into(),
        driver: "sim".into(),
        operator: OPERATOR.into(),
        seed: job.seed,
        tier: layout.tier.to_string(),
        software_version: format!("fiveshot {}", env!("CARGO_PKG_VERSION")),
        start_time_ns: start_ns,
        image_formats: Camera::ALL
            .iter()
            .map(|c| (c.name().to_owned(), settings.image_format.name().to_owned()))
            .collect(),
    };
    let options = WriterOptions {
        zstd_level: settings.zstd_level,
        // A corpus episode is regenerated, not recovered, after a crash: no fdatasync per
        // flush (finishing still syncs the file before the rename).
        sync_to_disk: false,
        ..WriterOptions::default()
    };
    let writer = EpisodeWriter::create(&job.path, meta, &[Attachment::urdf(model)], options)?;
    let mut rec = Recorder::new(writer, start_ns, settings, stop, wall_start);
    if varied.dart_sigma_m > 0.0 {
        rec.dart = Some(DartNoise::new(
            varied.dart_sigma_m,
            settings.variation.variation.dart_tau_s,
            varied.dart_seed,
        ));
    }
    let event = |kind: u8, stamp_s: f64, note: &str| EpisodeEvent {
        header: Header::at_secs(stamp_s, "base_link"),
        kind,
        episode_index: job.episode_index,
        task_id: task.id().to_owned(),
        instruction: layout.instruction.clone(),
        seed: job.seed,
        tier: layout.tier.to_string(),
        operator_name: OPERATOR.into(),
        note: note.to_owned(),
    };
    let outcome = rec.start(&sim).and_then(|()| {
        rec.put(
            &rec.topics.events.clone(),
            0.0,
            &event(EpisodeEvent::START, 0.0, OPERATOR),
        )?;
        let limits = EpisodeLimits {
            // As a demonstration: the whole script (release, retreat), then 0.5 s of settling.
            stop_at_success: false,
            settle_s: 0.5,
        };
        run_observed(
            &mut sim,
            task,
            &layout,
            Expert::new(task, job.seed),
            limits,
            &mut rec,
        )
    });
    let outcome = match outcome {
        Ok(o) => o,
        Err(e) => {
            // Nothing of a broken or interrupted episode is kept: it is regenerated next time.
            let _ = rec.writer.discard();
            return Err(e);
        }
    };
    let end_s = sim.time_s();
    let failure = match (&outcome.expert_failure, outcome.success) {
        (Some(why), _) => Some(format!("expert gave up: {why}")),
        (None, false) => Some(format!(
            "not solved within {:.0} s: {}",
            task.file.time_limit_s,
            outcome.verdicts.join("; ")
        )),
        (None, true) => None,
    };
    let mut report = EpisodeReport {
        task_id: task.id().to_owned(),
        seed: job.seed,
        episode_index: job.episode_index,
        instruction: layout.instruction.clone(),
        success: outcome.success,
        path: None,
        sim_s: end_s,
        wall_s: 0.0,
        messages: 0,
        bytes: 0,
        failure: failure.clone(),
        dart_sigma_m: varied.dart_sigma_m,
    };
    if !outcome.success && !settings.keep_failures {
        rec.writer.discard()?;
        report.wall_s = wall_start.elapsed().as_secs_f64();
        return Ok(report);
    }
    let (kind, label, note) = match &failure {
        None => (
            EpisodeEvent::END_SUCCESS,
            Label::Success,
            OPERATOR.to_owned(),
        ),
        Some(why) => (
            EpisodeEvent::END_FAILURE,
            Label::Failure,
            format!("{OPERATOR}: {why}"),
        ),
    };
    rec.put(
        &rec.topics.events.clone(),
        end_s,
        &event(kind, end_s, &note),
    )?;
    let attachments: Vec<Attachment> = Camera::ALL
        .iter()
        .zip(&rec.camera_info)
        .filter_map(|(c, info)| info.as_ref().map(|i| Attachment::calibration(c.name(), i)))
        .collect();
    let end_log_ns = rec.log_ns(end_s);
    let done = rec.writer.finish(label, &note, end_log_ns, &attachments)?;
    report.path = Some(done.path);
    report.messages = done.messages;
    report.bytes = done.bytes;
    report.wall_s = wall_start.elapsed().as_secs_f64();
    Ok(report)
}

/// MCAP topics, named as the recorder names them (`/` + bus key suffix).
#[derive(Clone, Debug)]
struct Topics {
    joint_states: String,
    gripper: String,
    tcp_pose: String,
    clock: String,
    tf: String,
    status: String,
    safety: String,
    target: String,
    events: String,
    infos: [String; 2],
    images: [String; 2],
}

impl Topics {
    fn new(image_format: ImageFormat) -> Self {
        let t = |suffix: &str| format::mcap_topic(suffix);
        let compressed = image_format != ImageFormat::Raw;
        Self {
            joint_states: t(topics::joint_states().suffix()),
            gripper: t(topics::gripper_state().suffix()),
            tcp_pose: t(topics::tcp_pose().suffix()),
            clock: t(topics::clock().suffix()),
            tf: t(topics::tf().suffix()),
            status: t(topics::status().suffix()),
            safety: t(topics::safety_events().suffix()),
            target: t(topics::target().suffix()),
            events: t(topics::episode_events().suffix()),
            infos: Camera::ALL.map(|c| t(topics::camera_info(c).suffix())),
            images: Camera::ALL.map(|c| camera_topic(c.name(), compressed)),
        }
    }
}

fn camera_slot(camera: Camera) -> usize {
    match camera {
        Camera::Front => 0,
        Camera::Wrist => 1,
    }
}

/// Writes what the driver publishes, as the recorder would, while the episode runs.
struct Recorder<'a> {
    writer: EpisodeWriter,
    start_ns: i64,
    topics: Topics,
    image_format: ImageFormat,
    jpeg_quality: u8,
    /// Latest camera info per camera (for the calibration attachments).
    camera_info: [Option<CameraInfo>; 2],
    next_status_s: f64,
    stop: &'a AtomicBool,
    wall_start: Instant,
    cdr: Vec<u8>,
    /// Offsets what the simulator executes; the record keeps the expert's targets.
    dart: Option<DartNoise>,
}

impl<'a> Recorder<'a> {
    fn new(
        writer: EpisodeWriter,
        start_ns: i64,
        settings: &EpisodeSettings,
        stop: &'a AtomicBool,
        wall_start: Instant,
    ) -> Self {
        Self {
            writer,
            start_ns,
            topics: Topics::new(settings.image_format),
            image_format: settings.image_format,
            jpeg_quality: settings.jpeg_quality,
            camera_info: [None, None],
            next_status_s: 0.0,
            stop,
            wall_start,
            cdr: Vec::new(),
            dart: None,
        }
    }

    /// The log time of simulation time `t_s`: the episode's wall-clock start + `t_s`.
    fn log_ns(&self, t_s: f64) -> i64 {
        self.start_ns + (t_s * 1e9).round() as i64
    }

    /// Writes `msg` on `topic` as the recorder does: CDR as published, capture stamp read from
    /// the header, logged at simulation time `t_s`.
    fn put<M: Message>(&mut self, topic: &str, t_s: f64, msg: &M) -> Result<(), CorpusError> {
        fiveshot_msgs::encode_into(msg, &mut self.cdr).map_err(|e| CorpusError::Encode {
            what: topic.to_owned(),
            reason: e.to_string(),
        })?;
        let stamp_ns = format::cdr_stamp_ns(M::DEF, &self.cdr);
        let log_ns = self.log_ns(t_s);
        self.writer
            .write_cdr(topic, M::DEF, log_ns, stamp_ns, &self.cdr)?;
        Ok(())
    }

    /// What the recorder writes when an episode starts: the latched camera infos and status.
    fn start(&mut self, sim: &Sim) -> Result<(), CorpusError> {
        let (w, h) = (sim.config().image_width, sim.config().image_height);
        if sim.config().cameras {
            for camera in Camera::ALL {
                let info = messages::camera_info(camera, 0.0, w, h);
                let topic = self.topics.infos[camera_slot(camera)].clone();
                self.put(&topic, 0.0, &info)?;
            }
        }
        let topic = self.topics.status.clone();
        self.put(&topic, 0.0, &messages::status(sim, 0.0))
    }

    fn frame(&mut self, frame: Frame, t_s: f64) -> Result<(), CorpusError> {
        let m = messages::frame_messages(frame);
        let slot = camera_slot(m.camera);
        let info_topic = self.topics.infos[slot].clone();
        self.put(&info_topic, t_s, &m.info)?;
        self.camera_info[slot] = Some(m.info);
        let image_topic = self.topics.images[slot].clone();
        if self.image_format == ImageFormat::Raw {
            return self.put(&image_topic, t_s, &m.image);
        }
        let compressed =
            fiveshot_recordings::images::compress(&m.image, self.image_format, self.jpeg_quality)
                .map_err(|reason| CorpusError::Encode {
                what: image_topic.clone(),
                reason,
            })?;
        self.put(&image_topic, t_s, &compressed)
    }
}

impl EpisodeObserver for Recorder<'_> {
    type Error = CorpusError;

    fn executed(&mut self, now_s: f64, target: &Target) -> Option<Target> {
        let dart = self.dart.as_mut()?;
        let [dx, dy] = dart.offset_at(now_s);
        if target.mode != Target::MODE_TCP_POSE {
            return None;
        }
        let mut t = target.clone();
        t.tcp_pose.position.x += dx;
        t.tcp_pose.position.y += dy;
        Some(t)
    }

    fn target(
        &mut self,
        sim: &Sim,
        target: &Target,
        outcome: &TargetOutcome,
    ) -> Result<(), CorpusError> {
        let t_s = sim.time_s();
        let topic = self.topics.target.clone();
        self.put(&topic, t_s, target)?;
        if let TargetOutcome::Malformed(event) = outcome {
            let topic = self.topics.safety.clone();
            self.put(&topic, t_s, event.as_ref())?;
        }
        Ok(())
    }

    fn cycle(
        &mut self,
        sim: &Sim,
        frames: Vec<Frame>,
        events: Vec<MotionEvent>,
    ) -> Result<(), CorpusError> {
        if self.stop.load(Ordering::Relaxed) {
            return Err(CorpusError::Interrupted);
        }
        let state = sim.state();
        let t_s = state.stamp_s;
        let m = messages::cycle_messages(sim, &state);
        let topics = self.topics.clone();
        self.put(&topics.clock, t_s, &m.clock)?;
        self.put(&topics.joint_states, t_s, &m.joint_states)?;
        self.put(&topics.gripper, t_s, &m.gripper)?;
        self.put(&topics.tcp_pose, t_s, &m.tcp_pose)?;
        for event in &events {
            if let Some(msg) = event.to_safety_msg() {
                tracing::debug!("safety: {}", msg.message);
                self.put(&topics.safety, t_s, &msg)?;
            }
        }
        if !frames.is_empty() {
            self.put(&topics.tf, t_s, &messages::transforms(sim, &state))?;
        }
        for frame in frames {
            self.frame(frame, t_s)?;
        }
        if t_s >= self.next_status_s {
            self.next_status_s += STATUS_PERIOD_S;
            let wall_s = self.wall_start.elapsed().as_secs_f64().max(1e-9);
            self.put(&topics.status, t_s, &messages::status(sim, t_s / wall_s))?;
        }
        self.writer.flush_if_due()?;
        Ok(())
    }
}
