//! Behaviour tests of the controller, driven by a simulated clock.

mod random;
mod rules;
mod stop;
mod tracking;

use std::f64::consts::FRAC_PI_2;

use fiveshot_robot::{Joints, RobotDescription, RobotModel};

use crate::{Command, MotionConfig, MotionController, MotionEventKind, Setpoint};

/// UR home: arm folded over the table, tool pointing down, TCP about 0.15 m above the table.
pub(crate) const HOME: Joints = [0.0, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, -FRAC_PI_2, 0.0];

pub(crate) fn controller_with(model: RobotModel, cfg: MotionConfig) -> MotionController {
    MotionController::new(RobotDescription::new(model), cfg, HOME, 0.085).expect("controller")
}

pub(crate) fn controller() -> MotionController {
    controller_with(RobotModel::Ur3e, MotionConfig::default())
}

/// A controller plus a clock and the recorded output.
pub(crate) struct Sim {
    pub mc: MotionController,
    pub now_s: f64,
    pub log: Vec<Setpoint>,
    /// When the last target was accepted.
    pub last_accepted_s: f64,
}

impl Sim {
    pub fn new(mc: MotionController) -> Self {
        Self {
            mc,
            now_s: 0.0,
            log: Vec::new(),
            last_accepted_s: f64::NAN,
        }
    }

    pub fn step(&mut self) -> Setpoint {
        self.now_s += self.mc.dt_s();
        let s = self.mc.update(self.now_s);
        self.log.push(s);
        s
    }

    pub fn set(&mut self, cmd: Command) -> Result<(), crate::SafetyViolation> {
        let result = self.mc.set_target(cmd, None, self.now_s);
        if result.is_ok() {
            self.last_accepted_s = self.now_s;
        }
        result
    }

    /// Sends `cmd` every `period_s` (feeding the watchdog) for `duration_s`.
    pub fn stream(&mut self, cmd: Command, duration_s: f64, period_s: f64) {
        let end_s = self.now_s + duration_s;
        let mut next_s = self.now_s;
        while self.now_s < end_s {
            if self.now_s >= next_s {
                self.set(cmd).expect("streamed target accepted");
                next_s += period_s;
            }
            self.step();
        }
    }

    pub fn last(&self) -> Setpoint {
        *self.log.last().expect("at least one cycle")
    }

    pub fn kinds(&mut self) -> Vec<MotionEventKind> {
        self.mc.drain_events().into_iter().map(|e| e.kind).collect()
    }
}

/// Velocity, acceleration and jerk limits hold on every sample (jerk from differences).
pub(crate) fn assert_kinematic_limits(log: &[Setpoint], mc: &MotionController, scaling: f64) {
    let desc = mc.description();
    let cfg = mc.config();
    let dt_s = mc.dt_s();
    let tol = 1e-6;
    for (k, s) in log.iter().enumerate() {
        // A stop may be a fault stop, which brakes with the stronger fault-stop limits.
        let stopping = s.state == crate::MotionState::Stopping
            || (k > 0 && log[k - 1].state == crate::MotionState::Stopping);
        for i in 0..6 {
            let v_max = desc.joints[i].max_velocity_rad_s * scaling;
            let a_max = if stopping {
                cfg.fault_stop_acceleration_rad_s2[i].max(cfg.max_acceleration_rad_s2[i])
            } else {
                cfg.max_acceleration_rad_s2[i] * scaling
            };
            let j_max = if stopping {
                cfg.fault_stop_jerk_rad_s3[i].max(cfg.max_jerk_rad_s3[i])
            } else {
                cfg.max_jerk_rad_s3[i]
            };
            assert!(
                s.velocity_rad_s[i].abs() <= v_max + tol,
                "cycle {k} joint {i} v {s:?}"
            );
            assert!(
                s.acceleration_rad_s2[i].abs() <= a_max + tol,
                "cycle {k} joint {i} a {s:?}"
            );
            if k > 0 {
                let prev = &log[k - 1];
                let jerk = (s.acceleration_rad_s2[i] - prev.acceleration_rad_s2[i]) / dt_s;
                assert!(
                    jerk.abs() <= j_max * (1.0 + 1e-6) + tol,
                    "cycle {k} joint {i} jerk {jerk}"
                );
                // Positions and velocities are consistent (no jumps): under constant jerk `j`
                // the trapezoid rule is off by exactly j dt^3 / 12.
                let mean_v = 0.5 * (s.velocity_rad_s[i] + prev.velocity_rad_s[i]);
                let dp = s.position_rad[i] - prev.position_rad[i];
                assert!(
                    (dp - mean_v * dt_s).abs() < 1e-3 * dt_s + j_max * dt_s.powi(3) / 12.0 + 1e-9,
                    "cycle {k} joint {i} jump"
                );
            }
        }
    }
}

pub(crate) fn max_abs_diff(a: &Joints, b: &Joints) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
