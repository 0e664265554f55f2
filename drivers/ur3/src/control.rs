//! [`Control`]: the bridge's control cycle without any I/O. Robot state and bus targets in, one
//! joint command (or none) out, at the controller rate, with the clock injected.
//!
//! It runs the same [`MotionController`] as the simulator, and adds what only the real robot
//! needs: streaming is allowed only while the robot reports that it executes our commands
//! (robot mode RUNNING, safety mode NORMAL, the external control program running), joint states
//! are fresh, the speed scaling is known, and the measured joints follow the commands. When a
//! robot-side condition fails the bridge stops streaming at once (the UR driver's forward
//! position controller keeps the last command: the arm holds); when a bridge-side one fails
//! (stale joint states, a tracking error) it first brakes along the commanded trajectory with
//! the fault-stop limits, then stops. Either way it forgets the motion state; when all hold
//! again it restarts from the measured joints, at rest, and waits for fresh targets.

use fiveshot_motion::{
    MotionConfig, MotionController, MotionState, RateLimited, TargetIntake, TargetOutcome,
};
use fiveshot_msgs::fiveshot_msgs::{SafetyEvent, Target};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_robot::{JOINT_NAMES, Joints, RobotDescription};

use crate::ur_msgs::{RobotMode, SafetyMode};

/// Rule name of the bridge's own safety events.
pub const RULE_NOT_READY: &str = "robot_not_ready";

/// After a tracking error the bridge waits this long before it streams again (s).
pub const TRACKING_ERROR_REARM_S: f64 = 1.0;

/// At most one "target refused while not ready" event per this many seconds.
const REFUSAL_EVENT_PERIOD_S: f64 = 1.0;

/// The latest measured joints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measured {
    /// Joint positions in `JOINT_NAMES` order (rad).
    pub position_rad: Joints,
    /// Joint velocities (rad/s).
    pub velocity_rad_s: Joints,
    /// When the bridge received them, on the control clock (s).
    pub received_s: f64,
    /// Their header stamp: the robot's clock (the UR driver's), which senders stamp targets
    /// with (s).
    pub stamp_s: f64,
}

impl Measured {
    /// The robot's clock at control time `now_s`: the joint states' stamp plus the time since
    /// they arrived. Comparing target stamps with it needs no agreement between this
    /// machine's clock and the UR driver's.
    pub fn robot_clock_s(&self, now_s: f64) -> f64 {
        self.stamp_s + (now_s - self.received_s)
    }
}

/// Everything the control cycle needs to know about the robot, as last received.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RobotInputs {
    pub joints: Option<Measured>,
    /// Speed scaling, already converted to 0..1.
    pub speed_scaling: Option<f64>,
    pub robot_mode: Option<i8>,
    pub safety_mode: Option<u8>,
    pub program_running: Option<bool>,
}

/// Why the bridge does not stream commands.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NotReady {
    #[error("no joint states received yet")]
    NoJointStates,
    #[error("joint states are stale: last one {age_ms:.0} ms ago (timeout {timeout_ms:.0} ms)")]
    JointStatesStale { age_ms: f64, timeout_ms: f64 },
    #[error("robot mode not received yet")]
    NoRobotMode,
    #[error("robot mode is {name} ({0}), not RUNNING", name = RobotMode::name(*.0))]
    RobotMode(i8),
    #[error("safety mode not received yet")]
    NoSafetyMode,
    #[error("safety mode is {name} ({0}), not NORMAL", name = SafetyMode::name(*.0))]
    SafetyMode(u8),
    #[error("program state not received yet")]
    NoProgramState,
    #[error("the external control program is not running on the robot")]
    ProgramNotRunning,
    #[error("speed scaling not received yet")]
    NoSpeedScaling,
    #[error(
        "speed scaling {0} is outside 0..1 (drivers that publish percent need speed_scaling_scale = 0.01)"
    )]
    SpeedScaling(f64),
    #[error(
        "{joint} is {error_rad:.3} rad away from the last command (limit {limit_rad} rad): the robot does not follow"
    )]
    TrackingError {
        joint: &'static str,
        error_rad: f64,
        limit_rad: f64,
    },
    #[error("waiting {remaining_s:.1} s after a tracking error")]
    Rearming { remaining_s: f64 },
    #[error("the measured joints cannot be a starting point: {0}")]
    InitialState(String),
}

impl NotReady {
    /// Same kind of reason (values aside): a change of kind is reported, a changing value not.
    fn same_kind(&self, other: &NotReady) -> bool {
        std::mem::discriminant(self) == std::mem::discriminant(other)
    }

    /// A fault on the bridge's side (the robot still executes what it is sent): the bridge
    /// brakes along the commanded trajectory before it stops streaming. On the robot's side
    /// (a protective stop, another mode, the program stopped) the robot is not executing our
    /// commands anyway, and the bridge stops streaming at once.
    fn bridge_side(&self) -> bool {
        matches!(
            self,
            NotReady::JointStatesStale { .. } | NotReady::TrackingError { .. }
        )
    }

    fn event(&self, stamp_s: f64, action: u8) -> SafetyEvent {
        let (joint, value, limit) = match self {
            NotReady::JointStatesStale { age_ms, timeout_ms } => {
                (String::new(), age_ms / 1e3, timeout_ms / 1e3)
            }
            NotReady::TrackingError {
                joint,
                error_rad,
                limit_rad,
            } => ((*joint).to_owned(), *error_rad, *limit_rad),
            NotReady::SpeedScaling(v) => (String::new(), *v, 1.0),
            _ => (String::new(), f64::NAN, f64::NAN),
        };
        SafetyEvent {
            header: Header::at_secs(stamp_s, "base_link"),
            rule: RULE_NOT_READY.into(),
            message: self.to_string(),
            joint,
            value,
            limit,
            action,
        }
    }
}

/// Tunables of [`Control`] (from the bridge config).
#[derive(Debug, Clone, PartialEq)]
pub struct ControlConfig {
    pub motion: MotionConfig,
    pub joint_state_timeout_s: f64,
    pub max_tracking_error_rad: f64,
    /// Unix time at control-clock 0, added to every published stamp (s).
    pub epoch_s: f64,
}

/// What one cycle decided.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleOutput {
    /// Joint positions to send to the robot now; `None`: send nothing.
    pub command_rad: Option<Joints>,
    /// The commanded gripper opening (m).
    pub gripper_opening_m: f64,
    /// `None` while not ready.
    pub motion_state: Option<MotionState>,
    pub ready: Result<(), NotReady>,
    /// To publish on `safety/events`.
    pub events: Vec<SafetyEvent>,
}

/// Counters for the run report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ControlCounters {
    pub cycles: u64,
    pub commands: u64,
    pub targets_accepted: u64,
    pub targets_rejected: u64,
    /// Refused for their stamp (older than `max_target_age_s` on the robot's clock).
    pub targets_stale: u64,
    /// Not applied because a newer target (or a STOP) came in the same cycle.
    pub targets_superseded: u64,
}

/// The control cycle (see the module docs). Not `Send`: it owns a [`MotionController`].
#[derive(Debug)]
pub struct Control {
    desc: RobotDescription,
    cfg: ControlConfig,
    motion: Option<MotionController>,
    last_reason: Option<NotReady>,
    /// The last command sent (cleared whenever streaming stops).
    last_command: Option<Joints>,
    rearm_until_s: f64,
    last_refusal_event_s: f64,
    /// One stale-target event per [`REFUSAL_EVENT_PERIOD_S`].
    stale_log: RateLimited,
    intake: TargetIntake,
    /// Braking after a bridge-side fault (the reason), until the arm holds.
    braking: Option<NotReady>,
    gripper_opening_m: f64,
    counters: ControlCounters,
}

impl Control {
    pub fn new(desc: RobotDescription, cfg: ControlConfig) -> Self {
        let gripper_opening_m = desc.gripper.stroke_m;
        let intake = TargetIntake::new(cfg.motion.max_target_age_s);
        Self {
            desc,
            cfg,
            motion: None,
            last_reason: None,
            last_command: None,
            rearm_until_s: f64::NEG_INFINITY,
            last_refusal_event_s: f64::NEG_INFINITY,
            stale_log: RateLimited::new(REFUSAL_EVENT_PERIOD_S),
            intake,
            braking: None,
            gripper_opening_m,
            counters: ControlCounters::default(),
        }
    }

    pub fn counters(&self) -> ControlCounters {
        self.counters
    }

    pub fn description(&self) -> &RobotDescription {
        &self.desc
    }

    /// The controller period (s).
    pub fn dt_s(&self) -> f64 {
        1.0 / self
            .cfg
            .motion
            .controller_rate_hz
            .unwrap_or_else(|| self.desc.model.controller_rate_hz())
    }

    fn stamp(&self, now_s: f64) -> f64 {
        self.cfg.epoch_s + now_s
    }

    /// Whether the robot executes what we stream, and the measured joints if so.
    fn check_ready(&self, now_s: f64, inputs: &RobotInputs) -> Result<Measured, NotReady> {
        let joints = inputs.joints.ok_or(NotReady::NoJointStates)?;
        let age_s = now_s - joints.received_s;
        if age_s > self.cfg.joint_state_timeout_s {
            return Err(NotReady::JointStatesStale {
                age_ms: age_s * 1e3,
                timeout_ms: self.cfg.joint_state_timeout_s * 1e3,
            });
        }
        match inputs.robot_mode {
            None => return Err(NotReady::NoRobotMode),
            Some(RobotMode::RUNNING) => {}
            Some(mode) => return Err(NotReady::RobotMode(mode)),
        }
        match inputs.safety_mode {
            None => return Err(NotReady::NoSafetyMode),
            Some(SafetyMode::NORMAL) => {}
            Some(mode) => return Err(NotReady::SafetyMode(mode)),
        }
        match inputs.program_running {
            None => return Err(NotReady::NoProgramState),
            Some(true) => {}
            Some(false) => return Err(NotReady::ProgramNotRunning),
        }
        match inputs.speed_scaling {
            None => return Err(NotReady::NoSpeedScaling),
            Some(s) if (0.0..=1.0).contains(&s) => {}
            Some(s) => return Err(NotReady::SpeedScaling(s)),
        }
        if let Some(commanded) = &self.last_command {
            let (i, error_rad) = (0..6)
                .map(|i| (i, (joints.position_rad[i] - commanded[i]).abs()))
                .fold((0, 0.0), |best, x| if x.1 > best.1 { x } else { best });
            if error_rad > self.cfg.max_tracking_error_rad {
                return Err(NotReady::TrackingError {
                    joint: JOINT_NAMES[i],
                    error_rad,
                    limit_rad: self.cfg.max_tracking_error_rad,
                });
            }
        }
        if now_s < self.rearm_until_s {
            return Err(NotReady::Rearming {
                remaining_s: self.rearm_until_s - now_s,
            });
        }
        Ok(joints)
    }

    /// One cycle at control time `now_s` with the targets received since the last one (in
    /// arrival order). Only the newest fresh one is applied ([`TargetIntake`]).
    pub fn cycle(&mut self, now_s: f64, inputs: &RobotInputs, targets: &[Target]) -> CycleOutput {
        self.counters.cycles += 1;
        let mut events = Vec::new();
        let measured = match self.check_ready(now_s, inputs) {
            Ok(measured) => measured,
            Err(reason)
                if reason.bridge_side()
                    && self
                        .motion
                        .as_ref()
                        .is_some_and(|m| m.state() != MotionState::Holding) =>
            {
                return self.brake(now_s, reason, targets, events);
            }
            Err(reason) => return self.not_ready(now_s, reason, targets, events),
        };
        self.braking = None;
        if self.motion.is_none() {
            match MotionController::new(
                self.desc.clone(),
                self.cfg.motion.clone(),
                measured.position_rad,
                self.gripper_opening_m,
            ) {
                Ok(motion) => {
                    tracing::info!("ur3: robot ready; holding at the measured joints");
                    self.motion = Some(motion);
                    self.last_reason = None;
                }
                Err(e) => {
                    let reason = NotReady::InitialState(e.to_string());
                    return self.not_ready(now_s, reason, targets, events);
                }
            }
        }
        let Some(motion) = self.motion.as_mut() else {
            return self.not_ready(now_s, NotReady::NoJointStates, targets, events);
        };
        if let Some(scaling) = inputs.speed_scaling
            && scaling != motion.speed_scaling()
        {
            // In range: checked above.
            let _ = motion.set_speed_scaling(scaling, now_s);
        }
        let chosen = self.intake.select(targets, measured.robot_clock_s(now_s));
        self.counters.targets_superseded += chosen.superseded as u64;
        if !chosen.stale.is_empty() {
            self.counters.targets_stale += chosen.stale.len() as u64;
            if let Some(skipped) = self.stale_log.ready(now_s) {
                events.push(self.intake.stale_event(
                    self.cfg.epoch_s + now_s,
                    measured.robot_clock_s(now_s),
                    &chosen.stale,
                    skipped,
                ));
            }
        }
        for target in chosen.to_apply() {
            // The same path as the simulator's (refusals come back as motion events).
            match motion.apply_target(target, now_s) {
                TargetOutcome::Accepted => self.counters.targets_accepted += 1,
                TargetOutcome::Refused => self.counters.targets_rejected += 1,
                TargetOutcome::Malformed(mut event) => {
                    event.header = Header::at_secs(self.cfg.epoch_s + now_s, "base_link");
                    events.push(*event);
                    self.counters.targets_rejected += 1;
                }
            }
        }
        let setpoint = motion.update(now_s);
        for event in motion.drain_events() {
            if let Some(mut msg) = event.to_safety_msg() {
                msg.header = Header::at_secs(self.cfg.epoch_s + event.stamp_s, "base_link");
                events.push(msg);
            }
        }
        self.gripper_opening_m = setpoint.gripper_opening_m;
        // Holding: send the hold position once; the forward controller keeps it.
        let command_rad = (setpoint.state != MotionState::Holding
            || self.last_command != Some(setpoint.position_rad))
        .then_some(setpoint.position_rad);
        if command_rad.is_some() {
            self.last_command = command_rad;
            self.counters.commands += 1;
        }
        CycleOutput {
            command_rad,
            gripper_opening_m: self.gripper_opening_m,
            motion_state: Some(setpoint.state),
            ready: Ok(()),
            events,
        }
    }

    /// A fault the bridge saw outside the cycle (a failed command publish, say): the arm
    /// brakes with the fault-stop limits along its commanded trajectory, then holds.
    pub fn fault_stop(&mut self, now_s: f64, reason: &str) {
        if let Some(motion) = self.motion.as_mut() {
            motion.fault_stop(now_s, reason);
        }
    }

    /// One cycle of a fault stop after a bridge-side fault: the motion layer brakes along the
    /// commanded trajectory (fault-stop limits) and its setpoints are still sent, so the arm
    /// comes to rest instead of freezing on a moving setpoint; targets are refused. Once it
    /// holds, the next cycle stops streaming as for any other reason.
    fn brake(
        &mut self,
        now_s: f64,
        reason: NotReady,
        targets: &[Target],
        mut events: Vec<SafetyEvent>,
    ) -> CycleOutput {
        let epoch_s = self.cfg.epoch_s;
        let Some(motion) = self.motion.as_mut() else {
            return self.not_ready(now_s, reason, targets, events);
        };
        if self.braking.is_none() {
            tracing::warn!("ur3: {reason}: braking to a stop along the commanded trajectory");
            let mut event = reason.event(epoch_s + now_s, SafetyEvent::STOPPED);
            event.message = format!("{}; braking to a stop", event.message);
            events.push(event);
            motion.fault_stop(now_s, reason.to_string());
            self.braking = Some(reason.clone());
        }
        let setpoint = motion.update(now_s);
        for event in motion.drain_events() {
            // The stop itself is reported above, under the bridge's own rule.
            if matches!(
                event.kind,
                fiveshot_motion::MotionEventKind::StopStarted(
                    fiveshot_motion::StopCause::DriverFault(_)
                )
            ) {
                continue;
            }
            if let Some(mut msg) = event.to_safety_msg() {
                msg.header = Header::at_secs(epoch_s + event.stamp_s, "base_link");
                events.push(msg);
            }
        }
        self.refuse_targets(now_s, &reason, targets, &mut events);
        self.gripper_opening_m = setpoint.gripper_opening_m;
        self.last_command = Some(setpoint.position_rad);
        self.counters.commands += 1;
        self.last_reason = Some(reason.clone());
        CycleOutput {
            command_rad: Some(setpoint.position_rad),
            gripper_opening_m: self.gripper_opening_m,
            motion_state: Some(setpoint.state),
            ready: Err(reason),
            events,
        }
    }

    /// Counts refused targets, with at most one `REJECTED` event per second.
    fn refuse_targets(
        &mut self,
        now_s: f64,
        reason: &NotReady,
        targets: &[Target],
        events: &mut Vec<SafetyEvent>,
    ) {
        if targets.is_empty() {
            return;
        }
        self.counters.targets_rejected += targets.len() as u64;
        if now_s - self.last_refusal_event_s >= REFUSAL_EVENT_PERIOD_S {
            self.last_refusal_event_s = now_s;
            let mut event = reason.event(self.stamp(now_s), SafetyEvent::REJECTED);
            event.message = format!("{} target(s) refused: {}", targets.len(), event.message);
            events.push(event);
        }
    }

    fn not_ready(
        &mut self,
        now_s: f64,
        reason: NotReady,
        targets: &[Target],
        mut events: Vec<SafetyEvent>,
    ) -> CycleOutput {
        // After a fault stop the STOPPED event went out when braking began.
        let braked = self.braking.take().is_some();
        let was_streaming = self.motion.is_some() && !braked;
        let changed = self
            .last_reason
            .as_ref()
            .is_none_or(|last| !last.same_kind(&reason));
        if was_streaming || changed {
            let action = if was_streaming {
                SafetyEvent::STOPPED
            } else {
                SafetyEvent::REJECTED
            };
            tracing::warn!("ur3: not streaming: {reason}");
            events.push(reason.event(self.stamp(now_s), action));
        }
        if let Some(mut motion) = self.motion.take() {
            for event in motion.drain_events() {
                if let Some(mut msg) = event.to_safety_msg() {
                    msg.header = Header::at_secs(self.cfg.epoch_s + event.stamp_s, "base_link");
                    events.push(msg);
                }
            }
        }
        if matches!(reason, NotReady::TrackingError { .. }) {
            self.rearm_until_s = now_s + TRACKING_ERROR_REARM_S;
        }
        self.last_command = None;
        self.refuse_targets(now_s, &reason, targets, &mut events);
        self.last_reason = Some(reason.clone());
        CycleOutput {
            command_rad: None,
            gripper_opening_m: self.gripper_opening_m,
            motion_state: None,
            ready: Err(reason),
            events,
        }
    }
}

/// A joint target message stamped `stamp_s` on the robot's clock (the latest joint state's
/// stamp), as teleop and policies send them.
pub fn joint_target(q: Joints, source: &str, stamp_s: f64) -> Target {
    Target {
        header: Header::at_secs(stamp_s, "base_link"),
        mode: Target::MODE_JOINTS,
        joint_positions: q.to_vec(),
        source: source.into(),
        ..Target::default()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use fiveshot_motion::RULE_STALE_TARGET;
    use fiveshot_robot::{HOME_JOINTS, RobotModel};

    const RATE_HZ: f64 = 125.0;
    const ROBOT_CLOCK_OFFSET_S: f64 = 100.0;

    fn control() -> Control {
        let desc = RobotDescription::new(RobotModel::Ur3);
        Control::new(
            desc,
            ControlConfig {
                motion: MotionConfig {
                    controller_rate_hz: Some(RATE_HZ),
                    ..MotionConfig::default()
                },
                joint_state_timeout_s: 0.05,
                max_tracking_error_rad: 0.25,
                epoch_s: 0.0,
            },
        )
    }

    fn ready_inputs(q: Joints, now_s: f64) -> RobotInputs {
        RobotInputs {
            joints: Some(Measured {
                position_rad: q,
                velocity_rad_s: [0.0; 6],
                received_s: now_s,
                // The robot's clock runs 100 s ahead of the control clock.
                stamp_s: now_s + ROBOT_CLOCK_OFFSET_S,
            }),
            speed_scaling: Some(1.0),
            robot_mode: Some(RobotMode::RUNNING),
            safety_mode: Some(SafetyMode::NORMAL),
            program_running: Some(true),
        }
    }

    /// Runs cycles with a perfect servo (measured = last command), streaming `target` each cycle.
    struct Rig {
        control: Control,
        q: Joints,
        t: f64,
        commands: u32,
    }

    impl Rig {
        fn new() -> Self {
            Self {
                control: control(),
                q: HOME_JOINTS,
                t: 0.0,
                commands: 0,
            }
        }

        fn step(&mut self, inputs: RobotInputs, targets: &[Target]) -> CycleOutput {
            let out = self.control.cycle(self.t, &inputs, targets);
            if let Some(cmd) = out.command_rad {
                self.q = cmd;
                self.commands += 1;
            }
            self.t += 1.0 / RATE_HZ;
            out
        }

        fn step_ready(&mut self, targets: &[Target]) -> CycleOutput {
            let inputs = ready_inputs(self.q, self.t);
            self.step(inputs, targets)
        }
    }

    /// A target stamped at control time `t` on the robot's clock.
    fn moved_target(dq0: f64, t: f64) -> Target {
        let mut q = HOME_JOINTS;
        q[0] += dq0;
        joint_target(q, "test", t + ROBOT_CLOCK_OFFSET_S)
    }

    #[test]
    fn first_command_holds_the_measured_joints_then_tracks_targets() {
        let mut rig = Rig::new();
        let out = rig.step_ready(&[]);
        assert_eq!(out.command_rad, Some(HOME_JOINTS));
        // Holding: nothing more is sent.
        assert_eq!(rig.step_ready(&[]).command_rad, None);
        for _ in 0..150 {
            rig.step_ready(&[moved_target(0.2, rig.t)]);
        }
        assert!(
            (rig.q[0] - (HOME_JOINTS[0] + 0.2)).abs() < 1e-6,
            "{:?}",
            rig.q
        );
    }

    /// Robot-side conditions (the robot does not execute what it is sent): streaming stops at
    /// once. Bridge-side faults brake first (`stale_joint_states_brake_then_stop_streaming`).
    #[test]
    fn each_not_ready_condition_stops_streaming() {
        type Spoil = Box<dyn Fn(&mut RobotInputs)>;
        let cases: Vec<(&str, Spoil)> = vec![
            ("program", Box::new(|i| i.program_running = Some(false))),
            (
                "safety",
                Box::new(|i| i.safety_mode = Some(SafetyMode::PROTECTIVE_STOP)),
            ),
            ("mode", Box::new(|i| i.robot_mode = Some(RobotMode::IDLE))),
            ("scaling", Box::new(|i| i.speed_scaling = Some(50.0))),
            ("none", Box::new(|i| i.joints = None)),
        ];
        for (name, spoil) in cases {
            let mut rig = Rig::new();
            for _ in 0..20 {
                rig.step_ready(&[moved_target(0.3, rig.t)]);
            }
            let before = rig.commands;
            let mut inputs = ready_inputs(rig.q, rig.t);
            spoil(&mut inputs);
            let out = rig.step(inputs, &[moved_target(0.3, rig.t)]);
            assert_eq!(out.command_rad, None, "{name}");
            assert!(out.ready.is_err(), "{name}");
            assert_eq!(rig.commands, before, "{name}");
            assert!(
                out.events
                    .iter()
                    .any(|e| e.rule == RULE_NOT_READY && e.action == SafetyEvent::STOPPED),
                "{name}: {:?}",
                out.events
            );
            // Back to normal: restart from the measured joints at rest, no jump.
            let q_stopped = rig.q;
            let out = rig.step_ready(&[]);
            assert_eq!(out.command_rad, Some(q_stopped), "{name}");
        }
    }

    #[test]
    fn target_stream_dying_stops_then_stops_streaming() {
        let mut rig = Rig::new();
        for _ in 0..40 {
            rig.step_ready(&[moved_target(1.0, rig.t)]);
        }
        // No more targets: the watchdog (0.1 s) brakes, then holds and streaming ends.
        let mut last_sent = 0;
        let mut stopped = false;
        for cycle in 0..200 {
            let out = rig.step_ready(&[]);
            stopped |= out.events.iter().any(|e| e.rule == "watchdog");
            if out.command_rad.is_some() {
                last_sent = cycle;
            }
        }
        assert!(stopped);
        assert!(last_sent < 100, "still streaming at cycle {last_sent}");
        assert!(rig.q[0] < HOME_JOINTS[0] + 1.0, "reached the target anyway");
    }

    #[test]
    fn limits_hold_and_nan_is_refused() {
        let mut rig = Rig::new();
        rig.step_ready(&[]);
        let mut q = HOME_JOINTS;
        q[2] = 4.0; // elbow limit is pi
        let out = rig.step_ready(&[joint_target(q, "test", rig.t + ROBOT_CLOCK_OFFSET_S)]);
        assert!(
            out.events.iter().any(|e| e.rule == "out_of_limit"),
            "{out:?}"
        );
        let mut q = HOME_JOINTS;
        q[1] = f64::NAN;
        let out = rig.step_ready(&[joint_target(q, "test", rig.t + ROBOT_CLOCK_OFFSET_S)]);
        assert!(out.events.iter().any(|e| e.rule == "non_finite"), "{out:?}");
        assert_eq!(rig.control.counters().targets_rejected, 2);
        assert_eq!(rig.q, HOME_JOINTS);
    }

    /// Joint states go stale while the base turns fast: the bridge keeps sending the motion
    /// layer's fault stop (jerk-limited, fault-stop limits) until the arm is at rest, instead
    /// of freezing the forward controller on a moving setpoint; then it stops streaming.
    #[test]
    fn stale_joint_states_brake_then_stop_streaming() {
        let mut rig = Rig::new();
        for _ in 0..100 {
            rig.step_ready(&[moved_target(2.0, rig.t)]);
        }
        let v0 = rig
            .control
            .motion
            .as_ref()
            .unwrap()
            .commanded()
            .velocity_rad_s[0];
        assert!(v0 > 1.0, "the base was moving: {v0} rad/s");
        let mut stale = ready_inputs(rig.q, rig.t);
        let (fault_s, q_fault) = (rig.t, rig.q);
        let mut commands = Vec::new();
        let mut stopped_events = 0;
        for _ in 0..(2.0 * RATE_HZ) as usize {
            // The joint states stopped arriving at `fault_s`; targets keep coming.
            if let Some(j) = stale.joints.as_mut() {
                j.received_s = fault_s - 0.06;
            }
            let out = rig.step(stale, &[moved_target(2.0, rig.t)]);
            assert!(matches!(out.ready, Err(NotReady::JointStatesStale { .. })));
            stopped_events += out
                .events
                .iter()
                .filter(|e| e.rule == RULE_NOT_READY && e.action == SafetyEvent::STOPPED)
                .count();
            match out.command_rad {
                Some(q) => commands.push(q),
                None => break,
            }
        }
        assert_eq!(stopped_events, 1);
        let rest = *commands.last().expect("the bridge braked");
        // At rest: the last step is below 0.01 rad/s; from ~2 rad/s with 20 rad/s^2, 400
        // rad/s^3 the stop takes ~0.15 s and ~0.16 rad.
        let last_step = (rest[0] - commands[commands.len() - 2][0]).abs();
        assert!(
            last_step * RATE_HZ < 0.01,
            "still moving at {} rad/s",
            last_step * RATE_HZ
        );
        let took_s = commands.len() as f64 / RATE_HZ;
        assert!(took_s < 0.35, "braking took {took_s} s");
        assert!(rest[0] > q_fault[0], "no braking travel: {rest:?}");
        assert!(
            rest[0] - q_fault[0] < 0.4,
            "{} rad of braking",
            rest[0] - q_fault[0]
        );
        for w in commands.windows(2) {
            assert!(
                w[1][0] >= w[0][0] - 1e-12,
                "the base reversed while braking"
            );
        }
        // Then nothing is sent until the joint states are back, and it restarts from them.
        let out = rig.step(stale, &[]);
        assert_eq!(out.command_rad, None);
        let out = rig.step_ready(&[]);
        assert_eq!(out.command_rad, Some(rig.q));
    }

    #[test]
    fn tracking_error_brakes_then_rearms_after_a_delay() {
        let mut rig = Rig::new();
        for _ in 0..20 {
            rig.step_ready(&[moved_target(0.3, rig.t)]);
        }
        // Someone pushes the arm 0.5 rad, and holds it there.
        let pushed = |rig: &Rig| {
            let mut q = rig.q;
            q[3] += 0.5;
            ready_inputs(q, rig.t)
        };
        let out = rig.step(pushed(&rig), &[moved_target(0.3, rig.t)]);
        assert!(matches!(
            out.ready,
            Err(NotReady::TrackingError {
                joint: "wrist_1_joint",
                ..
            })
        ));
        // The bridge brakes along the commanded trajectory, then stops and waits.
        let mut braking_cycles = 0;
        let out = loop {
            let out = rig.step(pushed(&rig), &[]);
            if !matches!(out.ready, Err(NotReady::TrackingError { .. })) {
                break out;
            }
            braking_cycles += 1;
            assert!(braking_cycles < 100, "never came to rest");
        };
        assert!(
            matches!(out.ready, Err(NotReady::Rearming { .. })),
            "{:?}",
            out.ready
        );
        for _ in 0..(TRACKING_ERROR_REARM_S * RATE_HZ) as usize {
            rig.step_ready(&[]);
        }
        assert!(rig.step_ready(&[]).ready.is_ok());
    }

    #[test]
    fn targets_while_not_ready_are_refused_with_one_event_per_second() {
        let mut rig = Rig::new();
        let mut refusals = 0;
        for _ in 0..(2.0 * RATE_HZ) as usize {
            let mut inputs = ready_inputs(rig.q, rig.t);
            inputs.program_running = Some(false);
            let out = rig.step(inputs, &[moved_target(0.1, rig.t)]);
            refusals += out
                .events
                .iter()
                .filter(|e| e.message.contains("refused"))
                .count();
        }
        assert_eq!(rig.commands, 0);
        assert_eq!(refusals, 2);
    }

    #[test]
    fn a_burst_of_stale_targets_does_not_move_the_arm_or_plan() {
        let mut rig = Rig::new();
        rig.step_ready(&[]);
        // 1,000 targets stamped 1 s ago (a backlog after a network stall), all in one cycle.
        let burst: Vec<Target> = (0..1000)
            .map(|i| moved_target(0.5, rig.t - 1.0 - f64::from(i) * 1e-3))
            .collect();
        let plans = |rig: &Rig| {
            rig.control
                .motion
                .as_ref()
                .map_or(0, MotionController::planner_calculations)
        };
        let before = plans(&rig);
        let out = rig.step_ready(&burst);
        assert_eq!(plans(&rig), before, "a stale target was planned");
        let stale: Vec<_> = out
            .events
            .iter()
            .filter(|e| e.rule == RULE_STALE_TARGET)
            .collect();
        assert_eq!(stale.len(), 1, "{:?}", out.events);
        assert!(
            stale[0].message.starts_with("1000 target(s)"),
            "{}",
            stale[0].message
        );
        for _ in 0..50 {
            rig.step_ready(&burst[..10]);
        }
        assert_eq!(rig.q, HOME_JOINTS, "the arm moved");
        let c = rig.control.counters();
        assert_eq!((c.targets_accepted, c.targets_stale), (0, 1500));
        // The stale stream never fed the watchdog: nothing to stop, the arm holds.
        assert_eq!(rig.step_ready(&[]).motion_state, Some(MotionState::Holding));
    }

    #[test]
    fn only_the_newest_target_is_planned_and_a_stop_wins() {
        let mut rig = Rig::new();
        rig.step_ready(&[]);
        let before = rig.control.motion.as_ref().unwrap().planner_calculations();
        let batch: Vec<Target> = (1..=100)
            .map(|i| moved_target(0.001 * f64::from(i), rig.t))
            .collect();
        rig.step_ready(&batch);
        let motion = rig.control.motion.as_ref().unwrap();
        assert!(
            motion.planner_calculations() - before <= 2,
            "{} plans for one cycle",
            motion.planner_calculations() - before
        );
        assert_eq!(rig.control.counters().targets_superseded, 99);
        for _ in 0..60 {
            rig.step_ready(&[moved_target(1.0, rig.t)]);
        }
        // A STOP in the middle of a batch of fresh targets wins.
        let mut stop = joint_target(HOME_JOINTS, "test", 0.0);
        stop.mode = Target::MODE_STOP;
        let batch = [moved_target(0.3, rig.t), stop, moved_target(0.3, rig.t)];
        let out = rig.step_ready(&batch);
        assert_eq!(out.motion_state, Some(MotionState::Stopping), "{out:?}");
    }

    #[test]
    fn speed_scaling_slows_the_motion() {
        let travel = |scaling: f64| {
            let mut rig = Rig::new();
            for _ in 0..60 {
                let mut inputs = ready_inputs(rig.q, rig.t);
                inputs.speed_scaling = Some(scaling);
                rig.step(inputs, &[moved_target(1.0, rig.t)]);
            }
            rig.q[0] - HOME_JOINTS[0]
        };
        let full = travel(1.0);
        let half = travel(0.5);
        assert!(half < 0.65 * full && half > 0.0, "full {full}, half {half}");
        assert_eq!(travel(0.0), 0.0);
    }
}
