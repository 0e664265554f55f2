//! The few Universal Robots ROS 2 interface types the bridge needs beyond `fiveshot-msgs`
//! (`ur_dashboard_msgs`, `ur_msgs`), CDR-compatible with the ones the UR driver publishes.

use serde::{Deserialize, Serialize};

/// `ur_dashboard_msgs/msg/RobotMode`: `io_and_status_controller/robot_mode` (latched).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RobotMode {
    pub mode: i8,
}

impl RobotMode {
    pub const NO_CONTROLLER: i8 = -1;
    pub const DISCONNECTED: i8 = 0;
    pub const CONFIRM_SAFETY: i8 = 1;
    pub const BOOTING: i8 = 2;
    pub const POWER_OFF: i8 = 3;
    pub const POWER_ON: i8 = 4;
    pub const IDLE: i8 = 5;
    pub const BACKDRIVE: i8 = 6;
    pub const RUNNING: i8 = 7;
    pub const UPDATING_FIRMWARE: i8 = 8;

    /// The constant's name, for status messages and logs.
    pub fn name(mode: i8) -> &'static str {
        match mode {
            Self::NO_CONTROLLER => "NO_CONTROLLER",
            Self::DISCONNECTED => "DISCONNECTED",
            Self::CONFIRM_SAFETY => "CONFIRM_SAFETY",
            Self::BOOTING => "BOOTING",
            Self::POWER_OFF => "POWER_OFF",
            Self::POWER_ON => "POWER_ON",
            Self::IDLE => "IDLE",
            Self::BACKDRIVE => "BACKDRIVE",
            Self::RUNNING => "RUNNING",
            Self::UPDATING_FIRMWARE => "UPDATING_FIRMWARE",
            _ => "UNKNOWN",
        }
    }
}

/// `ur_dashboard_msgs/msg/SafetyMode`: `io_and_status_controller/safety_mode` (latched).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SafetyMode {
    pub mode: u8,
}

impl SafetyMode {
    pub const NORMAL: u8 = 1;
    pub const REDUCED: u8 = 2;
    pub const PROTECTIVE_STOP: u8 = 3;
    pub const RECOVERY: u8 = 4;
    pub const SAFEGUARD_STOP: u8 = 5;
    pub const SYSTEM_EMERGENCY_STOP: u8 = 6;
    pub const ROBOT_EMERGENCY_STOP: u8 = 7;
    pub const VIOLATION: u8 = 8;
    pub const FAULT: u8 = 9;
    pub const VALIDATE_JOINT_ID: u8 = 10;
    pub const UNDEFINED_SAFETY_MODE: u8 = 11;
    pub const AUTOMATIC_MODE_SAFEGUARD_STOP: u8 = 12;
    pub const SYSTEM_THREE_POSITION_ENABLING_STOP: u8 = 13;

    /// The constant's name, as reported in `RobotStatus.safety_mode`.
    pub fn name(mode: u8) -> &'static str {
        match mode {
            Self::NORMAL => "NORMAL",
            Self::REDUCED => "REDUCED",
            Self::PROTECTIVE_STOP => "PROTECTIVE_STOP",
            Self::RECOVERY => "RECOVERY",
            Self::SAFEGUARD_STOP => "SAFEGUARD_STOP",
            Self::SYSTEM_EMERGENCY_STOP => "SYSTEM_EMERGENCY_STOP",
            Self::ROBOT_EMERGENCY_STOP => "ROBOT_EMERGENCY_STOP",
            Self::VIOLATION => "VIOLATION",
            Self::FAULT => "FAULT",
            Self::VALIDATE_JOINT_ID => "VALIDATE_JOINT_ID",
            Self::UNDEFINED_SAFETY_MODE => "UNDEFINED_SAFETY_MODE",
            Self::AUTOMATIC_MODE_SAFEGUARD_STOP => "AUTOMATIC_MODE_SAFEGUARD_STOP",
            Self::SYSTEM_THREE_POSITION_ENABLING_STOP => "SYSTEM_THREE_POSITION_ENABLING_STOP",
            _ => "UNKNOWN",
        }
    }
}

/// `ur_msgs/srv/SetIO` request: `io_and_status_controller/set_io`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SetIoRequest {
    pub fun: i8,
    pub pin: i8,
    pub state: f32,
}

impl SetIoRequest {
    pub const FUN_SET_DIGITAL_OUT: i8 = 1;
    pub const FUN_SET_TOOL_VOLTAGE: i8 = 4;
    pub const STATE_OFF: f32 = 0.0;
    pub const STATE_ON: f32 = 1.0;
}

/// `ur_msgs/srv/SetIO` response.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SetIoResponse {
    pub success: bool,
}

impl ros2_client::Message for SetIoRequest {}
impl ros2_client::Message for SetIoResponse {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_cover_the_constants() {
        assert_eq!(RobotMode::name(RobotMode::RUNNING), "RUNNING");
        assert_eq!(RobotMode::name(-1), "NO_CONTROLLER");
        assert_eq!(
            SafetyMode::name(SafetyMode::PROTECTIVE_STOP),
            "PROTECTIVE_STOP"
        );
        assert_eq!(SafetyMode::name(200), "UNKNOWN");
    }
}
