//! [`BridgeConfig`]: the typed config file of `fiveshot ur3` (robot model, rates, ROS 2 topic
//! names, limits, gripper). Samples: `drivers/ur3/config/ur3.toml`, `ur3e.toml`.

use std::path::{Path, PathBuf};

use fiveshot_bus::Camera;
use fiveshot_motion::MotionConfig;
use fiveshot_robot::RobotModel;
use serde::{Deserialize, Serialize};

/// A config file that cannot be used; every variant names the file, and the field where known.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Parse { path: PathBuf, reason: String },
    #[error("{path}: {field}: {reason}")]
    Invalid {
        path: PathBuf,
        field: String,
        reason: String,
    },
}

/// The whole bridge configuration. Every field but `model` has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    /// `ur3` (CB3, 125 Hz) or `ur3e` (e-Series, 500 Hz).
    pub model: RobotModel,
    /// Motion-layer rate; absent: the model's controller rate.
    #[serde(default)]
    pub controller_rate_hz: Option<f64>,
    /// ROS 2 domain (ROS_DOMAIN_ID of the UR driver and the cameras).
    #[serde(default)]
    pub domain_id: u16,
    /// The ROS 2 middleware the UR driver runs on (its `RMW_IMPLEMENTATION`). Topics are laid
    /// out the same on every DDS; services (the gripper's `set_io`) are not ([`Rmw`]).
    #[serde(default)]
    pub rmw: Rmw,
    /// The UR driver's `tf_prefix`, prepended to the joint names in `/joint_states`.
    #[serde(default)]
    pub joint_prefix: String,
    /// Joint states older than this stop the streaming (the arm holds).
    #[serde(default = "default_joint_state_timeout_ms")]
    pub joint_state_timeout_ms: f64,
    /// Measured joints further than this from the last command stop the streaming: the robot
    /// is not following (protective stop not yet reported, someone pushing the arm).
    #[serde(default = "default_max_tracking_error_rad")]
    pub max_tracking_error_rad: f64,
    /// The received speed scaling is multiplied by this to get 0..1 (0.01 for drivers that
    /// publish percent).
    #[serde(default = "one")]
    pub speed_scaling_scale: f64,
    /// `fiveshot/<robot>/status` rate.
    #[serde(default = "default_status_rate_hz")]
    pub status_rate_hz: f64,
    /// Where the bus `tcp_pose` comes from.
    #[serde(default)]
    pub tcp_pose_source: TcpPoseSource,
    #[serde(default)]
    pub topics: Topics,
    #[serde(default)]
    pub cameras: Cameras,
    #[serde(default)]
    pub gripper: GripperConfig,
    /// Motion-layer limits (`core/motion/config/motion.toml`); `controller_rate_hz` belongs at
    /// the top level here.
    #[serde(default)]
    pub motion: MotionConfig,
}

fn default_joint_state_timeout_ms() -> f64 {
    50.0
}
fn default_max_tracking_error_rad() -> f64 {
    0.25
}
fn one() -> f64 {
    1.0
}
fn default_status_rate_hz() -> f64 {
    2.0
}

/// A ROS 2 middleware (RMW) implementation, by its `RMW_IMPLEMENTATION` name. Each lays out a
/// service's request and reply on DDS its own way: rmw_fastrtps_cpp and rmw_connextdds carry
/// the request id in the sample's metadata (the DDS-RPC "enhanced" mapping; rmw_connextdds
/// with `RMW_CONNEXT_REQUEST_REPLY_MAPPING=extended`), rmw_cyclonedds_cpp puts a 16-byte header
/// (client id, sequence number) in front of the payload. A mismatch leaves every service call
/// undecodable on the other side.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rmw {
    /// eProsima Fast DDS: ROS 2's default middleware.
    #[default]
    RmwFastrtpsCpp,
    /// Eclipse Cyclone DDS.
    RmwCycloneddsCpp,
    /// RTI Connext DDS, with `RMW_CONNEXT_REQUEST_REPLY_MAPPING=extended`.
    RmwConnextdds,
}

impl Rmw {
    /// The `RMW_IMPLEMENTATION` name.
    pub fn name(self) -> &'static str {
        match self {
            Rmw::RmwFastrtpsCpp => "rmw_fastrtps_cpp",
            Rmw::RmwCycloneddsCpp => "rmw_cyclonedds_cpp",
            Rmw::RmwConnextdds => "rmw_connextdds",
        }
    }

    /// How ros2-client must lay out service calls to talk to this middleware.
    pub fn service_mapping(self) -> ros2_client::dds::ServiceMapping {
        match self {
            Rmw::RmwFastrtpsCpp | Rmw::RmwConnextdds => ros2_client::dds::ServiceMapping::Enhanced,
            Rmw::RmwCycloneddsCpp => ros2_client::dds::ServiceMapping::Cyclone,
        }
    }
}

/// Source of the bus `tcp_pose`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TcpPoseSource {
    /// Forward kinematics of the measured joints with fiveshot's TCP (what the sim and the
    /// motion layer use).
    #[default]
    Fk,
    /// `topics.tcp_pose` from the UR driver (the pendant's TCP), turned from UR's `base` frame
    /// into `base_link` when its frame_id says `base`.
    Ros,
}

/// ROS 2 topic names of the UR driver.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Topics {
    pub joint_states: String,
    /// `std_msgs/Float64MultiArray`, six positions in joint order.
    pub command: String,
    pub speed_scaling: String,
    pub robot_mode: String,
    pub safety_mode: String,
    pub program_running: String,
    pub tcp_pose: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            joint_states: "/joint_states".into(),
            command: "/forward_position_controller/commands".into(),
            speed_scaling: "/speed_scaling_state_broadcaster/speed_scaling".into(),
            robot_mode: "/io_and_status_controller/robot_mode".into(),
            safety_mode: "/io_and_status_controller/safety_mode".into(),
            program_running: "/io_and_status_controller/robot_program_running".into(),
            tcp_pose: "/tcp_pose_broadcaster/pose".into(),
        }
    }
}

/// The two cameras (realsense-ros).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Cameras {
    pub front: CameraTopics,
    pub wrist: CameraTopics,
}

impl Default for Cameras {
    fn default() -> Self {
        Self {
            front: CameraTopics::realsense(Camera::Front),
            wrist: CameraTopics::realsense(Camera::Wrist),
        }
    }
}

impl Cameras {
    pub fn get(&self, camera: Camera) -> &CameraTopics {
        match camera {
            Camera::Front => &self.front,
            Camera::Wrist => &self.wrist,
        }
    }
}

/// One camera's topics.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraTopics {
    /// Relay this camera at all.
    #[serde(default = "yes")]
    pub enabled: bool,
    /// `sensor_msgs/Image` (rgb8 or bgr8).
    pub image: String,
    /// `sensor_msgs/CameraInfo`.
    pub camera_info: String,
}

fn yes() -> bool {
    true
}

impl CameraTopics {
    /// realsense-ros defaults for `camera_name:=<name>`.
    pub fn realsense(camera: Camera) -> Self {
        Self {
            enabled: true,
            image: format!("/camera/{camera}/color/image_raw"),
            camera_info: format!("/camera/{camera}/color/camera_info"),
        }
    }
}

/// How the Robotiq 2F-85 is driven.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum GripperConfig {
    /// No gripper: gripper targets are accepted by the motion layer but go nowhere; the state
    /// reports the commanded opening.
    #[default]
    None,
    /// A gripper driver's position command topic (e.g. a `forward_command_controller` over the
    /// Robotiq driver's knuckle joint), mapping opening 0..stroke linearly onto
    /// `closed_position..open_position`; the measured opening comes from `state_joint` in
    /// `/joint_states` when present.
    Topic {
        /// Command topic.
        command_topic: String,
        /// `float64_multi_array` (one value) or `float64`.
        #[serde(default)]
        command_type: GripperCommandType,
        /// Joint position when fully open (stroke) and fully closed (0 m).
        open_position: f64,
        closed_position: f64,
        /// Gripper joint in `topics.joint_states`, for the measured opening.
        #[serde(default)]
        state_joint: Option<String>,
    },
    /// The UR tool digital output through `io_and_status_controller/set_io` (a Robotiq wired
    /// for IO control): open or closed, switched at half the stroke.
    ToolIo {
        /// The SetIO service.
        #[serde(default = "default_set_io")]
        service: String,
        /// Tool digital output pin (16 or 17 on the tool connector).
        #[serde(default = "default_tool_pin")]
        pin: i8,
        /// Whether the output high means closed.
        #[serde(default = "yes")]
        high_closes: bool,
    },
}

fn default_set_io() -> String {
    "/io_and_status_controller/set_io".into()
}
fn default_tool_pin() -> i8 {
    16
}

/// Message type of a gripper command topic.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripperCommandType {
    #[default]
    Float64MultiArray,
    Float64,
}

impl BridgeConfig {
    /// The defaults for `model`.
    pub fn for_model(model: RobotModel) -> Self {
        Self {
            model,
            controller_rate_hz: None,
            domain_id: 0,
            rmw: Rmw::default(),
            joint_prefix: String::new(),
            joint_state_timeout_ms: default_joint_state_timeout_ms(),
            max_tracking_error_rad: default_max_tracking_error_rad(),
            speed_scaling_scale: 1.0,
            status_rate_hz: default_status_rate_hz(),
            tcp_pose_source: TcpPoseSource::Fk,
            topics: Topics::default(),
            cameras: Cameras::default(),
            gripper: GripperConfig::None,
            motion: MotionConfig::default(),
        }
    }

    /// Reads, parses and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates config text; `path` is only used in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            reason: e.to_string().trim_end().to_owned(),
        })?;
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// The controller rate in use (Hz).
    pub fn rate_hz(&self) -> f64 {
        self.controller_rate_hz
            .unwrap_or_else(|| self.model.controller_rate_hz())
    }

    /// The motion config with the controller rate filled in.
    pub fn motion_config(&self) -> MotionConfig {
        MotionConfig {
            controller_rate_hz: Some(self.rate_hz()),
            ..self.motion.clone()
        }
    }

    /// Checks every value; `path` names the file in errors.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let invalid = |field: &str, reason: String| ConfigError::Invalid {
            path: path.to_owned(),
            field: field.to_owned(),
            reason,
        };
        let positive = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(invalid(field, format!("{v} must be finite and > 0")))
            }
        };
        if self.motion.controller_rate_hz.is_some() {
            return Err(invalid(
                "motion.controller_rate_hz",
                "set controller_rate_hz at the top level of the bridge config".into(),
            ));
        }
        if let Some(rate) = self.controller_rate_hz
            && !(rate.is_finite() && (1.0..=1000.0).contains(&rate))
        {
            return Err(invalid(
                "controller_rate_hz",
                format!("{rate} must be within 1..=1000 Hz"),
            ));
        }
        positive("joint_state_timeout_ms", self.joint_state_timeout_ms)?;
        positive("max_tracking_error_rad", self.max_tracking_error_rad)?;
        positive("speed_scaling_scale", self.speed_scaling_scale)?;
        positive("status_rate_hz", self.status_rate_hz)?;
        if self.joint_state_timeout_ms < 2000.0 / self.rate_hz() {
            return Err(invalid(
                "joint_state_timeout_ms",
                format!(
                    "{} ms is shorter than two controller periods at {} Hz",
                    self.joint_state_timeout_ms,
                    self.rate_hz()
                ),
            ));
        }
        self.motion_config()
            .validate()
            .map_err(|e| invalid("motion", e.to_string()))?;
        let t = &self.topics;
        for (field, name) in [
            ("topics.joint_states", &t.joint_states),
            ("topics.command", &t.command),
            ("topics.speed_scaling", &t.speed_scaling),
            ("topics.robot_mode", &t.robot_mode),
            ("topics.safety_mode", &t.safety_mode),
            ("topics.program_running", &t.program_running),
            ("topics.tcp_pose", &t.tcp_pose),
            ("cameras.front.image", &self.cameras.front.image),
            ("cameras.front.camera_info", &self.cameras.front.camera_info),
            ("cameras.wrist.image", &self.cameras.wrist.image),
            ("cameras.wrist.camera_info", &self.cameras.wrist.camera_info),
        ] {
            check_topic_name(name).map_err(|reason| invalid(field, reason))?;
        }
        match &self.gripper {
            GripperConfig::None => {}
            GripperConfig::Topic {
                command_topic,
                open_position,
                closed_position,
                ..
            } => {
                check_topic_name(command_topic)
                    .map_err(|reason| invalid("gripper.command_topic", reason))?;
                if !(open_position.is_finite()
                    && closed_position.is_finite()
                    && open_position != closed_position)
                {
                    return Err(invalid(
                        "gripper.open_position",
                        format!(
                            "open_position {open_position} and closed_position {closed_position} must be finite and differ"
                        ),
                    ));
                }
            }
            GripperConfig::ToolIo { service, pin, .. } => {
                check_topic_name(service).map_err(|reason| invalid("gripper.service", reason))?;
                if !(0..=17).contains(pin) {
                    return Err(invalid(
                        "gripper.pin",
                        format!(
                            "{pin} is not a UR digital output (0-7 standard, 8-15 configurable, 16-17 tool)"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// A ROS 2 name as ros2-client accepts it: absolute, `/`-separated tokens of letters, digits
/// and single underscores, not starting with a digit.
pub fn check_topic_name(name: &str) -> Result<(), String> {
    if !name.starts_with('/') {
        return Err(format!("{name:?} must be absolute (start with '/')"));
    }
    ros2_client::Name::parse(name)
        .map(drop)
        .map_err(|e| format!("{name:?} is not a valid ROS 2 name: {e:?}"))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn sample(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name)
    }

    #[test]
    fn every_sample_config_parses() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                BridgeConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
                seen += 1;
            }
        }
        assert!(seen >= 2, "expected ur3.toml and ur3e.toml in {dir:?}");
    }

    #[test]
    fn samples_match_their_model_rates() {
        let ur3 = BridgeConfig::load(&sample("ur3.toml")).unwrap();
        assert_eq!((ur3.model, ur3.rate_hz()), (RobotModel::Ur3, 125.0));
        let ur3e = BridgeConfig::load(&sample("ur3e.toml")).unwrap();
        assert_eq!((ur3e.model, ur3e.rate_hz()), (RobotModel::Ur3e, 500.0));
    }

    #[test]
    fn resolved_config_round_trips_through_toml() {
        for name in ["ur3.toml", "ur3e.toml"] {
            let cfg = BridgeConfig::load(&sample(name)).unwrap();
            let text = toml::to_string_pretty(&cfg).unwrap();
            assert_eq!(
                BridgeConfig::parse(&text, Path::new(name)).unwrap(),
                cfg,
                "{text}"
            );
        }
    }

    #[test]
    fn minimal_config_is_the_model_defaults() {
        let cfg = BridgeConfig::parse("model = \"ur3e\"\n", Path::new("x.toml")).unwrap();
        assert_eq!(cfg, BridgeConfig::for_model(RobotModel::Ur3e));
        assert_eq!(cfg.cameras.wrist.image, "/camera/wrist/color/image_raw");
    }

    #[test]
    fn errors_name_the_file_and_field() {
        let path = Path::new("/etc/fiveshot/ur3.toml");
        let err = BridgeConfig::parse("model = \"ur3\"\n[topics]\njoint_state = \"/x\"\n", path)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("/etc/fiveshot/ur3.toml") && err.contains("joint_state"),
            "{err}"
        );
        let err = BridgeConfig::parse("model = \"ur3\"\n[topics]\ncommand = \"no_slash\"\n", path)
            .unwrap_err()
            .to_string();
        assert!(err.contains("topics.command"), "{err}");
        let err = BridgeConfig::parse("model = \"ur3\"\njoint_state_timeout_ms = 5\n", path)
            .unwrap_err()
            .to_string();
        assert!(err.contains("joint_state_timeout_ms"), "{err}");
        let err = BridgeConfig::parse(
            "model = \"ur3\"\n[gripper]\nkind = \"tool_io\"\npin = 40\n",
            path,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("gripper.pin"), "{err}");
        let err = BridgeConfig::parse(
            "model = \"ur3\"\n[gripper]\nkind = \"tool_io\"\npins = 4\n",
            path,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("pins"), "{err}");
        let err = BridgeConfig::parse("model = \"ur5\"\n", path)
            .unwrap_err()
            .to_string();
        assert!(err.contains("ur5"), "{err}");
        let err = BridgeConfig::parse("model = \"ur3\"\n[motion]\nwatchdog_timeout_s = -1\n", path)
            .unwrap_err()
            .to_string();
        assert!(err.contains("motion") && err.contains("watchdog"), "{err}");
        let err = BridgeConfig::load(Path::new("/nonexistent/ur3.toml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("/nonexistent/ur3.toml"), "{err}");
    }
}
