//! `fiveshot sim`: the simulator on the bus, publishing exactly what the real driver publishes.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use fiveshot_bus::{Bus, BusArgs, BusError, Camera, Publisher, control, topics};
use fiveshot_motion::{MotionEvent, RateLimited, TARGETS_PER_CYCLE, TargetIntake};
use fiveshot_msgs::fiveshot_msgs::{GripperState, RobotStatus, SafetyEvent, Target};
use fiveshot_msgs::geometry_msgs::PoseStamped;
use fiveshot_msgs::rosgraph_msgs::Clock;
use fiveshot_msgs::sensor_msgs::{CameraInfo, Image, JointState};
use fiveshot_msgs::tf2_msgs::TfMessage;
use fiveshot_robot::RobotModel;

use fiveshot_tasks::{Registry, ResetReply, ResetRequest, TaskError, Tier};

use crate::messages;
use crate::scene::Quality;
use crate::sim::{Frame, RobotState, Sim, SimConfig, SimError};
use fiveshot_motion::TargetOutcome;

/// Flags of `fiveshot sim`.
#[derive(Clone, Debug, clap::Args)]
pub struct SimArgs {
    /// Robot model.
    #[arg(long, default_value = "ur3")]
    pub model: RobotModel,
    /// Run as fast as possible instead of in real time (data generation, evaluation).
    #[arg(long)]
    pub fast: bool,
    /// Pace at this multiple of real time (ignored with --fast): bus clients such as the expert
    /// must keep up with the 100 ms target watchdog in simulated time.
    #[arg(long, default_value_t = 1.0, value_parser = positive)]
    pub speed: f64,
    /// Camera image width (px).
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Camera image height (px).
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Camera rate (Hz of simulation time).
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Rendering quality.
    #[arg(long, value_enum, default_value_t = Quality::Fast)]
    pub quality: Quality,
    /// Physics and joint states only, no cameras.
    #[arg(long)]
    pub no_cameras: bool,
    /// Stop after this much simulation time (s); run until Ctrl-C otherwise.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Use this MJCF file instead of the generated scene (it must keep the robot's names).
    #[arg(long, conflicts_with = "task")]
    pub mjcf: Option<PathBuf>,
    /// Lay the scene out for this task (`fiveshot tasks list`); an empty table otherwise.
    #[arg(long)]
    pub task: Option<String>,
    /// Scene seed for `--task`.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Show the scene in an on-screen MuJoCo window as well (needs a display, and a build with
    /// `--features viewer`); closing the window stops the simulator.
    #[arg(long)]
    pub viewer: bool,
    /// Also load the task files in this folder (ids must not clash with the shipped ones).
    #[arg(long)]
    pub tasks_dir: Option<PathBuf>,
    /// Layout tier of `--task` and of resets that do not name one: `wide` (the task files'
    /// ranges) or `paper` (5 x 5 cm squares, yaw within 10 degrees; docs/TASKS.md).
    #[arg(long, default_value_t = Tier::Wide)]
    pub tier: Tier,
}

fn positive(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a positive number")),
    }
}

impl SimArgs {
    /// The shipped tasks plus `--tasks-dir`, in `--tier`.
    pub fn registry(&self) -> Result<Registry, DriverError> {
        let mut registry = Registry::embedded()?;
        if let Some(dir) = &self.tasks_dir {
            registry.load_dir(dir)?;
        }
        Ok(registry.in_tier(self.tier))
    }

    /// The simulator configuration these flags describe.
    pub fn sim_config(&self) -> Result<SimConfig, DriverError> {
        let objects = match &self.task {
            Some(id) => self.registry()?.task(id)?.layout(self.seed)?.objects,
            None => Vec::new(),
        };
        let mjcf_override = match &self.mjcf {
            Some(path) => Some(std::fs::read_to_string(path).map_err(|e| DriverError::Io {
                path: path.clone(),
                reason: e.to_string(),
            })?),
            None => None,
        };
        Ok(SimConfig {
            model: self.model,
            image_width: self.width,
            image_height: self.height,
            camera_fps: self.fps,
            quality: self.quality,
            cameras: !self.no_cameras,
            mjcf_override,
            objects,
            ..SimConfig::default()
        })
    }
}

/// Why `fiveshot sim` stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Task(#[from] TaskError),
    #[error("tokio runtime: {0}")]
    Runtime(String),
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct RunReport {
    pub sim_time_s: f64,
    pub wall_time_s: f64,
    pub cycles: u64,
    pub frames_per_camera: u64,
    pub targets_accepted: u64,
    /// Refused by the motion layer or malformed.
    pub targets_rejected: u64,
    /// Refused for their stamp (older than `max_target_age_s` on the simulated clock).
    pub targets_stale: u64,
    /// Not applied because a newer target (or a STOP) arrived in the same cycle.
    pub targets_superseded: u64,
}

impl RunReport {
    /// Simulated seconds per wall second.
    pub fn real_time_factor(&self) -> f64 {
        self.sim_time_s / self.wall_time_s.max(1e-9)
    }
}

struct Outputs {
    joint_states: Publisher<JointState>,
    gripper: Publisher<GripperState>,
    tcp_pose: Publisher<PoseStamped>,
    clock: Publisher<Clock>,
    status: Publisher<RobotStatus>,
    safety: Publisher<SafetyEvent>,
    images: [Publisher<Image>; 2],
    tf: Publisher<TfMessage>,
    infos: [Publisher<CameraInfo>; 2],
}

/// Runs the simulator on `bus_args`' bus until `stop` is set or `duration_s` passes.
pub fn run(
    bus_args: &BusArgs,
    args: &SimArgs,
    stop: &AtomicBool,
) -> Result<RunReport, DriverError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| DriverError::Runtime(e.to_string()))?;
    let bus = runtime.block_on(bus_args.open())?;
    let mut sim = Sim::new(args.sim_config()?)?;
    let report = runtime.block_on(async { serve(&bus, &mut sim, args, stop).await });
    let _ = runtime.block_on(bus.close());
    report
}

async fn serve(
    bus: &Bus,
    sim: &mut Sim,
    args: &SimArgs,
    stop: &AtomicBool,
) -> Result<RunReport, DriverError> {
    let out = Outputs {
        joint_states: bus.publisher(&topics::joint_states()).await?,
        gripper: bus.publisher(&topics::gripper_state()).await?,
        tcp_pose: bus.publisher(&topics::tcp_pose()).await?,
        clock: bus.publisher(&topics::clock()).await?,
        status: bus.publisher(&topics::status()).await?,
        safety: bus.publisher(&topics::safety_events()).await?,
        images: [
            bus.publisher(&topics::image(Camera::Front)).await?,
            bus.publisher(&topics::image(Camera::Wrist)).await?,
        ],
        infos: [
            bus.publisher(&topics::camera_info(Camera::Front)).await?,
            bus.publisher(&topics::camera_info(Camera::Wrist)).await?,
        ],
        tf: bus.publisher(&topics::tf()).await?,
    };
    let registry = args.registry()?;
    // Latest wins: a backlog of targets is dropped at the queue, never executed late.
    let targets = bus
        .latest_subscriber(&topics::target(), TARGETS_PER_CYCLE)
        .await?;
    let resets = bus.serve_control(control::SIM_RESET).await?;
    let object_queries = bus.serve_control(control::SIM_OBJECTS).await?;
    tracing::info!(
        "sim: {} at {:.0} Hz on fiveshot/{}/..., cameras {}",
        sim.config().model,
        1.0 / sim.dt_s(),
        bus.robot(),
        if sim.config().cameras {
            format!(
                "{}x{} @ {} Hz",
                sim.config().image_width,
                sim.config().image_height,
                sim.config().camera_fps
            )
        } else {
            "off".into()
        }
    );
    let mut wall_start = Instant::now();
    // Wall time the simulation has given up catching up on (see the pacing below).
    let mut slip_s = 0.0;
    // Simulated time of episodes before the last reset (sim time restarts at 0 on reset).
    let mut earlier_episodes_s = 0.0;
    let mut earlier_wall_s = 0.0;
    let mut report = RunReport {
        sim_time_s: 0.0,
        wall_time_s: 0.0,
        cycles: 0,
        frames_per_camera: 0,
        targets_accepted: 0,
        targets_rejected: 0,
        targets_stale: 0,
        targets_superseded: 0,
    };
    let intake = TargetIntake::new(sim.config().motion.max_target_age_s);
    let mut stale_log = RateLimited::new(STALE_EVENT_PERIOD_S);
    let mut next_status_s = 0.0;
    let mut viewer = Viewer::open(sim, args.viewer)?;
    loop {
        if stop.load(Ordering::Relaxed) || args.duration_s.is_some_and(|d| sim.time_s() >= d - 1e-9)
        {
            break;
        }
        let batch: Vec<Target> = targets
            .drain_at_most(TARGETS_PER_CYCLE)?
            .into_iter()
            .map(|r| r.msg)
            .collect();
        let chosen = intake.select(&batch, sim.time_s());
        report.targets_superseded += chosen.superseded as u64;
        if !chosen.stale.is_empty() {
            report.targets_stale += chosen.stale.len() as u64;
            if let Some(skipped) = stale_log.ready(sim.time_s()) {
                let event = intake.stale_event(sim.time_s(), sim.time_s(), &chosen.stale, skipped);
                tracing::warn!("safety: {}", event.message);
                out.safety.put(&event).await?;
            }
        }
        for target in chosen.to_apply() {
            match sim.apply_target(target) {
                TargetOutcome::Accepted => report.targets_accepted += 1,
                TargetOutcome::Refused => report.targets_rejected += 1,
                TargetOutcome::Malformed(event) => {
                    report.targets_rejected += 1;
                    tracing::warn!("safety: {}", event.message);
                    out.safety.put(&event).await?;
                }
            }
        }
        for request in resets.drain()? {
            let before_s = sim.time_s();
            match reset(sim, &registry, &request.payload()) {
                Ok(reply) => {
                    viewer = Viewer::open(sim, args.viewer)?;
                    earlier_episodes_s += before_s;
                    earlier_wall_s += wall_start.elapsed().as_secs_f64();
                    wall_start = Instant::now();
                    slip_s = 0.0;
                    next_status_s = 0.0;
                    request.reply(reply).await?;
                }
                Err(message) => {
                    tracing::warn!("sim/reset refused: {message}");
                    request.refuse(&message).await?;
                }
            }
        }
        for request in object_queries.drain()? {
            request.reply(objects_json(sim)).await?;
        }
        let frames = sim.step_cycle()?;
        report.cycles += 1;
        let state = sim.state();
        publish_state(&out, sim, &state).await?;
        for event in sim.drain_events() {
            publish_event(&out, &event).await?;
        }
        if !frames.is_empty() {
            report.frames_per_camera += 1;
            out.tf.put(&messages::transforms(sim, &state)).await?;
        }
        for frame in frames {
            publish_frame(&out, frame).await?;
        }
        if !viewer.show(sim)? {
            break;
        }
        let now_s = sim.time_s();
        let wall_s = wall_start.elapsed().as_secs_f64();
        if now_s >= next_status_s {
            next_status_s += messages::STATUS_PERIOD_S;
            out.status
                .put(&messages::status(sim, now_s / wall_s.max(1e-9)))
                .await?;
        }
        if !args.fast {
            // Real time (or `speed` times it): never run ahead of the wall clock, and never
            // race to catch up either. After a stall (a loaded machine) the simulation slips
            // instead: bursting through 100 ms of simulated time in a few wall milliseconds
            // would starve every client's targets of that time and trip the motion layer's
            // watchdog, which a real robot, living in real time, never does.
            let ahead_s = now_s / args.speed - (wall_start.elapsed().as_secs_f64() - slip_s);
            if ahead_s > 0.0 {
                tokio::time::sleep(Duration::from_secs_f64(ahead_s)).await;
            } else if -ahead_s > MAX_LAG_S {
                slip_s += -ahead_s - MAX_LAG_S;
            }
        }
    }
    report.sim_time_s = earlier_episodes_s + sim.time_s();
    report.wall_time_s = earlier_wall_s + wall_start.elapsed().as_secs_f64();
    tracing::info!(
        "sim: {:.2} s simulated in {:.2} s (real-time factor {:.2}), {} frames per camera",
        report.sim_time_s,
        report.wall_time_s,
        report.real_time_factor(),
        report.frames_per_camera
    );
    Ok(report)
}

/// At most one stale-target safety event per this many seconds (with the count in between).
const STALE_EVENT_PERIOD_S: f64 = 1.0;

/// How far real-time pacing may fall behind the wall clock before it slips rather than
/// catching up: less than a quarter of the motion layer's 100 ms watchdog.
const MAX_LAG_S: f64 = 0.02;

/// The optional on-screen window, refreshed at about 60 Hz of simulated time.
struct Viewer {
    #[cfg(feature = "viewer")]
    window: Option<(mujoco_rs::viewer::MjViewer, f64)>,
}

impl Viewer {
    #[cfg(feature = "viewer")]
    fn open(sim: &Sim, wanted: bool) -> Result<Self, DriverError> {
        let window = if wanted {
            Some((sim.open_viewer()?, 0.0))
        } else {
            None
        };
        Ok(Self { window })
    }

    #[cfg(not(feature = "viewer"))]
    fn open(_sim: &Sim, wanted: bool) -> Result<Self, DriverError> {
        if wanted {
            return Err(DriverError::Sim(SimError::Config(
                "--viewer needs a build with the viewer feature: cargo build --release -p fiveshot --features viewer".into(),
            )));
        }
        Ok(Self {})
    }

    /// Refreshes the window; `false` once the user closed it.
    #[cfg(feature = "viewer")]
    fn show(&mut self, sim: &mut Sim) -> Result<bool, DriverError> {
        let Some((window, next_s)) = self.window.as_mut() else {
            return Ok(true);
        };
        if !window.running() {
            return Ok(false);
        }
        if sim.time_s() >= *next_s {
            *next_s = sim.time_s() + 1.0 / 60.0;
            sim.show(window)?;
        }
        Ok(true)
    }

    #[cfg(not(feature = "viewer"))]
    fn show(&mut self, _sim: &mut Sim) -> Result<bool, DriverError> {
        Ok(true)
    }
}

/// Serves a `sim/reset` ([`ResetRequest`], the contract the clients use too): the scene is
/// rebuilt and time restarts at 0; the reply is a [`ResetReply`].
fn reset(sim: &mut Sim, registry: &Registry, payload: &[u8]) -> Result<Vec<u8>, String> {
    let request = ResetRequest::from_json(payload)?;
    let mut config = sim.config().clone();
    let mut instruction = None;
    let mut tier = None;
    match (&request.task, request.objects) {
        (Some(_), Some(_)) => {
            return Err("reset request: give either task (+ seed) or objects, not both".into());
        }
        (Some(id), None) => {
            let layout = registry
                .task(id)
                .and_then(|t| match request.tier {
                    Some(asked) if asked != t.tier => {
                        t.in_tier(asked).layout(request.seed.unwrap_or(0))
                    }
                    _ => t.layout(request.seed.unwrap_or(0)),
                })
                .map_err(|e| format!("reset request: {e}"))?;
            instruction = Some(layout.instruction);
            tier = Some(layout.tier);
            config.objects = layout.objects;
        }
        (None, Some(objects)) => config.objects = objects,
        (None, None) => {}
    }
    if let Some(q) = request.joints {
        config.initial_joints = q;
    }
    *sim = Sim::new(config).map_err(|e| e.to_string())?;
    let reply = ResetReply {
        time_s: sim.time_s(),
        task: request.task,
        seed: request.seed,
        tier,
        instruction,
        objects: sim.config().objects.len(),
    };
    serde_json::to_vec(&reply).map_err(|e| e.to_string())
}

fn objects_json(sim: &Sim) -> Vec<u8> {
    serde_json::to_vec(&sim.world()).unwrap_or_default()
}

async fn publish_event(out: &Outputs, event: &MotionEvent) -> Result<(), BusError> {
    if let Some(msg) = event.to_safety_msg() {
        tracing::warn!("safety: {}", msg.message);
        out.safety.put(&msg).await?;
    }
    Ok(())
}

async fn publish_state(out: &Outputs, sim: &Sim, state: &RobotState) -> Result<(), BusError> {
    let m = messages::cycle_messages(sim, state);
    out.clock.put(&m.clock).await?;
    out.joint_states.put(&m.joint_states).await?;
    out.gripper.put(&m.gripper).await?;
    out.tcp_pose.put(&m.tcp_pose).await
}

async fn publish_frame(out: &Outputs, frame: Frame) -> Result<(), BusError> {
    let m = messages::frame_messages(frame);
    let i = match m.camera {
        Camera::Front => 0,
        Camera::Wrist => 1,
    };
    out.infos[i].put(&m.info).await?;
    out.images[i].put(&m.image).await
}
