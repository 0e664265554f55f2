//! The scripted expert as a bus device: it drives any robot on the bus that answers the sim-only
//! ground-truth query, sending the same `target` messages a teleoperator's device sends, so its
//! demonstrations flow through the same driver, motion layer and recorder; and `fiveshot
//! expert`, which runs it for a range of seeds.
//!
//! The task family (`fiveshot-tasks`: scenes, success checks, the expert's state machine) has no
//! bus; this crate puts the expert on it, as `fiveshot-teleop` puts a person's device on it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use fiveshot_bus::{Bus, BusArgs, BusError, control, topics};
use fiveshot_tasks::cli::TasksArgs;
use fiveshot_tasks::{
    EXPERT_RATE_HZ, Expert, Gripper, Observation, ResetReply, ResetRequest, Step, SuccessTracker,
    Task, TaskError, WorldState,
};

/// How long the expert waits for the robot's state before giving up.
const STATE_TIMEOUT: Duration = Duration::from_secs(3);
/// Simulated time the scene may settle after the script ends before the verdict, s.
const SETTLE_S: f64 = 0.5;

/// Why the expert could not run.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(
        "no {what} from robot {robot:?} within {timeout:?}: is `fiveshot sim --robot {robot}` running?"
    )]
    NoState {
        what: &'static str,
        robot: String,
        timeout: Duration,
    },
    #[error("{key}: {reason}")]
    BadReply { key: String, reason: String },
}

/// What an expert episode on the bus did.
#[derive(Clone, Debug, PartialEq)]
pub struct BusEpisode {
    pub task_id: String,
    pub seed: u64,
    pub instruction: Option<String>,
    pub success: bool,
    pub success_at_s: Option<f64>,
    /// Simulated time from the first state to the end, s.
    pub duration_s: f64,
    pub targets_sent: u64,
    pub expert_failure: Option<String>,
    pub verdicts: Vec<String>,
}

/// Options of one run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DeviceOptions {
    /// Reset the simulator to the task and seed first (`sim/reset`).
    pub reset: bool,
    /// End as soon as success latches instead of when the script is done.
    pub stop_at_success: bool,
}

async fn world(bus: &Bus) -> Result<WorldState, DeviceError> {
    let reply = bus
        .request(control::SIM_OBJECTS, Vec::new(), STATE_TIMEOUT)
        .await?;
    serde_json::from_slice(&reply).map_err(|e| DeviceError::BadReply {
        key: bus.control_key(control::SIM_OBJECTS),
        reason: e.to_string(),
    })
}

/// Sends `request` on `sim/reset` and reads the typed reply; `Ok(None)` when nobody answers (a
/// real robot has no `sim/reset`).
pub async fn reset_scene(
    bus: &Bus,
    request: &ResetRequest,
    timeout: Duration,
) -> Result<Option<ResetReply>, DeviceError> {
    match bus
        .request(control::SIM_RESET, request.to_json(), timeout)
        .await
    {
        Ok(reply) => serde_json::from_slice(&reply)
            .map(Some)
            .map_err(|e| DeviceError::BadReply {
                key: bus.control_key(control::SIM_RESET),
                reason: e.to_string(),
            }),
        Err(BusError::NoReply { .. }) => Ok(None),
        Err(e) => Err(e.into()),
    }
}

/// Runs `task`'s expert with the variation of `seed` against the robot on `bus` until it is
/// done (or succeeded), the time limit passes, or `stop` is set.
pub async fn run_expert_on_bus(
    bus: &Bus,
    task: &Task,
    seed: u64,
    options: DeviceOptions,
    stop: &AtomicBool,
) -> Result<BusEpisode, DeviceError> {
    let poses = bus.subscriber(&topics::tcp_pose()).await?;
    let grippers = bus.subscriber(&topics::gripper_state()).await?;
    let targets = bus.publisher(&topics::target()).await?;
    let no_state = |what| DeviceError::NoState {
        what,
        robot: bus.robot().to_owned(),
        timeout: STATE_TIMEOUT,
    };
    // The robot is up (its queryables declared) once it publishes.
    tokio::time::timeout(STATE_TIMEOUT, poses.recv())
        .await
        .ok()
        .flatten()
        .ok_or_else(|| no_state("tcp_pose"))?;
    let mut instruction = None;
    if options.reset {
        let reply = reset_scene(
            bus,
            &ResetRequest::task(task, seed),
            Duration::from_secs(10),
        )
        .await?
        .ok_or_else(|| DeviceError::BadReply {
            key: bus.control_key(control::SIM_RESET),
            reason: "no reply: the expert needs the simulator".into(),
        })?;
        instruction = reply.instruction;
        // States from before the reset are of the old scene.
        let _ = poses.drain()?;
        let _ = grippers.drain()?;
    }
    let mut expert = Expert::new(task, seed);
    let mut tracker = SuccessTracker::new();
    let mut opening_m = None;
    let mut next_send_s = f64::NEG_INFINITY;
    let mut start_s = None;
    let mut done_at_s = None;
    let mut sent = 0;
    let mut failure = None;
    let mut now_s = 0.0;
    while !stop.load(Ordering::Relaxed) {
        let received = tokio::time::timeout(STATE_TIMEOUT, poses.recv())
            .await
            .ok()
            .flatten()
            .ok_or_else(|| no_state("tcp_pose"))?;
        if let Some(g) = grippers.drain()?.pop() {
            opening_m = Some(g.msg.opening_m);
        }
        let Some(opening) = opening_m else {
            match tokio::time::timeout(STATE_TIMEOUT, grippers.recv()).await {
                Ok(Some(g)) => opening_m = Some(g.msg.opening_m),
                _ => return Err(no_state("gripper/state")),
            }
            continue;
        };
        now_s = received.msg.header.stamp.to_secs_f64();
        let start = *start_s.get_or_insert(now_s);
        if now_s < next_send_s {
            continue;
        }
        next_send_s = now_s + 1.0 / EXPERT_RATE_HZ - 1e-6;
        let world = world(bus).await?;
        let tcp = received.msg.pose.to_isometry();
        let succeeded = tracker.update(
            task,
            &world,
            &Gripper {
                tcp_m: tcp.translation.vector,
                opening_m: opening,
            },
        );
        if (succeeded && options.stop_at_success)
            || now_s - start >= task.file.time_limit_s
            || done_at_s.is_some_and(|t| now_s - t >= SETTLE_S)
        {
            break;
        }
        let obs = Observation {
            time_s: now_s,
            tcp,
            gripper_opening_m: opening,
            world: &world,
        };
        let command = match expert.step(&obs) {
            Step::Run(c) => c,
            Step::Done(c) => {
                done_at_s.get_or_insert(now_s);
                c
            }
            Step::Failed(why) => {
                failure = Some(why);
                break;
            }
        };
        targets.put(&command.to_target(now_s, "expert")).await?;
        sent += 1;
    }
    Ok(BusEpisode {
        task_id: task.id().to_owned(),
        seed,
        instruction,
        success: tracker.succeeded_at_s().is_some(),
        success_at_s: tracker.succeeded_at_s(),
        duration_s: now_s - start_s.unwrap_or(now_s),
        targets_sent: sent,
        expert_failure: failure,
        verdicts: tracker
            .verdicts()
            .iter()
            .map(|v| v.detail.clone())
            .collect(),
    })
}

/// Flags of `fiveshot expert`.
#[derive(Clone, Debug, clap::Args)]
pub struct ExpertArgs {
    /// Task id (`fiveshot tasks list`).
    #[arg(long)]
    pub task: String,
    /// Scene and style seed of the first episode.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episodes to run, with seeds seed, seed+1, ...
    #[arg(long, default_value_t = 1)]
    pub episodes: u64,
    /// Drive the scene as it is instead of resetting the simulator to the task and seed.
    #[arg(long)]
    pub no_reset: bool,
    #[command(flatten)]
    pub tasks: TasksArgs,
}

/// Why `fiveshot expert` failed.
#[derive(Debug, thiserror::Error)]
pub enum ExpertCliError {
    #[error(transparent)]
    Task(#[from] TaskError),
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("{0}")]
    Usage(String),
}

/// Runs the expert on the bus for `args.episodes` episodes; prints one line per episode.
pub async fn run_expert(
    bus_args: &BusArgs,
    args: &ExpertArgs,
    stop: &AtomicBool,
) -> Result<Vec<BusEpisode>, ExpertCliError> {
    let registry = args.tasks.registry()?;
    let task = registry.task(&args.task)?;
    let bus = bus_args.open().await?;
    let mut episodes = Vec::new();
    let seeds = fiveshot_tasks::seed_range(args.seed, args.episodes, "--seed")
        .map_err(ExpertCliError::Usage)?;
    for seed in seeds {
        let episode = run_expert_on_bus(
            &bus,
            task,
            seed,
            DeviceOptions {
                reset: !args.no_reset,
                stop_at_success: false,
            },
            stop,
        )
        .await?;
        println!(
            "{} seed {}: {} in {:.1} s ({} targets){}",
            episode.task_id,
            episode.seed,
            if episode.success { "success" } else { "FAILED" },
            episode.duration_s,
            episode.targets_sent,
            if episode.success {
                String::new()
            } else {
                format!(
                    ": {}",
                    episode
                        .expert_failure
                        .clone()
                        .unwrap_or_else(|| episode.verdicts.join("; "))
                )
            }
        );
        episodes.push(episode);
        if stop.load(Ordering::Relaxed) {
            break;
        }
    }
    let _ = bus.close().await;
    Ok(episodes)
}
