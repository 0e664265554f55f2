//! Jerk-limited online trajectory generation over the `ruckig` crate.
//!
//! Ruckig comes from a patched copy of the `ruckig` 0.19.4 crate (`core/ruckig`, its
//! PATCHES.md): the published crate always compiles Ruckig's cloud client, an HTTP client that
//! computes trajectories with intermediate waypoints on an outside host. The copy builds
//! without it and has no waypoint API at all, so this module can only ask for state-to-state
//! trajectories (CI checks the `fiveshot` binary for the client's host name and symbols).
//!
//! Each new target is calculated once into a trial trajectory, checked by the caller, then
//! adopted; every cycle samples the adopted trajectory one period further. This is what
//! `Ruckig::update` does internally, without calculating twice when a target is checked first.

use std::fmt;

use fiveshot_robot::Joints;
use ruckig::{
    ControlInterface, InputParameter, Result as RuckigResult, Ruckig, Synchronization, Trajectory,
};

use crate::safety::SafetyViolation;

const DOFS: usize = 6;

/// Position, velocity and acceleration of the six joints.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointState {
    /// rad
    pub position_rad: Joints,
    /// rad/s
    pub velocity_rad_s: Joints,
    /// rad/s^2
    pub acceleration_rad_s2: Joints,
}

impl JointState {
    /// At rest at `position_rad`.
    pub fn at_rest(position_rad: Joints) -> Self {
        Self {
            position_rad,
            ..Self::default()
        }
    }

    /// True when velocity and acceleration are (numerically) zero.
    pub fn is_at_rest(&self) -> bool {
        self.velocity_rad_s
            .iter()
            .chain(&self.acceleration_rad_s2)
            .all(|v| v.abs() < 1e-9)
    }
}

/// Kinematic limits handed to Ruckig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Limits {
    pub velocity_rad_s: Joints,
    pub acceleration_rad_s2: Joints,
    pub jerk_rad_s3: Joints,
}

/// What to plan towards.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Goal {
    /// Reach this position with this velocity (zero acceleration), time-synchronised.
    Position {
        position_rad: Joints,
        velocity_rad_s: Joints,
    },
    /// Each joint brakes to zero velocity as fast as its limits allow.
    Stop,
}

/// Ruckig planner plus the adopted and the trial trajectory.
pub(crate) struct Otg {
    ruckig: Ruckig,
    input: InputParameter,
    active: Trajectory,
    trial: Trajectory,
    /// Time along `active` of the last output (s).
    time_s: f64,
    dt_s: f64,
    /// Number of inputs handed to Ruckig.
    calculations: u64,
    trial_goal: Option<(Goal, Limits)>,
    active_goal: Option<(Goal, Limits)>,
}

impl fmt::Debug for Otg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Otg")
            .field("time_s", &self.time_s)
            .field("dt_s", &self.dt_s)
            .field("active_duration_s", &self.active.get_duration())
            .field("calculations", &self.calculations)
            .finish_non_exhaustive()
    }
}

fn copy_into(dst: &mut Vec<f64>, src: &[f64]) {
    dst.clear();
    dst.extend_from_slice(src);
}

fn to_joints(v: &[f64]) -> Joints {
    let mut out = [f64::NAN; DOFS];
    for (o, x) in out.iter_mut().zip(v) {
        *o = *x;
    }
    out
}

fn sample(traj: &Trajectory, time_s: f64) -> JointState {
    let (p, v, a) = traj.at_time(time_s);
    JointState {
        position_rad: to_joints(&p),
        velocity_rad_s: to_joints(&v),
        acceleration_rad_s2: to_joints(&a),
    }
}

impl Otg {
    /// A planner for the cycle period `dt_s`, holding at `start`.
    pub fn new(dt_s: f64, start: &JointState) -> Result<Self, SafetyViolation> {
        let mut otg = Self {
            ruckig: Ruckig::new_direct(DOFS, dt_s),
            input: InputParameter::new(DOFS),
            active: Trajectory::new_direct(DOFS),
            trial: Trajectory::new_direct(DOFS),
            time_s: 0.0,
            dt_s,
            calculations: 0,
            trial_goal: None,
            active_goal: None,
        };
        // A zero-length trajectory that holds `start`: sampling it extrapolates at rest.
        let hold = Limits {
            velocity_rad_s: [1.0; DOFS],
            acceleration_rad_s2: [1.0; DOFS],
            jerk_rad_s3: [1.0; DOFS],
        };
        let at_rest = JointState::at_rest(start.position_rad);
        otg.plan_trial(
            &at_rest,
            &Goal::Position {
                position_rad: start.position_rad,
                velocity_rad_s: [0.0; DOFS],
            },
            &hold,
        )?;
        otg.adopt_trial();
        Ok(otg)
    }

    /// The one function that fills the Ruckig input: current state -> target state.
    fn build_input(&mut self, from: &JointState, goal: &Goal, limits: &Limits) {
        let input = &mut self.input;
        copy_into(&mut input.current_position, &from.position_rad);
        copy_into(&mut input.current_velocity, &from.velocity_rad_s);
        copy_into(&mut input.current_acceleration, &from.acceleration_rad_s2);
        copy_into(&mut input.max_velocity, &limits.velocity_rad_s);
        copy_into(&mut input.max_acceleration, &limits.acceleration_rad_s2);
        copy_into(&mut input.max_jerk, &limits.jerk_rad_s3);
        copy_into(&mut input.target_acceleration, &[0.0; DOFS]);
        match goal {
            Goal::Position {
                position_rad,
                velocity_rad_s,
            } => {
                input.control_interface = ControlInterface::Position;
                input.synchronization = Synchronization::Time;
                copy_into(&mut input.target_position, position_rad);
                copy_into(&mut input.target_velocity, velocity_rad_s);
            }
            Goal::Stop => {
                input.control_interface = ControlInterface::Velocity;
                // Phase synchronisation keeps the joints in proportion, so the arm brakes along
                // its current direction; Ruckig falls back to time synchronisation when the
                // state does not allow it. Either way the stop takes as long as the slowest
                // joint's fastest stop.
                input.synchronization = Synchronization::Phase;
                copy_into(&mut input.target_position, &from.position_rad);
                copy_into(&mut input.target_velocity, &[0.0; DOFS]);
            }
        }
    }

    /// Calculates the trial trajectory; returns its duration (s).
    pub fn plan_trial(
        &mut self,
        from: &JointState,
        goal: &Goal,
        limits: &Limits,
    ) -> Result<f64, SafetyViolation> {
        self.build_input(from, goal, limits);
        self.calculations += 1;
        let mut result = self.ruckig.calculate(&mut self.input, &mut self.trial);
        if !matches!(result, RuckigResult::Working | RuckigResult::Finished)
            && self.input.synchronization != Synchronization::None
        {
            // Ruckig's synchronisation step can fail on degenerate inputs (e.g. a state a
            // hair's breadth from the target); unsynchronised per-joint profiles always exist.
            // The caller checks the path either way.
            self.input.synchronization = Synchronization::None;
            self.calculations += 1;
            result = self.ruckig.calculate(&mut self.input, &mut self.trial);
        }
        match result {
            RuckigResult::Working | RuckigResult::Finished => {
                self.trial_goal = Some((*goal, *limits));
                Ok(self.trial.get_duration())
            }
            other => Err(SafetyViolation::Planning { code: other as i32 }),
        }
    }

    /// True when the adopted trajectory was planned for this goal and these limits: planning
    /// again from a state on it would give the same trajectory (Ruckig's own `update` skips
    /// the calculation in that case too).
    pub fn is_following(&self, goal: &Goal, limits: &Limits) -> bool {
        self.active_goal
            .as_ref()
            .is_some_and(|(g, l)| g == goal && l == limits)
    }

    /// The trial trajectory at `time_s` after its start.
    pub fn trial_at(&self, time_s: f64) -> JointState {
        sample(&self.trial, time_s)
    }

    /// Makes the trial trajectory the one that [`Otg::step`] follows, from its start.
    pub fn adopt_trial(&mut self) {
        std::mem::swap(&mut self.active, &mut self.trial);
        std::mem::swap(&mut self.active_goal, &mut self.trial_goal);
        self.time_s = 0.0;
    }

    /// Advances one cycle along the adopted trajectory.
    pub fn step(&mut self) -> JointState {
        self.time_s += self.dt_s;
        sample(&self.active, self.time_s)
    }

    /// True once the adopted trajectory has been followed to its end.
    pub fn finished(&self) -> bool {
        self.time_s >= self.active.get_duration()
    }

    /// Inputs handed to Ruckig so far.
    pub fn calculations(&self) -> u64 {
        self.calculations
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            velocity_rad_s: [1.0; DOFS],
            acceleration_rad_s2: [3.0; DOFS],
            jerk_rad_s3: [30.0; DOFS],
        }
    }

    #[test]
    fn reaches_target_and_holds() {
        let mut otg = Otg::new(0.002, &JointState::default()).expect("otg");
        let goal = Goal::Position {
            position_rad: [0.2; DOFS],
            velocity_rad_s: [0.0; DOFS],
        };
        let duration_s = otg
            .plan_trial(&JointState::default(), &goal, &limits())
            .expect("plan");
        assert!(duration_s > 0.2 && duration_s < 2.0, "{duration_s}");
        otg.adopt_trial();
        let mut last = JointState::default();
        while !otg.finished() {
            last = otg.step();
        }
        let after = otg.step();
        for i in 0..DOFS {
            assert!((last.position_rad[i] - 0.2).abs() < 1e-9);
            assert_eq!(after.position_rad[i], last.position_rad[i]);
            assert!(after.velocity_rad_s[i].abs() < 1e-12);
        }
    }
}
