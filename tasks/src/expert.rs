//! Scripted experts: solve a task from the simulator's ground truth with Cartesian waypoints
//! (approach, grasp, lift, transport, place / push / press), streamed as TCP pose targets
//! through the same `target` interface a teleoperator's device uses.
//!
//! The expert is a pure state machine: [`Expert::step`] takes the latest observation (measured
//! TCP, gripper, object states, simulation time) and returns the pose and gripper command to
//! send now. Whoever runs it (the bus device, the lockstep runner in the simulator crate) decides
//! how the command travels; [`ExpertCommand::to_target`] makes the bus message.

use std::collections::VecDeque;
use std::f64::consts::{FRAC_PI_2, PI};

use fiveshot_msgs::fiveshot_msgs::Target;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::scene::{ObjectKind, WorldState};
use crate::spec::{ExpertSpec, Task};

/// Rate at which experts send targets, Hz (teleop devices use 30-100 Hz).
pub const EXPERT_RATE_HZ: f64 = 50.0;
/// Largest opening of the gripper, m.
const STROKE_M: f64 = 0.085;
/// Distance from the TCP (pad centres) down to the pads' lower edge, m.
const PAD_BELOW_TCP_M: f64 = 0.0185;
/// Half the pads' extent along the fingers' closing direction's normal (tool x), m.
const PAD_HALF_WIDTH_M: f64 = 0.011;
/// Lowest TCP height for grasps and pushes: the pads clear the table by 6 mm.
const LOW_TCP_Z_M: f64 = PAD_BELOW_TCP_M + 0.006;
/// How far past the measured pose a segment may end before the expert moves on anyway, m.
const ARRIVE_TOL_M: f64 = 0.004;
/// How long a finished segment waits for the arm to arrive, s.
const ARRIVE_TIMEOUT_S: f64 = 1.5;

/// What the expert observes each step.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    pub time_s: f64,
    /// Measured `base_link_from_tcp`.
    pub tcp: Isometry3<f64>,
    pub gripper_opening_m: f64,
    pub world: &'a WorldState,
}

/// A pose target and gripper command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertCommand {
    pub tcp: Isometry3<f64>,
    pub gripper_opening_m: f64,
}

impl ExpertCommand {
    /// The bus message for this command (`MODE_TCP_POSE` with a gripper command).
    pub fn to_target(&self, stamp_s: f64, source: &str) -> Target {
        Target::tcp_pose(&self.tcp, self.gripper_opening_m, stamp_s, source)
    }
}

/// Where the expert is.
#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    /// Send this command.
    Run(ExpertCommand),
    /// The script is finished; hold this command.
    Done(ExpertCommand),
    /// The script cannot go on (an object it needs is missing).
    Failed(String),
}

/// Small per-episode variations so that five demonstrations are not identical.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Style {
    /// Transport speed, m/s.
    pub speed_m_s: f64,
    /// Height of approach waypoints above the object's top, m.
    pub approach_m: f64,
    /// Offset of grasp and place points in the table plane, m.
    pub grasp_offset_m: [f64; 2],
    /// Offset of the grasp height, m.
    pub grasp_dz_m: f64,
    /// Offset of the place point, m.
    pub place_offset_m: [f64; 2],
    /// Offset of the finger direction, rad.
    pub yaw_jitter_rad: f64,
    /// Pause after grasping, s.
    pub pause_s: f64,
}

impl Style {
    /// The variation for `seed` (the same seed always gives the same style).
    pub fn sample(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e8e7);
        let mut r = |lo: f64, hi: f64| rng.random_range(lo..hi);
        Self {
            speed_m_s: r(0.12, 0.2),
            approach_m: r(0.06, 0.1),
            grasp_offset_m: [r(-0.003, 0.003), r(-0.003, 0.003)],
            grasp_dz_m: r(-0.003, 0.004),
            place_offset_m: [r(-0.006, 0.006), r(-0.006, 0.006)],
            yaw_jitter_rad: r(-0.08, 0.08),
            pause_s: r(0.0, 0.2),
        }
    }

    /// No variation (tests, debugging).
    pub fn nominal() -> Self {
        Self {
            speed_m_s: 0.16,
            approach_m: 0.08,
            grasp_offset_m: [0.0; 2],
            grasp_dz_m: 0.0,
            place_offset_m: [0.0; 2],
            yaw_jitter_rad: 0.0,
            pause_s: 0.1,
        }
    }
}

/// A gripper-down pose: TCP position and the direction the fingers close along (yaw in the
/// table plane, rad; the gripper is symmetric, so `psi` and `psi + pi` grip alike).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Waypoint {
    p: Vector3<f64>,
    psi: f64,
}

impl Waypoint {
    fn pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.p), down_rotation(self.psi))
    }
}

/// `base_link_from_tcp` rotation with tool z pointing down and the fingers (tool y) closing
/// along `(cos psi, sin psi, 0)`.
pub fn down_rotation(psi: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), psi + FRAC_PI_2)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI)
}

/// The finger direction of a measured TCP rotation.
fn finger_yaw(rotation: &UnitQuaternion<f64>) -> f64 {
    let y = rotation * Vector3::y();
    y.y.atan2(y.x)
}

/// The angle equal to `target` modulo `period` closest to `current`.
fn nearest_equivalent(target: f64, current: f64, period: f64) -> f64 {
    target + ((current - target) / period).round() * period
}

#[derive(Clone, Debug, PartialEq)]
enum Segment {
    /// Move in a straight line to the waypoint at a speed, gripper unchanged.
    Move { to: Waypoint, speed_m_s: f64 },
    /// Hold the pose and drive the gripper to an opening, then wait for it to settle.
    Grip { opening_m: f64 },
    /// Hold for a while.
    Wait { s: f64 },
    /// Plan the rest from the world state as it is now (after the earlier segments ran).
    Plan(Phase),
    /// Push an object into a zone, steering from its measured position.
    Push { object: String, zone: String },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Start,
    Place,
    PushApproach,
}

/// The running state of the current segment.
#[derive(Clone, Debug, PartialEq)]
struct Active {
    segment: Segment,
    started_s: f64,
    from: Waypoint,
    duration_s: f64,
    last_opening_m: f64,
    settled_since_s: Option<f64>,
}

/// A scripted expert for one episode.
#[derive(Clone, Debug)]
pub struct Expert {
    task: Task,
    style: Style,
    queue: VecDeque<Segment>,
    active: Option<Active>,
    /// Last commanded waypoint and gripper opening (segments start from the command, not the
    /// measurement, so the stream is continuous).
    cmd: Option<Waypoint>,
    gripper_m: f64,
    /// Grasped object: the TCP height above its bottom at the grasp.
    grasp_above_bottom_m: f64,
    pushes: u32,
    done: bool,
    last_time_s: Option<f64>,
    /// Time since the previous step, s.
    dt_s: f64,
}

impl Expert {
    /// An expert for `task` with the variation of `seed` (mixed with the task id, so tasks
    /// sharing a seed vary differently).
    pub fn new(task: &Task, seed: u64) -> Self {
        Self::with_style(task, Style::sample(seed ^ task.id_hash().rotate_left(17)))
    }

    pub fn with_style(task: &Task, style: Style) -> Self {
        Self {
            task: task.clone(),
            style,
            queue: VecDeque::from([Segment::Plan(Phase::Start)]),
            active: None,
            cmd: None,
            gripper_m: STROKE_M,
            grasp_above_bottom_m: 0.0,
            pushes: 0,
            done: false,
            last_time_s: None,
            dt_s: 0.0,
        }
    }

    pub fn style(&self) -> &Style {
        &self.style
    }

    /// Advances the script by one observation and returns what to command now.
    pub fn step(&mut self, obs: &Observation<'_>) -> Step {
        if self.cmd.is_none() {
            // First step: start from where the arm is, holding the gripper as it is.
            self.cmd = Some(Waypoint {
                p: obs.tcp.translation.vector,
                psi: finger_yaw(&obs.tcp.rotation),
            });
            self.gripper_m = obs.gripper_opening_m;
        }
        self.dt_s = self
            .last_time_s
            .map_or(1.0 / EXPERT_RATE_HZ, |t| (obs.time_s - t).clamp(0.0, 0.1));
        self.last_time_s = Some(obs.time_s);
        // Run segments until one needs more time (at most a few per step: plans are instant).
        for _ in 0..8 {
            if self.active.is_none() {
                let Some(segment) = self.queue.pop_front() else {
                    self.done = true;
                    break;
                };
                if let Segment::Plan(phase) = segment {
                    if let Err(e) = self.plan(phase, obs) {
                        return Step::Failed(e);
                    }
                    continue;
                }
                self.active = Some(self.activate(segment, obs));
            }
            match self.advance(obs) {
                Ok(true) => self.active = None,
                Ok(false) => break,
                Err(e) => return Step::Failed(e),
            }
        }
        let command = self.command();
        if self.done {
            Step::Done(command)
        } else {
            Step::Run(command)
        }
    }

    fn command(&self) -> ExpertCommand {
        let wp = self.cmd.unwrap_or(Waypoint {
            p: Vector3::zeros(),
            psi: 0.0,
        });
        ExpertCommand {
            tcp: wp.pose(),
            gripper_opening_m: self.gripper_m,
        }
    }

    fn activate(&self, segment: Segment, obs: &Observation<'_>) -> Active {
        let from = self.cmd.unwrap_or(Waypoint {
            p: obs.tcp.translation.vector,
            psi: finger_yaw(&obs.tcp.rotation),
        });
        let duration_s = match &segment {
            Segment::Move { to, speed_m_s } => {
                let d = (to.p - from.p).norm();
                let turn = (to.psi - from.psi).abs();
                // Min-jerk peaks at 1.875x the mean speed.
                (1.875 * d / speed_m_s).max(turn / 1.2).max(0.3)
            }
            _ => 0.0,
        };
        Active {
            segment,
            started_s: obs.time_s,
            from,
            duration_s,
            last_opening_m: obs.gripper_opening_m,
            settled_since_s: None,
        }
    }

    /// Runs the active segment; `Ok(true)` when it is finished.
    fn advance(&mut self, obs: &Observation<'_>) -> Result<bool, String> {
        let Some(active) = self.active.as_mut() else {
            return Ok(true);
        };
        let t = obs.time_s - active.started_s;
        match active.segment.clone() {
            Segment::Move { to, .. } => {
                let tau = (t / active.duration_s).clamp(0.0, 1.0);
                let s = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau);
                let from = active.from;
                self.cmd = Some(Waypoint {
                    p: from.p + (to.p - from.p) * s,
                    psi: from.psi + (to.psi - from.psi) * s,
                });
                let arrived = (obs.tcp.translation.vector - to.p).norm() < ARRIVE_TOL_M;
                Ok(tau >= 1.0 && (arrived || t > active.duration_s + ARRIVE_TIMEOUT_S))
            }
            Segment::Grip { opening_m } => {
                self.gripper_m = opening_m;
                let moved = (obs.gripper_opening_m - active.last_opening_m).abs();
                active.last_opening_m = obs.gripper_opening_m;
                // Settled: the fingers stopped (at the command or on an object) for 0.15 s.
                if moved < 2e-5 {
                    let since = *active.settled_since_s.get_or_insert(obs.time_s);
                    Ok((t > 0.25 && obs.time_s - since > 0.15) || t > 1.5)
                } else {
                    active.settled_since_s = None;
                    Ok(t > 1.5)
                }
            }
            Segment::Wait { s } => Ok(t >= s),
            Segment::Plan(_) => Ok(true),
            Segment::Push { object, zone } => self.push_step(obs, &object, &zone),
        }
    }

    fn object(
        &self,
        obs: &Observation<'_>,
        name: &str,
    ) -> Result<(Vector3<f64>, f64, ObjectKind), String> {
        let state = obs
            .world
            .object(name)
            .ok_or_else(|| format!("the simulator reports no object {name:?}"))?;
        let kind = *self
            .task
            .kind_of(name)
            .ok_or_else(|| format!("task {} has no object {name:?}", self.task.id()))?;
        Ok((state.position(), state.yaw_rad(), kind))
    }

    fn moves(&mut self, speed: f64, waypoints: &[Waypoint]) {
        for wp in waypoints {
            self.queue.push_back(Segment::Move {
                to: *wp,
                speed_m_s: speed,
            });
        }
    }

    fn plan(&mut self, phase: Phase, obs: &Observation<'_>) -> Result<(), String> {
        let psi_now = self.cmd.map_or(0.0, |c| c.psi);
        let style = self.style;
        let v = style.speed_m_s;
        match (phase, self.task.file.expert.clone()) {
            (Phase::Start, ExpertSpec::PickPlace { object, .. })
            | (Phase::Start, ExpertSpec::PickLift { object, .. }) => {
                let (p, yaw, kind) = self.object(obs, &object)?;
                let width = kind.grasp_width_m().unwrap_or(0.04);
                // Grip across the narrow faces of a block; any direction for round objects.
                let psi = match kind {
                    ObjectKind::Block { size_m } => {
                        // Close along the narrow axis; a square block grips either way.
                        let across = if size_m[0] <= size_m[1] {
                            yaw
                        } else {
                            yaw + FRAC_PI_2
                        };
                        let square = (size_m[0] - size_m[1]).abs() < 1e-6;
                        nearest_equivalent(across, psi_now, if square { FRAC_PI_2 } else { PI })
                    }
                    _ => psi_now,
                } + style.yaw_jitter_rad;
                let psi = nearest_equivalent(psi, psi_now, PI);
                let bottom = p.z - kind.rest_height_m();
                let top = bottom + kind.height_m();
                let grasp_z = (p.z + style.grasp_dz_m)
                    .max(LOW_TCP_Z_M)
                    .min(top - 0.012)
                    .max(LOW_TCP_Z_M);
                self.grasp_above_bottom_m = grasp_z - bottom;
                let xy = Vector3::new(
                    p.x + style.grasp_offset_m[0],
                    p.y + style.grasp_offset_m[1],
                    0.0,
                );
                let above = Waypoint {
                    p: xy + Vector3::z() * (top + style.approach_m + 0.02),
                    psi,
                };
                let grasp = Waypoint {
                    p: xy + Vector3::z() * grasp_z,
                    psi,
                };
                self.queue.push_back(Segment::Grip {
                    opening_m: (width + 0.03).min(STROKE_M),
                });
                self.moves(v, &[above]);
                self.moves(v * 0.5, &[grasp]);
                // Squeeze 12 mm past the object's width: ~24 N per pad with the simulated servo.
                self.queue.push_back(Segment::Grip {
                    opening_m: (width - 0.012).max(0.0),
                });
                self.queue.push_back(Segment::Wait { s: style.pause_s });
                match self.task.file.expert.clone() {
                    ExpertSpec::PickLift { height_m, .. } => {
                        let lifted = Waypoint {
                            p: grasp.p + Vector3::z() * (height_m + 0.03),
                            psi,
                        };
                        self.moves(v * 0.6, &[lifted]);
                        self.queue.push_back(Segment::Wait { s: 1.0 });
                    }
                    _ => {
                        let lifted = Waypoint {
                            p: xy + Vector3::z() * 0.16_f64.max(top + style.approach_m),
                            psi,
                        };
                        self.moves(v * 0.6, &[lifted]);
                        self.queue.push_back(Segment::Plan(Phase::Place));
                    }
                }
            }
            (Phase::Place, ExpertSpec::PickPlace { object, target }) => {
                let (_, _, okind) = self.object(obs, &object)?;
                let (t, _, tkind) = self.object(obs, &target)?;
                // Where the object's bottom goes.
                let bottom_z = match tkind {
                    ObjectKind::Bowl { height_m, .. } => t.z + height_m + 0.015,
                    ObjectKind::Zone { .. } => 0.004,
                    _ => t.z - tkind.rest_height_m() + tkind.height_m() + 0.004,
                };
                let xy = Vector3::new(
                    t.x + style.place_offset_m[0],
                    t.y + style.place_offset_m[1],
                    0.0,
                );
                let place_z = bottom_z + self.grasp_above_bottom_m;
                let carry_z = (place_z + style.approach_m).max(0.16);
                let psi = psi_now;
                let width = okind.grasp_width_m().unwrap_or(0.04);
                self.moves(
                    v,
                    &[Waypoint {
                        p: xy + Vector3::z() * carry_z,
                        psi,
                    }],
                );
                self.moves(
                    v * 0.5,
                    &[Waypoint {
                        p: xy + Vector3::z() * place_z,
                        psi,
                    }],
                );
                self.queue.push_back(Segment::Grip {
                    opening_m: (width + 0.025).min(STROKE_M),
                });
                self.moves(
                    v * 0.6,
                    &[Waypoint {
                        p: xy + Vector3::z() * carry_z,
                        psi,
                    }],
                );
            }
            (Phase::Start, ExpertSpec::Push { .. }) => {
                // Half-open fingers across the push direction make a two-point pusher.
                self.queue.push_back(Segment::Grip { opening_m: 0.03 });
                self.queue.push_back(Segment::Plan(Phase::PushApproach));
            }
            (Phase::PushApproach, ExpertSpec::Push { object, zone }) => {
                self.pushes += 1;
                if self.pushes > 4 {
                    return Err(format!("{object} keeps slipping off the fingers"));
                }
                let (o, _, okind) = self.object(obs, &object)?;
                let (z, _, _) = self.object(obs, &zone)?;
                let d = (z - o).xy();
                if d.norm() < 1e-6 {
                    return Ok(());
                }
                let d = d.normalize();
                let dir = Vector3::new(d.x, d.y, 0.0);
                let psi = nearest_equivalent(d.y.atan2(d.x) + FRAC_PI_2, psi_now, PI);
                let behind = o - dir * (okind.footprint_radius_m() + PAD_HALF_WIDTH_M + 0.03);
                let high = Waypoint {
                    p: Vector3::new(behind.x, behind.y, okind.height_m() + style.approach_m),
                    psi,
                };
                let low = Waypoint {
                    p: Vector3::new(behind.x, behind.y, LOW_TCP_Z_M + 0.002),
                    psi,
                };
                let now = self.cmd.map_or(high.p, |c| c.p);
                if now.z < high.p.z - 0.01 {
                    // Lift clear before moving over the object.
                    self.moves(
                        v * 0.6,
                        &[Waypoint {
                            p: Vector3::new(now.x, now.y, high.p.z),
                            psi: psi_now,
                        }],
                    );
                }
                self.moves(v, &[high]);
                self.moves(v * 0.5, &[low]);
                self.queue.push_back(Segment::Push { object, zone });
            }
            (Phase::Start, ExpertSpec::Press { button }) => {
                let (b, _, kind) = self.object(obs, &button)?;
                let ObjectKind::Button { travel_m, .. } = kind else {
                    return Err(format!("{button} is not a button"));
                };
                let top = b.z + kind.top_above_origin_m();
                let xy = Vector3::new(
                    b.x + style.grasp_offset_m[0],
                    b.y + style.grasp_offset_m[1],
                    0.0,
                );
                let psi = psi_now + style.yaw_jitter_rad;
                self.queue.push_back(Segment::Grip { opening_m: 0.0 });
                let above = Waypoint {
                    p: xy + Vector3::z() * (top + PAD_BELOW_TCP_M + style.approach_m),
                    psi,
                };
                let touch = Waypoint {
                    p: xy + Vector3::z() * (top + PAD_BELOW_TCP_M + 0.005),
                    psi,
                };
                let pressed = Waypoint {
                    p: xy + Vector3::z() * (top + PAD_BELOW_TCP_M - 0.85 * travel_m),
                    psi,
                };
                self.moves(v, &[above]);
                self.moves(v * 0.5, &[touch]);
                self.moves(0.03, &[pressed]);
                self.queue.push_back(Segment::Wait { s: 0.5 });
                self.moves(v * 0.6, &[above]);
            }
            _ => {}
        }
        Ok(())
    }

    /// One step of the closed-loop push; `Ok(true)` when the object is at the zone's centre.
    fn push_step(
        &mut self,
        obs: &Observation<'_>,
        object: &str,
        zone: &str,
    ) -> Result<bool, String> {
        const SPEED_M_S: f64 = 0.04;
        let (o, _, okind) = self.object(obs, object)?;
        let (z, _, _) = self.object(obs, zone)?;
        let cmd = self.cmd.unwrap_or(Waypoint {
            p: obs.tcp.translation.vector,
            psi: 0.0,
        });
        let to_zone = (z - o).xy();
        if to_zone.norm() < 0.008 {
            // Back off and lift clear.
            let back = to_zone.try_normalize(1e-9).unwrap_or_default() * -0.03;
            self.moves(
                self.style.speed_m_s * 0.5,
                &[Waypoint {
                    p: Vector3::new(cmd.p.x + back.x, cmd.p.y + back.y, okind.height_m() + 0.06),
                    psi: cmd.psi,
                }],
            );
            return Ok(true);
        }
        let d = to_zone.normalize();
        let rel = (cmd.p - o).xy();
        let along = rel.dot(&d);
        let lateral = rel - d * along;
        let r = okind.footprint_radius_m();
        if lateral.norm() > 0.6 * r || along > 0.0 {
            // The object turned or slid sideways off the fingers: go round and push again.
            self.queue.push_front(Segment::Plan(Phase::PushApproach));
            return Ok(true);
        }
        // Advance along the push line, steering back onto it.
        let dt = self.dt_s;
        let heading = (d - lateral * 4.0).normalize();
        let step = heading * SPEED_M_S * dt;
        let psi_goal = nearest_equivalent(d.y.atan2(d.x) + FRAC_PI_2, cmd.psi, PI);
        let psi = cmd.psi + (psi_goal - cmd.psi).clamp(-0.5 * dt, 0.5 * dt);
        self.cmd = Some(Waypoint {
            p: Vector3::new(cmd.p.x + step.x, cmd.p.y + step.y, cmd.p.z),
            psi,
        });
        Ok(false)
    }
}
