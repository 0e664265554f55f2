//! [`MotionConfig`]: the tunables of the motion layer, with documented defaults.

use serde::{Deserialize, Serialize};

use crate::MotionError;

/// Configuration of the motion layer. Every field has a default (see [`MotionConfig::default`]
/// and `config/motion.toml`, which spells them out); unknown fields are rejected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionConfig {
    /// Controller rate in Hz. Absent: the model's rate (125 Hz UR3 CB3, 500 Hz UR3e).
    pub controller_rate_hz: Option<f64>,
    /// Joint acceleration limit per joint at speed scaling 1 (rad/s^2). Default 3.0: UR does not
    /// publish one, MoveIt's UR configs use 5; 3 keeps margin for a 3 kg payload on the small
    /// wrist drives and is still fast enough to reach 180 deg/s in about one second.
    pub max_acceleration_rad_s2: [f64; 6],
    /// Joint jerk limit per joint (rad/s^3). Default 30.0: full acceleration is reached in
    /// 0.1 s (12 cycles at 125 Hz), smooth enough for servoj's 0.03 s lookahead.
    pub max_jerk_rad_s3: [f64; 6],
    /// Command watchdog (s): with no fresh accepted target for this long the arm stops.
    /// Default 0.1 s, MoveIt Servo's incoming command timeout.
    pub watchdog_timeout_s: f64,
    /// Joint deceleration limit of fault stops (rad/s^2): the watchdog and the output monitor.
    /// Default 20.0 on every joint, with `fault_stop_jerk_rad_s3` 400.0: from a wrist joint's
    /// 6.28 rad/s the arm is at rest 0.36 s after the stop begins (0.21 s from a base joint's
    /// 3.14 rad/s), so within 0.5 s of the last target with the 0.1 s watchdog. A commanded
    /// stop (an operator releasing the deadman) keeps the gentler motion limits.
    pub fault_stop_acceleration_rad_s2: [f64; 6],
    /// Joint jerk limit of fault stops (rad/s^3). Default 400.0: full deceleration in 0.05 s.
    pub fault_stop_jerk_rad_s3: [f64; 6],
    /// Oldest target a driver applies, by its header stamp on the robot's clock (s); older
    /// ones are refused and never feed the watchdog ([`crate::TargetIntake`]). Default 0.2 s.
    pub max_target_age_s: f64,
    /// Allowed box for the TCP in base_link.
    pub workspace: WorkspaceConfig,
    /// Floor (table) plane the TCP must stay above.
    pub floor: FloorConfig,
    /// Largest accepted TCP twist, linear part (m/s). Default 0.5.
    pub max_tcp_speed_m_s: f64,
    /// Largest accepted TCP twist, angular part (rad/s). Default 2.0.
    pub max_tcp_angular_speed_rad_s: f64,
    /// A twist is checked at its end point this far ahead (s), plus the time the arm needs to
    /// brake from its current joint speeds. Default 0.3 s (three watchdog periods).
    pub twist_lookahead_s: f64,
    /// The moving twist target may run at most this far ahead of the commanded joints (rad);
    /// beyond it the target waits, so the arm never chases a target far away. Default 0.2.
    pub twist_max_lead_rad: f64,
    /// Every planned path is sampled and each sample checked against every rule before the
    /// target is accepted; samples are spaced so that no joint moves more than this (rad)
    /// between two of them, and every joint reversal is sampled too. Default 0.01 rad: the
    /// TCP moves at most about 1 cm between samples (usually a few mm).
    pub path_check_step_rad: f64,
}

/// Axis-aligned box for the TCP position in base_link (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceConfig {
    /// Lower corner (x, y, z). Default (-0.6, -0.6, 0.0).
    pub min_m: [f64; 3],
    /// Upper corner (x, y, z). Default (0.6, 0.6, 0.75).
    pub max_m: [f64; 3],
}

/// Horizontal plane in base_link; TCP z must stay at or above `z_m + margin_m`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FloorConfig {
    /// Plane height (m). Default 0.0: base_link sits on the table top.
    pub z_m: f64,
    /// Clearance kept above the plane (m). Default 0.01.
    pub margin_m: f64,
}

impl Default for WorkspaceConfig {
    /// The UR3's reach (0.5 m plus a 0.15 m gripper) over a 1.2 m x 1.2 m table centred on the
    /// base, up to 0.75 m above it. Tighten it per task.
    fn default() -> Self {
        Self {
            min_m: [-0.6, -0.6, 0.0],
            max_m: [0.6, 0.6, 0.75],
        }
    }
}

impl Default for FloorConfig {
    fn default() -> Self {
        Self {
            z_m: 0.0,
            margin_m: 0.01,
        }
    }
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            controller_rate_hz: None,
            max_acceleration_rad_s2: [3.0; 6],
            max_jerk_rad_s3: [30.0; 6],
            watchdog_timeout_s: 0.1,
            fault_stop_acceleration_rad_s2: [20.0; 6],
            fault_stop_jerk_rad_s3: [400.0; 6],
            max_target_age_s: crate::DEFAULT_MAX_TARGET_AGE_S,
            workspace: WorkspaceConfig::default(),
            floor: FloorConfig::default(),
            max_tcp_speed_m_s: 0.5,
            max_tcp_angular_speed_rad_s: 2.0,
            twist_lookahead_s: 0.3,
            twist_max_lead_rad: 0.2,
            path_check_step_rad: 0.01,
        }
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), MotionError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(MotionError::InvalidConfig {
            field,
            value,
            reason: "must be finite and > 0",
        })
    }
}

impl MotionConfig {
    /// Checks every field; [`crate::MotionController::new`] calls it.
    pub fn validate(&self) -> Result<(), MotionError> {
        if let Some(rate_hz) = self.controller_rate_hz
            && !(1.0..=10_000.0).contains(&rate_hz)
        {
            return Err(MotionError::InvalidConfig {
                field: "controller_rate_hz",
                value: rate_hz,
                reason: "must be within 1..=10000",
            });
        }
        for &a in &self.max_acceleration_rad_s2 {
            positive("max_acceleration_rad_s2", a)?;
        }
        for &j in &self.max_jerk_rad_s3 {
            positive("max_jerk_rad_s3", j)?;
        }
        positive("watchdog_timeout_s", self.watchdog_timeout_s)?;
        for &a in &self.fault_stop_acceleration_rad_s2 {
            positive("fault_stop_acceleration_rad_s2", a)?;
        }
        for &j in &self.fault_stop_jerk_rad_s3 {
            positive("fault_stop_jerk_rad_s3", j)?;
        }
        positive("max_target_age_s", self.max_target_age_s)?;
        positive("max_tcp_speed_m_s", self.max_tcp_speed_m_s)?;
        positive(
            "max_tcp_angular_speed_rad_s",
            self.max_tcp_angular_speed_rad_s,
        )?;
        positive("twist_lookahead_s", self.twist_lookahead_s)?;
        positive("twist_max_lead_rad", self.twist_max_lead_rad)?;
        positive("path_check_step_rad", self.path_check_step_rad)?;
        for axis in 0..3 {
            let (lo, hi) = (self.workspace.min_m[axis], self.workspace.max_m[axis]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(MotionError::InvalidConfig {
                    field: "workspace",
                    value: hi - lo,
                    reason: "min_m must be finite and below max_m on every axis",
                });
            }
        }
        if !self.floor.z_m.is_finite() {
            return Err(MotionError::InvalidConfig {
                field: "floor.z_m",
                value: self.floor.z_m,
                reason: "must be finite",
            });
        }
        if !(self.floor.margin_m.is_finite() && self.floor.margin_m >= 0.0) {
            return Err(MotionError::InvalidConfig {
                field: "floor.margin_m",
                value: self.floor.margin_m,
                reason: "must be finite and >= 0",
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_config_is_the_default() {
        let text = include_str!("../config/motion.toml");
        let parsed: MotionConfig = toml::from_str(text).expect("parse config/motion.toml");
        assert_eq!(parsed, MotionConfig::default());
        parsed.validate().expect("default validates");
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let err = toml::from_str::<MotionConfig>("max_jerk = 3.0").unwrap_err();
        assert!(err.to_string().contains("unknown field"), "{err}");
    }

    #[test]
    fn partial_config_keeps_defaults() {
        let cfg: MotionConfig =
            toml::from_str("controller_rate_hz = 125.0\n[floor]\nz_m = -0.02\nmargin_m = 0.0\n")
                .expect("parse");
        assert_eq!(cfg.controller_rate_hz, Some(125.0));
        assert_eq!(cfg.floor.z_m, -0.02);
        assert_eq!(cfg.watchdog_timeout_s, 0.1);
    }

    #[test]
    fn invalid_values_are_rejected() {
        let cfg = MotionConfig {
            watchdog_timeout_s: 0.0,
            ..MotionConfig::default()
        };
        assert!(matches!(
            cfg.validate(),
            Err(MotionError::InvalidConfig {
                field: "watchdog_timeout_s",
                ..
            })
        ));
        let mut cfg = MotionConfig::default();
        cfg.workspace.min_m[1] = 1.0;
        assert!(matches!(
            cfg.validate(),
            Err(MotionError::InvalidConfig {
                field: "workspace",
                ..
            })
        ));
        let cfg = MotionConfig {
            controller_rate_hz: Some(f64::NAN),
            ..MotionConfig::default()
        };
        assert!(cfg.validate().is_err());
    }
}
