//! [`MotionController`]: targets in, one checked setpoint per controller cycle out.

use std::collections::VecDeque;

use fiveshot_robot::{Joints, RobotDescription};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::MotionError;
use crate::config::MotionConfig;
use crate::gripper::GripperChannel;
use crate::otg::{Goal, JointState, Limits, Otg};
use crate::safety::{
    SafetyRule, SafetyRules, SafetyViolation, Watchdog, check_finite, check_finite_joints,
    check_pose_well_formed,
};

const ZERO: Joints = [0.0; 6];

/// Below this speed scaling the arm is paused: it stops and waits for the scaling to rise.
pub const MIN_SPEED_SCALING: f64 = 1e-3;

/// Most samples a path check takes (about 20 rad of joint travel at the default step); a
/// longer path is refused rather than checked loosely.
const MAX_PATH_SAMPLES: usize = 2000;

/// [`SafetyViolation::Planning`] code of a path too long to check.
pub(crate) const PATH_TOO_LONG: i32 = -1001;

/// Events kept for [`MotionController::drain_events`]; older ones are dropped (and counted).
const MAX_EVENTS: usize = 1024;

/// Fraction of the (scaled) velocity limit a twist's feed-forward joint velocity may use.
const FEEDFORWARD_FRACTION: f64 = 0.95;

/// A motion target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Joint positions (rad), reached at rest.
    Joints(Joints),
    /// TCP pose `base_link_from_tcp`, through IK seeded with the commanded joints.
    TcpPose(Isometry3<f64>),
    /// TCP twist in base_link, held until the next command (and the watchdog).
    TcpTwist {
        /// Linear velocity of the TCP point (m/s).
        linear_m_s: Vector3<f64>,
        /// Angular velocity (rad/s), about the TCP point.
        angular_rad_s: Vector3<f64>,
    },
    /// The fastest jerk-limited stop, then hold.
    Stop,
}

/// What the arm is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionState {
    /// Following a target (also while resting at a reached target).
    Tracking,
    /// Braking to zero velocity.
    Stopping,
    /// At rest without a target.
    Holding,
}

/// The output of one controller cycle, already checked against every rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// The `now_s` this setpoint was computed for (s).
    pub stamp_s: f64,
    /// Joint positions (rad).
    pub position_rad: Joints,
    /// Joint velocities (rad/s).
    pub velocity_rad_s: Joints,
    /// Joint accelerations (rad/s^2).
    pub acceleration_rad_s2: Joints,
    /// Commanded gripper opening (m).
    pub gripper_opening_m: f64,
    /// Gripper opening rate (m/s).
    pub gripper_velocity_m_s: f64,
    /// What the arm is doing.
    pub state: MotionState,
}

/// Why a stop began.
#[derive(Debug, Clone, PartialEq)]
pub enum StopCause {
    /// A [`Command::Stop`].
    Commanded,
    /// The speed scaling went to zero.
    SpeedScalingZero,
    /// The watchdog expired or the output monitor caught a violation.
    Violation(SafetyViolation),
    /// The driver saw a fault of its own ([`MotionController::fault_stop`]): stale joint
    /// states, a tracking error, a lost link.
    DriverFault(String),
}

/// What happened.
#[derive(Debug, Clone, PartialEq)]
pub enum MotionEventKind {
    /// A target (or a step of a twist, or a re-plan) was refused; the arm keeps following the
    /// previous target, or holds.
    TargetRejected(SafetyViolation),
    /// The arm began a jerk-limited stop.
    StopStarted(StopCause),
    /// The arm is at rest and holds.
    Holding,
    /// A target was accepted after a stop; the arm moves again.
    Resumed,
}

/// A timestamped event for the driver to publish.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionEvent {
    /// The `now_s` of the call that produced it (s).
    pub stamp_s: f64,
    /// What happened.
    pub kind: MotionEventKind,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct TwistTarget {
    linear_m_s: Vector3<f64>,
    angular_rad_s: Vector3<f64>,
    /// The moving pose target.
    base_from_tcp: Isometry3<f64>,
    /// IK of `base_from_tcp`.
    joints_rad: Joints,
    /// Target joint velocity of the last plan.
    feedforward_rad_s: Joints,
    /// A step broke a rule: the pose target stays put until the next twist command.
    blocked: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    None,
    Joints(Joints),
    Twist(TwistTarget),
}

/// The motion layer both drivers run at the controller rate.
///
/// Call [`MotionController::set_target`] whenever a command arrives and
/// [`MotionController::update`] once per controller cycle; both take the current time, the
/// controller never reads a clock. Each cycle advances one period (`1 / rate`) along a
/// jerk-limited Ruckig trajectory from the commanded state to the target; a new target
/// re-plans from the commanded state at once. Targets, planned paths and every output pass
/// the [`SafetyRules`]; refusals are returned and recorded as [`MotionEvent`]s.
///
/// Not `Send` (the Ruckig planner is a C++ object): create it on the thread that runs it.
#[derive(Debug)]
pub struct MotionController {
    desc: RobotDescription,
    cfg: MotionConfig,
    dt_s: f64,
    rules: SafetyRules,
    otg: Otg,
    gripper: GripperChannel,
    watchdog: Watchdog,
    speed_scaling: f64,
    state: MotionState,
    /// Stopping because of a fault (fault-stop limits): targets are refused until it holds.
    fault_stopping: bool,
    target: Target,
    /// The last output (the state every plan starts from).
    commanded: JointState,
    hold_position_rad: Joints,
    /// The last pose target and its IK solution.
    last_pose_ik: Option<(Isometry3<f64>, Joints)>,
    events: VecDeque<MotionEvent>,
    dropped_events: u64,
}

fn max_abs_diff(a: &Joints, b: &Joints) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn translated(pose: &Isometry3<f64>, offset_m: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(pose.translation.vector + offset_m),
        pose.rotation,
    )
}

impl MotionController {
    /// A controller holding at `initial_q` with the gripper at `initial_gripper_opening_m`.
    ///
    /// Fails on an invalid config, or when the initial state breaks a rule (outside the joint
    /// limits, the workspace or above the floor): move the arm into the allowed region first.
    pub fn new(
        desc: RobotDescription,
        cfg: MotionConfig,
        initial_q: Joints,
        initial_gripper_opening_m: f64,
    ) -> Result<Self, MotionError> {
        cfg.validate()?;
        let rate_hz = cfg
            .controller_rate_hz
            .unwrap_or_else(|| desc.model.controller_rate_hz());
        let dt_s = 1.0 / rate_hz;
        let rules = SafetyRules::standard(&desc, &cfg);
        check_finite_joints(&initial_q).map_err(MotionError::InitialState)?;
        rules
            .check_joints(&initial_q, &ZERO)
            .map_err(MotionError::InitialState)?;
        rules
            .check_tcp(&desc.fk_tcp(&initial_q))
            .map_err(MotionError::InitialState)?;
        let gripper = GripperChannel::new(&desc.gripper, initial_gripper_opening_m)
            .map_err(MotionError::InitialState)?;
        let commanded = JointState::at_rest(initial_q);
        let otg = Otg::new(dt_s, &commanded).map_err(MotionError::InitialState)?;
        Ok(Self {
            watchdog: Watchdog::new(cfg.watchdog_timeout_s),
            desc,
            cfg,
            dt_s,
            rules,
            otg,
            gripper,
            speed_scaling: 1.0,
            state: MotionState::Holding,
            target: Target::None,
            commanded,
            hold_position_rad: initial_q,
            fault_stopping: false,
            last_pose_ik: None,
            events: VecDeque::new(),
            dropped_events: 0,
        })
    }

    /// Sets a new target (and optionally a gripper opening, m) at time `now_s`.
    ///
    /// The whole command is refused when any part of it breaks a rule: the error is returned,
    /// recorded as [`MotionEventKind::TargetRejected`], and the arm keeps following its
    /// previous target (or holds). An accepted target feeds the watchdog.
    pub fn set_target(
        &mut self,
        command: Command,
        gripper_opening_m: Option<f64>,
        now_s: f64,
    ) -> Result<(), SafetyViolation> {
        let result = self.accept(command, gripper_opening_m, now_s);
        if let Err(violation) = &result {
            self.record(now_s, MotionEventKind::TargetRejected(violation.clone()));
        }
        result
    }

    /// Brakes with the fault-stop limits along the commanded trajectory because of a fault the
    /// driver saw (`reason`): the target is dropped, the arm stops (a stop already under way is
    /// re-planned with the fault-stop limits), then holds. Keep calling [`Self::update`] and
    /// sending its setpoints until [`MotionState::Holding`].
    pub fn fault_stop(&mut self, now_s: f64, reason: impl Into<String>) {
        self.target = Target::None;
        self.watchdog.disarm();
        if self.state != MotionState::Holding {
            self.begin_stop(now_s, StopCause::DriverFault(reason.into()));
        }
    }

    /// Sets only the gripper opening (m); the arm keeps following its target. Gripper commands
    /// do not feed the arm's watchdog.
    pub fn set_gripper(&mut self, opening_m: f64, now_s: f64) -> Result<(), SafetyViolation> {
        let result = self
            .gripper
            .validate(opening_m)
            .and_then(|()| self.gripper.set_target(opening_m));
        if let Err(violation) = &result {
            self.record(now_s, MotionEventKind::TargetRejected(violation.clone()));
        }
        result
    }

    fn accept(
        &mut self,
        command: Command,
        gripper_opening_m: Option<f64>,
        now_s: f64,
    ) -> Result<(), SafetyViolation> {
        if let Some(opening_m) = gripper_opening_m {
            self.gripper.validate(opening_m)?;
        }
        // A fault stop runs to rest: resuming from its braking state would carry decelerations
        // beyond the motion limits into the new trajectory.
        if self.fault_stopping && command != Command::Stop {
            return Err(SafetyViolation::FaultStopping);
        }
        let target = match command {
            Command::Stop => {
                if let Some(opening_m) = gripper_opening_m {
                    self.gripper.set_target(opening_m)?;
                }
                self.target = Target::None;
                self.watchdog.disarm();
                if self.state == MotionState::Tracking {
                    self.begin_stop(now_s, StopCause::Commanded);
                }
                return Ok(());
            }
            Command::Joints(q) => {
                self.check_joint_target(&q)?;
                Target::Joints(q)
            }
            Command::TcpPose(base_from_tcp) => {
                check_pose_well_formed(&base_from_tcp)?;
                self.rules.check_tcp(&base_from_tcp)?;
                let q = match self.last_pose_ik {
                    // The same pose streamed again: keep its solution (no branch flips).
                    Some((pose, q)) if pose == base_from_tcp => q,
                    _ => self
                        .desc
                        .ik_tcp(&base_from_tcp, &self.commanded.position_rad)
                        .map_err(SafetyViolation::Ik)?,
                };
                // The TCP rules already passed on the pose itself.
                check_finite_joints(&q)?;
                self.rules.check_joints(&q, &ZERO)?;
                self.last_pose_ik = Some((base_from_tcp, q));
                Target::Joints(q)
            }
            Command::TcpTwist {
                linear_m_s,
                angular_rad_s,
            } => Target::Twist(self.twist_target(linear_m_s, angular_rad_s)?),
        };
        if !self.paused()
            && let Target::Joints(q) = &target
        {
            self.plan_position(q, &ZERO)?;
        }
        if let Some(opening_m) = gripper_opening_m {
            self.gripper.set_target(opening_m)?;
        }
        self.target = target;
        self.watchdog.feed(now_s);
        if !self.paused() && self.state != MotionState::Tracking {
            self.state = MotionState::Tracking;
            self.record(now_s, MotionEventKind::Resumed);
        }
        Ok(())
    }

    /// Advances one controller cycle at time `now_s` and returns the checked setpoint.
    pub fn update(&mut self, now_s: f64) -> Setpoint {
        self.gripper.step(self.dt_s);

        if self.target != Target::None
            && let Err(violation) = self.watchdog.check(now_s)
        {
            self.target = Target::None;
            self.watchdog.disarm();
            if self.state == MotionState::Tracking {
                self.begin_stop(now_s, StopCause::Violation(violation));
            } else {
                // A target waiting for the speed scaling went stale.
                self.record(now_s, MotionEventKind::TargetRejected(violation));
            }
        }
        if self.paused() && self.state == MotionState::Tracking {
            self.begin_stop(now_s, StopCause::SpeedScalingZero);
        }
        if self.state == MotionState::Tracking {
            self.advance_twist(now_s);
        }

        let mut out = match self.state {
            MotionState::Holding => JointState::at_rest(self.hold_position_rad),
            MotionState::Tracking | MotionState::Stopping => self.otg.step(),
        };
        if let Err(violation) = self.check_output(&out) {
            out = self.on_output_violation(violation, now_s);
        }
        self.commanded = out;
        if self.state == MotionState::Stopping && self.otg.finished() {
            self.enter_hold(now_s);
        }

        Setpoint {
            stamp_s: now_s,
            position_rad: out.position_rad,
            velocity_rad_s: out.velocity_rad_s,
            acceleration_rad_s2: out.acceleration_rad_s2,
            gripper_opening_m: self.gripper.opening_m(),
            gripper_velocity_m_s: self.gripper.velocity_m_s(),
            state: self.state,
        }
    }

    /// Sets the speed scaling (0..=1, the robot's speed slider). It scales the velocity and
    /// acceleration limits of new plans and the speed of twists; a joint or pose target being
    /// followed is re-planned at once. Below [`MIN_SPEED_SCALING`] the arm stops and waits;
    /// targets set meanwhile are checked and kept, and followed once the scaling rises.
    pub fn set_speed_scaling(&mut self, scaling: f64, now_s: f64) -> Result<(), SafetyViolation> {
        if !(0.0..=1.0).contains(&scaling) {
            let violation = SafetyViolation::SpeedScaling { value: scaling };
            self.record(now_s, MotionEventKind::TargetRejected(violation.clone()));
            return Err(violation);
        }
        let was_paused = self.paused();
        let changed = scaling != self.speed_scaling;
        self.speed_scaling = scaling;
        if self.paused() || !changed {
            return Ok(());
        }
        let target = self.target;
        match target {
            Target::Joints(q) if was_paused || self.state == MotionState::Tracking => {
                if let Err(violation) = self.plan_position(&q, &ZERO) {
                    // Tracking: keep the trajectory planned before; paused: drop the target.
                    if was_paused {
                        self.target = Target::None;
                        self.watchdog.disarm();
                    }
                    self.record(now_s, MotionEventKind::TargetRejected(violation));
                } else if was_paused {
                    self.state = MotionState::Tracking;
                    self.record(now_s, MotionEventKind::Resumed);
                }
            }
            Target::Twist(_) if was_paused => {
                self.state = MotionState::Tracking;
                self.record(now_s, MotionEventKind::Resumed);
            }
            _ => {}
        }
        Ok(())
    }

    /// Adds a safety rule after the standard ones. Refused when the current commanded state
    /// already breaks it (the arm could never leave it).
    pub fn add_rule(&mut self, rule: Box<dyn SafetyRule>) -> Result<(), SafetyViolation> {
        let q = &self.commanded.position_rad;
        rule.check_joints(q, &self.commanded.velocity_rad_s)?;
        rule.check_tcp(&self.desc.fk_tcp(q))?;
        self.rules.push(rule);
        Ok(())
    }

    /// Forgets the target and holds at `position_rad` (e.g. the measured joints after the
    /// real robot's own protective stop), at rest.
    pub fn reset(&mut self, position_rad: Joints, now_s: f64) -> Result<(), SafetyViolation> {
        check_finite_joints(&position_rad)?;
        self.rules.check_joints(&position_rad, &ZERO)?;
        self.rules.check_tcp(&self.desc.fk_tcp(&position_rad))?;
        self.target = Target::None;
        self.watchdog.disarm();
        self.last_pose_ik = None;
        self.commanded = JointState::at_rest(position_rad);
        self.enter_hold(now_s);
        Ok(())
    }

    /// Takes the events recorded since the last call, oldest first.
    pub fn drain_events(&mut self) -> Vec<MotionEvent> {
        self.events.drain(..).collect()
    }

    /// Events dropped because nobody drained them (the queue keeps the newest 1024).
    pub fn dropped_events(&self) -> u64 {
        self.dropped_events
    }

    /// What the arm is doing.
    pub fn state(&self) -> MotionState {
        self.state
    }

    /// The last output state (where the next plan starts).
    pub fn commanded(&self) -> &JointState {
        &self.commanded
    }

    /// Commanded gripper opening (m).
    pub fn gripper_opening_m(&self) -> f64 {
        self.gripper.opening_m()
    }

    /// Current speed scaling.
    pub fn speed_scaling(&self) -> f64 {
        self.speed_scaling
    }

    /// The cycle period (s).
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// The controller rate (Hz).
    pub fn rate_hz(&self) -> f64 {
        1.0 / self.dt_s
    }

    /// The configuration in use.
    pub fn config(&self) -> &MotionConfig {
        &self.cfg
    }

    /// The robot description in use.
    pub fn description(&self) -> &RobotDescription {
        &self.desc
    }

    /// The rules every target, path and output passes.
    pub fn rules(&self) -> &SafetyRules {
        &self.rules
    }

    /// Number of trajectories calculated so far (all state-to-state).
    pub fn planner_calculations(&self) -> u64 {
        self.otg.calculations()
    }

    fn paused(&self) -> bool {
        self.speed_scaling < MIN_SPEED_SCALING
    }

    fn record(&mut self, stamp_s: f64, kind: MotionEventKind) {
        tracing::trace!(stamp_s, ?kind, "motion event");
        if self.events.len() >= MAX_EVENTS {
            self.events.pop_front();
            self.dropped_events += 1;
        }
        self.events.push_back(MotionEvent { stamp_s, kind });
    }

    /// Limits for new plans: velocity and acceleration scaled by the speed scaling. While the
    /// arm is faster than the scaled velocity limit (the scaling was just lowered) it brakes
    /// with the full acceleration, instead of overshooting on a scaled-down one.
    fn scaled_limits(&self) -> Limits {
        let s = self.speed_scaling;
        let velocity_rad_s = self
            .desc
            .joints
            .each_ref()
            .map(|j| j.max_velocity_rad_s * s);
        let too_fast = self
            .commanded
            .velocity_rad_s
            .iter()
            .zip(&velocity_rad_s)
            .any(|(v, max)| v.abs() > *max);
        let accel_scale = if too_fast { 1.0 } else { s };
        Limits {
            velocity_rad_s,
            acceleration_rad_s2: self.cfg.max_acceleration_rad_s2.map(|a| a * accel_scale),
            jerk_rad_s3: self.cfg.max_jerk_rad_s3,
        }
    }

    fn full_limits(&self) -> Limits {
        Limits {
            velocity_rad_s: self.desc.joints.each_ref().map(|j| j.max_velocity_rad_s),
            acceleration_rad_s2: self.cfg.max_acceleration_rad_s2,
            jerk_rad_s3: self.cfg.max_jerk_rad_s3,
        }
    }

    fn fault_stop_limits(&self) -> Limits {
        Limits {
            velocity_rad_s: self.desc.joints.each_ref().map(|j| j.max_velocity_rad_s),
            acceleration_rad_s2: self.cfg.fault_stop_acceleration_rad_s2,
            jerk_rad_s3: self.cfg.fault_stop_jerk_rad_s3,
        }
    }

    /// Longest time any joint needs to brake from the commanded state at full limits (s).
    fn braking_time_s(&self) -> f64 {
        (0..6)
            .map(|i| {
                let a = self.cfg.max_acceleration_rad_s2[i];
                let j = self.cfg.max_jerk_rad_s3[i];
                self.commanded.velocity_rad_s[i].abs() / a
                    + a / j
                    + self.commanded.acceleration_rad_s2[i].abs() / j
            })
            .fold(0.0, f64::max)
    }

    fn check_joint_target(&self, q: &Joints) -> Result<(), SafetyViolation> {
        check_finite_joints(q)?;
        self.rules.check_joints(q, &ZERO)?;
        self.rules.check_tcp(&self.desc.fk_tcp(q))
    }

    /// Every rule on one state of the arm (a path sample or an output).
    fn check_state(&self, s: &JointState) -> Result<(), SafetyViolation> {
        check_finite("setpoint.position_rad", &s.position_rad)?;
        check_finite("setpoint.velocity_rad_s", &s.velocity_rad_s)?;
        check_finite("setpoint.acceleration_rad_s2", &s.acceleration_rad_s2)?;
        self.rules
            .check_joints(&s.position_rad, &s.velocity_rad_s)?;
        self.rules.check_tcp(&self.desc.fk_tcp(&s.position_rad))
    }

    fn check_output(&self, s: &JointState) -> Result<(), SafetyViolation> {
        self.check_state(s)?;
        self.gripper.check_output()
    }

    /// Plans from the commanded state to `q` (arriving with velocity `v`), checks the path
    /// and adopts it; on failure the previous trajectory stays.
    fn plan_position(&mut self, q: &Joints, v: &Joints) -> Result<(), SafetyViolation> {
        let limits = self.scaled_limits();
        let goal = Goal::Position {
            position_rad: *q,
            velocity_rad_s: *v,
        };
        if self.state == MotionState::Tracking && self.otg.is_following(&goal, &limits) {
            return Ok(());
        }
        let duration_s = self.otg.plan_trial(&self.commanded, &goal, &limits)?;
        let end = JointState {
            position_rad: *q,
            velocity_rad_s: *v,
            acceleration_rad_s2: ZERO,
        };
        self.check_trial_path(duration_s, &end)?;
        self.otg.adopt_trial();
        Ok(())
    }

    /// Checks the trial trajectory at samples spaced so that no joint moves more than
    /// `path_check_step_rad` between two of them (from |v| h + a_max h^2 / 2 <= step), plus
    /// the turning point of every joint that reverses between two samples. The end state is
    /// the target, which the caller has checked already.
    fn check_trial_path(&self, duration_s: f64, end: &JointState) -> Result<(), SafetyViolation> {
        let step_rad = self.cfg.path_check_step_rad;
        let accel = self.cfg.max_acceleration_rad_s2;
        let mut prev = self.commanded;
        let mut prev_s = 0.0;
        let mut samples = 0;
        while prev_s < duration_s {
            let h_s = (0..6)
                .map(|i| {
                    let v = prev.velocity_rad_s[i].abs();
                    2.0 * step_rad / (v + (v * v + 2.0 * accel[i] * step_rad).sqrt())
                })
                .fold(f64::INFINITY, f64::min);
            let at_s = (prev_s + h_s).min(duration_s);
            let sample = if at_s < duration_s {
                let sample = self.otg.trial_at(at_s);
                self.check_path_sample(&sample, at_s)?;
                sample
            } else {
                *end
            };
            for i in 0..6 {
                let (v0, v1) = (prev.velocity_rad_s[i], sample.velocity_rad_s[i]);
                if v0 * v1 < 0.0 {
                    // Velocity zero crossing, linearly interpolated: the joint's extreme.
                    let turn_s = prev_s + (at_s - prev_s) * v0 / (v0 - v1);
                    self.check_path_sample(&self.otg.trial_at(turn_s), turn_s)?;
                    samples += 1;
                }
            }
            samples += 1;
            if samples > MAX_PATH_SAMPLES {
                return Err(SafetyViolation::Planning {
                    code: PATH_TOO_LONG,
                });
            }
            prev = sample;
            prev_s = at_s;
        }
        Ok(())
    }

    fn check_path_sample(&self, sample: &JointState, at_s: f64) -> Result<(), SafetyViolation> {
        self.check_state(sample).map_err(|v| SafetyViolation::Path {
            at_s,
            violation: Box::new(v),
        })
    }

    fn twist_target(
        &self,
        linear_m_s: Vector3<f64>,
        angular_rad_s: Vector3<f64>,
    ) -> Result<TwistTarget, SafetyViolation> {
        check_finite("twist.linear_m_s", linear_m_s.as_slice())?;
        check_finite("twist.angular_rad_s", angular_rad_s.as_slice())?;
        let speed_m_s = linear_m_s.norm();
        if speed_m_s > self.cfg.max_tcp_speed_m_s {
            return Err(SafetyViolation::TcpSpeed {
                quantity: "linear",
                value: speed_m_s,
                limit: self.cfg.max_tcp_speed_m_s,
            });
        }
        let speed_rad_s = angular_rad_s.norm();
        if speed_rad_s > self.cfg.max_tcp_angular_speed_rad_s {
            return Err(SafetyViolation::TcpSpeed {
                quantity: "angular",
                value: speed_rad_s,
                limit: self.cfg.max_tcp_angular_speed_rad_s,
            });
        }
        // Continue a twist from its moving pose target, anything else from where the arm is.
        let (base_from_tcp, joints_rad, feedforward_rad_s) = match self.target {
            Target::Twist(tw) if self.state == MotionState::Tracking => {
                (tw.base_from_tcp, tw.joints_rad, tw.feedforward_rad_s)
            }
            _ => {
                let q = self.commanded.position_rad;
                (self.desc.fk_tcp(&q), q, ZERO)
            }
        };
        self.check_twist_end(&base_from_tcp, &linear_m_s)?;
        Ok(TwistTarget {
            linear_m_s,
            angular_rad_s,
            base_from_tcp,
            joints_rad,
            feedforward_rad_s,
            blocked: false,
        })
    }

    /// The end point of a twist: where the TCP gets if it keeps the twist for the lookahead
    /// plus the braking time.
    fn check_twist_end(
        &self,
        base_from_tcp: &Isometry3<f64>,
        linear_m_s: &Vector3<f64>,
    ) -> Result<(), SafetyViolation> {
        let horizon_s = self.cfg.twist_lookahead_s + self.braking_time_s();
        let end = translated(base_from_tcp, linear_m_s * (self.speed_scaling * horizon_s));
        self.rules.check_tcp(&end)
    }

    /// Moves a twist's pose target one cycle and re-plans towards it.
    fn advance_twist(&mut self, now_s: f64) {
        let Target::Twist(mut tw) = self.target else {
            return;
        };
        if tw.blocked {
            return;
        }
        let still = tw.linear_m_s == Vector3::zeros() && tw.angular_rad_s == Vector3::zeros();
        let lead_rad = max_abs_diff(&tw.joints_rad, &self.commanded.position_rad);
        let result = if still || lead_rad > self.cfg.twist_max_lead_rad {
            // Let the arm catch up with the pose target, at rest.
            if tw.feedforward_rad_s == ZERO {
                Ok(())
            } else {
                self.plan_position(&tw.joints_rad, &ZERO)
                    .map(|()| tw.feedforward_rad_s = ZERO)
            }
        } else {
            self.step_twist(&mut tw)
        };
        if let Err(violation) = result {
            tw.blocked = true;
            self.record(now_s, MotionEventKind::TargetRejected(violation));
            if tw.feedforward_rad_s != ZERO {
                if let Err(violation) = self.plan_position(&tw.joints_rad, &ZERO) {
                    self.target = Target::None;
                    self.watchdog.disarm();
                    self.begin_stop(now_s, StopCause::Violation(violation));
                    return;
                }
                tw.feedforward_rad_s = ZERO;
            }
        }
        self.target = Target::Twist(tw);
    }

    fn step_twist(&mut self, tw: &mut TwistTarget) -> Result<(), SafetyViolation> {
        let scaled_dt_s = self.speed_scaling * self.dt_s;
        let rotation = UnitQuaternion::from_scaled_axis(tw.angular_rad_s * scaled_dt_s)
            * tw.base_from_tcp.rotation;
        let translation = tw.base_from_tcp.translation.vector + tw.linear_m_s * scaled_dt_s;
        let base_from_tcp = Isometry3::from_parts(Translation3::from(translation), rotation);
        self.rules.check_tcp(&base_from_tcp)?;
        self.check_twist_end(&base_from_tcp, &tw.linear_m_s)?;
        let q = self
            .desc
            .ik_tcp(&base_from_tcp, &tw.joints_rad)
            .map_err(SafetyViolation::Ik)?;
        check_finite_joints(&q)?;
        let mut feedforward_rad_s = [0.0; 6];
        for i in 0..6 {
            feedforward_rad_s[i] = (q[i] - tw.joints_rad[i]) / self.dt_s;
        }
        // Keep the feed-forward inside the limits, same direction (near a singularity the
        // arm then lags and the lead limit holds the pose target back).
        let limits = self.scaled_limits();
        let mut factor: f64 = 1.0;
        for (v, max) in feedforward_rad_s.iter().zip(&limits.velocity_rad_s) {
            let allowed = FEEDFORWARD_FRACTION * max;
            if v.abs() > allowed {
                factor = factor.min(allowed / v.abs());
            }
        }
        let feedforward_rad_s = feedforward_rad_s.map(|v| v * factor);
        self.rules.check_joints(&q, &feedforward_rad_s)?;
        self.plan_position(&q, &feedforward_rad_s)?;
        tw.base_from_tcp = base_from_tcp;
        tw.joints_rad = q;
        tw.feedforward_rad_s = feedforward_rad_s;
        Ok(())
    }

    fn begin_stop(&mut self, now_s: f64, cause: StopCause) {
        let fault = matches!(cause, StopCause::Violation(_) | StopCause::DriverFault(_));
        self.record(now_s, MotionEventKind::StopStarted(cause));
        if self.commanded.is_at_rest() {
            self.enter_hold(now_s);
            return;
        }
        // Faults (the watchdog, the output monitor) brake with the fault-stop limits; a
        // commanded stop or a paused speed scaling with the motion limits.
        let limits = if fault {
            self.fault_stop_limits()
        } else {
            self.full_limits()
        };
        match self.otg.plan_trial(&self.commanded, &Goal::Stop, &limits) {
            Ok(_) => {
                self.otg.adopt_trial();
                self.state = MotionState::Stopping;
                // A commanded stop re-planned as a fault stays one.
                self.fault_stopping |= fault;
            }
            Err(violation) => {
                // Cannot happen for a valid state; hold where the arm is as a last resort.
                self.record(now_s, MotionEventKind::TargetRejected(violation));
                self.enter_hold(now_s);
            }
        }
    }

    fn enter_hold(&mut self, now_s: f64) {
        self.state = MotionState::Holding;
        self.fault_stopping = false;
        self.hold_position_rad = self.commanded.position_rad;
        self.record(now_s, MotionEventKind::Holding);
    }

    /// The output monitor caught a violation: stop from the last valid state, or hold it.
    fn on_output_violation(&mut self, violation: SafetyViolation, now_s: f64) -> JointState {
        tracing::warn!(%violation, "motion output refused; stopping");
        self.target = Target::None;
        self.watchdog.disarm();
        self.gripper.hold();
        let was_stopping = self.state == MotionState::Stopping;
        self.begin_stop(now_s, StopCause::Violation(violation));
        if !was_stopping && self.state == MotionState::Stopping {
            let out = self.otg.step();
            if self.check_output(&out).is_ok() {
                return out;
            }
        }
        if self.state != MotionState::Holding {
            self.enter_hold(now_s);
        }
        JointState::at_rest(self.hold_position_rad)
    }
}
