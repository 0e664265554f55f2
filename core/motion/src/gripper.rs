//! The gripper channel: a commanded opening rate-limited to the gripper's maximum speed.

use fiveshot_robot::GripperSpec;

use crate::safety::SafetyViolation;

/// Commanded gripper opening (m, 0 = closed .. stroke = open), moved towards its target at no
/// more than the gripper's maximum speed.
#[derive(Debug, Clone, PartialEq)]
pub struct GripperChannel {
    stroke_m: f64,
    max_speed_m_s: f64,
    opening_m: f64,
    target_m: f64,
    velocity_m_s: f64,
}

impl GripperChannel {
    /// A channel for `spec`, currently at `opening_m` (which must be within the stroke).
    pub fn new(spec: &GripperSpec, opening_m: f64) -> Result<Self, SafetyViolation> {
        let mut channel = Self {
            stroke_m: spec.stroke_m,
            max_speed_m_s: spec.max_speed_m_s,
            opening_m: 0.0,
            target_m: 0.0,
            velocity_m_s: 0.0,
        };
        channel.validate(opening_m)?;
        channel.opening_m = opening_m;
        channel.target_m = opening_m;
        Ok(channel)
    }

    /// Checks a requested opening: finite and within 0..=stroke.
    pub fn validate(&self, opening_m: f64) -> Result<(), SafetyViolation> {
        if !opening_m.is_finite() {
            return Err(SafetyViolation::NonFinite {
                field: "gripper_opening_m",
            });
        }
        if !(0.0..=self.stroke_m).contains(&opening_m) {
            return Err(SafetyViolation::GripperOutOfRange {
                value_m: opening_m,
                min_m: 0.0,
                max_m: self.stroke_m,
            });
        }
        Ok(())
    }

    /// Sets a new target opening after checking it.
    pub fn set_target(&mut self, opening_m: f64) -> Result<(), SafetyViolation> {
        self.validate(opening_m)?;
        self.target_m = opening_m;
        Ok(())
    }

    /// Moves one cycle of `dt_s` towards the target.
    pub fn step(&mut self, dt_s: f64) {
        let max_step_m = self.max_speed_m_s * dt_s;
        let step_m = (self.target_m - self.opening_m).clamp(-max_step_m, max_step_m);
        self.opening_m += step_m;
        self.velocity_m_s = step_m / dt_s;
    }

    /// Checks the commanded opening and its rate (the output monitor).
    pub fn check_output(&self) -> Result<(), SafetyViolation> {
        self.validate(self.opening_m)?;
        if self.velocity_m_s.abs() > self.max_speed_m_s * (1.0 + 1e-9) {
            return Err(SafetyViolation::GripperSpeed {
                value_m_s: self.velocity_m_s,
                limit_m_s: self.max_speed_m_s,
            });
        }
        Ok(())
    }

    /// Stops the gripper where it is.
    pub fn hold(&mut self) {
        self.target_m = self.opening_m;
        self.velocity_m_s = 0.0;
    }

    /// Commanded opening (m).
    pub fn opening_m(&self) -> f64 {
        self.opening_m
    }

    /// Target opening (m).
    pub fn target_m(&self) -> f64 {
        self.target_m
    }

    /// Opening rate of the last cycle (m/s).
    pub fn velocity_m_s(&self) -> f64 {
        self.velocity_m_s
    }
}
