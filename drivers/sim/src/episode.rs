//! Expert episodes in lockstep with the simulator, without the bus: the expert observes every
//! controller cycle and its targets go through [`Sim::apply_target`], the same path the driver
//! takes for every target it receives. Success-rate measurement and corpus generation use it;
//! demonstrations for people go through the bus (`fiveshot expert`).

use fiveshot_motion::MotionEvent;
use fiveshot_msgs::fiveshot_msgs::Target;
use fiveshot_tasks::{
    EXPERT_RATE_HZ, Expert, Gripper, Layout, Observation, Step, SuccessTracker, Task,
};

use crate::sim::{Frame, Sim, SimConfig, SimError};
use fiveshot_motion::TargetOutcome;

/// Sees an expert episode as the driver's outputs would show it: every target as it is handed
/// to the simulator, and every controller cycle with the frames that came due and the motion
/// events. An error stops the episode and is returned by [`run_observed`].
pub trait EpisodeObserver {
    type Error: From<SimError>;

    /// `target` was just handed to [`Sim::apply_target`] (stamped with the current sim time).
    fn target(
        &mut self,
        sim: &Sim,
        target: &Target,
        outcome: &TargetOutcome,
    ) -> Result<(), Self::Error>;

    /// What the simulator executes instead of `target` (the expert's), or None for the
    /// target itself; [`Self::target`] still gets the expert's. A corpus injects DART noise
    /// here: the arm is pushed off the expert's path and the record keeps the expert's
    /// corrective label.
    fn executed(&mut self, _now_s: f64, _target: &Target) -> Option<Target> {
        None
    }

    /// One controller cycle has run: `sim.state()` is the state after it.
    fn cycle(
        &mut self,
        sim: &Sim,
        frames: Vec<Frame>,
        events: Vec<MotionEvent>,
    ) -> Result<(), Self::Error>;
}

/// Observes nothing (success-rate runs).
impl EpisodeObserver for () {
    type Error = SimError;

    fn target(&mut self, _: &Sim, _: &Target, _: &TargetOutcome) -> Result<(), SimError> {
        Ok(())
    }

    fn cycle(&mut self, _: &Sim, _: Vec<Frame>, _: Vec<MotionEvent>) -> Result<(), SimError> {
        Ok(())
    }
}

/// How an expert episode ended.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeOutcome {
    pub task_id: String,
    pub seed: u64,
    pub success: bool,
    /// When success latched, simulation time (s).
    pub success_at_s: Option<f64>,
    /// Simulated duration of the episode, s.
    pub duration_s: f64,
    /// Targets the motion layer refused (an expert should have none).
    pub targets_refused: u64,
    /// Why the expert gave up, if it did.
    pub expert_failure: Option<String>,
    /// The predicates' last verdicts.
    pub verdicts: Vec<String>,
}

/// When an episode stops.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeLimits {
    /// Stop as soon as success latches (evaluation) instead of when the expert is done.
    pub stop_at_success: bool,
    /// Extra time after the expert finished, s.
    pub settle_s: f64,
}

impl Default for EpisodeLimits {
    fn default() -> Self {
        Self {
            stop_at_success: true,
            settle_s: 0.5,
        }
    }
}

/// Runs `task`'s expert for scene and style `seed` on a simulator built from `base` (its
/// objects replaced by the layout), until success, the task's time limit, or the expert's end.
pub fn run_expert_episode(
    task: &Task,
    seed: u64,
    base: &SimConfig,
    limits: EpisodeLimits,
) -> Result<EpisodeOutcome, SimError> {
    let layout = task
        .layout(seed)
        .map_err(|e| SimError::Config(e.to_string()))?;
    let mut sim = Sim::new(SimConfig {
        objects: layout.objects.clone(),
        ..base.clone()
    })?;
    run_in(&mut sim, task, &layout, limits)
}

/// As [`run_expert_episode`], on a simulator already laid out with `layout`.
pub fn run_in(
    sim: &mut Sim,
    task: &Task,
    layout: &Layout,
    limits: EpisodeLimits,
) -> Result<EpisodeOutcome, SimError> {
    run_with(sim, task, layout, Expert::new(task, layout.seed), limits)
}

/// As [`run_in`], with a given expert (a fixed style, for tests).
pub fn run_with(
    sim: &mut Sim,
    task: &Task,
    layout: &Layout,
    expert: Expert,
    limits: EpisodeLimits,
) -> Result<EpisodeOutcome, SimError> {
    run_observed(sim, task, layout, expert, limits, &mut ())
}

/// As [`run_with`], showing every target and cycle to `observer` (corpus recording).
pub fn run_observed<O: EpisodeObserver>(
    sim: &mut Sim,
    task: &Task,
    layout: &Layout,
    mut expert: Expert,
    limits: EpisodeLimits,
    observer: &mut O,
) -> Result<EpisodeOutcome, O::Error> {
    let mut tracker = SuccessTracker::new();
    let period_s = 1.0 / EXPERT_RATE_HZ;
    let mut next_send_s = 0.0;
    let mut refused = 0;
    let mut failure = None;
    let mut done_at_s = None;
    let start_s = sim.time_s();
    loop {
        let now_s = sim.time_s();
        let state = sim.state();
        let world = sim.world();
        let gripper = Gripper {
            tcp_m: state.base_link_from_tcp.translation.vector,
            opening_m: state.gripper_opening_m,
        };
        let succeeded = tracker.update(task, &world, &gripper);
        if succeeded && limits.stop_at_success {
            break;
        }
        if now_s - start_s >= task.file.time_limit_s {
            break;
        }
        if done_at_s.is_some_and(|t| now_s - t >= limits.settle_s) {
            break;
        }
        if now_s + 1e-9 >= next_send_s {
            // Targets at the expert's rate; after the script ends it keeps holding its last
            // command (which feeds the motion layer's watchdog) while the scene settles.
            next_send_s += period_s;
            let obs = Observation {
                time_s: now_s,
                tcp: state.base_link_from_tcp,
                gripper_opening_m: state.gripper_opening_m,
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
            let target = command.to_target(now_s, "expert");
            let executed = observer.executed(now_s, &target);
            let outcome = sim.apply_target(executed.as_ref().unwrap_or(&target));
            if outcome != TargetOutcome::Accepted {
                refused += 1;
            }
            observer.target(sim, &target, &outcome)?;
        }
        let frames = sim.step_cycle()?;
        let events = sim.drain_events();
        observer.cycle(sim, frames, events)?;
    }
    Ok(EpisodeOutcome {
        task_id: task.id().to_owned(),
        seed: layout.seed,
        success: tracker.succeeded_at_s().is_some(),
        success_at_s: tracker.succeeded_at_s(),
        duration_s: sim.time_s() - start_s,
        targets_refused: refused,
        expert_failure: failure,
        verdicts: tracker
            .verdicts()
            .iter()
            .map(|v| v.detail.clone())
            .collect(),
    })
}
