//! `fiveshot ur3`: the ROS 2 node, the bus session, the control thread and the camera relays.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use fiveshot_bus::{Bus, BusArgs, BusError, Camera, Publisher, Subscriber, topics};
use fiveshot_motion::{MotionState, RateLimited, TARGETS_PER_CYCLE};
use fiveshot_msgs::builtin_interfaces::Time;
use fiveshot_msgs::fiveshot_msgs::{GripperState, RobotStatus, SafetyEvent, Target};
use fiveshot_msgs::geometry_msgs::{Pose, PoseStamped, Transform, TransformStamped};
use fiveshot_msgs::rosgraph_msgs::Clock;
use fiveshot_msgs::sensor_msgs::{CameraInfo, Image, JointState};
use fiveshot_msgs::std_msgs::{Float64MultiArray, Header};
use fiveshot_msgs::tf2_msgs::TfMessage;
use fiveshot_robot::{JOINT_NAMES, RobotDescription};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use crate::config::{BridgeConfig, ConfigError, TcpPoseSource};
use crate::control::{Control, ControlConfig, CycleOutput, Measured, RobotInputs};
use crate::gripper::Gripper;
use crate::ros::{self, RosError, RosNode, UrTopics, arm_joints, take_all};
use crate::ur_msgs::SafetyMode;

/// The node name on the ROS 2 graph.
pub const NODE_NAME: &str = "fiveshot_ur3_bridge";

/// `RobotStatus.driver` of the real robot.
pub const DRIVER_NAME: &str = "ur3-ros2";

/// On shutdown the arm gets at most this long to brake before the bridge exits (s).
const SHUTDOWN_STOP_S: f64 = 2.0;

/// tf (TCP frame) rate (Hz), as the simulator's camera-frame rate.
const TF_RATE_HZ: f64 = 30.0;

/// Why `fiveshot ur3` stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Ros(#[from] RosError),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("tokio runtime: {0}")]
    Runtime(String),
    #[error("the control thread panicked")]
    ControlThread,
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunReport {
    pub wall_time_s: f64,
    pub cycles: u64,
    /// Cycles that started more than one period late.
    pub overruns: u64,
    pub joint_states: u64,
    pub joint_states_rejected: u64,
    /// State messages dropped because the bus was behind.
    pub bus_dropped: u64,
    pub commands: u64,
    pub targets_accepted: u64,
    pub targets_rejected: u64,
    /// Refused for their stamp (older than `max_target_age_s` on the robot's clock).
    pub targets_stale: u64,
    /// Not applied because a newer target (or a STOP) came in the same cycle.
    pub targets_superseded: u64,
    /// Images relayed per camera (front, wrist).
    pub frames: [u64; 2],
}

/// The control clock: monotonic seconds since start, and the Unix time it started at (stamps).
#[derive(Debug, Clone, Copy)]
struct ControlClock {
    start: Instant,
    epoch_s: f64,
}

impl ControlClock {
    fn start() -> Self {
        let epoch_s = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        Self {
            start: Instant::now(),
            epoch_s,
        }
    }

    fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

/// Bus publishers of the control thread.
struct StateOutputs {
    joint_states: Publisher<JointState>,
    clock: Publisher<Clock>,
    tcp_pose: Publisher<PoseStamped>,
    gripper: Publisher<GripperState>,
    tf: Publisher<TfMessage>,
    status: Publisher<RobotStatus>,
    safety: Publisher<SafetyEvent>,
}

/// One message from the control thread to the bus thread.
enum BusMsg {
    JointState(JointState),
    Clock(Clock),
    TcpPose(PoseStamped),
    Gripper(GripperState),
    Tf(TfMessage),
    Status(RobotStatus),
    Safety(SafetyEvent),
}

/// Messages the control thread may queue for the bus before it drops new ones (about 2 s of
/// 500 Hz state).
const BUS_QUEUE: usize = 4096;

/// The control thread's way to the bus: never blocks, drops (and counts) when the bus thread is
/// behind, so a slow bus reader can never stall the command stream.
struct BusQueue {
    tx: std::sync::mpsc::SyncSender<BusMsg>,
    dropped: u64,
}

impl BusQueue {
    fn send(&mut self, msg: BusMsg) {
        if self.tx.try_send(msg).is_err() {
            self.dropped += 1;
            if self.dropped.is_power_of_two() {
                tracing::warn!("ur3: the bus is behind; {} messages dropped", self.dropped);
            }
        }
    }
}

impl StateOutputs {
    /// Publishes until the control thread hangs up; the first bus error ends it.
    fn serve(&self, rx: &std::sync::mpsc::Receiver<BusMsg>) -> Result<(), BusError> {
        while let Ok(msg) = rx.recv() {
            match msg {
                BusMsg::JointState(m) => self.joint_states.put_blocking(&m)?,
                BusMsg::Clock(m) => self.clock.put_blocking(&m)?,
                BusMsg::TcpPose(m) => self.tcp_pose.put_blocking(&m)?,
                BusMsg::Gripper(m) => self.gripper.put_blocking(&m)?,
                BusMsg::Tf(m) => self.tf.put_blocking(&m)?,
                BusMsg::Status(m) => self.status.put_blocking(&m)?,
                BusMsg::Safety(m) => self.safety.put_blocking(&m)?,
            }
        }
        Ok(())
    }

    async fn declare(bus: &Bus) -> Result<Self, BusError> {
        Ok(Self {
            joint_states: bus.publisher(&topics::joint_states()).await?,
            clock: bus.publisher(&topics::clock()).await?,
            tcp_pose: bus.publisher(&topics::tcp_pose()).await?,
            gripper: bus.publisher(&topics::gripper_state()).await?,
            tf: bus.publisher(&topics::tf()).await?,
            status: bus.publisher(&topics::status()).await?,
            safety: bus.publisher(&topics::safety_events()).await?,
        })
    }
}

/// Runs the bridge with the config file at `cfg` until `stop` is set or `duration_s` passes.
pub fn run(
    bus_args: &BusArgs,
    cfg: &BridgeConfig,
    stop: &AtomicBool,
    duration_s: Option<f64>,
) -> Result<RunReport, BridgeError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| BridgeError::Runtime(e.to_string()))?;
    let bus = runtime.block_on(bus_args.open())?;
    let result = serve(&runtime, &bus, cfg, stop, duration_s);
    let _ = runtime.block_on(bus.close());
    result
}

fn serve(
    runtime: &tokio::runtime::Runtime,
    bus: &Bus,
    cfg: &BridgeConfig,
    stop: &AtomicBool,
    duration_s: Option<f64>,
) -> Result<RunReport, BridgeError> {
    let desc = RobotDescription::new(cfg.model);
    let mut ros = RosNode::new(cfg.domain_id, NODE_NAME)?;
    let ur = UrTopics::new(&mut ros, cfg)?;
    if let Ok(env) = std::env::var("RMW_IMPLEMENTATION")
        && env != cfg.rmw.name()
    {
        tracing::warn!(
            "ur3: RMW_IMPLEMENTATION is {env} here but the config says rmw = \"{}\": the gripper's set_io calls only work when `rmw` names the UR driver's middleware",
            cfg.rmw.name()
        );
    }
    let gripper = Gripper::new(
        &mut ros,
        &cfg.gripper,
        desc.gripper.stroke_m,
        cfg.rmw.service_mapping(),
    )?;
    let outputs = runtime.block_on(StateOutputs::declare(bus))?;
    // Latest wins: a backlog is dropped at the queue, never executed late.
    let targets = runtime.block_on(bus.latest_subscriber(&topics::target(), TARGETS_PER_CYCLE))?;

    let mut cameras = Vec::new();
    for camera in Camera::ALL {
        let topics_cfg = cfg.cameras.get(camera);
        if !topics_cfg.enabled {
            continue;
        }
        let subs = ros::CameraTopics::new(&mut ros, topics_cfg)?;
        let image_pub = runtime.block_on(bus.publisher(&topics::image(camera)))?;
        let info_pub = runtime.block_on(bus.publisher(&topics::camera_info(camera)))?;
        cameras.push(CameraRelay {
            camera,
            subs,
            image_pub,
            info_pub,
        });
    }
    tracing::info!(
        "ur3: {} at {:.0} Hz; ROS 2 domain {}, commands on {}; bus fiveshot/{}/...",
        cfg.model,
        cfg.rate_hz(),
        cfg.domain_id,
        cfg.topics.command,
        bus.robot()
    );

    let loop_cfg = LoopConfig {
        cfg: cfg.clone(),
        desc,
        duration_s,
    };
    let (tx, rx) = std::sync::mpsc::sync_channel(BUS_QUEUE);
    let bus_failed = AtomicBool::new(false);
    let relays_stop = AtomicBool::new(false);
    let frames = [AtomicU64::new(0), AtomicU64::new(0)];
    let report = std::thread::scope(|scope| {
        let spawn_err = |e: std::io::Error| BridgeError::Runtime(e.to_string());
        let (bus_failed, relays_stop, frames) = (&bus_failed, &relays_stop, &frames);
        let publisher = std::thread::Builder::new()
            .name("ur3-bus".into())
            .spawn_scoped(scope, move || {
                let result = outputs.serve(&rx);
                if result.is_err() {
                    bus_failed.store(true, Ordering::Relaxed);
                }
                result
            })
            .map_err(spawn_err)?;
        for relay in cameras {
            std::thread::Builder::new()
                .name(format!("ur3-camera-{}", relay.camera))
                .spawn_scoped(scope, move || relay.run(relays_stop, frames))
                .map_err(spawn_err)?;
        }
        let mut queue = BusQueue { tx, dropped: 0 };
        let mut gripper = gripper;
        let control = std::thread::Builder::new()
            .name("ur3-control".into())
            .spawn_scoped(scope, move || {
                let io = ControlIo {
                    ur: &ur,
                    gripper: &mut gripper,
                    out: &mut queue,
                    targets: &targets,
                };
                control_loop(&loop_cfg, io, stop, bus_failed)
            })
            .map_err(spawn_err)?;
        let report = control.join().map_err(|_| BridgeError::ControlThread);
        relays_stop.store(true, Ordering::Relaxed);
        publisher.join().map_err(|_| BridgeError::ControlThread)??;
        report
    })?;
    // Keep the node (and its DDS participant) alive until every thread is done.
    drop(ros);
    let mut report = report?;
    report.frames = frames.map(|n| n.load(Ordering::Relaxed));
    tracing::info!(
        "ur3: {} cycles ({} late), {} joint states, {} commands, {} targets accepted, {} refused, {} stale, {} superseded",
        report.cycles,
        report.overruns,
        report.joint_states,
        report.commands,
        report.targets_accepted,
        report.targets_rejected,
        report.targets_stale,
        report.targets_superseded
    );
    Ok(report)
}

struct LoopConfig {
    cfg: BridgeConfig,
    desc: RobotDescription,
    duration_s: Option<f64>,
}

/// Robot-side state the control thread keeps between cycles.
struct RobotSide {
    inputs: RobotInputs,
    /// `ur_dashboard_msgs` latest values, for the status message.
    safety_mode: Option<u8>,
    tcp_from_ros: Option<PoseStamped>,
    last_tcp: Option<Isometry3<f64>>,
    last_stamp: Time,
    joint_states: u64,
    rejected: u64,
    last_rejection_log_s: f64,
}

/// What the control thread reads and writes.
struct ControlIo<'a> {
    ur: &'a UrTopics,
    gripper: &'a mut Gripper,
    out: &'a mut BusQueue,
    targets: &'a Subscriber<Target>,
}

/// The control thread: poll ROS 2, forward state to the bus, run [`Control`], stream commands.
fn control_loop(
    lc: &LoopConfig,
    io: ControlIo<'_>,
    stop: &AtomicBool,
    bus_failed: &AtomicBool,
) -> Result<RunReport, BridgeError> {
    let ControlIo {
        ur,
        gripper,
        out,
        targets,
    } = io;
    let cfg = &lc.cfg;
    let clock = ControlClock::start();
    // Created here: the motion layer is not `Send`.
    let mut control = Control::new(
        lc.desc.clone(),
        ControlConfig {
            motion: cfg.motion_config(),
            joint_state_timeout_s: cfg.joint_state_timeout_ms / 1e3,
            max_tracking_error_rad: cfg.max_tracking_error_rad,
            epoch_s: clock.epoch_s,
        },
    );
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz());
    let mut side = RobotSide {
        inputs: RobotInputs::default(),
        safety_mode: None,
        tcp_from_ros: None,
        last_tcp: None,
        last_stamp: Time::default(),
        joint_states: 0,
        rejected: 0,
        last_rejection_log_s: f64::NEG_INFINITY,
    };
    let mut report = RunReport::default();
    let mut next_status_s = 0.0;
    let mut next_tf_s = 0.0;
    let mut next_wake = Instant::now();
    let mut last = CycleOutput {
        command_rad: None,
        gripper_opening_m: lc.desc.gripper.stroke_m,
        motion_state: None,
        ready: Ok(()),
        events: Vec::new(),
    };
    // Set once asked to stop: the arm brakes (jerk-limited) before the bridge exits, so it never
    // ends on a moving setpoint.
    let mut stopping_since_s: Option<f64> = None;
    let mut failure_log = RateLimited::new(1.0);
    loop {
        let now_s = clock.now_s();
        let asked_to_stop = stop.load(Ordering::Relaxed)
            || bus_failed.load(Ordering::Relaxed)
            || lc.duration_s.is_some_and(|d| now_s >= d);
        let mut received: Vec<Target> = Vec::new();
        match stopping_since_s {
            None if asked_to_stop => {
                stopping_since_s = Some(now_s);
                // Only a moving arm needs the stop (and only a ready bridge could take it).
                if last.ready.is_ok() && last.motion_state.is_some() {
                    received.push(Target {
                        mode: Target::MODE_STOP,
                        source: "fiveshot ur3 shutdown".into(),
                        ..Target::default()
                    });
                }
            }
            None => {}
            Some(since_s) => {
                let moving = matches!(
                    last.motion_state,
                    Some(MotionState::Tracking | MotionState::Stopping)
                ) && last.command_rad.is_some();
                if !moving || now_s - since_s > SHUTDOWN_STOP_S {
                    break;
                }
            }
        }
        poll_robot(cfg, &lc.desc, ur, gripper, out, &mut side, &last, now_s);
        if stopping_since_s.is_none() {
            // Bounded intake: the latest-wins queue holds at most TARGETS_PER_CYCLE. A closed
            // subscription ends the bridge through the braking shutdown, never by returning
            // with the arm on a moving setpoint.
            match targets.drain_at_most(TARGETS_PER_CYCLE) {
                Ok(batch) => received.extend(batch.into_iter().map(|r| r.msg)),
                Err(e) => {
                    tracing::error!("ur3: {e}: stopping the arm and the bridge");
                    bus_failed.store(true, Ordering::Relaxed);
                }
            }
        }
        let output = control.cycle(now_s, &side.inputs, &received);
        if let Some(q) = output.command_rad
            && let Err(e) = ur.command.publish(Float64MultiArray {
                data: q.to_vec(),
                ..Float64MultiArray::default()
            })
        {
            // A lost command is not retried; the arm brakes (fault stop) along the commanded
            // trajectory in case the link is going. Logged at most once a second (a failing
            // publish fails every cycle).
            control.fault_stop(now_s, &format!("publishing {}: {e}", cfg.topics.command));
            if let Some(skipped) = failure_log.ready(now_s) {
                tracing::warn!(
                    "ur3: {}: {e} ({} failed publish(es) since the last report)",
                    cfg.topics.command,
                    skipped + 1
                );
            }
        }
        if output.ready.is_ok() {
            gripper.command(now_s, output.gripper_opening_m);
        }
        for event in &output.events {
            out.send(BusMsg::Safety(event.clone()));
        }
        if now_s >= next_status_s {
            next_status_s = now_s + 1.0 / cfg.status_rate_hz;
            out.send(BusMsg::Status(status(
                cfg,
                &side,
                &output,
                clock.epoch_s + now_s,
            )));
        }
        if now_s >= next_tf_s
            && let Some(pose) = side.last_tcp
        {
            next_tf_s = now_s + 1.0 / TF_RATE_HZ;
            out.send(BusMsg::Tf(TfMessage {
                transforms: vec![TransformStamped {
                    header: Header {
                        stamp: side.last_stamp,
                        frame_id: "base_link".into(),
                    },
                    child_frame_id: "tcp".into(),
                    transform: Transform::from_isometry(&pose),
                }],
            }));
        }
        last = output;

        next_wake += period;
        let now = Instant::now();
        if next_wake + period < now {
            // More than a period late (a stall): restart the schedule instead of catching up.
            report.overruns += 1;
            next_wake = now;
        } else if next_wake > now {
            std::thread::sleep(next_wake - now);
        }
    }
    let counters = control.counters();
    report.wall_time_s = clock.now_s();
    report.cycles = counters.cycles;
    report.commands = counters.commands;
    report.targets_accepted = counters.targets_accepted;
    report.targets_rejected = counters.targets_rejected;
    report.targets_stale = counters.targets_stale;
    report.targets_superseded = counters.targets_superseded;
    report.joint_states = side.joint_states;
    report.joint_states_rejected = side.rejected;
    report.bus_dropped = out.dropped;
    Ok(report)
}

/// Reads everything new from the UR driver and forwards the state to the bus.
#[allow(clippy::too_many_arguments)]
fn poll_robot(
    cfg: &BridgeConfig,
    desc: &RobotDescription,
    ur: &UrTopics,
    gripper: &mut Gripper,
    out: &mut BusQueue,
    side: &mut RobotSide,
    last: &CycleOutput,
    now_s: f64,
) {
    let warn_read = |topic: &str, err: Option<String>| {
        if let Some(e) = err {
            tracing::warn!("ur3: reading {topic}: {e}");
        }
    };
    let (msgs, err) = take_all(&ur.speed_scaling);
    warn_read(&cfg.topics.speed_scaling, err);
    if let Some(m) = msgs.last() {
        side.inputs.speed_scaling = Some(m.data * cfg.speed_scaling_scale);
    }
    let (msgs, err) = take_all(&ur.robot_mode);
    warn_read(&cfg.topics.robot_mode, err);
    if let Some(m) = msgs.last() {
        side.inputs.robot_mode = Some(m.mode);
    }
    let (msgs, err) = take_all(&ur.safety_mode);
    warn_read(&cfg.topics.safety_mode, err);
    if let Some(m) = msgs.last() {
        side.inputs.safety_mode = Some(m.mode);
        side.safety_mode = Some(m.mode);
    }
    let (msgs, err) = take_all(&ur.program_running);
    warn_read(&cfg.topics.program_running, err);
    if let Some(m) = msgs.last() {
        side.inputs.program_running = Some(m.data);
    }
    let (msgs, err) = take_all(&ur.tcp_pose);
    warn_read(&cfg.topics.tcp_pose, err);
    if let Some(m) = msgs.into_iter().last() {
        side.tcp_from_ros = Some(m);
    }
    let (msgs, err) = take_all(&ur.joint_states);
    warn_read(&cfg.topics.joint_states, err);
    for msg in msgs {
        gripper.observe(&msg);
        let arm = match arm_joints(&msg, &cfg.joint_prefix) {
            Ok(arm) => arm,
            Err(e) => {
                // Messages of other joint sets (a gripper driver's) share the topic: skip them,
                // and say so now and then in case it is the arm's.
                side.rejected += 1;
                if now_s - side.last_rejection_log_s > 5.0 {
                    side.last_rejection_log_s = now_s;
                    tracing::warn!("ur3: {}: {e} (skipped)", cfg.topics.joint_states);
                }
                continue;
            }
        };
        side.joint_states += 1;
        side.inputs.joints = Some(Measured {
            position_rad: arm.position_rad,
            velocity_rad_s: arm.velocity_rad_s,
            received_s: now_s,
            stamp_s: msg.header.stamp.to_secs_f64(),
        });
        let stamp = msg.header.stamp;
        side.last_stamp = stamp;
        let header = |frame: &str| Header {
            stamp,
            frame_id: frame.into(),
        };
        out.send(BusMsg::Clock(Clock { clock: stamp }));
        out.send(BusMsg::JointState(JointState {
            header: header("base_link"),
            name: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
            position: arm.position_rad.to_vec(),
            velocity: arm.velocity_rad_s.to_vec(),
            effort: arm.effort.to_vec(),
        }));
        let tcp = match cfg.tcp_pose_source {
            TcpPoseSource::Fk => Some(desc.fk_tcp(&arm.position_rad)),
            TcpPoseSource::Ros => side.tcp_from_ros.as_ref().and_then(base_link_from_tcp),
        };
        if let Some(pose) = tcp {
            side.last_tcp = Some(pose);
            out.send(BusMsg::TcpPose(PoseStamped {
                header: header("base_link"),
                pose: Pose::from_isometry(&pose),
            }));
        }
        let commanded = last.gripper_opening_m;
        let measured = gripper.measured_m();
        let opening_m = measured.unwrap_or(commanded);
        out.send(BusMsg::Gripper(GripperState {
            header: header("tool0"),
            opening_m,
            velocity_m_s: 0.0,
            commanded_opening_m: commanded,
            force_n: 0.0,
            object_detected: measured.is_some_and(|m| commanded < m - 0.003),
        }));
    }
}

/// The UR driver's TCP pose in `base_link`. Its `base` frame is `base_link` turned half a turn
/// about z (REP-103 versus the controller's convention).
fn base_link_from_tcp(msg: &PoseStamped) -> Option<Isometry3<f64>> {
    let pose = msg.pose.to_isometry();
    let frame = msg.header.frame_id.as_str();
    if frame.ends_with("base_link") {
        Some(pose)
    } else if frame.ends_with("base") {
        let base_link_from_base = Isometry3::from_parts(
            nalgebra::Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
        );
        Some(base_link_from_base * pose)
    } else {
        None
    }
}

fn status(cfg: &BridgeConfig, side: &RobotSide, out: &CycleOutput, stamp_s: f64) -> RobotStatus {
    let motion_state = match out.motion_state {
        Some(MotionState::Tracking) => "tracking",
        Some(MotionState::Stopping) => "stopping",
        _ => "holding",
    };
    RobotStatus {
        header: Header::at_secs(stamp_s, "base_link"),
        robot_model: cfg.model.name().into(),
        driver: DRIVER_NAME.into(),
        motion_state: motion_state.into(),
        motion_enabled: out.ready.is_ok(),
        program_running: side.inputs.program_running.unwrap_or(false),
        safety_mode: side.safety_mode.map_or("UNKNOWN", SafetyMode::name).into(),
        speed_scaling: side.inputs.speed_scaling.unwrap_or(0.0),
        real_time_factor: 1.0,
    }
}

fn camera_frame_id(camera: Camera) -> String {
    format!("{camera}_camera_color_optical_frame")
}

/// An image as the bus carries it: rgb8 in the camera's optical frame (bgr8 is swapped).
pub fn to_bus_image(camera: Camera, mut img: Image) -> Result<Image, String> {
    img.validate().map_err(|e| e.to_string())?;
    match img.encoding.as_str() {
        "rgb8" => {}
        "bgr8" => {
            for px in img.data.chunks_exact_mut(3) {
                px.swap(0, 2);
            }
            img.encoding = "rgb8".into();
        }
        other => {
            return Err(format!(
                "encoding {other:?}: set the camera to rgb8 or bgr8"
            ));
        }
    }
    img.header.frame_id = camera_frame_id(camera);
    Ok(img)
}

/// One camera's relay thread: polls the DDS readers, publishes on the bus.
struct CameraRelay {
    camera: Camera,
    subs: ros::CameraTopics,
    image_pub: Publisher<Image>,
    info_pub: Publisher<CameraInfo>,
}

impl CameraRelay {
    /// Poll period when nothing arrived (s): small against a 33 ms frame period.
    const IDLE: Duration = Duration::from_millis(2);

    fn run(self, stop: &AtomicBool, frames: &[AtomicU64; 2]) {
        let camera = self.camera;
        let mut last_warning: Option<Instant> = None;
        let mut warn = |what: String| {
            if last_warning.is_none_or(|t| t.elapsed() > Duration::from_secs(5)) {
                last_warning = Some(Instant::now());
                tracing::warn!("ur3: {camera} camera: {what}");
            }
        };
        let index = usize::from(camera == Camera::Wrist);
        while !stop.load(Ordering::Relaxed) {
            let (images, err) = take_all(&self.subs.image);
            if let Some(e) = err {
                warn(e);
            }
            let (infos, err) = take_all(&self.subs.camera_info);
            if let Some(e) = err {
                warn(e);
            }
            let idle = images.is_empty() && infos.is_empty();
            for mut info in infos {
                info.header.frame_id = camera_frame_id(camera);
                if let Err(e) = self.info_pub.put_blocking(&info) {
                    warn(e.to_string());
                }
            }
            // Only the newest frame: an older one waiting here is already stale.
            if let Some(img) = images.into_iter().last() {
                match to_bus_image(camera, img) {
                    Ok(img) => match self.image_pub.put_blocking(&img) {
                        Ok(()) => {
                            frames[index].fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => warn(e.to_string()),
                    },
                    Err(e) => warn(e),
                }
            }
            if idle {
                std::thread::sleep(Self::IDLE);
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn bgr_images_become_rgb_in_the_optical_frame() {
        let img = Image {
            encoding: "bgr8".into(),
            width: 2,
            height: 1,
            step: 6,
            data: vec![1, 2, 3, 4, 5, 6],
            ..Image::default()
        };
        let out = to_bus_image(Camera::Wrist, img).unwrap();
        assert_eq!(out.data, vec![3, 2, 1, 6, 5, 4]);
        assert_eq!(out.encoding, "rgb8");
        assert_eq!(out.header.frame_id, "wrist_camera_color_optical_frame");
        let depth = Image {
            encoding: "16UC1".into(),
            ..Image::default()
        };
        assert!(to_bus_image(Camera::Front, depth).is_err());
    }

    #[test]
    fn ur_base_frame_is_turned_into_base_link() {
        let mut msg = PoseStamped::default();
        msg.pose.orientation.w = 1.0;
        msg.pose.position.x = 0.3;
        msg.header.frame_id = "base".into();
        let pose = base_link_from_tcp(&msg).unwrap();
        assert!((pose.translation.vector.x + 0.3).abs() < 1e-12);
        msg.header.frame_id = "base_link".into();
        assert!((base_link_from_tcp(&msg).unwrap().translation.vector.x - 0.3).abs() < 1e-12);
        msg.header.frame_id = "world".into();
        assert!(base_link_from_tcp(&msg).is_none());
    }
}
