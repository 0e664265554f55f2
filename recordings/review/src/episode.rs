//! One episode file into one Rerun recording.

use std::collections::{BTreeMap, HashMap, VecDeque};

use fiveshot_msgs::fiveshot_msgs::{
    ActionChunk, Attention, EpisodeEvent, GripperState, RobotStatus, SafetyEvent, SkillChoice,
    Target,
};
use fiveshot_msgs::sensor_msgs::{CameraInfo, CompressedImage, Image, JointState};
use fiveshot_recordings::EpisodeFile;
use fiveshot_recordings::format::{self, ATTACHMENT_URDF};
use fiveshot_robot::{JOINT_NAMES, RobotDescription, RobotModel};
use rerun::external::re_importer::UrdfTree;
use rerun::external::urdf_rs;
use rerun::{RecordingStream, TimeCell};

use crate::ReviewError;
use crate::paths;

/// Joint states closer than this to the last animated one move the 3D model and the TCP plots
/// only in the plots: the viewer does not need 500 Hz of transforms to show the motion.
const ANIMATION_PERIOD_NS: i64 = 10_000_000;

/// Stamps at or above this are Unix time (hardware); below, a duration (simulation time).
const UNIX_STAMP_MIN_NS: i64 = 1_000_000_000_000_000_000;

/// What went into the recording: rows per kind, for the command line and the tests.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Logged {
    /// Frames per camera name.
    pub camera_frames: BTreeMap<String, u64>,
    /// Image size (width, height) per camera name, from its first frame shown.
    pub camera_sizes: BTreeMap<String, (u32, u32)>,
    /// Attention overlays drawn on camera images (a rollout's `/policy/attention`, or the
    /// `--skills` labels' attention).
    pub attention_overlays: u64,
    pub joint_states: u64,
    /// Joint states that also moved the 3D model (at most one per 10 ms).
    pub animated_states: u64,
    pub gripper_states: u64,
    pub targets: u64,
    pub action_chunks: u64,
    /// Policy chunks that carried the skill codes their prior chose.
    pub prior_skills: u64,
    /// The prior's choices (`/policy/skill`) whose probabilities were plotted.
    pub skill_choices: u64,
    /// Policy chunks drawn as a predicted TCP path (those with dx/dy/dz and a joint state to
    /// start from).
    pub predicted_paths: u64,
    /// Samples labelled by `--skills` (the Stage I encoder).
    pub skill_labels: u64,
    /// Episode events, safety events and driver status changes.
    pub events: u64,
    /// Messages of topics that are not shown (clock, tf, camera info, ...).
    pub skipped: u64,
    /// Where the URDF came from: the episode's attachment, or generated for the robot model.
    pub urdf_source: String,
    /// Set when an interrupted file's data ended in an unreadable record.
    pub truncated: Option<String>,
    /// Live review: scene segments after the first (times the robot's clock restarted).
    pub segments: u64,
}

/// The URDF model of the episode, with its per-joint transforms.
struct Model {
    tree: UrdfTree,
    robot: RobotDescription,
    /// Arm joint name to the URDF joint.
    joints: HashMap<String, urdf_rs::Joint>,
    /// The gripper's prismatic finger joints (driver and mimic), moved by the opening.
    fingers: Vec<urdf_rs::Joint>,
    root_frame: String,
}

/// Logs `episode` into `rec`: static documents and the robot model first, then every message in
/// file order on the capture-time and frame timelines.
pub fn log_episode(rec: &RecordingStream, episode: &EpisodeFile) -> Result<Logged, ReviewError> {
    // The SDK's wall-clock `log_time` would be the time of the review, not of the episode.
    rec.set_log_time_enabled(false);
    let mut logged = Logged::default();
    let model = load_model(episode, &mut logged)?;
    let rerun_err = |source| ReviewError::Rerun {
        path: episode.path.clone(),
        source,
    };
    rec.log_static(
        paths::METADATA,
        &rerun::TextDocument::from_markdown(metadata_markdown(episode)),
    )
    .map_err(rerun_err)?;
    rec.log_static(
        paths::SYNC,
        &rerun::TextDocument::from_markdown(sync_markdown(episode)),
    )
    .map_err(rerun_err)?;
    for entity in [
        paths::TCP_PATH,
        paths::TCP_NOW,
        paths::TCP_TARGETS,
        paths::TCP_PREDICTED,
    ] {
        rec.log_static(
            entity,
            &rerun::CoordinateFrame::update_fields().with_frame(model.root_frame.clone()),
        )
        .map_err(rerun_err)?;
    }
    log_model(rec, &model).map_err(rerun_err)?;
    let mut state = State::new(episode);
    let messages = episode.messages()?;
    for message in messages {
        let message = match message {
            Ok(m) => m,
            Err(e) if !episode.complete => {
                tracing::warn!("{e}; showing what was read before");
                logged.truncated = Some(e.to_string());
                break;
            }
            Err(e) => return Err(e.into()),
        };
        let type_name = message
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.as_str())
            .unwrap_or_default();
        state
            .log_message(
                rec,
                &model,
                (message.channel.topic.as_str(), type_name, &message.data[..]),
                &mut logged,
            )
            .map_err(rerun_err)?;
    }
    state.finish(rec, episode, &mut logged).map_err(rerun_err)?;
    Ok(logged)
}

fn load_model(episode: &EpisodeFile, logged: &mut Logged) -> Result<Model, ReviewError> {
    let model_name = if episode.meta.robot_model.is_empty() {
        "ur3"
    } else {
        episode.meta.robot_model.as_str()
    };
    let robot_model: RobotModel = model_name.parse().map_err(|_| ReviewError::Urdf {
        path: episode.path.clone(),
        reason: format!("unknown robot model {model_name:?}"),
    })?;
    let robot = RobotDescription::new(robot_model);
    let (text, source) = match episode.attachment(ATTACHMENT_URDF)? {
        Some(bytes) => (
            String::from_utf8_lossy(&bytes).into_owned(),
            format!("attachment {ATTACHMENT_URDF}"),
        ),
        None => (
            robot.urdf(),
            format!("generated by fiveshot-robot for {model_name}"),
        ),
    };
    logged.urdf_source = source;
    model_from_urdf(robot, &text, &episode.path)
}

/// The model from URDF text; `path` names the source in errors.
fn model_from_urdf(
    robot: RobotDescription,
    text: &str,
    path: &std::path::Path,
) -> Result<Model, ReviewError> {
    let urdf_err = |reason: String| ReviewError::Urdf {
        path: path.to_owned(),
        reason,
    };
    let parsed = urdf_rs::read_from_string(text).map_err(|e| urdf_err(e.to_string()))?;
    let tree = UrdfTree::new(parsed, None, Some(rerun::EntityPath::from(paths::WORLD)))
        .map_err(|e| urdf_err(format!("{e:#}")))?;
    let mut joints = HashMap::new();
    let mut fingers = Vec::new();
    for joint in tree.joints() {
        match joint.joint_type {
            urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                joints.insert(joint.name.clone(), joint.clone());
            }
            urdf_rs::JointType::Prismatic => fingers.push(joint.clone()),
            _ => {}
        }
    }
    let root_frame = tree.apply_frame_prefix(&tree.root().name);
    Ok(Model {
        tree,
        robot,
        joints,
        fingers,
        root_frame,
    })
}

/// The URDF geometry (static, Rerun's URDF importer layout under `world/<robot>`), the fixed
/// joints' transforms (static) and the movable joints at zero until the first joint state.
fn log_model(rec: &RecordingStream, model: &Model) -> rerun::RecordingStreamResult<()> {
    let mut chunks = Vec::new();
    // Without the importer's static joint transforms: each joint's transform has one entity of
    // its own, static for fixed joints and on the timelines for the others.
    if let Err(e) = model.tree.emit(
        &mut |chunk| chunks.push(chunk),
        &rerun::TimePoint::default(),
        false,
    ) {
        tracing::warn!("URDF geometry: {e:#}");
    }
    rec.send_chunks(chunks);
    for joint in model.tree.joints() {
        if joint.joint_type == urdf_rs::JointType::Fixed
            && let Ok(t) = model.tree.compute_joint_transform(joint, 0.0, false)
        {
            rec.log_static(paths::joint_transform(&joint.name), &t)?;
        }
    }
    Ok(())
}

/// The per-message logging state: timelines, the TCP paths, change detection.
struct State {
    /// The camera whose frames count the frame timeline.
    primary_camera: Option<String>,
    frame: i64,
    unix_time: Option<bool>,
    last_stamp_ns: i64,
    last_animated_ns: Option<i64>,
    tcp_path: Vec<[f32; 3]>,
    tcp_targets: Vec<[f32; 3]>,
    /// The arm joints of the latest joint states (every one, not only the animated ones),
    /// with their stamps: each action chunk's predicted path starts at the TCP of one of them
    /// (forward kinematics only for those, at the policy's rate).
    recent_joints: VecDeque<(i64, [f64; 6])>,
    last_status: Option<(String, String, bool)>,
    /// Live review: when it started (the session timeline's origin), the scene segment, and
    /// the latest joint-state stamp (a drop of more than [`CLOCK_RESTART_NS`] is a reset).
    session: Option<Session>,
}

/// How many recent joint states [`State`] keeps for the predicted paths (a second of a
/// 500 Hz joint stream).
const RECENT_JOINTS: usize = 512;

/// A chunk's predicted path starts at the joint state it was predicted from; one older than
/// this (a gap in the stream) starts none.
const PREDICTION_ORIGIN_MAX_AGE_NS: i64 = 100_000_000;

/// The six arm joint positions of `js`, in driver order, if it has them all.
fn arm_positions(js: &JointState) -> Option<[f64; 6]> {
    let mut q = [0.0; 6];
    for (k, joint) in JOINT_NAMES.iter().enumerate() {
        let i = js.name.iter().position(|n| n == joint)?;
        q[k] = *js.position.get(i)?;
    }
    Some(q)
}

/// A chunk's predicted TCP positions in `base_link`: `origin` (the TCP it was predicted at)
/// and then each step's `origin + (dx, dy, dz)` (chunks on the bus are base-frame offsets,
/// docs/MODELS.md). `None` for a chunk without the three position columns.
fn predicted_path(origin: [f64; 3], chunk: &ActionChunk) -> Option<Vec<[f32; 3]>> {
    let dim = chunk.action_dim as usize;
    let column = |name: &str| chunk.action_names.iter().position(|n| n == name);
    let axes = [column("dx")?, column("dy")?, column("dz")?];
    if dim == 0 || axes.iter().any(|&a| a >= dim) {
        return None;
    }
    let point = |d: [f64; 3]| {
        [
            (origin[0] + d[0]) as f32,
            (origin[1] + d[1]) as f32,
            (origin[2] + d[2]) as f32,
        ]
    };
    let mut path = vec![point([0.0; 3])];
    path.extend(
        chunk
            .actions
            .chunks_exact(dim)
            .map(|step| point(axes.map(|a| step[a]))),
    );
    (path.len() > 1).then_some(path)
}

/// The live review's session clock ([`paths::TIMELINE_SESSION`], [`paths::TIMELINE_SEGMENT`]).
struct Session {
    start: std::time::Instant,
    segment: i64,
    last_joint_ns: Option<i64>,
}

/// A joint-state stamp this far below the previous one is a restarted clock (a `sim/reset`),
/// not reordering.
const CLOCK_RESTART_NS: i64 = 500_000_000;

impl State {
    fn new(episode: &EpisodeFile) -> Self {
        let cameras: Vec<&str> = episode
            .channels
            .iter()
            .filter_map(|c| camera_of(&c.topic).map(|(name, _)| name))
            .collect();
        let primary_camera = if cameras.contains(&"front") {
            Some("front".to_owned())
        } else {
            cameras.first().map(|c| (*c).to_owned())
        };
        Self::empty(primary_camera)
    }

    fn empty(primary_camera: Option<String>) -> Self {
        State {
            primary_camera,
            frame: 0,
            unix_time: None,
            last_stamp_ns: 0,
            last_animated_ns: None,
            tcp_path: Vec::new(),
            tcp_targets: Vec::new(),
            recent_joints: VecDeque::with_capacity(RECENT_JOINTS),
            last_status: None,
            session: None,
        }
    }

    /// Sets both timelines for a message stamped `stamp_ns`.
    fn set_time(&mut self, rec: &RecordingStream, stamp_ns: i64) {
        self.last_stamp_ns = stamp_ns;
        let unix = *self.unix_time.get_or_insert(stamp_ns >= UNIX_STAMP_MIN_NS);
        let cell = if unix {
            TimeCell::from_timestamp_nanos_since_epoch(stamp_ns)
        } else {
            TimeCell::from_duration_nanos(stamp_ns)
        };
        rec.set_time(paths::TIMELINE_CAPTURE, cell);
        rec.set_time_sequence(paths::TIMELINE_FRAME, self.frame);
        if let Some(s) = &self.session {
            rec.set_time(
                paths::TIMELINE_SESSION,
                TimeCell::from_duration_nanos(
                    i64::try_from(s.start.elapsed().as_nanos()).unwrap_or(i64::MAX),
                ),
            );
            rec.set_time_sequence(paths::TIMELINE_SEGMENT, s.segment);
        }
    }

    /// Live review: a joint state whose stamp fell back by more than [`CLOCK_RESTART_NS`]
    /// starts a new scene segment; the TCP paths start again with it. `true` on a restart.
    fn note_joint_stamp(&mut self, stamp_ns: i64) -> bool {
        let Some(s) = self.session.as_mut() else {
            return false;
        };
        let restarted = s
            .last_joint_ns
            .is_some_and(|last| stamp_ns < last - CLOCK_RESTART_NS);
        s.last_joint_ns = Some(stamp_ns);
        if restarted {
            s.segment += 1;
            self.tcp_path.clear();
            self.tcp_targets.clear();
            self.recent_joints.clear();
            self.last_animated_ns = None;
        }
        restarted
    }

    fn log_message(
        &mut self,
        rec: &RecordingStream,
        model: &Model,
        (topic, type_name, data): (&str, &str, &[u8]),
        logged: &mut Logged,
    ) -> rerun::RecordingStreamResult<()> {
        let stamp_ns = format::definition(type_name)
            .and_then(|def| format::cdr_stamp_ns(def, data))
            .unwrap_or(self.last_stamp_ns);
        if let Some((camera, compressed)) = camera_of(topic) {
            if self.primary_camera.as_deref() == Some(camera) {
                self.frame += 1;
            }
            self.set_time(rec, stamp_ns);
            let entity = paths::camera(camera);
            let logged_frame = if compressed {
                match fiveshot_msgs::decode::<CompressedImage>(data) {
                    Ok(img) => {
                        if !logged.camera_sizes.contains_key(camera)
                            && let Ok(rgb) = fiveshot_recordings::images::decompress(&img)
                        {
                            logged
                                .camera_sizes
                                .insert(camera.to_owned(), rgb.dimensions());
                        }
                        rec.log(entity, &encoded_image(img))?;
                        true
                    }
                    Err(e) => {
                        tracing::warn!("{topic}: {e}");
                        false
                    }
                }
            } else {
                let sizes = &mut logged.camera_sizes;
                match fiveshot_msgs::decode::<Image>(data)
                    .map_err(|e| e.to_string())
                    .and_then(|img| {
                        sizes
                            .entry(camera.to_owned())
                            .or_insert((img.width, img.height));
                        raw_image(img)
                    }) {
                    Ok(img) => {
                        rec.log(entity, &img)?;
                        true
                    }
                    Err(e) => {
                        tracing::warn!("{topic}: {e}");
                        false
                    }
                }
            };
            if logged_frame {
                *logged.camera_frames.entry(camera.to_owned()).or_insert(0) += 1;
            }
            return Ok(());
        }
        self.set_time(rec, stamp_ns);
        match topic {
            "/joint_states" => match fiveshot_msgs::decode::<JointState>(data) {
                Ok(js) => self.log_joint_state(rec, model, &js, stamp_ns, logged)?,
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            "/gripper/state" => match fiveshot_msgs::decode::<GripperState>(data) {
                Ok(g) => {
                    rec.log(paths::GRIPPER_OPENING, &rerun::Scalars::single(g.opening_m))?;
                    rec.log(
                        paths::GRIPPER_COMMANDED,
                        &rerun::Scalars::single(g.commanded_opening_m),
                    )?;
                    // Each finger travels half the opening (URDF limits 0 .. stroke / 2).
                    for finger in &model.fingers {
                        if let Ok(t) =
                            model
                                .tree
                                .compute_joint_transform(finger, g.opening_m / 2.0, false)
                        {
                            rec.log(paths::joint_transform(&finger.name), &t)?;
                        }
                    }
                    logged.gripper_states += 1;
                }
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            "/target" => match fiveshot_msgs::decode::<Target>(data) {
                Ok(t) => {
                    self.log_target(rec, &t)?;
                    logged.targets += 1;
                }
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            "/policy/action_chunk" => match fiveshot_msgs::decode::<ActionChunk>(data) {
                Ok(chunk) => {
                    let dim = chunk.action_dim as usize;
                    for (i, value) in chunk.actions.iter().take(dim).enumerate() {
                        let name = chunk
                            .action_names
                            .get(i)
                            .cloned()
                            .unwrap_or_else(|| format!("a{i}"));
                        rec.log(paths::policy_action(&name), &rerun::Scalars::single(*value))?;
                    }
                    if !chunk.skill_codes.is_empty() {
                        log_codes(rec, "prior", &chunk.skill_codes)?;
                        logged.prior_skills += 1;
                    }
                    if let Some(path) = self
                        .tcp_at(model, stamp_ns)
                        .and_then(|o| predicted_path(o, &chunk))
                    {
                        rec.log(
                            paths::TCP_PREDICTED,
                            &rerun::LineStrips3D::new([path])
                                .with_colors([rerun::Color::from_rgb(230, 0, 200)])
                                .with_radii([0.0015]),
                        )?;
                        logged.predicted_paths += 1;
                    }
                    logged.action_chunks += 1;
                }
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            "/policy/skill" => match fiveshot_msgs::decode::<SkillChoice>(data) {
                Ok(choice) => {
                    for (level, p) in choice.probabilities.iter().enumerate() {
                        rec.log(
                            paths::skill_probability(level + 1),
                            &rerun::Scalars::single(f64::from(*p)),
                        )?;
                    }
                    logged.skill_choices += 1;
                }
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            // Not shown, but its size places the attention overlays before the first frame.
            t if t.starts_with("/camera/") && t.ends_with("/camera_info") => {
                if let Some(camera) = t
                    .strip_prefix("/camera/")
                    .and_then(|r| r.strip_suffix("/camera_info"))
                    && let Ok(info) = fiveshot_msgs::decode::<CameraInfo>(data)
                    && info.width > 0
                    && info.height > 0
                {
                    logged
                        .camera_sizes
                        .entry(camera.to_owned())
                        .or_insert((info.width, info.height));
                }
                logged.skipped += 1;
            }
            "/policy/attention" => match fiveshot_msgs::decode::<Attention>(data) {
                Ok(a) => {
                    logged.attention_overlays +=
                        crate::attention::log_attention(rec, &a, &logged.camera_sizes)?;
                }
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            "/episode/events" => match fiveshot_msgs::decode::<EpisodeEvent>(data) {
                Ok(ev) => {
                    rec.log(
                        paths::EVENTS,
                        &rerun::TextLog::new(event_text(&ev)).with_level(rerun::TextLogLevel::INFO),
                    )?;
                    logged.events += 1;
                }
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            "/safety/events" => match fiveshot_msgs::decode::<SafetyEvent>(data) {
                Ok(ev) => {
                    let action = if ev.action == SafetyEvent::STOPPED {
                        "stopped"
                    } else {
                        "rejected"
                    };
                    rec.log(
                        paths::EVENTS,
                        &rerun::TextLog::new(format!(
                            "safety {} ({action}): {} [{} = {:.4}, limit {:.4}]",
                            ev.rule, ev.message, ev.joint, ev.value, ev.limit
                        ))
                        .with_level(rerun::TextLogLevel::WARN),
                    )?;
                    logged.events += 1;
                }
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            "/status" => match fiveshot_msgs::decode::<RobotStatus>(data) {
                Ok(s) => {
                    let key = (
                        s.motion_state.clone(),
                        s.safety_mode.clone(),
                        s.motion_enabled,
                    );
                    if self.last_status.as_ref() != Some(&key) {
                        rec.log(
                            paths::EVENTS,
                            &rerun::TextLog::new(format!(
                                "driver {} {}: motion {}{}, safety {}",
                                s.driver,
                                s.robot_model,
                                s.motion_state,
                                if s.motion_enabled { "" } else { " (disabled)" },
                                s.safety_mode
                            ))
                            .with_level(rerun::TextLogLevel::DEBUG),
                        )?;
                        self.last_status = Some(key);
                        logged.events += 1;
                    }
                }
                Err(e) => tracing::warn!("{topic}: {e}"),
            },
            _ => logged.skipped += 1,
        }
        Ok(())
    }

    fn log_joint_state(
        &mut self,
        rec: &RecordingStream,
        model: &Model,
        js: &JointState,
        stamp_ns: i64,
        logged: &mut Logged,
    ) -> rerun::RecordingStreamResult<()> {
        logged.joint_states += 1;
        for (i, name) in js.name.iter().enumerate() {
            if let Some(p) = js.position.get(i) {
                rec.log(paths::joint_position(name), &rerun::Scalars::single(*p))?;
            }
            if let Some(v) = js.velocity.get(i) {
                rec.log(paths::joint_velocity(name), &rerun::Scalars::single(*v))?;
            }
        }
        let q = arm_positions(js);
        if let Some(q) = q {
            if self.recent_joints.len() == RECENT_JOINTS {
                self.recent_joints.pop_front();
            }
            self.recent_joints.push_back((stamp_ns, q));
        }
        let due = self
            .last_animated_ns
            .is_none_or(|last| stamp_ns - last >= ANIMATION_PERIOD_NS || stamp_ns < last);
        if !due {
            return Ok(());
        }
        self.last_animated_ns = Some(stamp_ns);
        logged.animated_states += 1;
        for (i, name) in js.name.iter().enumerate() {
            if let (Some(joint), Some(p)) = (model.joints.get(name), js.position.get(i))
                && let Ok(t) = model.tree.compute_joint_transform(joint, *p, false)
            {
                rec.log(paths::joint_transform(name), &t)?;
            }
        }
        // The TCP from the arm joints, in driver order, with fiveshot-robot's kinematics.
        let Some(q) = q else {
            return Ok(());
        };
        let tcp = model.robot.fk_tcp(&q).translation.vector;
        let p = [tcp.x as f32, tcp.y as f32, tcp.z as f32];
        for (axis, value) in ["x", "y", "z"].iter().zip([tcp.x, tcp.y, tcp.z]) {
            rec.log(paths::tcp_axis(axis), &rerun::Scalars::single(value))?;
        }
        rec.log(
            paths::TCP_NOW,
            &rerun::Points3D::new([p])
                .with_radii([0.008])
                .with_colors([rerun::Color::from_rgb(255, 200, 0)]),
        )?;
        self.tcp_path.push(p);
        Ok(())
    }

    /// The measured TCP a chunk stamped `stamp_ns` was predicted from: the latest joint state
    /// at or before the stamp (the policy's observation), if one is at most
    /// [`PREDICTION_ORIGIN_MAX_AGE_NS`] older.
    fn tcp_at(&self, model: &Model, stamp_ns: i64) -> Option<[f64; 3]> {
        self.recent_joints
            .iter()
            .rev()
            .find(|(t, _)| *t <= stamp_ns)
            .filter(|(t, _)| stamp_ns - t <= PREDICTION_ORIGIN_MAX_AGE_NS)
            .map(|(_, q)| {
                let p = model.robot.fk_tcp(q).translation.vector;
                [p.x, p.y, p.z]
            })
    }

    fn log_target(
        &mut self,
        rec: &RecordingStream,
        t: &Target,
    ) -> rerun::RecordingStreamResult<()> {
        match t.mode {
            Target::MODE_JOINTS => {
                for (i, value) in t.joint_positions.iter().enumerate() {
                    let name = t
                        .joint_names
                        .get(i)
                        .map(String::as_str)
                        .or_else(|| JOINT_NAMES.get(i).copied());
                    if let Some(name) = name {
                        rec.log(paths::joint_command(name), &rerun::Scalars::single(*value))?;
                    }
                }
            }
            Target::MODE_TCP_POSE => {
                let p = &t.tcp_pose.position;
                for (axis, value) in ["x", "y", "z"].iter().zip([p.x, p.y, p.z]) {
                    rec.log(paths::tcp_target_axis(axis), &rerun::Scalars::single(value))?;
                }
                self.tcp_targets.push([p.x as f32, p.y as f32, p.z as f32]);
            }
            _ => {}
        }
        if t.has_gripper {
            rec.log(
                paths::GRIPPER_TARGET,
                &rerun::Scalars::single(t.gripper_opening_m),
            )?;
        }
        Ok(())
    }

    /// The whole TCP paths (static) and the episode's end label on the event log.
    fn finish(
        &mut self,
        rec: &RecordingStream,
        episode: &EpisodeFile,
        logged: &mut Logged,
    ) -> rerun::RecordingStreamResult<()> {
        if !self.tcp_path.is_empty() {
            rec.log_static(
                paths::TCP_PATH,
                &rerun::LineStrips3D::new([self.tcp_path.clone()])
                    .with_colors([rerun::Color::from_rgb(255, 200, 0)])
                    .with_radii([0.002]),
            )?;
        }
        if !self.tcp_targets.is_empty() {
            rec.log_static(
                paths::TCP_TARGETS,
                &rerun::LineStrips3D::new([self.tcp_targets.clone()])
                    .with_colors([rerun::Color::from_rgb(0, 160, 255)])
                    .with_radii([0.0015]),
            )?;
        }
        let end = match &episode.result {
            Some(r) => format!(
                "episode {} labelled {} after {:.2} s{}",
                episode.meta.episode_index,
                r.label.name(),
                r.duration_s,
                if r.note.is_empty() {
                    String::new()
                } else {
                    format!(": {}", r.note)
                }
            ),
            None => format!(
                "episode {} has no result record (interrupted recording)",
                episode.meta.episode_index
            ),
        };
        let stamp = self.last_stamp_ns;
        self.set_time(rec, stamp);
        rec.log(
            paths::EVENTS,
            &rerun::TextLog::new(end).with_level(rerun::TextLogLevel::INFO),
        )?;
        logged.events += 1;
        if let Some(sync) = &episode.sync {
            for warning in &sync.warnings {
                rec.log(
                    paths::EVENTS,
                    &rerun::TextLog::new(format!("sync: {warning}"))
                        .with_level(rerun::TextLogLevel::WARN),
                )?;
                logged.events += 1;
            }
        }
        Ok(())
    }
}

/// `(camera, compressed)` of a camera frame topic.
fn camera_of(topic: &str) -> Option<(&str, bool)> {
    let rest = topic.strip_prefix("/camera/")?;
    if let Some(name) = rest.strip_suffix("/image/compressed") {
        Some((name, true))
    } else {
        rest.strip_suffix("/image").map(|name| (name, false))
    }
}

fn encoded_image(img: CompressedImage) -> rerun::EncodedImage {
    let media_type = match img.format.to_ascii_lowercase().as_str() {
        f if f.contains("png") => Some(rerun::MediaType::PNG),
        f if f.contains("jpeg") || f.contains("jpg") => Some(rerun::MediaType::JPEG),
        _ => None,
    };
    let encoded = rerun::EncodedImage::from_file_contents(img.data);
    match media_type {
        Some(m) => encoded.with_media_type(m),
        None => encoded,
    }
}

/// A raw `sensor_msgs/Image` as a Rerun image (rows repacked if `step` has padding).
fn raw_image(img: Image) -> Result<rerun::Image, String> {
    let (model, channels) = match img.encoding.as_str() {
        "rgb8" => (rerun::ColorModel::RGB, 3),
        "bgr8" => (rerun::ColorModel::BGR, 3),
        "rgba8" => (rerun::ColorModel::RGBA, 4),
        "bgra8" => (rerun::ColorModel::BGRA, 4),
        "mono8" => (rerun::ColorModel::L, 1),
        other => return Err(format!("image encoding {other:?} is not shown")),
    };
    let row = img.width as usize * channels;
    let step = img.step as usize;
    let rows = img.height as usize;
    if step < row || img.data.len() < step * rows {
        return Err(format!(
            "image {}x{} {} has step {} and {} bytes",
            img.width,
            img.height,
            img.encoding,
            img.step,
            img.data.len()
        ));
    }
    let bytes = if step == row {
        img.data
    } else {
        img.data
            .chunks(step)
            .take(rows)
            .flat_map(|r| r[..row].iter().copied())
            .collect()
    };
    Ok(rerun::Image::from_color_model_and_bytes(
        bytes,
        [img.width, img.height],
        model,
        rerun::ChannelDatatype::U8,
    ))
}

fn event_text(ev: &EpisodeEvent) -> String {
    let kind = match ev.kind {
        EpisodeEvent::START => "START",
        EpisodeEvent::END_SUCCESS => "END_SUCCESS",
        EpisodeEvent::END_FAILURE => "END_FAILURE",
        EpisodeEvent::DISCARD => "DISCARD",
        EpisodeEvent::NEXT_TASK => "NEXT_TASK",
        EpisodeEvent::QUIT => "QUIT",
        _ => "UNKNOWN",
    };
    let mut text = format!("{kind} episode {}", ev.episode_index);
    if !ev.task_id.is_empty() {
        text.push_str(&format!(" task {}", ev.task_id));
    }
    if !ev.instruction.is_empty() {
        text.push_str(&format!(": {:?}", ev.instruction));
    }
    if !ev.operator_name.is_empty() {
        text.push_str(&format!(" (operator {})", ev.operator_name));
    }
    if !ev.note.is_empty() {
        text.push_str(&format!(" note: {}", ev.note));
    }
    text
}

fn metadata_markdown(episode: &EpisodeFile) -> String {
    let mut out = format!(
        "# {}\n\n**{}** episode {}: {:?}\n\n",
        episode.path.display(),
        episode.meta.task_id,
        episode.meta.episode_index,
        episode.meta.instruction
    );
    match &episode.result {
        Some(r) => out.push_str(&format!(
            "Label: **{}**, {:.2} s, {} messages{}\n\n",
            r.label.name(),
            r.duration_s,
            r.messages,
            if r.note.is_empty() {
                String::new()
            } else {
                format!(", note: {}", r.note)
            }
        )),
        None => out.push_str("No result record: an interrupted recording.\n\n"),
    }
    for (record, map) in &episode.metadata {
        if record == format::META_SYNC {
            continue;
        }
        out.push_str(&format!("## {record}\n\n| key | value |\n|---|---|\n"));
        for (k, v) in map {
            out.push_str(&format!("| `{k}` | {v} |\n"));
        }
        out.push('\n');
    }
    out.push_str("## Channels\n\n| topic | type | messages |\n|---|---|---|\n");
    for c in &episode.channels {
        out.push_str(&format!(
            "| `{}` | `{}` | {} |\n",
            c.topic,
            c.type_name,
            c.messages.map_or_else(|| "?".to_owned(), |n| n.to_string())
        ));
    }
    if !episode.attachments.is_empty() {
        out.push_str("\n## Attachments\n\n");
        for a in &episode.attachments {
            out.push_str(&format!(
                "- `{}` ({}, {} B)\n",
                a.name, a.media_type, a.size
            ));
        }
    }
    if let Some(damage) = &episode.damage {
        out.push_str(&format!("\n**Damage:** {damage}\n"));
    }
    out
}

fn sync_markdown(episode: &EpisodeFile) -> String {
    let Some(map) = episode.metadata.get(format::META_SYNC) else {
        return "No sync report (an interrupted recording; `fiveshot episodes recover` writes one)."
            .to_owned();
    };
    let mut out = String::from("# Sync report\n\n");
    match map.get("warnings").filter(|w| !w.is_empty()) {
        Some(w) => {
            out.push_str("**Warnings:**\n\n");
            for warning in w.split("; ") {
                out.push_str(&format!("- {warning}\n"));
            }
        }
        None => out.push_str("No warnings.\n"),
    }
    out.push_str("\n| key | value |\n|---|---|\n");
    for (k, v) in map.iter().filter(|(k, _)| *k != "json" && *k != "warnings") {
        out.push_str(&format!("| `{k}` | {v} |\n"));
    }
    out
}

/// Logs a running session message by message (`fiveshot review --live`): the same entities and
/// timelines as an episode, the model generated for the robot model.
pub struct LiveLogger {
    model: Model,
    state: State,
    logged: Logged,
    last_paths_ns: i64,
}

impl LiveLogger {
    /// Logs the static model; `source` names the session in errors.
    pub fn new(
        rec: &RecordingStream,
        robot_model: RobotModel,
        source: &std::path::Path,
    ) -> Result<Self, ReviewError> {
        rec.set_log_time_enabled(false);
        let robot = RobotDescription::new(robot_model);
        let urdf = robot.urdf();
        let model = model_from_urdf(robot, &urdf, source)?;
        let rerun_err = |e| ReviewError::Rerun {
            path: source.to_owned(),
            source: e,
        };
        for entity in [
            paths::TCP_PATH,
            paths::TCP_NOW,
            paths::TCP_TARGETS,
            paths::TCP_PREDICTED,
        ] {
            rec.log_static(
                entity,
                &rerun::CoordinateFrame::update_fields().with_frame(model.root_frame.clone()),
            )
            .map_err(rerun_err)?;
        }
        log_model(rec, &model).map_err(rerun_err)?;
        Ok(Self {
            model,
            state: State {
                session: Some(Session {
                    start: std::time::Instant::now(),
                    segment: 0,
                    last_joint_ns: None,
                }),
                ..State::empty(Some("front".to_owned()))
            },
            logged: Logged {
                urdf_source: format!("generated by fiveshot-robot for {robot_model}"),
                ..Logged::default()
            },
            last_paths_ns: 0,
        })
    }

    /// Logs one message: `topic` as in episodes (`/joint_states`), its ROS type, its CDR bytes.
    /// The TCP paths are re-logged twice a second (of capture time), keeping the last 5,000
    /// points, so memory stays bounded however long the session runs.
    pub fn log(
        &mut self,
        rec: &RecordingStream,
        topic: &str,
        type_name: &str,
        data: &[u8],
    ) -> rerun::RecordingStreamResult<()> {
        if topic == "/joint_states"
            && let Some(stamp) =
                format::definition(type_name).and_then(|def| format::cdr_stamp_ns(def, data))
            && self.state.note_joint_stamp(stamp)
        {
            // A new scene: its paths start empty and are re-logged from its first points on.
            self.last_paths_ns = stamp;
            self.logged.segments += 1;
            self.state.set_time(rec, stamp);
            for entity in [paths::TCP_PATH, paths::TCP_TARGETS, paths::TCP_PREDICTED] {
                rec.log(entity, &rerun::Clear::flat())?;
            }
            rec.log(
                paths::EVENTS,
                &rerun::TextLog::new(format!(
                    "robot clock restarted (scene reset): segment {}",
                    self.logged.segments
                ))
                .with_level(rerun::TextLogLevel::INFO),
            )?;
        }
        self.state
            .log_message(rec, &self.model, (topic, type_name, data), &mut self.logged)?;
        const KEEP: usize = 5_000;
        for path in [&mut self.state.tcp_path, &mut self.state.tcp_targets] {
            if path.len() > KEEP {
                path.drain(..path.len() - KEEP);
            }
        }
        if self.state.last_stamp_ns - self.last_paths_ns >= 500_000_000 {
            self.last_paths_ns = self.state.last_stamp_ns;
            for (entity, points, color) in [
                (
                    paths::TCP_PATH,
                    &self.state.tcp_path,
                    rerun::Color::from_rgb(255, 200, 0),
                ),
                (
                    paths::TCP_TARGETS,
                    &self.state.tcp_targets,
                    rerun::Color::from_rgb(0, 160, 255),
                ),
            ] {
                if !points.is_empty() {
                    rec.log(
                        entity,
                        &rerun::LineStrips3D::new([points.clone()]).with_colors([color]),
                    )?;
                }
            }
        }
        Ok(())
    }

    pub fn logged(&self) -> &Logged {
        &self.logged
    }
}

/// One skill label: each level's code as a scalar (a step plot per level), the pair as text
/// when it changes is left to [`log_skill_track`], which knows the previous one.
fn log_codes<T: Copy + Into<f64>>(
    rec: &RecordingStream,
    source: &str,
    codes: &[T],
) -> rerun::RecordingStreamResult<()> {
    for (level, code) in codes.iter().enumerate() {
        rec.log(
            paths::skill_level(source, level + 1),
            &rerun::Scalars::single((*code).into()),
        )?;
    }
    Ok(())
}

/// Logs `track` on the capture timeline (only: a label is no camera frame): every sample's
/// codes per level, a text line where the pair changes, and its attention over each camera
/// (overlaid on the cameras of `sizes`). Returns the samples and the overlays logged.
pub fn log_skill_track(
    rec: &RecordingStream,
    track: &crate::SkillTrack,
    sizes: &BTreeMap<String, (u32, u32)>,
) -> rerun::RecordingStreamResult<(u64, u64)> {
    let Some(&(first, _)) = track.samples.first() else {
        return Ok((0, 0));
    };
    let unix = first >= UNIX_STAMP_MIN_NS;
    let at = |stamp_ns: i64| {
        rec.reset_time();
        rec.set_time(
            paths::TIMELINE_CAPTURE,
            if unix {
                TimeCell::from_timestamp_nanos_since_epoch(stamp_ns)
            } else {
                TimeCell::from_duration_nanos(stamp_ns)
            },
        );
    };
    let mut previous: Option<&[u32]> = None;
    for (stamp_ns, codes) in &track.samples {
        at(*stamp_ns);
        log_codes(rec, "encoder", codes)?;
        if previous != Some(codes.as_slice()) {
            let pair: Vec<String> = codes.iter().map(u32::to_string).collect();
            rec.log(
                paths::SKILL_TEXT,
                &rerun::TextLog::new(format!("skill {} ({})", pair.join("·"), track.source)),
            )?;
            previous = Some(codes);
        }
    }
    let mut overlays = 0;
    for a in &track.attention {
        at(a.header.stamp.to_nanos());
        overlays += crate::attention::log_attention(rec, a, sizes)?;
    }
    Ok((track.samples.len() as u64, overlays))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(names: &[&str], actions: Vec<f64>) -> ActionChunk {
        ActionChunk {
            action_dim: names.len() as u32,
            horizon: (actions.len() / names.len().max(1)) as u32,
            action_names: names.iter().map(|n| (*n).to_owned()).collect(),
            actions,
            ..Default::default()
        }
    }

    #[test]
    fn the_predicted_path_starts_at_the_origin_and_adds_each_steps_offset() {
        // Columns found by name, wherever they are.
        let c = chunk(
            &["gripper", "dz", "dx", "dy"],
            vec![0.04, 0.1, 0.01, 0.02, 0.0, 0.2, 0.03, 0.04],
        );
        let path = predicted_path([0.3, -0.1, 0.2], &c).unwrap();
        let expected = [[0.3, -0.1, 0.2], [0.31, -0.08, 0.3], [0.33, -0.06, 0.4]];
        assert_eq!(path.len(), expected.len());
        for (p, e) in path.iter().zip(expected) {
            for axis in 0..3 {
                assert!((f64::from(p[axis]) - e[axis]).abs() < 1e-6, "{path:?}");
            }
        }
        // No position columns (an unnamed action space), or no steps: no path.
        assert!(predicted_path([0.0; 3], &chunk(&["x", "gripper"], vec![0.3, 0.04])).is_none());
        assert!(predicted_path([0.0; 3], &chunk(&["dx", "dy", "dz"], vec![])).is_none());
    }
}
