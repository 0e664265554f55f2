//! The ROS 2 side: a ros2-client (RustDDS) node with the UR driver's and the cameras' topics, the
//! QoS each needs, and the joint-state reordering.
//!
//! QoS choices (a reader matches a writer only if the writer offers at least what it asks):
//! - streams (joint states, speed scaling, TCP pose, images): best-effort, volatile, keep-last;
//!   a best-effort reader matches reliable and best-effort writers alike, and old samples are
//!   worthless.
//! - robot mode, safety mode, program running: reliable, transient-local, keep-last 1, as the
//!   driver latches them (published on change only: a late joiner must get the last value).
//! - the position command: reliable (the forward command controller's reader is reliable and
//!   would not match a best-effort writer), volatile, keep-last 1 (only the newest command
//!   matters; never block the control loop on a full window).

use fiveshot_msgs::geometry_msgs::PoseStamped;
use fiveshot_msgs::sensor_msgs::{CameraInfo, Image, JointState};
use fiveshot_msgs::std_msgs::{Bool, Float64, Float64MultiArray};
use fiveshot_robot::{JOINT_NAMES, Joints};
use ros2_client::dds::{Context, ContextOptions, Node, Publisher, Subscription};
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{MessageTypeName, Name, NodeName, NodeOptions, QosProfile};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::config::BridgeConfig;
use crate::ur_msgs::{RobotMode, SafetyMode};

/// A ROS 2 entity that could not be created; names the topic.
#[derive(Debug, thiserror::Error)]
pub enum RosError {
    #[error("ROS 2 (DDS) context, domain {domain_id}: {reason}")]
    Context { domain_id: u16, reason: String },
    #[error("ROS 2 node {name}: {reason}")]
    Node { name: String, reason: String },
    #[error("ROS 2 topic {topic} ({type_name}): {reason}")]
    Topic {
        topic: String,
        type_name: String,
        reason: String,
    },
}

/// Streams: best-effort, volatile, the newest `depth` samples.
pub fn stream_qos(depth: usize) -> QosProfile {
    QosProfile::subscription_default()
        .reliability_best_effort()
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
}

/// Latched status topics of `io_and_status_controller`.
pub fn latched_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability_reliable(WhenFull::Fail)
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 })
}

/// The streamed joint command.
pub fn command_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability(Reliability::Reliable {
            when_full: WhenFull::Fail,
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 1 })
}

/// The ROS 2 type name of a `fiveshot-msgs` type (`sensor_msgs/msg/JointState` ->
/// `sensor_msgs`, `JointState`; on the wire `sensor_msgs::msg::dds_::JointState_`).
pub fn type_name<M: fiveshot_msgs::Message>() -> MessageTypeName {
    let full = M::type_name();
    let mut parts = full.split('/');
    let package = parts.next().unwrap_or_default();
    let ty = parts.next_back().unwrap_or_default();
    MessageTypeName::new(package, ty)
}

/// A node plus helpers that name the topic in every error.
pub struct RosNode {
    // Dropping the context ends the DDS participant; keep it with the node.
    context: Context,
    node: Node,
}

impl std::fmt::Debug for RosNode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RosNode")
            .field("name", &self.node.fully_qualified_name())
            .finish_non_exhaustive()
    }
}

impl RosNode {
    /// A DDS participant in `domain_id` with one node `/<name>`.
    pub fn new(domain_id: u16, name: &str) -> Result<Self, RosError> {
        let context =
            Context::with_options(ContextOptions::new().domain_id(domain_id)).map_err(|e| {
                RosError::Context {
                    domain_id,
                    reason: e.to_string(),
                }
            })?;
        let node_err = |reason: String| RosError::Node {
            name: name.to_owned(),
            reason,
        };
        let node_name = NodeName::new("/", name).map_err(|e| node_err(format!("{e:?}")))?;
        let node = context
            .new_node(node_name, NodeOptions::new().enable_rosout(false))
            .map_err(|e| node_err(e.to_string()))?;
        Ok(Self { context, node })
    }

    /// The DDS participant's context (graph queries in tests and diagnostics).
    pub fn context(&self) -> &Context {
        &self.context
    }

    fn topic(
        &mut self,
        topic: &str,
        type_name: &MessageTypeName,
        qos: &QosProfile,
    ) -> Result<ros2_client::dds::rustdds::Topic, RosError> {
        let err = |reason: String| RosError::Topic {
            topic: topic.to_owned(),
            type_name: type_name.dds_msg_type(),
            reason,
        };
        let name = Name::parse(topic).map_err(|e| err(format!("{e:?}")))?;
        self.node
            .create_topic(&name, type_name.clone(), qos)
            .map_err(|e| err(e.to_string()))
    }

    /// Subscribes `topic` with type `type_name`.
    pub fn subscribe_as<M: DeserializeOwned + 'static>(
        &mut self,
        topic: &str,
        type_name: &MessageTypeName,
        qos: QosProfile,
    ) -> Result<Subscription<M>, RosError> {
        let t = self.topic(topic, type_name, &qos)?;
        self.node
            .create_subscription(&t, Some(qos))
            .map_err(|e| RosError::Topic {
                topic: topic.to_owned(),
                type_name: type_name.dds_msg_type(),
                reason: e.to_string(),
            })
    }

    /// Publishes `topic` with type `type_name`.
    pub fn publish_as<M: Serialize>(
        &mut self,
        topic: &str,
        type_name: &MessageTypeName,
        qos: QosProfile,
    ) -> Result<Publisher<M>, RosError> {
        let t = self.topic(topic, type_name, &qos)?;
        self.node
            .create_publisher(&t, Some(qos))
            .map_err(|e| RosError::Topic {
                topic: topic.to_owned(),
                type_name: type_name.dds_msg_type(),
                reason: e.to_string(),
            })
    }

    /// Subscribes a `fiveshot-msgs` type under its standard ROS 2 name.
    pub fn subscribe<M: fiveshot_msgs::Message>(
        &mut self,
        topic: &str,
        qos: QosProfile,
    ) -> Result<Subscription<M>, RosError> {
        self.subscribe_as(topic, &type_name::<M>(), qos)
    }

    /// Publishes a `fiveshot-msgs` type under its standard ROS 2 name.
    pub fn publish<M: fiveshot_msgs::Message>(
        &mut self,
        topic: &str,
        qos: QosProfile,
    ) -> Result<Publisher<M>, RosError> {
        self.publish_as(topic, &type_name::<M>(), qos)
    }

    /// The underlying node (services).
    pub fn node_mut(&mut self) -> &mut Node {
        &mut self.node
    }
}

/// `ur_dashboard_msgs/msg/RobotMode`.
pub fn robot_mode_type() -> MessageTypeName {
    MessageTypeName::new("ur_dashboard_msgs", "RobotMode")
}

/// `ur_dashboard_msgs/msg/SafetyMode`.
pub fn safety_mode_type() -> MessageTypeName {
    MessageTypeName::new("ur_dashboard_msgs", "SafetyMode")
}

/// Everything the control thread reads and writes on the ROS 2 side.
pub struct UrTopics {
    pub joint_states: Subscription<JointState>,
    pub speed_scaling: Subscription<Float64>,
    pub robot_mode: Subscription<RobotMode>,
    pub safety_mode: Subscription<SafetyMode>,
    pub program_running: Subscription<Bool>,
    pub tcp_pose: Subscription<PoseStamped>,
    pub command: Publisher<Float64MultiArray>,
}

impl std::fmt::Debug for UrTopics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UrTopics").finish_non_exhaustive()
    }
}

impl UrTopics {
    pub fn new(ros: &mut RosNode, cfg: &BridgeConfig) -> Result<Self, RosError> {
        let t = &cfg.topics;
        Ok(Self {
            // Deep enough for a few cycles of 500 Hz states between two polls.
            joint_states: ros.subscribe(&t.joint_states, stream_qos(16))?,
            speed_scaling: ros.subscribe(&t.speed_scaling, stream_qos(4))?,
            robot_mode: ros.subscribe_as(&t.robot_mode, &robot_mode_type(), latched_qos())?,
            safety_mode: ros.subscribe_as(&t.safety_mode, &safety_mode_type(), latched_qos())?,
            program_running: ros.subscribe(&t.program_running, latched_qos())?,
            tcp_pose: ros.subscribe(&t.tcp_pose, stream_qos(4))?,
            command: ros.publish(&t.command, command_qos())?,
        })
    }
}

/// One camera's subscriptions.
pub struct CameraTopics {
    pub image: Subscription<Image>,
    pub camera_info: Subscription<CameraInfo>,
}

impl std::fmt::Debug for CameraTopics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraTopics").finish_non_exhaustive()
    }
}

impl CameraTopics {
    pub fn new(ros: &mut RosNode, cfg: &crate::config::CameraTopics) -> Result<Self, RosError> {
        Ok(Self {
            // Keep only the newest frames: a slow bus never queues stale images.
            image: ros.subscribe(&cfg.image, stream_qos(2))?,
            camera_info: ros.subscribe(&cfg.camera_info, stream_qos(2))?,
        })
    }
}

/// Takes every sample waiting in `sub`; read errors are returned after the good samples.
pub fn take_all<M: DeserializeOwned + 'static>(sub: &Subscription<M>) -> (Vec<M>, Option<String>) {
    let mut out = Vec::new();
    // Bounded: a flood cannot keep the control loop here.
    for _ in 0..256 {
        match sub.take() {
            Ok(Some((msg, _info))) => out.push(msg),
            Ok(None) => return (out, None),
            Err(e) => return (out, Some(e.to_string())),
        }
    }
    (out, None)
}

/// A `/joint_states` message that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JointStateError {
    #[error("joint state lacks {0:?}")]
    MissingJoint(String),
    #[error("joint state has {positions} positions for {names} names")]
    Lengths { names: usize, positions: usize },
    #[error("joint state {joint:?} position is not finite")]
    NonFinite { joint: String },
}

/// The arm's joints out of a `/joint_states` message, in `JOINT_NAMES` order (the UR driver
/// publishes them sorted by name, with its tf_prefix).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmJoints {
    pub position_rad: Joints,
    pub velocity_rad_s: Joints,
    pub effort: Joints,
}

/// Picks the arm joints out of `msg`. Velocity and effort are optional (zeros when absent).
pub fn arm_joints(msg: &JointState, prefix: &str) -> Result<ArmJoints, JointStateError> {
    if msg.position.len() != msg.name.len() {
        return Err(JointStateError::Lengths {
            names: msg.name.len(),
            positions: msg.position.len(),
        });
    }
    let mut out = ArmJoints {
        position_rad: [0.0; 6],
        velocity_rad_s: [0.0; 6],
        effort: [0.0; 6],
    };
    for (i, joint) in JOINT_NAMES.iter().enumerate() {
        let full = format!("{prefix}{joint}");
        let k = msg
            .name
            .iter()
            .position(|n| *n == full)
            .ok_or(JointStateError::MissingJoint(full.clone()))?;
        let q = msg.position[k];
        if !q.is_finite() {
            return Err(JointStateError::NonFinite { joint: full });
        }
        out.position_rad[i] = q;
        let finite = |v: Option<&f64>| v.copied().filter(|x| x.is_finite()).unwrap_or(0.0);
        if msg.velocity.len() == msg.name.len() {
            out.velocity_rad_s[i] = finite(msg.velocity.get(k));
        }
        if msg.effort.len() == msg.name.len() {
            out.effort[i] = finite(msg.effort.get(k));
        }
    }
    Ok(out)
}

/// Position of one named joint in `msg`, if present and finite.
pub fn joint_position(msg: &JointState, name: &str) -> Option<f64> {
    let k = msg.name.iter().position(|n| n == name)?;
    msg.position.get(k).copied().filter(|v| v.is_finite())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn type_names_are_the_standard_dds_ones() {
        assert_eq!(
            type_name::<JointState>().dds_msg_type(),
            "sensor_msgs::msg::dds_::JointState_"
        );
        assert_eq!(
            type_name::<Float64MultiArray>().dds_msg_type(),
            "std_msgs::msg::dds_::Float64MultiArray_"
        );
        assert_eq!(
            robot_mode_type().dds_msg_type(),
            "ur_dashboard_msgs::msg::dds_::RobotMode_"
        );
    }

    #[test]
    fn joints_are_reordered_and_prefixed() {
        let mut names: Vec<String> = JOINT_NAMES.iter().map(|n| format!("ur_{n}")).collect();
        names.sort();
        let position: Vec<f64> = names
            .iter()
            .map(|n| JOINT_NAMES.iter().position(|j| n.ends_with(j)).unwrap() as f64)
            .collect();
        let msg = JointState {
            name: names,
            position,
            ..JointState::default()
        };
        let arm = arm_joints(&msg, "ur_").unwrap();
        assert_eq!(arm.position_rad, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(arm.velocity_rad_s, [0.0; 6]);
        assert!(matches!(
            arm_joints(&msg, ""),
            Err(JointStateError::MissingJoint(_))
        ));
        let mut bad = msg.clone();
        bad.position[3] = f64::NAN;
        assert!(matches!(
            arm_joints(&bad, "ur_"),
            Err(JointStateError::NonFinite { .. })
        ));
    }
}
