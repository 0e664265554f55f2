//! `fiveshot execute`: an adapted policy driving a robot on the bus.
//!
//! Closed loop at the policy's sample rate: the latest front + wrist frames (paired when their
//! stamps are within 20 ms, the dataset reader's tolerance) and the latest joint, TCP and gripper
//! state go through [`PolicyRunner`]; every chunk is published on `policy/action_chunk` (with the
//! skill codes the prior chose, so a recording shows them on `fiveshot review`'s timeline; the
//! skill and the prior's probability of it also go on `policy/skill`, where the task-aware
//! encoder looked on `policy/attention`) and
//! blended into the target stream by the temporal ensemble, which goes out at 50 Hz on `target`,
//! through the driver's own Ruckig motion layer and safety limits.
//!
//! Fail safe: on a non-finite action, a state older than [`STALE`], a lost link, a safety stop
//! (a watchdog stop from late targets is ridden through up to [`MAX_WATCHDOG_STOPS`] times: the
//! arm holds and resumes on the next target), the time limit, an operator key (Enter) or Ctrl-C, no further target is sent and a `MODE_STOP` goes out: the driver
//! holds the last target and stops the arm once targets stop (its 100 ms watchdog).
//!
//! With `--task`, a simulator is reset to the task and seed first (`sim/reset`) and success is
//! checked against its ground truth (`sim/objects`); a real robot has neither and runs until the
//! time limit or the operator stops it. `--record DIR` runs the recorder in the same process, so
//! every rollout is saved as an ordinary episode.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use fiveshot_adapt::runtime::{Aggregator, Chunk, LiveObservation, PolicyRunner};
use fiveshot_backbones::RgbFrame;
use fiveshot_bus::{Bus, BusArgs, Camera, Publisher, Subscriber, control, topics};
use fiveshot_msgs::fiveshot_msgs::{
    ActionChunk, Attention, EpisodeEvent, GripperState, SafetyEvent, SkillChoice, Target,
};
use fiveshot_msgs::geometry_msgs::PoseStamped;
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::images::to_rgb;
use fiveshot_tasks::{Gripper, SuccessTracker, Task, WorldState};
use serde::Serialize;

use crate::eval::{TARGET_RATE_HZ, keep_in_gripper_range, keep_in_workspace, quantile};

/// A robot state older than this (wall clock) stops the policy.
pub const STALE: Duration = Duration::from_millis(250);
/// Watchdog stops (late targets) a rollout rides through; one more ends it.
pub const MAX_WATCHDOG_STOPS: u32 = 3;
/// Front and wrist frames closer than this pair into one observation.
const PAIR_TOLERANCE_S: f64 = 0.02;

/// A camera whose newest frame is this much older than the robot's clock (the joint-state /
/// TCP stamps) stops the rollout; one this much ahead of it is a clock mismatch (s).
pub const CAMERA_STALE_S: f64 = 0.5;

/// Why the cameras cannot drive the policy at robot time `now_s`, `running_s` into the
/// rollout, given each camera's newest frame stamp this rollout: none yet after
/// [`CAMERA_STALE_S`], a stale one, or one on another clock.
fn camera_fault(newest_s: &[Option<f64>; 2], now_s: f64, running_s: f64) -> Option<String> {
    for (stamp_s, name) in newest_s.iter().zip(["front", "wrist"]) {
        match stamp_s {
            None if running_s > CAMERA_STALE_S => {
                return Some(format!(
                    "camera {name}: no frame {running_s:.2} s into the rollout"
                ));
            }
            None => {}
            Some(stamp_s) => {
                let age_s = now_s - stamp_s;
                if age_s > CAMERA_STALE_S {
                    return Some(format!(
                        "camera {name}: stale, newest frame {age_s:.2} s older than the joint states"
                    ));
                }
                if age_s < -CAMERA_STALE_S {
                    return Some(format!(
                        "camera {name}: its clock is {:.2} s ahead of the joint states' (clock skew)",
                        -age_s
                    ));
                }
            }
        }
    }
    None
}

/// `fiveshot execute` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ExecuteArgs {
    /// A policy folder (`fiveshot adapt` output).
    #[arg(long)]
    pub policy: PathBuf,
    /// Reset a simulator to this task (default: the policy's task when the robot is simulated)
    /// and check success against its ground truth. A multi-task policy follows this task's
    /// instruction (the scene's sentence when it was trained on it); on a real robot it names
    /// which of the policy's tasks to do.
    #[arg(long)]
    pub task: Option<String>,
    /// Scene seed of the first rollout; the next ones use seed+1, ...
    #[arg(long, default_value_t = crate::eval::EVAL_SEED_BASE)]
    pub seed: u64,
    #[arg(long, default_value_t = 1)]
    pub rollouts: u64,
    /// Time limit per rollout, s (default: the task's, else 60).
    #[arg(long)]
    pub timeout_s: Option<f64>,
    /// ACT temporal-ensemble weight `m`.
    #[arg(long, default_value_t = 0.01)]
    pub aggregation: f64,
    /// Record every rollout as an episode into this folder.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// The driver's motion limits, whose workspace box and floor the policy's TCP targets are
    /// kept inside (each clamped target is counted and the first of a rollout logged): a
    /// motion-layer file (`core/motion/config/motion.toml`) or a bridge config with a
    /// `[motion]` table (`drivers/ur3/config/ur3.toml`). Default: the motion layer's defaults,
    /// which the simulator runs with.
    #[arg(long, value_name = "FILE")]
    pub motion_config: Option<PathBuf>,
    /// Ignore the terminal: no operator keys (Enter ends the rollout, q + Enter the session).
    #[arg(long)]
    pub no_keys: bool,
    #[command(flatten)]
    pub tasks: fiveshot_tasks::cli::TasksArgs,
}

/// How one rollout on the bus ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BusRollout {
    pub seed: Option<u64>,
    pub success: Option<bool>,
    pub duration_s: f64,
    pub policy_steps: usize,
    pub targets_sent: u64,
    /// Targets moved into the driver's workspace box or above its floor before sending.
    pub targets_clamped: u64,
    /// Targets the driver's motion layer refused.
    pub targets_rejected: u64,
    /// Times the driver's watchdog stopped the arm because targets came late (the arm holds
    /// and resumes on the next target; more than [`MAX_WATCHDOG_STOPS`] end the rollout).
    pub watchdog_stops: u32,
    /// Why it stopped (success, time limit, safety stop, ...).
    pub stopped_by: String,
    pub inference_ms_p50: f64,
    /// Policy steps per second of robot time.
    pub control_rate_hz: f64,
}

#[derive(Default)]
struct Latest {
    /// Frames not yet used by a policy step.
    frames: [Option<Image>; 2],
    /// Each camera's newest frame stamp (s), kept when a step takes the frame.
    newest_frame_s: [Option<f64>; 2],
    tcp: Option<(nalgebra::Isometry3<f64>, f64, Instant)>,
    joints: Option<[f64; 6]>,
    gripper_m: Option<f64>,
}

struct Session<'a> {
    bus: &'a Bus,
    runner: Arc<Mutex<PolicyRunner>>,
    args: &'a ExecuteArgs,
    /// The driver's limits (`--motion-config`).
    motion: fiveshot_motion::MotionConfig,
    task: Option<&'a Task>,
    keys: &'a OperatorKeys,
}

/// The operator's keys, read from the terminal a line at a time (works over SSH): Enter (or
/// any line) ends the current rollout, a line starting with `q` ends it and the session. The
/// arm holds either way, as on every other stop.
#[derive(Debug, Default)]
pub struct OperatorKeys {
    end_rollout: AtomicBool,
    quit: AtomicBool,
}

impl OperatorKeys {
    /// Starts reading stdin when it is a terminal (otherwise no key ever arrives).
    pub fn from_terminal() -> Arc<Self> {
        use std::io::{BufRead, IsTerminal};
        let keys = Arc::new(Self::default());
        if std::io::stdin().is_terminal() {
            let k = keys.clone();
            let _ = std::thread::Builder::new()
                .name("execute keys".into())
                .spawn(move || {
                    for line in std::io::stdin().lock().lines() {
                        let Ok(line) = line else { return };
                        k.press(&line);
                    }
                });
            println!("keys: Enter ends the rollout (the arm holds), q + Enter ends the session");
        }
        keys
    }

    /// Acts on one line typed by the operator.
    pub fn press(&self, line: &str) {
        if line.trim().to_ascii_lowercase().starts_with('q') {
            self.quit.store(true, Ordering::Relaxed);
        }
        self.end_rollout.store(true, Ordering::Relaxed);
    }

    /// Whether a key ended the rollout (and forgets it, so the next rollout runs).
    fn take_end_rollout(&self) -> bool {
        self.end_rollout.swap(false, Ordering::Relaxed)
    }

    pub fn quit(&self) -> bool {
        self.quit.load(Ordering::Relaxed)
    }
}

async fn world(bus: &Bus) -> Option<WorldState> {
    let reply = bus
        .request(control::SIM_OBJECTS, Vec::new(), Duration::from_secs(1))
        .await
        .ok()?;
    serde_json::from_slice(&reply).ok()
}

impl Session<'_> {
    fn lock(&self) -> anyhow::Result<std::sync::MutexGuard<'_, PolicyRunner>> {
        self.runner
            .lock()
            .map_err(|_| anyhow::anyhow!("the policy runner is poisoned"))
    }

    async fn rollout(
        &mut self,
        index: u32,
        seed: u64,
        stop: &AtomicBool,
    ) -> anyhow::Result<BusRollout> {
        let io = Endpoints::open(self.bus).await?;
        let scene = self.prepare_scene(seed).await?;
        io.clear();
        let event = |kind: u8, stamp_s: f64, note: &str| EpisodeEvent {
            header: Header::at_secs(stamp_s, "base_link"),
            kind,
            episode_index: index,
            task_id: scene.task_id.clone(),
            instruction: scene.instruction.clone(),
            seed,
            tier: scene.tier.clone(),
            operator_name: "policy".into(),
            note: note.to_owned(),
        };
        let limit_s = self
            .args
            .timeout_s
            .or(self.task.map(|t| t.file.time_limit_s))
            .unwrap_or(60.0);
        {
            let mut runner = self.lock()?;
            runner.reset();
            runner.condition(&scene.task_id, Some(&scene.instruction))?;
        }
        // A key pressed between rollouts does not end the next one.
        let _ = self.keys.take_end_rollout();
        // The target stream runs as its own task, so neither inference nor the success query
        // ever delays a target (the driver stops the arm when they are > 100 ms apart).
        let stream = Arc::new(Mutex::new(Stream {
            agg: Aggregator::new(self.args.aggregation),
            now_s: 0.0,
            now_at: Instant::now(),
            last_stamp_s: f64::NEG_INFINITY,
            running: true,
            sent: 0,
            clamped: 0,
            motion: self.motion.clone(),
            stroke_m: fiveshot_robot::GripperSpec::robotiq_2f85().stroke_m,
        }));
        let targets = self.bus.publisher(&topics::target()).await?;
        let sender = tokio::spawn(stream_targets(stream.clone(), targets));
        let mut ctl = Control::new(stream.clone(), limit_s, scene.simulated, scene.period_s);
        // Every error inside the loop ends the rollout the fail-safe way below (the stream
        // stops, MODE_STOP goes out), never by returning with targets still streaming.
        let stopped_by = loop {
            if stop.load(Ordering::Relaxed) {
                break "operator (Ctrl-C)".to_owned();
            }
            if self.keys.take_end_rollout() {
                break "operator key".to_owned();
            }
            if let Err(why) = ctl.tick(self, &io, &event).await {
                break why;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        };
        if let Some(handle) = ctl.inflight.take() {
            // Let a running step finish before the next rollout resets the history.
            let _ = handle.await;
        }
        // Hold: the stream ends, an explicit stop goes out, then nothing more.
        lock(&stream)?.running = false;
        let targets = sender.await.context("the target stream panicked")??;
        let (sent, clamped) = {
            let s = lock(&stream)?;
            (s.sent, s.clamped)
        };
        let stop_stamp_s = lock(&stream)?.target_stamp_s();
        targets
            .put(&Target {
                header: Header::at_secs(stop_stamp_s, "base_link"),
                mode: Target::MODE_STOP,
                source: "policy".into(),
                ..Target::default()
            })
            .await?;
        let success = scene.simulated.then(|| stopped_by == "success");
        if ctl.started {
            let kind = if success == Some(true) {
                EpisodeEvent::END_SUCCESS
            } else {
                EpisodeEvent::END_FAILURE
            };
            // Stamped when made, as the targets: after the STOP, so the episode holds it.
            let end_stamp_s = lock(&stream)?.target_stamp_s();
            io.events
                .put(&event(kind, end_stamp_s, &stopped_by))
                .await?;
        }
        let duration_s = ctl.now_s - ctl.start_s.unwrap_or(ctl.now_s);
        Ok(BusRollout {
            seed: scene.simulated.then_some(seed),
            success,
            duration_s,
            policy_steps: ctl.steps,
            targets_sent: sent,
            targets_clamped: clamped,
            targets_rejected: ctl.rejected,
            watchdog_stops: ctl.watchdog_stops,
            stopped_by,
            inference_ms_p50: quantile(&ctl.inference, 0.5),
            control_rate_hz: if duration_s > 0.0 {
                ctl.steps as f64 / duration_s
            } else {
                0.0
            },
        })
    }

    /// The task and instruction of the next rollout: with `--task`, a simulator is reset to
    /// the task and seed first (its scene may word the instruction); a robot that does not
    /// answer `sim/reset` is a real one (no reset, no success check).
    async fn prepare_scene(&self, seed: u64) -> anyhow::Result<Scene> {
        let bus = self.bus;
        let task_id = match self.task {
            Some(t) => t.id().to_owned(),
            None => self.lock()?.info().task_id.clone(),
        };
        // The policy's own instruction for the task, unless the simulator's scene says one.
        let (mut instruction, period_s) = {
            let runner = self.lock()?;
            let trained = runner.info().conditioning(&task_id, None)?;
            (trained.instruction, runner.period_s())
        };
        let mut simulated = false;
        let mut tier = String::new();
        if let Some(task) = self.task {
            let request = fiveshot_tasks::ResetRequest::task(task, seed);
            match fiveshot_expert::reset_scene(bus, &request, Duration::from_secs(10)).await? {
                Some(reply) => {
                    simulated = true;
                    tier = reply.tier.map(|t| t.to_string()).unwrap_or_default();
                    if let Some(s) = reply.instruction {
                        instruction = s;
                    }
                }
                None => {
                    tracing::warn!(
                        "robot {:?} does not answer sim/reset: a real robot, no reset and no success check",
                        bus.robot()
                    );
                }
            }
        }
        Ok(Scene {
            task_id,
            instruction,
            tier,
            simulated,
            period_s,
        })
    }
}

/// What one rollout runs on.
struct Scene {
    task_id: String,
    instruction: String,
    /// The simulator's layout tier (empty on a real robot).
    tier: String,
    /// A simulator answered the reset: success is checked against its ground truth.
    simulated: bool,
    /// The policy's step period, s.
    period_s: f64,
}

/// A rollout's bus endpoints, opened for it (the target publisher goes to the target stream).
struct Endpoints {
    joints: Subscriber<JointState>,
    poses: Subscriber<PoseStamped>,
    grippers: Subscriber<GripperState>,
    safety: Subscriber<SafetyEvent>,
    cams: [Subscriber<Image>; 2],
    chunks: Publisher<ActionChunk>,
    skills: Publisher<SkillChoice>,
    attention: Publisher<Attention>,
    events: Publisher<EpisodeEvent>,
}

impl Endpoints {
    /// Opens them and waits for the robot: it is up once it publishes its TCP pose.
    async fn open(bus: &Bus) -> anyhow::Result<Self> {
        let io = Self {
            joints: bus.subscriber(&topics::joint_states()).await?,
            poses: bus.subscriber(&topics::tcp_pose()).await?,
            grippers: bus.subscriber(&topics::gripper_state()).await?,
            safety: bus.subscriber(&topics::safety_events()).await?,
            cams: [
                bus.subscriber(&topics::image(Camera::Front)).await?,
                bus.subscriber(&topics::image(Camera::Wrist)).await?,
            ],
            chunks: bus.publisher(&topics::action_chunk()).await?,
            skills: bus.publisher(&topics::skill_choice()).await?,
            attention: bus.publisher(&topics::attention()).await?,
            events: bus.publisher(&topics::episode_events()).await?,
        };
        if tokio::time::timeout(Duration::from_secs(5), io.poses.recv())
            .await
            .ok()
            .flatten()
            .is_none()
        {
            bail!(
                "no tcp_pose from robot {:?} within 5 s: is `fiveshot sim --robot {0}` (or `fiveshot ur3`) running?",
                bus.robot()
            );
        }
        Ok(io)
    }

    /// Drops what arrived before the rollout (the reset's transients).
    fn clear(&self) {
        for s in [
            &self.joints as &dyn Drain,
            &self.poses,
            &self.grippers,
            &self.safety,
            &self.cams[0],
            &self.cams[1],
        ] {
            s.clear();
        }
    }
}

/// `what: error`, the reason a failed bus or policy operation gives for ending the rollout.
fn reason<E: std::fmt::Display>(what: &'static str) -> impl FnOnce(E) -> String {
    move |e| format!("{what}: {e:#}")
}

/// The control loop's state within one rollout. Each [`Control::tick`] reads the robot, checks
/// every reason to stop, collects a finished policy step and starts the next; `Err(reason)`
/// ends the rollout.
struct Control {
    stream: Arc<Mutex<Stream>>,
    limit_s: f64,
    simulated: bool,
    period_s: f64,
    latest: Latest,
    tracker: SuccessTracker,
    /// The robot's clock: the newest TCP pose stamp.
    now_s: f64,
    start_s: Option<f64>,
    next_policy_s: f64,
    next_world_s: f64,
    inference: Vec<f64>,
    inflight: Option<tokio::task::JoinHandle<anyhow::Result<Chunk>>>,
    steps: usize,
    rejected: u64,
    watchdog_stops: u32,
    /// The START event went out.
    started: bool,
}

impl Control {
    fn new(stream: Arc<Mutex<Stream>>, limit_s: f64, simulated: bool, period_s: f64) -> Self {
        Self {
            stream,
            limit_s,
            simulated,
            period_s,
            latest: Latest::default(),
            tracker: SuccessTracker::new(),
            now_s: 0.0,
            start_s: None,
            next_policy_s: f64::NEG_INFINITY,
            next_world_s: f64::NEG_INFINITY,
            inference: Vec::new(),
            inflight: None,
            steps: 0,
            rejected: 0,
            watchdog_stops: 0,
            started: false,
        }
    }

    async fn tick(
        &mut self,
        session: &Session<'_>,
        io: &Endpoints,
        event: &impl Fn(u8, f64, &str) -> EpisodeEvent,
    ) -> Result<(), String> {
        self.read_robot(io)?;
        self.read_safety(io)?;
        let Some((tcp, tcp_s, received)) = self.latest.tcp else {
            return Ok(());
        };
        if received.elapsed() > STALE {
            return Err(format!(
                "lost link: no tcp_pose for {:.0} ms",
                received.elapsed().as_secs_f64() * 1e3
            ));
        }
        if !self.started {
            io.events
                .put(&event(EpisodeEvent::START, tcp_s, "policy"))
                .await
                .map_err(reason("bus"))?;
            self.started = true;
        }
        let start = *self.start_s.get_or_insert(tcp_s);
        if let Some(why) = camera_fault(&self.latest.newest_frame_s, self.now_s, self.now_s - start)
        {
            return Err(why);
        }
        if self.now_s - start >= self.limit_s {
            return Err(format!("time limit {} s", self.limit_s));
        }
        if self.simulated && self.now_s >= self.next_world_s {
            self.next_world_s = self.now_s + 0.1;
            if let (Some(world), Some(opening_m)) =
                (world(session.bus).await, self.latest.gripper_m)
                && let Some(task) = session.task
                && self.tracker.update(
                    task,
                    &world,
                    &Gripper {
                        tcp_m: tcp.translation.vector,
                        opening_m,
                    },
                )
            {
                return Err("success".to_owned());
            }
        }
        self.collect_step(io).await?;
        self.start_step(session, tcp)
    }

    /// The newest joint, TCP, gripper and camera messages into `latest`; the TCP stamp is the
    /// target stream's clock.
    fn read_robot(&mut self, io: &Endpoints) -> Result<(), String> {
        // By name: a joint state without an arm joint stops the rollout, never a 0.
        let named: Result<Vec<_>, _> = io
            .joints
            .drain()
            .map_err(reason("bus"))?
            .iter()
            .map(|s| fiveshot_robot::joints_by_name(&s.msg.name, &s.msg.position))
            .collect();
        if let Some(q) = named.map_err(reason("joint_states"))?.pop() {
            self.latest.joints = Some(q);
        }
        let mut new_pose = false;
        for s in io.poses.drain().map_err(reason("bus"))? {
            self.now_s = s.msg.header.stamp.to_secs_f64();
            self.latest.tcp = Some((s.msg.pose.to_isometry(), self.now_s, Instant::now()));
            new_pose = true;
        }
        if new_pose {
            let mut s = lock(&self.stream).map_err(reason("target stream"))?;
            s.now_s = self.now_s;
            s.now_at = Instant::now();
        }
        if let Some(g) = io.grippers.drain().map_err(reason("bus"))?.pop() {
            self.latest.gripper_m = Some(g.msg.opening_m);
        }
        for (slot, cam) in io.cams.iter().enumerate() {
            if let Some(img) = cam.drain().map_err(reason("bus"))?.pop() {
                self.latest.newest_frame_s[slot] = Some(img.msg.header.stamp.to_secs_f64());
                self.latest.frames[slot] = Some(img.msg);
            }
        }
        Ok(())
    }

    /// The driver's safety events: a stop ends the rollout (a watchdog stop from late targets
    /// only after [`MAX_WATCHDOG_STOPS`]); rejected targets are counted.
    fn read_safety(&mut self, io: &Endpoints) -> Result<(), String> {
        let mut safety_stop = None;
        for ev in io.safety.drain().map_err(reason("bus"))? {
            if ev.msg.action == SafetyEvent::STOPPED && ev.msg.rule == "watchdog" {
                // Targets arrived late (a loaded machine, a network hiccup): the arm has
                // stopped and holds, and resumes on the next accepted target, as MoveIt
                // Servo does. Repeated, it ends the rollout.
                self.watchdog_stops += 1;
                tracing::warn!("watchdog stop {}: {}", self.watchdog_stops, ev.msg.message);
                if self.watchdog_stops > MAX_WATCHDOG_STOPS {
                    safety_stop = Some(format!(
                        "safety stop: watchdog {} times ({})",
                        self.watchdog_stops, ev.msg.message
                    ));
                }
            } else if ev.msg.action == SafetyEvent::STOPPED {
                safety_stop = Some(format!("safety stop: {} ({})", ev.msg.rule, ev.msg.message));
            } else {
                self.rejected += 1;
                if self.rejected == 1 || self.rejected.is_multiple_of(50) {
                    tracing::warn!(
                        "target rejected ({} so far): {}: {}",
                        self.rejected,
                        ev.msg.rule,
                        ev.msg.message
                    );
                }
            }
        }
        safety_stop.map_or(Ok(()), Err)
    }

    /// A finished policy step: its chunk published and blended into the target stream.
    async fn collect_step(&mut self, io: &Endpoints) -> Result<(), String> {
        if !self
            .inflight
            .as_ref()
            .is_some_and(tokio::task::JoinHandle::is_finished)
        {
            return Ok(());
        }
        let Some(handle) = self.inflight.take() else {
            return Err("internal: no policy step in flight".to_owned());
        };
        let chunk = handle
            .await
            .map_err(reason("the policy step panicked"))?
            .map_err(|e| format!("policy: {e}"))?;
        self.inference.push(chunk.inference_s * 1e3);
        io.chunks
            .put(&chunk_message(&chunk))
            .await
            .map_err(reason("bus"))?;
        if let Some(skill) = skill_message(&chunk) {
            io.skills.put(&skill).await.map_err(reason("bus"))?;
        }
        if let Some(attention) = &chunk.attention {
            io.attention.put(attention).await.map_err(reason("bus"))?;
        }
        lock(&self.stream)
            .map_err(reason("target stream"))?
            .agg
            .push(chunk);
        self.steps += 1;
        Ok(())
    }

    /// A policy step on each new frame pair one period after the last, on a blocking thread,
    /// so the target stream never waits for inference.
    fn start_step(
        &mut self,
        session: &Session<'_>,
        tcp: nalgebra::Isometry3<f64>,
    ) -> Result<(), String> {
        let ([Some(front), Some(wrist)], Some(q), Some(g)) = (
            &self.latest.frames,
            self.latest.joints,
            self.latest.gripper_m,
        ) else {
            return Ok(());
        };
        if self.inflight.is_some() {
            return Ok(());
        }
        let fs = front.header.stamp.to_secs_f64();
        let ws = wrist.header.stamp.to_secs_f64();
        let stamp = fs.max(ws);
        if (fs - ws).abs() > PAIR_TOLERANCE_S || stamp < self.next_policy_s {
            return Ok(());
        }
        // (RGB bytes, width, height), owned, for the blocking thread.
        let owned = |img: &Image, what: &'static str| -> Result<(Vec<u8>, usize, usize), String> {
            let rgb = to_rgb(img).map_err(reason(what))?.into_raw();
            Ok((rgb, img.width as usize, img.height as usize))
        };
        let f = owned(front, "front camera image")?;
        let w = owned(wrist, "wrist camera image")?;
        let runner = session.runner.clone();
        self.inflight = Some(tokio::task::spawn_blocking(move || {
            let obs = LiveObservation {
                front: RgbFrame {
                    data: &f.0,
                    width: f.1,
                    height: f.2,
                },
                wrist: RgbFrame {
                    data: &w.0,
                    width: w.1,
                    height: w.2,
                },
                joints: q,
                tcp,
                gripper_opening_m: g,
            };
            let mut runner = runner
                .lock()
                .map_err(|_| anyhow::anyhow!("the policy runner is poisoned"))?;
            runner.step(&obs, stamp)
        }));
        // Slightly early, so camera jitter does not skip a step.
        self.next_policy_s = stamp + self.period_s - PAIR_TOLERANCE_S;
        self.latest.frames = [None, None];
        Ok(())
    }
}

/// What the target stream shares with the control loop.
struct Stream {
    agg: Aggregator,
    /// The robot's clock: the latest TCP pose stamp, and when it arrived.
    now_s: f64,
    now_at: Instant,
    /// The stamp of the last target sent.
    last_stamp_s: f64,
    running: bool,
    sent: u64,
    /// Targets kept inside the workspace (`keep_in_workspace` moved them).
    clamped: u64,
    /// The driver's limits (`--motion-config`; the driver enforces its own regardless).
    motion: fiveshot_motion::MotionConfig,
    /// The gripper's stroke (both robots carry the 2F-85).
    stroke_m: f64,
}

impl Stream {
    /// A target's stamp: when it is made, on the robot's clock (the latest TCP pose stamp plus
    /// the wall time since it arrived, at most one target period, so a stalled pose stream
    /// never stamps ahead of the robot by more than that), and always later than the previous
    /// target's. Stamping with the pose alone repeated stamps whenever no pose arrived between
    /// two targets.
    fn target_stamp_s(&mut self) -> f64 {
        let since = self
            .now_at
            .elapsed()
            .as_secs_f64()
            .min(1.0 / TARGET_RATE_HZ);
        let stamp = (self.now_s + since).max(self.last_stamp_s + 1e-6);
        self.last_stamp_s = stamp;
        stamp
    }
}

fn lock(stream: &Mutex<Stream>) -> anyhow::Result<std::sync::MutexGuard<'_, Stream>> {
    stream
        .lock()
        .map_err(|_| anyhow::anyhow!("the target stream is poisoned"))
}

/// Sends the blended target every 1 / [`TARGET_RATE_HZ`] until the stream stops; returns the
/// publisher for the final stop.
async fn stream_targets(
    stream: Arc<Mutex<Stream>>,
    targets: Publisher<Target>,
) -> anyhow::Result<Publisher<Target>> {
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / TARGET_RATE_HZ));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_sent: Option<Instant> = None;
    loop {
        tick.tick().await;
        if let Some(t) = last_sent
            && t.elapsed() > Duration::from_millis(60)
        {
            tracing::warn!(
                "target stream stalled {:.0} ms (the machine is overloaded?)",
                t.elapsed().as_secs_f64() * 1e3
            );
        }
        let msg = {
            let mut s = lock(&stream)?;
            if !s.running {
                break;
            }
            let now_s = s.now_s;
            let stamp_s = s.target_stamp_s();
            match s.agg.target_at(now_s) {
                Some((pose, g)) => {
                    let g = keep_in_gripper_range(g, s.stroke_m);
                    let kept = keep_in_workspace(&pose, &s.motion);
                    let (asked, sent) = (pose.translation.vector, kept.translation.vector);
                    // NaN stays NaN (and is refused by the driver): not a clamp.
                    if (asked - sent).iter().any(|d| d.abs() > 1e-9) {
                        if s.clamped == 0 {
                            tracing::warn!(
                                "policy target ({:.2}, {:.2}, {:.2}) mm is outside the driver's workspace or below its floor: sent as ({:.2}, {:.2}, {:.2}) mm (further clamps are counted in the rollout summary)",
                                asked.x * 1e3,
                                asked.y * 1e3,
                                asked.z * 1e3,
                                sent.x * 1e3,
                                sent.y * 1e3,
                                sent.z * 1e3
                            );
                        }
                        s.clamped += 1;
                    }
                    Some(Target::tcp_pose(&kept, g, stamp_s, "policy"))
                }
                None => None,
            }
        };
        if let Some(msg) = msg {
            targets.put(&msg).await?;
            lock(&stream)?.sent += 1;
            last_sent = Some(Instant::now());
        }
    }
    Ok(targets)
}

/// Reads the driver's motion limits from a motion-layer file or from the `[motion]` table of
/// a bridge config; errors name the file (and the field, where the value is invalid).
pub fn load_motion_config(path: &Path) -> anyhow::Result<fiveshot_motion::MotionConfig> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the motion config {}", path.display()))?;
    let doc: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}: not TOML", path.display()))?;
    let table = match doc.get("motion") {
        Some(toml::Value::Table(motion)) => motion.clone(),
        Some(_) => anyhow::bail!("{}: `motion` is not a table", path.display()),
        None => doc,
    };
    let mut motion: fiveshot_motion::MotionConfig = table
        .try_into()
        .with_context(|| format!("{}: motion config", path.display()))?;
    // The bridge config keeps the controller rate at its top level.
    motion.controller_rate_hz = None;
    motion
        .validate()
        .with_context(|| format!("{}: motion config", path.display()))?;
    Ok(motion)
}

/// Clears a subscriber's queue (messages from before a reset are of the old scene).
trait Drain {
    fn clear(&self);
}

impl<M: fiveshot_msgs::Message> Drain for Subscriber<M> {
    fn clear(&self) {
        let _ = self.drain();
    }
}

/// The chunk as published on `policy/action_chunk`.
pub fn chunk_message(chunk: &Chunk) -> ActionChunk {
    ActionChunk {
        header: Header::at_secs(chunk.stamp_s, "tcp"),
        dt_s: chunk.dt_s,
        horizon: chunk.actions.len() as u32,
        action_dim: fiveshot_adapt::actions::ACTION_DIM as u32,
        action_names: ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
            .map(str::to_owned)
            .to_vec(),
        actions: chunk.actions.iter().flatten().copied().collect(),
        skill_codes: chunk
            .skill
            .map(|s| s.codes.iter().map(|c| *c as i32).collect())
            .unwrap_or_default(),
    }
}

/// The chunk's skill as published on `policy/skill` (None for behaviour cloning), stamped as
/// the chunk.
pub fn skill_message(chunk: &Chunk) -> Option<SkillChoice> {
    chunk.skill.map(|s| SkillChoice {
        header: Header::at_secs(chunk.stamp_s, "tcp"),
        codes: s.codes.iter().map(|c| *c as i32).collect(),
        probabilities: s.probabilities.to_vec(),
    })
}

/// Runs `fiveshot execute` on `bus_args`' bus.
pub fn run(
    bus_args: &BusArgs,
    args: &ExecuteArgs,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Vec<BusRollout>> {
    let keys = if args.no_keys {
        Arc::new(OperatorKeys::default())
    } else {
        OperatorKeys::from_terminal()
    };
    run_with_keys(bus_args, args, stop, &keys)
}

/// [`run`] with the operator's keys from `keys` (tests press them).
pub fn run_with_keys(
    bus_args: &BusArgs,
    args: &ExecuteArgs,
    stop: &Arc<AtomicBool>,
    keys: &OperatorKeys,
) -> anyhow::Result<Vec<BusRollout>> {
    let registry = args.tasks.registry()?;
    let motion = match &args.motion_config {
        Some(path) => load_motion_config(path)?,
        None => fiveshot_motion::MotionConfig::default(),
    };
    let runner = PolicyRunner::load(&args.policy, None, args.seed)?;
    let task_id = args
        .task
        .clone()
        .unwrap_or_else(|| runner.info().task_id.clone());
    let task = registry.get(&task_id);
    if args.task.is_some() && task.is_none() {
        registry.task(&task_id)?;
    }
    // A multi-task policy refuses a task it was not trained on before the robot moves.
    let trained = runner.info().conditioning(&task_id, None)?;
    let recorder = args.record.as_ref().map(|dir| {
        let rec_args = fiveshot_recorder::RecordArgs {
            bus: bus_args.clone(),
            out: dir.clone(),
            task: task_id.clone(),
            instruction: trained.instruction.clone(),
            operator: "policy".into(),
            no_keys: true,
            ..fiveshot_recorder::RecordArgs::default()
        };
        let rec_stop = Arc::new(AtomicBool::new(false));
        let handle = {
            let rec_stop = rec_stop.clone();
            std::thread::spawn(move || fiveshot_recorder::record_with_stop(&rec_args, &rec_stop))
        };
        (handle, rec_stop)
    });
    let runtime = tokio::runtime::Runtime::new()?;
    let result = runtime.block_on(async {
        let bus = bus_args.open().await?;
        // Give the recorder a moment to subscribe before the first START.
        if recorder.is_some() {
            tokio::time::sleep(Duration::from_millis(1500)).await;
        }
        let mut session = Session {
            bus: &bus,
            runner: Arc::new(Mutex::new(runner)),
            args,
            motion: motion.clone(),
            task,
            keys,
        };
        let mut out = Vec::new();
        let seeds = fiveshot_tasks::seed_range(args.seed, args.rollouts, "--seed")
            .map_err(anyhow::Error::msg)?;
        for (i, seed) in seeds.enumerate() {
            let i = i as u64;
            let r = session.rollout(i as u32, seed, stop).await?;
            println!(
                "rollout {i} (seed {seed}): {} after {:.1} s, {} policy steps ({:.1} Hz), inference p50 {:.1} ms, {} targets ({} clamped into the workspace, {} refused by the driver)",
                r.stopped_by,
                r.duration_s,
                r.policy_steps,
                r.control_rate_hz,
                r.inference_ms_p50,
                r.targets_sent,
                r.targets_clamped,
                r.targets_rejected
            );
            let interrupted = stop.load(Ordering::Relaxed) || keys.quit();
            out.push(r);
            if interrupted {
                break;
            }
        }
        // Let the recorder write the last END before it stops.
        if recorder.is_some() {
            tokio::time::sleep(Duration::from_millis(1000)).await;
        }
        anyhow::Ok(out)
    });
    if let Some((handle, rec_stop)) = recorder {
        rec_stop.store(true, Ordering::Relaxed);
        match handle.join() {
            Ok(Ok(summary)) => println!(
                "recorded {} rollout episodes into {}",
                summary.saved.len(),
                args.record
                    .as_ref()
                    .map_or(String::new(), |d| d.display().to_string())
            ),
            Ok(Err(e)) => tracing::error!("recorder: {e:#}"),
            Err(_) => tracing::error!("the recorder thread panicked"),
        }
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Targets made between two TCP poses get their own stamps: later than the pose, later
    /// than the previous target, never more than one target period ahead of the robot.
    #[test]
    fn targets_are_stamped_when_made_and_never_repeat() {
        let mut s = Stream {
            agg: Aggregator::new(0.01),
            now_s: 12.0,
            now_at: Instant::now(),
            last_stamp_s: f64::NEG_INFINITY,
            running: true,
            sent: 0,
            clamped: 0,
            motion: fiveshot_motion::MotionConfig::default(),
            stroke_m: 0.085,
        };
        let mut stamps = Vec::new();
        for _ in 0..5 {
            stamps.push(s.target_stamp_s());
            std::thread::sleep(Duration::from_millis(3));
        }
        // The pose stream stalls: still distinct stamps, at most one period ahead (+ the
        // microsecond steps).
        std::thread::sleep(Duration::from_millis(30));
        for _ in 0..3 {
            stamps.push(s.target_stamp_s());
        }
        for w in stamps.windows(2) {
            assert!(w[1] > w[0], "{stamps:?}");
        }
        let lead = stamps.last().unwrap() - 12.0;
        assert!(lead <= 1.0 / TARGET_RATE_HZ + 1e-5, "{lead}");
        assert!(stamps[0] >= 12.0);
        // Stamps survive the header's nanosecond rounding as distinct values.
        let ns: Vec<i64> = stamps
            .iter()
            .map(|&t| Header::at_secs(t, "base_link").stamp.to_nanos())
            .collect();
        for w in ns.windows(2) {
            assert!(w[1] > w[0], "{ns:?}");
        }
    }

    /// The shipped bridge configs and the motion layer's own file all give the driver's
    /// limits; a bad value names the file.
    #[test]
    fn motion_limits_load_from_a_bridge_config_or_a_motion_file() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let motion = load_motion_config(&root.join("core/motion/config/motion.toml")).unwrap();
        assert_eq!(motion, fiveshot_motion::MotionConfig::default());
        let ur3 = load_motion_config(&root.join("drivers/ur3/config/ur3.toml")).unwrap();
        assert_eq!(ur3.workspace.max_m[2], 0.75);
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, "[motion]\nwatchdog_timeout_s = -1.0\n").unwrap();
        let err = format!("{:#}", load_motion_config(&bad).unwrap_err());
        assert!(
            err.contains("bad.toml") && err.contains("watchdog"),
            "{err}"
        );
    }

    #[test]
    fn enter_ends_the_rollout_once_and_q_the_session() {
        let keys = OperatorKeys::default();
        assert!(!keys.take_end_rollout());
        keys.press("");
        assert!(keys.take_end_rollout(), "Enter ends the rollout");
        assert!(!keys.take_end_rollout(), "and only that one");
        assert!(!keys.quit());
        keys.press(" Q\n");
        assert!(
            keys.take_end_rollout() && keys.quit(),
            "q ends rollout and session"
        );
    }

    #[test]
    fn a_missing_stale_or_skewed_camera_is_a_named_stop() {
        let frame = Some;
        assert_eq!(camera_fault(&[frame(9.97), frame(9.98)], 10.0, 3.0), None);
        // No frames yet: fine for a moment, then a stop naming the camera.
        assert_eq!(camera_fault(&[None, None], 10.0, 0.1), None);
        let why = camera_fault(&[frame(9.97), None], 10.0, 1.0).unwrap();
        assert!(why.starts_with("camera wrist: no frame"), "{why}");
        let why = camera_fault(&[frame(9.2), frame(9.98)], 10.0, 3.0).unwrap();
        assert!(why.starts_with("camera front: stale"), "{why}");
        let why = camera_fault(&[frame(9.98), frame(12.0)], 10.0, 3.0).unwrap();
        assert!(why.contains("clock skew"), "{why}");
    }
}
