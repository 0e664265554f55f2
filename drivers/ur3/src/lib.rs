//! The real UR3 on the fiveshot bus: `fiveshot ur3` bridges Universal_Robots_ROS2_Driver and
//! realsense-ros (over ros2-client, pure-Rust DDS, no ROS installation) to the same bus keys and
//! types `fiveshot sim` publishes, so teleop, recorder, review and policies cannot tell the two
//! apart.
//!
//! - [`BridgeConfig`] is the typed config file (model, rates, topic names, limits, gripper);
//!   samples in `drivers/ur3/config/`.
//! - [`Control`] is the control cycle without I/O: the shared `fiveshot-motion` controller at
//!   the controller rate, plus the gates only the real robot needs (robot mode, safety mode,
//!   program running, fresh joint states, tracking error). Clock injected; unit-tested alone.
//! - [`ros`] holds the ROS 2 node, its QoS choices and the joint-state reordering; [`Gripper`]
//!   drives the Robotiq 2F-85 through a topic or the UR tool IO.
//! - [`bridge::run`] wires them: a control thread polls ROS 2, forwards state to the bus, runs
//!   [`Control`] and streams `/forward_position_controller/commands`; each camera has a relay thread.
//!
//! docs/UR3.md has the design, the config, the watchdogs and the hardware bring-up.

pub mod bridge;
pub mod cli;
pub mod config;
pub mod control;
pub mod gripper;
pub mod ros;
pub mod ur_msgs;

pub use bridge::{BridgeError, RunReport, run};
pub use config::{BridgeConfig, ConfigError, GripperConfig};
pub use control::{Control, ControlConfig, CycleOutput, NotReady, RobotInputs};
pub use gripper::Gripper;
