//! [`Control`]: the bridge's control cycle without any I/O. Robot state and bus targets in, one
//! joint command (or none) out, at the controller rate, with the clock injected.
//!
//! It runs the same [`MotionController`] as the simulator, and adds what only the real robot
//! needs: streaming is allowed only while the robot reports that it executes our commands
//! (robot mode RUNNING, safety mode NORMAL, the external control program running), joint states
//! are fresh, the speed scaling is known, and the measured joints follow the commands. Whenever
//! one of these fails the bridge stops streaming at once (the UR driver's forward position
//! controller keeps the last command: the arm holds) and forgets the motion state; when all hold
//! again it restarts from the measured joints, at rest, and waits for fresh targets.

use fiveshot_motion::{
    MotionConfig, MotionController, MotionState, SafetyViolation, decode_target,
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
    gripper_opening_m: f64,
    counters: ControlCounters,
}

impl Control {
    pub fn new(desc: RobotDescription, cfg: ControlConfig) -> Self {
        let gripper_opening_m = desc.gripper.stroke_m;
        Self {
            desc,
            cfg,
            motion: None,
            last_reason: None,
            last_command: None,
            rearm_until_s: f64::NEG_INFINITY,
            last_refusal_event_s: f64::NEG_INFINITY,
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

    /// One cycle at control time `now_s` with the targets received since the last one.
    pub fn cycle(&mut self, now_s: f64, inputs: &RobotInputs, targets: &[Target]) -> CycleOutput {
        self.counters.cycles += 1;
        let mut events = Vec::new();
        let measured = match self.check_ready(now_s, inputs) {
            Ok(measured) => measured,
            Err(reason) => return self.not_ready(now_s, reason, targets, events),
        };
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
        for target in targets {
            if apply_target(motion, target, now_s, &mut events, self.cfg.epoch_s) {
                self.counters.targets_accepted += 1;
            } else {
                self.counters.targets_rejected += 1;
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

    fn not_ready(
        &mut self,
        now_s: f64,
        reason: NotReady,
        targets: &[Target],
        mut events: Vec<SafetyEvent>,
    ) -> CycleOutput {
        let was_streaming = self.motion.is_some();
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
        if !targets.is_empty() {
            self.counters.targets_rejected += targets.len() as u64;
            if now_s - self.last_refusal_event_s >= REFUSAL_EVENT_PERIOD_S {
                self.last_refusal_event_s = now_s;
                let mut event = reason.event(self.stamp(now_s), SafetyEvent::REJECTED);
                event.message = format!("{} target(s) refused: {}", targets.len(), event.message);
                events.push(event);
            }
        }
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

/// Hands one bus target to the motion layer, as the simulator does; `false` if refused.
fn apply_target(
    motion: &mut MotionController,
    msg: &Target,
    now_s: f64,
    events: &mut Vec<SafetyEvent>,
    epoch_s: f64,
) -> bool {
    let decoded = match decode_target(msg) {
        Ok(decoded) => decoded,
        Err(e) => {
            events.push(SafetyEvent {
                header: Header::at_secs(epoch_s + now_s, "base_link"),
                rule: e.rule().into(),
                message: format!("target from {:?}: {e}", msg.source),
                action: SafetyEvent::REJECTED,
                value: f64::NAN,
                limit: f64::NAN,
                ..SafetyEvent::default()
            });
            return false;
        }
    };
    // Motion-layer refusals come back as motion events.
    let result: Result<(), SafetyViolation> = match (decoded.command, decoded.gripper_opening_m) {
        (Some(command), gripper) => motion.set_target(command, gripper, now_s),
        (None, Some(opening_m)) => motion.set_gripper(opening_m, now_s),
        (None, None) => Ok(()),
    };
    if let Err(v) = &result {
        tracing::debug!("target from {:?} rejected: {v}", msg.source);
    }
    result.is_ok()
}

/// A joint target message, as teleop and policies send them.
pub fn joint_target(q: Joints, source: &str) -> Target {
    Target {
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
    use fiveshot_robot::{HOME_JOINTS, RobotModel};

    const RATE_HZ: f64 = 125.0;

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

    fn moved_target(dq0: f64) -> Target {
        let mut q = HOME_JOINTS;
        q[0] += dq0;
        joint_target(q, "test")
    }

    #[test]
    fn first_command_holds_the_measured_joints_then_tracks_targets() {
        let mut rig = Rig::new();
        let out = rig.step_ready(&[]);
        assert_eq!(out.command_rad, Some(HOME_JOINTS));
        // Holding: nothing more is sent.
        assert_eq!(rig.step_ready(&[]).command_rad, None);
        for _ in 0..150 {
            rig.step_ready(&[moved_target(0.2)]);
        }
        assert!(
            (rig.q[0] - (HOME_JOINTS[0] + 0.2)).abs() < 1e-6,
            "{:?}",
            rig.q
        );
    }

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
            (
                "stale",
                Box::new(|i| {
                    if let Some(j) = i.joints.as_mut() {
                        j.received_s -= 0.2;
                    }
                }),
            ),
            ("scaling", Box::new(|i| i.speed_scaling = Some(50.0))),
            ("none", Box::new(|i| i.joints = None)),
        ];
        for (name, spoil) in cases {
            let mut rig = Rig::new();
            for _ in 0..20 {
                rig.step_ready(&[moved_target(0.3)]);
            }
            let before = rig.commands;
            let mut inputs = ready_inputs(rig.q, rig.t);
            spoil(&mut inputs);
            let out = rig.step(inputs, &[moved_target(0.3)]);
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
            rig.step_ready(&[moved_target(1.0)]);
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
        let out = rig.step_ready(&[joint_target(q, "test")]);
        assert!(
            out.events.iter().any(|e| e.rule == "out_of_limit"),
            "{out:?}"
        );
        let mut q = HOME_JOINTS;
        q[1] = f64::NAN;
        let out = rig.step_ready(&[joint_target(q, "test")]);
        assert!(out.events.iter().any(|e| e.rule == "non_finite"), "{out:?}");
        assert_eq!(rig.control.counters().targets_rejected, 2);
        assert_eq!(rig.q, HOME_JOINTS);
    }

    #[test]
    fn tracking_error_stops_and_rearms_after_a_delay() {
        let mut rig = Rig::new();
        for _ in 0..20 {
            rig.step_ready(&[moved_target(0.3)]);
        }
        // Someone pushes the arm 0.5 rad.
        rig.q[3] += 0.5;
        let out = rig.step_ready(&[moved_target(0.3)]);
        assert!(matches!(
            out.ready,
            Err(NotReady::TrackingError {
                joint: "wrist_1_joint",
                ..
            })
        ));
        let out = rig.step_ready(&[]);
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
            let out = rig.step(inputs, &[moved_target(0.1)]);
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
    fn speed_scaling_slows_the_motion() {
        let travel = |scaling: f64| {
            let mut rig = Rig::new();
            for _ in 0..60 {
                let mut inputs = ready_inputs(rig.q, rig.t);
                inputs.speed_scaling = Some(scaling);
                rig.step(inputs, &[moved_target(1.0)]);
            }
            rig.q[0] - HOME_JOINTS[0]
        };
        let full = travel(1.0);
        let half = travel(0.5);
        assert!(half < 0.65 * full && half > 0.0, "full {full}, half {half}");
        assert_eq!(travel(0.0), 0.0);
    }
}
