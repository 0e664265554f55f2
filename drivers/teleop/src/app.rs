//! `fiveshot teleop`: a device on the bus, with recording controls and a status line.

use std::collections::VecDeque;
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use fiveshot_bus::{Bus, BusArgs, BusError, Camera, Publisher, topics};
use fiveshot_expert::{DeviceOptions, run_expert_on_bus};
use fiveshot_msgs::fiveshot_msgs::{EpisodeEvent, Target};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_tasks::cli::TasksArgs;
use fiveshot_tasks::{Registry, Task};

use crate::gamepad::Gamepad;
use crate::input::{DeviceError, InputDevice, InputEvent};
use crate::keyboard::Keyboard;
use crate::spacemouse::SpaceMouse;
use crate::teleop::{Motion, Teleop, TeleopConfig};

/// Which device drives the arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceKind {
    /// The terminal (raw mode; works over SSH and in tmux).
    Keyboard,
    /// The first gamepad (gilrs).
    Gamepad,
    /// A 3Dconnexion SpaceMouse (hidraw).
    Spacemouse,
    /// The task's scripted expert (needs --task; the simulator's ground truth).
    Expert,
}

/// Flags of `fiveshot teleop`.
#[derive(Clone, Debug, clap::Args)]
pub struct TeleopArgs {
    #[arg(long, value_enum, default_value_t = DeviceKind::Keyboard)]
    pub device: DeviceKind,
    /// The task being demonstrated (recorded in episode events; the simulator is reset to it
    /// and the seed at each episode start).
    #[arg(long)]
    pub task: Option<String>,
    /// Scene seed of the first episode; "next task" and each expert episode advance it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Operator name stored with the episodes (default: $USER).
    #[arg(long)]
    pub operator: Option<String>,
    /// Target send rate, Hz.
    #[arg(long, default_value_t = 50.0)]
    pub rate_hz: f64,
    /// SpaceMouse hidraw node (default: the first 3Dconnexion device).
    #[arg(long)]
    pub spacemouse: Option<PathBuf>,
    /// Expert device: episodes to record, with seeds seed, seed+1, ...
    #[arg(long, default_value_t = 1)]
    pub episodes: u64,
    /// Expert device: record exactly these scene seeds instead (comma-separated), e.g. the
    /// layouts `fiveshot tasks plan` chose.
    #[arg(long, value_delimiter = ',', conflicts_with = "episodes")]
    pub seeds: Vec<u64>,
    /// Planned demonstrations (docs/TASKS.md, "Planned demonstrations"): each episode's layout
    /// is the one that best covers the task's layout space given the demonstrations saved so
    /// far in this session, chosen from the 512 seeds from `--seed`. It is printed (every
    /// object's x, y and yaw in the base frame and its move from the last demonstration) and
    /// the simulator is reset to it; "next task" takes the plan's next-best layout instead.
    /// With the expert, its `--episodes` layouts are planned together.
    #[arg(long, requires = "task", conflicts_with = "seeds")]
    pub plan: bool,
    #[command(flatten)]
    pub tasks: TasksArgs,
}

/// Why teleop stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum TeleopError {
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Task(#[from] fiveshot_tasks::TaskError),
    #[error(transparent)]
    Expert(#[from] fiveshot_expert::DeviceError),
    #[error("{0}")]
    Usage(String),
}

/// What a session did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TeleopReport {
    pub targets_sent: u64,
    pub episode_events: Vec<(u8, u32)>,
}

/// The session's demonstration plan (`--plan`): the layouts saved so far and how many of the
/// planned ones the operator skipped since the last.
struct Plan {
    candidates: std::ops::Range<u64>,
    saved: Vec<fiveshot_tasks::Layout>,
    skipped: usize,
}

impl Plan {
    fn new(first_seed: u64) -> Self {
        Self {
            candidates: first_seed
                ..first_seed.saturating_add(fiveshot_tasks::plan::PLAN_CANDIDATES),
            saved: Vec::new(),
            skipped: 0,
        }
    }

    /// The layout to demonstrate next: the plan's best given the saved ones, or its
    /// `skipped + 1`-th best after skips.
    fn next(&self, task: &Task) -> Result<fiveshot_tasks::Layout, TeleopError> {
        let planned = fiveshot_tasks::plan::plan(
            task,
            self.skipped + 1,
            self.candidates.clone(),
            &self.saved,
        )?;
        if planned.len() <= self.skipped {
            return Err(TeleopError::Usage(format!(
                "--plan: every one of the {} candidate layouts from seed {} was skipped",
                self.candidates.end - self.candidates.start,
                self.candidates.start
            )));
        }
        planned
            .into_iter()
            .last()
            .ok_or_else(|| TeleopError::Usage("--plan: the planner chose no layout".into()))
    }

    /// What the operator reads before placing the objects.
    fn describe(&self, task: &Task, layout: &fiveshot_tasks::Layout) -> String {
        let gap = fiveshot_tasks::plan::nearest_m(task, layout, &self.saved);
        let mut text = format!(
            "next planned layout for {} (demonstration {}, seed {}{}), x and y in the robot's base frame:",
            task.id(),
            self.saved.len() + 1,
            layout.seed,
            if gap.is_finite() {
                format!(", {:.0} mm from the nearest saved one", gap * 1e3)
            } else {
                String::new()
            }
        );
        for line in fiveshot_tasks::cli::placement_lines(task, layout, self.saved.last()) {
            text.push_str("\r\n  ");
            text.push_str(&line);
        }
        text
    }
}

struct Session<'a> {
    bus: &'a Bus,
    targets: Publisher<Target>,
    episodes: Publisher<EpisodeEvent>,
    task: Option<&'a Task>,
    seed: u64,
    /// The layout tier the simulator last reset the scene to; empty on a real robot.
    tier: String,
    operator: String,
    device_name: String,
    report: TeleopReport,
    /// `--plan`: the demonstration plan.
    plan: Option<Plan>,
}

impl Session<'_> {
    async fn episode_event(&mut self, kind: u8, index: u32, stamp_s: f64) -> Result<(), BusError> {
        let instruction = self
            .task
            .and_then(|t| t.layout(self.seed).ok())
            .map(|l| l.instruction)
            .unwrap_or_default();
        self.episodes
            .put(&EpisodeEvent {
                header: Header::at_secs(stamp_s, "base_link"),
                kind,
                episode_index: index,
                task_id: self.task.map(|t| t.id().to_owned()).unwrap_or_default(),
                instruction,
                seed: self.seed,
                tier: self.tier.clone(),
                operator_name: self.operator.clone(),
                note: self.device_name.clone(),
            })
            .await?;
        self.report.episode_events.push((kind, index));
        Ok(())
    }

    /// Resets a simulator to the task and the current seed; a real robot has no `sim/reset` and
    /// is left as it is.
    async fn reset_scene(&mut self) -> Result<bool, fiveshot_expert::DeviceError> {
        let Some(task) = self.task else {
            return Ok(false);
        };
        let request = fiveshot_tasks::ResetRequest::task(task, self.seed);
        let reply =
            fiveshot_expert::reset_scene(self.bus, &request, Duration::from_secs(10)).await?;
        self.tier = reply
            .as_ref()
            .and_then(|r| r.tier)
            .map(|t| t.to_string())
            .unwrap_or_default();
        Ok(reply.is_some())
    }
}

/// Messages per second over the last second.
#[derive(Default)]
struct Rate(VecDeque<Instant>);

impl Rate {
    fn add(&mut self, n: usize, now: Instant) {
        for _ in 0..n {
            self.0.push_back(now);
        }
        while self
            .0
            .front()
            .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1))
        {
            self.0.pop_front();
        }
    }

    fn hz(&self) -> usize {
        self.0.len()
    }
}

fn open_device(args: &TeleopArgs) -> Result<Box<dyn InputDevice>, TeleopError> {
    Ok(match args.device {
        DeviceKind::Keyboard => Box::new(Keyboard::open()?),
        DeviceKind::Gamepad => Box::new(Gamepad::open()?),
        DeviceKind::Spacemouse => Box::new(SpaceMouse::open(args.spacemouse.as_deref())?),
        DeviceKind::Expert => {
            return Err(TeleopError::Usage(
                "the expert is not an input device".into(),
            ));
        }
    })
}

/// How often devices are polled, s: events go out at once (not at the next send tick), so a
/// key press reaches the bus within a poll period.
const POLL_PERIOD: Duration = Duration::from_millis(2);

/// Runs teleop on `bus_args`' bus until the operator quits, the device is lost, or `stop` is set.
pub async fn run(
    bus_args: &BusArgs,
    args: &TeleopArgs,
    stop: &AtomicBool,
) -> Result<TeleopReport, TeleopError> {
    let device = if args.device == DeviceKind::Expert {
        None
    } else {
        Some(open_device(args)?)
    };
    run_with(bus_args, args, device, stop).await
}

/// As [`run`], with a device the caller opened (`None` for the expert).
pub async fn run_with(
    bus_args: &BusArgs,
    args: &TeleopArgs,
    device: Option<Box<dyn InputDevice>>,
    stop: &AtomicBool,
) -> Result<TeleopReport, TeleopError> {
    if !(args.rate_hz.is_finite() && (10.0..=500.0).contains(&args.rate_hz)) {
        return Err(TeleopError::Usage(format!(
            "--rate-hz {} must be within 10..500 (the driver's watchdog is 100 ms)",
            args.rate_hz
        )));
    }
    let registry: Registry = args.tasks.registry()?;
    let task = match &args.task {
        Some(id) => Some(registry.task(id)?),
        None => None,
    };
    let bus = bus_args.open().await?;
    let mut session = Session {
        bus: &bus,
        targets: bus.publisher(&topics::target()).await?,
        episodes: bus.publisher(&topics::episode_events()).await?,
        task,
        seed: args.seed,
        tier: String::new(),
        operator: args
            .operator
            .clone()
            .or_else(|| std::env::var("USER").ok())
            .unwrap_or_default(),
        device_name: String::new(),
        report: TeleopReport::default(),
        plan: (args.plan && task.is_some()).then(|| Plan::new(args.seed)),
    };
    let result = match device {
        None => run_expert(&mut session, args, stop).await,
        Some(device) => run_device(&mut session, device, args, stop).await,
    };
    let report = std::mem::take(&mut session.report);
    drop(session);
    let _ = bus.close().await;
    result.map(|()| report)
}

async fn run_device(
    session: &mut Session<'_>,
    mut device: Box<dyn InputDevice>,
    args: &TeleopArgs,
    stop: &AtomicBool,
) -> Result<(), TeleopError> {
    session.device_name = device.name();
    let bus = session.bus;
    let poses = bus.subscriber(&topics::tcp_pose()).await?;
    let joints = bus.subscriber(&topics::joint_states()).await?;
    let infos = bus.subscriber(&topics::camera_info(Camera::Front)).await?;
    let mut teleop = Teleop::new(
        TeleopConfig {
            rate_hz: args.rate_hz,
            source: format!("teleop/{}", device.name()),
            ..TeleopConfig::default()
        },
        device.has_deadman(),
    );
    let mut out = std::io::stdout();
    // The status line redraws in place: only on a terminal (not into logs or pipes).
    let show_status = {
        use std::io::IsTerminal as _;
        out.is_terminal()
    };
    let planned = match (&session.plan, session.task) {
        (Some(plan), Some(task)) => {
            let next = plan.next(task)?;
            session.seed = next.seed;
            Some(plan.describe(task, &next))
        }
        _ => None,
    };
    let _ = write!(
        out,
        "fiveshot teleop: {} on robot {:?}{}\r\n{}\r\n",
        device.name(),
        bus.robot(),
        session
            .task
            .map(|t| format!(", task {} seed {}", t.id(), session.seed))
            .unwrap_or_default(),
        device.help()
    );
    if let Some(text) = planned {
        let _ = write!(out, "{text}\r\n");
    }
    let start = Instant::now();
    let send_period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let mut tick = tokio::time::interval(POLL_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_send: Option<Instant> = None;
    let mut last_target: Option<Target> = None;
    let (mut joint_rate, mut camera_rate) = (Rate::default(), Rate::default());
    let mut robot_s = 0.0;
    let mut last_state: Option<Instant> = None;
    let mut next_draw = Instant::now();
    // An episode is being recorded (a START not yet ended or discarded).
    let mut recording = false;
    loop {
        tick.tick().await;
        let now = Instant::now();
        let wall_s = now.duration_since(start).as_secs_f64();
        let events = match device.poll() {
            Ok(events) => events,
            Err(e) => {
                // Lost device: stop the arm before anything else.
                teleop.handle(InputEvent::Stop, wall_s);
                session.targets.put(&teleop.target(robot_s)).await?;
                let _ = write!(out, "\r\n");
                return Err(e.into());
            }
        };
        let new_input = !events.is_empty();
        for event in events {
            teleop.handle(event, wall_s);
        }
        if let Some(p) = poses.drain()?.pop() {
            teleop.set_measured(p.msg.pose.to_isometry());
        }
        let states = joints.drain()?;
        joint_rate.add(states.len(), now);
        if let Some(s) = states.last() {
            robot_s = s.msg.header.stamp.to_secs_f64();
            last_state = Some(now);
        }
        camera_rate.add(infos.drain()?.len(), now);
        for (kind, index) in teleop.take_episode_events() {
            if kind == EpisodeEvent::START && session.reset_scene().await? {
                // The arm is back at its start pose: wait for it before stepping from it.
                teleop.reset_motion();
                if let Ok(Some(p)) =
                    tokio::time::timeout(Duration::from_secs(2), poses.recv()).await
                {
                    teleop.set_measured(p.msg.pose.to_isometry());
                    robot_s = p.msg.header.stamp.to_secs_f64();
                }
            }
            // "Next task" moves the seed before its event (which names the new scene); a
            // saved demonstration counts toward the plan after its END (which names its own).
            if kind == EpisodeEvent::NEXT_TASK {
                match (&mut session.plan, session.task) {
                    (Some(plan), Some(task)) => {
                        plan.skipped += 1;
                        let next = plan.next(task)?;
                        session.seed = next.seed;
                        let _ = write!(out, "\r\x1b[2K{}\r\n", plan.describe(task, &next));
                    }
                    _ => session.seed += 1,
                }
            }
            session.episode_event(kind, index, robot_s).await?;
            if let (Some(plan), Some(task)) = (&mut session.plan, session.task) {
                let was_recording = recording;
                let next = match kind {
                    EpisodeEvent::END_SUCCESS => {
                        plan.saved.push(task.layout(session.seed)?);
                        plan.skipped = 0;
                        Some(plan.next(task)?)
                    }
                    // Discarding the last saved demonstration (not a take in progress): it no
                    // longer counts, and its layout is the one to record again.
                    EpisodeEvent::DISCARD if !was_recording => {
                        plan.saved.pop().inspect(|_| plan.skipped = 0)
                    }
                    _ => None,
                };
                if let Some(next) = next {
                    session.seed = next.seed;
                    let _ = write!(out, "\r\x1b[2K{}\r\n", plan.describe(task, &next));
                }
            }
            recording = kind == EpisodeEvent::START;
        }
        // At the send rate, and at once when input changed the target (a twist device reports
        // its axes every poll; an unchanged twist waits for the next send tick).
        let target = teleop.target(robot_s);
        let changed = new_input
            && last_target.as_ref().is_none_or(|last: &Target| {
                let mut last = last.clone();
                last.header = target.header.clone();
                last != target
            });
        if changed || last_send.is_none_or(|t| now.duration_since(t) >= send_period) {
            session.targets.put(&target).await?;
            session.report.targets_sent += 1;
            last_send = Some(now);
            last_target = Some(target);
        }
        if teleop.quit_requested() || stop.load(Ordering::Relaxed) {
            break;
        }
        if show_status && now >= next_draw {
            next_draw = now + Duration::from_millis(200);
            let connected =
                last_state.is_some_and(|t| now.duration_since(t) < Duration::from_millis(500));
            let e = teleop.episode();
            let episode = match e.recording_since_s {
                Some(since) => format!("episode {} RECORDING {:.1} s", e.index, wall_s - since),
                None => format!("episode {} idle ({} done)", e.index, e.completed),
            };
            let motion = match teleop.motion() {
                _ if !teleop.deadman_held() => "deadman released",
                Motion::Hold => "holding",
                Motion::Twist { .. } => "moving (twist)",
                Motion::Pose(_) => "moving (pose)",
            };
            let _ = write!(
                out,
                "\r\x1b[2K{} | joint_states {} Hz, cameras {} Hz | {episode} | {motion} | {:.3} m/s | gripper {:.0} mm",
                if connected {
                    "robot connected"
                } else {
                    "NO ROBOT"
                },
                joint_rate.hz(),
                camera_rate.hz(),
                teleop.speed_m_s(),
                teleop.gripper_opening_m() * 1e3
            );
            let _ = out.flush();
        }
    }
    let _ = write!(out, "\r\n");
    Ok(())
}

/// The expert as a device: per episode, reset the scene to the task and seed, announce START,
/// let the expert drive, and end with its verdict.
async fn run_expert(
    session: &mut Session<'_>,
    args: &TeleopArgs,
    stop: &AtomicBool,
) -> Result<(), TeleopError> {
    let task = session.task.ok_or_else(|| {
        TeleopError::Usage("--device expert needs --task (fiveshot tasks list)".into())
    })?;
    session.device_name = "expert".into();
    // Wait for the robot: its `sim/reset` exists once it publishes.
    let joints = session.bus.subscriber(&topics::joint_states()).await?;
    if tokio::time::timeout(Duration::from_secs(5), joints.recv())
        .await
        .ok()
        .flatten()
        .is_none()
    {
        return Err(TeleopError::Usage(format!(
            "no joint_states from robot {:?} within 5 s: is `fiveshot sim --robot {0}` running?",
            session.bus.robot()
        )));
    }
    drop(joints);
    let seeds: Vec<u64> = if let Some(plan) = &session.plan {
        let planned =
            fiveshot_tasks::plan::plan(task, args.episodes as usize, plan.candidates.clone(), &[])?;
        planned.iter().map(|l| l.seed).collect()
    } else if args.seeds.is_empty() {
        fiveshot_tasks::seed_range(args.seed, args.episodes, "--seed")
            .map_err(TeleopError::Usage)?
            .collect()
    } else {
        args.seeds.clone()
    };
    for (index, seed) in seeds.into_iter().enumerate() {
        session.seed = seed;
        if !session.reset_scene().await? {
            return Err(TeleopError::Usage(format!(
                "robot {:?} does not answer sim/reset: the expert needs the simulator",
                session.bus.robot()
            )));
        }
        let index = index as u32;
        session
            .episode_event(EpisodeEvent::START, index, 0.0)
            .await?;
        let episode = run_expert_on_bus(
            session.bus,
            task,
            seed,
            DeviceOptions {
                reset: false,
                stop_at_success: false,
            },
            stop,
        )
        .await?;
        session.report.targets_sent += episode.targets_sent;
        let kind = if episode.success {
            EpisodeEvent::END_SUCCESS
        } else {
            EpisodeEvent::END_FAILURE
        };
        session
            .episode_event(kind, index, episode.duration_s)
            .await?;
        println!(
            "{} seed {seed}: {} in {:.1} s",
            task.id(),
            if episode.success {
                "success"
            } else {
                "failure"
            },
            episode.duration_s
        );
        if stop.load(Ordering::Relaxed) {
            break;
        }
    }
    Ok(())
}
