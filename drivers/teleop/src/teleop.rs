//! The teleop core: device events in, one target per tick and episode controls out. Pure (no
//! bus, no clock): the app calls [`Teleop::handle`] for each event, [`Teleop::set_measured`] with
//! the robot's TCP pose, and [`Teleop::target`] at the send rate.

use fiveshot_msgs::fiveshot_msgs::{EpisodeEvent, Target};
use fiveshot_msgs::geometry_msgs::{Pose, Twist, Vector3 as MsgVector3};
use fiveshot_msgs::std_msgs::Header;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::input::{EpisodeCommand, GripperCommand, InputEvent};

/// Speeds, gains and rates of teleoperation.
#[derive(Clone, Debug, PartialEq)]
pub struct TeleopConfig {
    /// Target send rate, Hz (30-100; the driver's watchdog is 100 ms).
    pub rate_hz: f64,
    /// Translation speed levels, m/s; `Speed(+-1)` moves between them.
    pub speed_levels_m_s: Vec<f64>,
    /// Starting level (index into `speed_levels_m_s`).
    pub start_level: usize,
    /// Rotation speed per translation speed, rad/s per m/s (0.05 m/s -> 0.2 rad/s).
    pub rad_per_m: f64,
    /// Time one keyboard step stands for, s (a step at 0.05 m/s moves 5 mm).
    pub step_s: f64,
    /// Farthest the pose target may lead the measured TCP, m (so holding a key against a limit
    /// does not wind the target up far beyond it).
    pub max_lead_m: f64,
    /// Gripper stroke, m.
    pub stroke_m: f64,
    /// `Target.source`.
    pub source: String,
}

impl Default for TeleopConfig {
    fn default() -> Self {
        Self {
            rate_hz: 50.0,
            speed_levels_m_s: vec![0.01, 0.025, 0.05, 0.1, 0.2],
            start_level: 2,
            rad_per_m: 4.0,
            step_s: 0.1,
            max_lead_m: 0.05,
            stroke_m: 0.085,
            source: "teleop".into(),
        }
    }
}

/// What the arm is being asked to do.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Motion {
    /// Stop and hold (no deadman, no input, or `Stop`).
    Hold,
    /// Follow a velocity (gamepad, SpaceMouse).
    Twist {
        linear: Vector3<f64>,
        angular: Vector3<f64>,
    },
    /// Go to a pose (keyboard steps).
    Pose(Isometry3<f64>),
}

/// Episode bookkeeping as the operator sees it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeStatus {
    /// Index of the episode being (or next to be) recorded.
    pub index: u32,
    /// Recording since this time (the app's clock), if recording.
    pub recording_since_s: Option<f64>,
    /// Episodes ended (success or failure) this session.
    pub completed: u32,
}

/// The teleop state machine.
#[derive(Clone, Debug)]
pub struct Teleop {
    config: TeleopConfig,
    level: usize,
    needs_deadman: bool,
    deadman: bool,
    motion: Motion,
    measured: Option<Isometry3<f64>>,
    opening_m: f64,
    episode: EpisodeStatus,
    pending: Vec<(u8, u32)>,
    quit: bool,
}

impl Teleop {
    pub fn new(config: TeleopConfig, needs_deadman: bool) -> Self {
        Self {
            level: config
                .start_level
                .min(config.speed_levels_m_s.len().saturating_sub(1)),
            opening_m: config.stroke_m,
            config,
            needs_deadman,
            deadman: false,
            motion: Motion::Hold,
            measured: None,
            episode: EpisodeStatus::default(),
            pending: Vec::new(),
            quit: false,
        }
    }

    pub fn config(&self) -> &TeleopConfig {
        &self.config
    }

    /// Current translation speed, m/s.
    pub fn speed_m_s(&self) -> f64 {
        self.config
            .speed_levels_m_s
            .get(self.level)
            .copied()
            .unwrap_or(0.05)
    }

    pub fn motion(&self) -> Motion {
        self.motion
    }

    pub fn gripper_opening_m(&self) -> f64 {
        self.opening_m
    }

    pub fn episode(&self) -> &EpisodeStatus {
        &self.episode
    }

    pub fn deadman_held(&self) -> bool {
        !self.needs_deadman || self.deadman
    }

    /// Whether the operator asked to quit.
    pub fn quit_requested(&self) -> bool {
        self.quit
    }

    /// The robot's measured TCP pose (`tcp_pose`).
    pub fn set_measured(&mut self, base_from_tcp: Isometry3<f64>) {
        self.measured = Some(base_from_tcp);
    }

    /// Forget the pose target (after a scene reset the arm is elsewhere).
    pub fn reset_motion(&mut self) {
        self.motion = Motion::Hold;
    }

    /// Applies one device event at time `now_s`.
    pub fn handle(&mut self, event: InputEvent, now_s: f64) {
        match event {
            InputEvent::Twist { linear, angular } => {
                let clamp = |v: Vector3<f64>| v.map(|x| x.clamp(-1.0, 1.0));
                let (linear, angular) = (clamp(linear), clamp(angular));
                self.motion = if linear.norm() == 0.0 && angular.norm() == 0.0 {
                    Motion::Hold
                } else {
                    let v = self.speed_m_s();
                    Motion::Twist {
                        linear: linear * v,
                        angular: angular * v * self.config.rad_per_m,
                    }
                };
            }
            InputEvent::Nudge { linear, angular } => {
                let base = match self.motion {
                    Motion::Pose(p) => Some(p),
                    _ => self.measured,
                };
                // No pose known yet: nothing to step from.
                let Some(base) = base else { return };
                let d = self.speed_m_s() * self.config.step_s;
                let mut translation = base.translation.vector + linear * d;
                if let Some(m) = self.measured {
                    let lead = translation - m.translation.vector;
                    if lead.norm() > self.config.max_lead_m {
                        translation =
                            m.translation.vector + lead.normalize() * self.config.max_lead_m;
                    }
                }
                let turn = UnitQuaternion::from_scaled_axis(angular * d * self.config.rad_per_m);
                self.motion = Motion::Pose(Isometry3::from_parts(
                    Translation3::from(translation),
                    turn * base.rotation,
                ));
            }
            InputEvent::Deadman(held) => {
                self.deadman = held;
                if !held {
                    self.motion = Motion::Hold;
                }
            }
            InputEvent::Gripper(command) => {
                self.opening_m = match command {
                    GripperCommand::Open => self.config.stroke_m,
                    GripperCommand::Close => 0.0,
                    GripperCommand::Toggle => {
                        if self.opening_m > self.config.stroke_m / 2.0 {
                            0.0
                        } else {
                            self.config.stroke_m
                        }
                    }
                    GripperCommand::Set(w) if w.is_finite() => w.clamp(0.0, self.config.stroke_m),
                    GripperCommand::Set(_) => self.opening_m,
                }
            }
            InputEvent::Speed(steps) => {
                let top = self.config.speed_levels_m_s.len().saturating_sub(1) as i64;
                self.level = (self.level as i64 + i64::from(steps)).clamp(0, top) as usize;
            }
            InputEvent::Stop => self.motion = Motion::Hold,
            InputEvent::Episode(command) => self.episode_command(command, now_s),
        }
    }

    fn episode_command(&mut self, command: EpisodeCommand, now_s: f64) {
        let e = &mut self.episode;
        match command {
            EpisodeCommand::Start if e.recording_since_s.is_none() => {
                e.recording_since_s = Some(now_s);
                self.pending.push((EpisodeEvent::START, e.index));
            }
            EpisodeCommand::EndSuccess | EpisodeCommand::EndFailure
                if e.recording_since_s.is_some() =>
            {
                let kind = if command == EpisodeCommand::EndSuccess {
                    EpisodeEvent::END_SUCCESS
                } else {
                    EpisodeEvent::END_FAILURE
                };
                self.pending.push((kind, e.index));
                e.recording_since_s = None;
                e.index += 1;
                e.completed += 1;
            }
            EpisodeCommand::Discard => {
                if e.recording_since_s.take().is_some() {
                    // The episode in progress goes; the same index is recorded again.
                    self.pending.push((EpisodeEvent::DISCARD, e.index));
                } else if e.index > 0 {
                    // The last saved episode goes; record it again.
                    e.index -= 1;
                    e.completed = e.completed.saturating_sub(1);
                    self.pending.push((EpisodeEvent::DISCARD, e.index));
                }
            }
            EpisodeCommand::NextTask => {
                if e.recording_since_s.take().is_some() {
                    self.pending.push((EpisodeEvent::DISCARD, e.index));
                }
                self.pending.push((EpisodeEvent::NEXT_TASK, e.index));
            }
            EpisodeCommand::Quit => {
                if e.recording_since_s.take().is_some() {
                    self.pending.push((EpisodeEvent::END_FAILURE, e.index));
                    e.index += 1;
                }
                self.pending.push((EpisodeEvent::QUIT, e.index));
                self.quit = true;
                self.motion = Motion::Hold;
            }
            // Start while recording, End while idle: nothing to do.
            _ => {}
        }
    }

    /// Episode events (kind, episode index) since the last call, in order.
    pub fn take_episode_events(&mut self) -> Vec<(u8, u32)> {
        std::mem::take(&mut self.pending)
    }

    /// The target to send now, stamped `stamp_s`.
    pub fn target(&self, stamp_s: f64) -> Target {
        let motion = if self.deadman_held() {
            self.motion
        } else {
            Motion::Hold
        };
        let mut target = Target {
            header: Header::at_secs(stamp_s, "base_link"),
            has_gripper: true,
            gripper_opening_m: self.opening_m,
            source: self.config.source.clone(),
            ..Target::default()
        };
        match motion {
            Motion::Hold => target.mode = Target::MODE_STOP,
            Motion::Twist { linear, angular } => {
                target.mode = Target::MODE_TCP_TWIST;
                let v = |v: Vector3<f64>| MsgVector3 {
                    x: v.x,
                    y: v.y,
                    z: v.z,
                };
                target.tcp_twist = Twist {
                    linear: v(linear),
                    angular: v(angular),
                };
            }
            Motion::Pose(pose) => {
                target.mode = Target::MODE_TCP_POSE;
                target.tcp_pose = Pose::from_isometry(&pose);
            }
        }
        target
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn home() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.3, 0.1, 0.2),
            fiveshot_tasks::down_rotation(0.0),
        )
    }

    #[test]
    fn steps_move_the_pose_target_from_the_measured_pose() {
        let mut t = Teleop::new(TeleopConfig::default(), false);
        // No measured pose yet: a step has nothing to start from.
        t.handle(
            InputEvent::Nudge {
                linear: Vector3::x(),
                angular: Vector3::zeros(),
            },
            0.0,
        );
        assert_eq!(t.target(0.0).mode, Target::MODE_STOP);
        t.set_measured(home());
        for _ in 0..3 {
            t.handle(
                InputEvent::Nudge {
                    linear: Vector3::x(),
                    angular: Vector3::zeros(),
                },
                0.0,
            );
        }
        let target = t.target(1.0);
        assert_eq!(target.mode, Target::MODE_TCP_POSE);
        // Three steps of 0.05 m/s x 0.1 s.
        assert!((target.tcp_pose.position.x - 0.315).abs() < 1e-12);
        assert!((target.tcp_pose.position.y - 0.1).abs() < 1e-12);
        assert_eq!(target.header.stamp.sec, 1);
        // The target never leads the measured pose by more than 5 cm.
        for _ in 0..100 {
            t.handle(
                InputEvent::Nudge {
                    linear: Vector3::x(),
                    angular: Vector3::zeros(),
                },
                0.0,
            );
        }
        assert!((t.target(1.0).tcp_pose.position.x - 0.35).abs() < 1e-9);
        t.handle(InputEvent::Stop, 0.0);
        assert_eq!(t.target(1.0).mode, Target::MODE_STOP);
    }

    #[test]
    fn twists_need_the_deadman_where_the_device_has_one() {
        let mut t = Teleop::new(TeleopConfig::default(), true);
        let twist = InputEvent::Twist {
            linear: Vector3::new(0.0, 2.0, 0.0),
            angular: Vector3::new(0.0, 0.0, -0.5),
        };
        t.handle(twist, 0.0);
        assert_eq!(t.target(0.0).mode, Target::MODE_STOP, "no deadman yet");
        t.handle(InputEvent::Deadman(true), 0.0);
        t.handle(twist, 0.0);
        let target = t.target(0.0);
        assert_eq!(target.mode, Target::MODE_TCP_TWIST);
        // Clamped to full deflection at the 0.05 m/s level; 4 rad/m.
        assert!((target.tcp_twist.linear.y - 0.05).abs() < 1e-12);
        assert!((target.tcp_twist.angular.z + 0.1).abs() < 1e-12);
        t.handle(InputEvent::Speed(1), 0.0);
        t.handle(twist, 0.0);
        assert!((t.target(0.0).tcp_twist.linear.y - 0.1).abs() < 1e-12);
        t.handle(InputEvent::Deadman(false), 0.0);
        assert_eq!(t.target(0.0).mode, Target::MODE_STOP, "released: hold");
        t.handle(InputEvent::Deadman(true), 0.0);
        assert_eq!(
            t.target(0.0).mode,
            Target::MODE_STOP,
            "pressing again does not resume an old twist"
        );
    }

    #[test]
    fn gripper_and_speed_commands() {
        let mut t = Teleop::new(TeleopConfig::default(), false);
        assert_eq!(t.target(0.0).gripper_opening_m, 0.085);
        t.handle(InputEvent::Gripper(GripperCommand::Toggle), 0.0);
        assert_eq!(t.target(0.0).gripper_opening_m, 0.0);
        t.handle(InputEvent::Gripper(GripperCommand::Set(0.5)), 0.0);
        assert_eq!(t.gripper_opening_m(), 0.085);
        t.handle(InputEvent::Gripper(GripperCommand::Set(f64::NAN)), 0.0);
        assert_eq!(t.gripper_opening_m(), 0.085);
        for _ in 0..10 {
            t.handle(InputEvent::Speed(-1), 0.0);
        }
        assert_eq!(t.speed_m_s(), 0.01);
        for _ in 0..10 {
            t.handle(InputEvent::Speed(1), 0.0);
        }
        assert_eq!(t.speed_m_s(), 0.2);
    }

    #[test]
    fn episode_controls_follow_the_recording_state() {
        let mut t = Teleop::new(TeleopConfig::default(), false);
        let ev = |t: &mut Teleop, c| {
            t.handle(InputEvent::Episode(c), 1.0);
            t.take_episode_events()
        };
        assert_eq!(
            ev(&mut t, EpisodeCommand::EndSuccess),
            vec![],
            "not recording"
        );
        assert_eq!(
            ev(&mut t, EpisodeCommand::Start),
            vec![(EpisodeEvent::START, 0)]
        );
        assert_eq!(
            ev(&mut t, EpisodeCommand::Start),
            vec![],
            "already recording"
        );
        assert_eq!(t.episode().recording_since_s, Some(1.0));
        assert_eq!(
            ev(&mut t, EpisodeCommand::EndSuccess),
            vec![(EpisodeEvent::END_SUCCESS, 0)]
        );
        // Discard the saved episode 0: it is recorded again under the same index.
        assert_eq!(
            ev(&mut t, EpisodeCommand::Discard),
            vec![(EpisodeEvent::DISCARD, 0)]
        );
        assert_eq!(
            ev(&mut t, EpisodeCommand::Start),
            vec![(EpisodeEvent::START, 0)]
        );
        assert_eq!(
            ev(&mut t, EpisodeCommand::EndFailure),
            vec![(EpisodeEvent::END_FAILURE, 0)]
        );
        assert_eq!(
            ev(&mut t, EpisodeCommand::Start),
            vec![(EpisodeEvent::START, 1)]
        );
        assert_eq!(
            ev(&mut t, EpisodeCommand::NextTask),
            vec![(EpisodeEvent::DISCARD, 1), (EpisodeEvent::NEXT_TASK, 1)]
        );
        assert_eq!(
            ev(&mut t, EpisodeCommand::Quit),
            vec![(EpisodeEvent::QUIT, 1)]
        );
        assert!(t.quit_requested());
    }
}
