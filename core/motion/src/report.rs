//! Motion events as `fiveshot_msgs/SafetyEvent` messages, which both drivers publish on
//! `safety/events` so every violation leaves a trace on the bus.

use fiveshot_msgs::fiveshot_msgs::SafetyEvent;
use fiveshot_msgs::std_msgs::Header;

use crate::{MotionEvent, MotionEventKind, SafetyViolation, StopCause};

/// Rule name of a [`StopCause::DriverFault`] stop on `safety/events`.
pub const RULE_DRIVER_FAULT: &str = "driver_fault";

impl SafetyViolation {
    /// A stable, machine-readable rule name (`out_of_limit`, `workspace`, `watchdog`, ...).
    pub fn rule(&self) -> &'static str {
        match self {
            SafetyViolation::NonFinite { .. } => "non_finite",
            SafetyViolation::Malformed { .. } => "malformed",
            SafetyViolation::OutOfLimit { .. } => "out_of_limit",
            SafetyViolation::VelocityLimit { .. } => "velocity_limit",
            SafetyViolation::Workspace { .. } => "workspace",
            SafetyViolation::BelowFloor { .. } => "below_floor",
            SafetyViolation::TcpSpeed { .. } => "tcp_speed",
            SafetyViolation::GripperOutOfRange { .. } => "gripper_range",
            SafetyViolation::GripperSpeed { .. } => "gripper_speed",
            SafetyViolation::SpeedScaling { .. } => "speed_scaling",
            SafetyViolation::Ik(_) => "ik",
            SafetyViolation::Path { violation, .. } => violation.rule(),
            SafetyViolation::Planning { .. } => "planning",
            SafetyViolation::WatchdogExpired { .. } => "watchdog",
            SafetyViolation::FaultStopping => "fault_stopping",
        }
    }

    /// The joint or axis concerned (empty if none), the offending value and the limit.
    pub fn subject(&self) -> (String, f64, f64) {
        match self {
            SafetyViolation::OutOfLimit {
                joint,
                value,
                limit,
            } => ((*joint).into(), *value, *limit),
            SafetyViolation::VelocityLimit {
                joint,
                value_rad_s,
                limit_rad_s,
            } => ((*joint).into(), *value_rad_s, *limit_rad_s),
            SafetyViolation::Workspace {
                axis,
                value_m,
                min_m,
                max_m,
            } => {
                let limit = if value_m < min_m { *min_m } else { *max_m };
                (axis.to_string(), *value_m, limit)
            }
            SafetyViolation::BelowFloor { z_m, min_z_m } => ("z".into(), *z_m, *min_z_m),
            SafetyViolation::TcpSpeed {
                quantity,
                value,
                limit,
            } => ((*quantity).into(), *value, *limit),
            SafetyViolation::GripperOutOfRange {
                value_m,
                min_m,
                max_m,
            } => {
                let limit = if value_m < min_m { *min_m } else { *max_m };
                ("gripper".into(), *value_m, limit)
            }
            SafetyViolation::GripperSpeed {
                value_m_s,
                limit_m_s,
            } => ("gripper".into(), *value_m_s, *limit_m_s),
            SafetyViolation::SpeedScaling { value } => (String::new(), *value, 1.0),
            SafetyViolation::WatchdogExpired { age_s, timeout_s } => {
                (String::new(), *age_s, *timeout_s)
            }
            SafetyViolation::Path { violation, .. } => violation.subject(),
            SafetyViolation::NonFinite { field } | SafetyViolation::Malformed { field, .. } => {
                ((*field).into(), f64::NAN, f64::NAN)
            }
            SafetyViolation::Ik(_)
            | SafetyViolation::Planning { .. }
            | SafetyViolation::FaultStopping => (String::new(), f64::NAN, f64::NAN),
        }
    }
}

impl MotionEvent {
    /// The event as published on `safety/events`; `None` for events that are not about safety
    /// (holding, resuming, a commanded stop).
    pub fn to_safety_msg(&self) -> Option<SafetyEvent> {
        let (violation, action) = match &self.kind {
            MotionEventKind::TargetRejected(v) => (v, SafetyEvent::REJECTED),
            MotionEventKind::StopStarted(StopCause::Violation(v)) => (v, SafetyEvent::STOPPED),
            MotionEventKind::StopStarted(StopCause::DriverFault(reason)) => {
                return Some(SafetyEvent {
                    header: Header::at_secs(self.stamp_s, "base_link"),
                    rule: RULE_DRIVER_FAULT.into(),
                    message: format!("fault stop: {reason}"),
                    action: SafetyEvent::STOPPED,
                    value: f64::NAN,
                    limit: f64::NAN,
                    ..SafetyEvent::default()
                });
            }
            MotionEventKind::StopStarted(_)
            | MotionEventKind::Holding
            | MotionEventKind::Resumed => {
                return None;
            }
        };
        let (joint, value, limit) = violation.subject();
        Some(SafetyEvent {
            header: Header::at_secs(self.stamp_s, "base_link"),
            rule: violation.rule().into(),
            message: violation.to_string(),
            joint,
            value,
            limit,
            action,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejected_target_becomes_a_safety_message() {
        let event = MotionEvent {
            stamp_s: 1.5,
            kind: MotionEventKind::TargetRejected(SafetyViolation::OutOfLimit {
                joint: "elbow_joint",
                value: 3.3,
                limit: std::f64::consts::PI,
            }),
        };
        let msg = event.to_safety_msg().unwrap();
        assert_eq!(msg.rule, "out_of_limit");
        assert_eq!(msg.joint, "elbow_joint");
        assert_eq!(msg.action, SafetyEvent::REJECTED);
        assert_eq!(msg.header.stamp.to_nanos(), 1_500_000_000);
        assert!(msg.message.contains("elbow_joint"), "{}", msg.message);
        // And it survives the wire.
        let bytes = fiveshot_msgs::encode(&msg).unwrap();
        assert_eq!(fiveshot_msgs::decode::<SafetyEvent>(&bytes).unwrap(), msg);
    }

    #[test]
    fn watchdog_stop_is_reported_and_plain_holding_is_not() {
        let stop = MotionEvent {
            stamp_s: 2.0,
            kind: MotionEventKind::StopStarted(StopCause::Violation(
                SafetyViolation::WatchdogExpired {
                    age_s: 0.15,
                    timeout_s: 0.1,
                },
            )),
        };
        let msg = stop.to_safety_msg().unwrap();
        assert_eq!(
            (msg.rule.as_str(), msg.action, msg.value, msg.limit),
            ("watchdog", SafetyEvent::STOPPED, 0.15, 0.1)
        );
        let hold = MotionEvent {
            stamp_s: 2.5,
            kind: MotionEventKind::Holding,
        };
        assert!(hold.to_safety_msg().is_none());
    }
}
