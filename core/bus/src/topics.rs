//! Every key expression on the bus, the ROS 2 type it carries and its QoS.
//!
//! Keys are `fiveshot/<robot>/<suffix>`. The simulated and the real driver publish the same
//! topics with the same types, so no other process can tell them apart.

use std::fmt;
use std::marker::PhantomData;

use fiveshot_msgs::Message;
use fiveshot_msgs::fiveshot_msgs::{
    ActionChunk, Attention, EpisodeEvent, GripperState, RobotStatus, SafetyEvent, SkillChoice,
    Target,
};
use fiveshot_msgs::geometry_msgs::PoseStamped;
use fiveshot_msgs::rosgraph_msgs::Clock;
use fiveshot_msgs::sensor_msgs::{CameraInfo, CompressedImage, Image, JointState};
use fiveshot_msgs::tf2_msgs::TfMessage;
use zenoh::qos::{CongestionControl, Priority};

/// Prefix of every fiveshot key expression.
pub const ROOT: &str = "fiveshot";

/// The two cameras of the fiveshot setup.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Camera {
    /// Fixed camera on a tripod facing the robot (RealSense D435i on hardware).
    Front,
    /// Camera on the gripper.
    Wrist,
}

impl Camera {
    pub const ALL: [Camera; 2] = [Camera::Front, Camera::Wrist];

    pub fn name(self) -> &'static str {
        match self {
            Camera::Front => "front",
            Camera::Wrist => "wrist",
        }
    }
}

impl fmt::Display for Camera {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A typed topic: the key suffix, the message type `M` and the QoS it is published with.
pub struct Topic<M> {
    suffix: String,
    priority: Priority,
    express: bool,
    queue_depth: usize,
    congestion: CongestionControl,
    _message: PhantomData<fn() -> M>,
}

impl<M> fmt::Debug for Topic<M> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Topic")
            .field("suffix", &self.suffix)
            .field("type", &std::any::type_name::<M>())
            .finish()
    }
}

impl<M> Clone for Topic<M> {
    fn clone(&self) -> Self {
        Self {
            suffix: self.suffix.clone(),
            priority: self.priority,
            express: self.express,
            queue_depth: self.queue_depth,
            congestion: self.congestion,
            _message: PhantomData,
        }
    }
}

impl<M: Message> Topic<M> {
    fn new(suffix: impl Into<String>, class: Class) -> Self {
        // Congestion: a stream is dropped at a link whose queue stays full (a reader that
        // stopped reading), so no reader can stall the publisher (a driver's control loop)
        // or the other readers; on a healthy link nothing is dropped. Only episode markers
        // block: losing one would cut an episode, and apps, not control loops, send them.
        let (priority, express, queue_depth, congestion) = match class {
            // Commands: highest priority, never batched; latest wins at the driver.
            Class::Command => (Priority::RealTime, true, 1024, CongestionControl::Drop),
            Class::Marker => (Priority::RealTime, true, 1024, CongestionControl::Block),
            // Small, high-rate state: not batched, deep queue (500 Hz joint states).
            Class::State => (
                Priority::InteractiveHigh,
                true,
                4096,
                CongestionControl::Drop,
            ),
            // Images: ~1 MB each; a short queue bounds a slow reader's memory to ~64 MB.
            Class::Bulk => (Priority::DataHigh, false, 64, CongestionControl::Drop),
            Class::Event => (
                Priority::InteractiveLow,
                true,
                1024,
                CongestionControl::Drop,
            ),
        };
        Self {
            suffix: suffix.into(),
            priority,
            express,
            queue_depth,
            congestion,
            _message: PhantomData,
        }
    }

    /// A topic outside the fiveshot table (tools, benchmarks, extensions), with the QoS of
    /// small state messages or, with `bulk`, of images.
    pub fn custom(suffix: impl Into<String>, bulk: bool) -> Self {
        Self::new(suffix, if bulk { Class::Bulk } else { Class::State })
    }

    /// The part after `fiveshot/<robot>/`.
    pub fn suffix(&self) -> &str {
        &self.suffix
    }

    /// The full key expression for `robot`.
    pub fn key(&self, robot: &str) -> String {
        format!("{ROOT}/{robot}/{}", self.suffix)
    }

    /// ROS 2 type name of the payload.
    pub fn type_name(&self) -> &'static str {
        M::type_name()
    }

    pub fn priority(&self) -> Priority {
        self.priority
    }

    pub fn express(&self) -> bool {
        self.express
    }

    /// What a put does when a link's queue is full: drop for that link (streams, commands,
    /// driver events) or wait (episode markers).
    pub fn congestion(&self) -> CongestionControl {
        self.congestion
    }

    /// Messages a subscriber buffers before it back-pressures the publisher.
    pub fn queue_depth(&self) -> usize {
        self.queue_depth
    }
}

#[derive(Clone, Copy)]
enum Class {
    Command,
    /// Episode boundaries: never dropped.
    Marker,
    State,
    Bulk,
    Event,
}

/// `joint_states`: sensor_msgs/JointState at the controller rate.
pub fn joint_states() -> Topic<JointState> {
    Topic::new("joint_states", Class::State)
}

/// `camera/<name>/image`: sensor_msgs/Image (rgb8).
pub fn image(camera: Camera) -> Topic<Image> {
    Topic::new(format!("camera/{camera}/image"), Class::Bulk)
}

/// `camera/<name>/image/compressed`: sensor_msgs/CompressedImage (jpeg/png).
pub fn compressed_image(camera: Camera) -> Topic<CompressedImage> {
    Topic::new(format!("camera/{camera}/image/compressed"), Class::Bulk)
}

/// `camera/<name>/camera_info`: sensor_msgs/CameraInfo.
pub fn camera_info(camera: Camera) -> Topic<CameraInfo> {
    Topic::new(format!("camera/{camera}/camera_info"), Class::Event)
}

/// `gripper/state`: fiveshot_msgs/GripperState.
pub fn gripper_state() -> Topic<GripperState> {
    Topic::new("gripper/state", Class::State)
}

/// `tcp_pose`: geometry_msgs/PoseStamped, base_link_from_tcp.
pub fn tcp_pose() -> Topic<PoseStamped> {
    Topic::new("tcp_pose", Class::State)
}

/// `tf`: tf2_msgs/TFMessage.
pub fn tf() -> Topic<TfMessage> {
    Topic::new("tf", Class::State)
}

/// `target`: fiveshot_msgs/Target, the only topic that moves the arm.
pub fn target() -> Topic<Target> {
    Topic::new("target", Class::Command)
}

/// `episode/events`: fiveshot_msgs/EpisodeEvent (recording controls).
pub fn episode_events() -> Topic<EpisodeEvent> {
    Topic::new("episode/events", Class::Marker)
}

/// `clock`: rosgraph_msgs/Clock, the driver's time (simulation time in the simulator).
pub fn clock() -> Topic<Clock> {
    Topic::new("clock", Class::State)
}

/// `safety/events`: fiveshot_msgs/SafetyEvent from the motion layer.
pub fn safety_events() -> Topic<SafetyEvent> {
    Topic::new("safety/events", Class::Event)
}

/// `status`: fiveshot_msgs/RobotStatus, driver health.
pub fn status() -> Topic<RobotStatus> {
    Topic::new("status", Class::Event)
}

/// `policy/action_chunk`: fiveshot_msgs/ActionChunk from a running policy.
pub fn action_chunk() -> Topic<ActionChunk> {
    Topic::new("policy/action_chunk", Class::Event)
}

/// `policy/skill`: fiveshot_msgs/SkillChoice, the skill a running policy's prior chose at
/// each step and its probability (skill-conditioned policies only).
pub fn skill_choice() -> Topic<SkillChoice> {
    Topic::new("policy/skill", Class::Event)
}

/// `policy/attention`: fiveshot_msgs/Attention, where a running policy's task-aware encoder
/// looked at each step (policies with task tokens).
pub fn attention() -> Topic<Attention> {
    Topic::new("policy/attention", Class::Event)
}

/// One row of the key table: suffix, ROS 2 type, who publishes it.
#[derive(Debug, Clone)]
pub struct KeyRow {
    pub suffix: String,
    pub type_name: &'static str,
    pub publisher: &'static str,
    /// Decodes a payload as this row's type, discarding the value (for surveys).
    pub check: fn(&[u8]) -> Result<(), fiveshot_msgs::DecodeError>,
}

/// The full key table (docs/BUS.md is checked against it by a test).
pub fn table() -> Vec<KeyRow> {
    fn row<M: Message>(t: &Topic<M>, publisher: &'static str) -> KeyRow {
        KeyRow {
            suffix: t.suffix().to_owned(),
            type_name: M::type_name(),
            publisher,
            check: |bytes| fiveshot_msgs::decode::<M>(bytes).map(drop),
        }
    }
    let mut rows = vec![
        row(&joint_states(), "driver"),
        row(&gripper_state(), "driver"),
        row(&tcp_pose(), "driver"),
        row(&tf(), "driver"),
        row(&clock(), "driver"),
        row(&status(), "driver"),
        row(&safety_events(), "driver"),
    ];
    for camera in Camera::ALL {
        rows.push(row(&image(camera), "driver"));
        rows.push(row(&compressed_image(camera), "driver"));
        rows.push(row(&camera_info(camera), "driver"));
    }
    rows.push(row(&target(), "teleop, expert, policy"));
    rows.push(row(&episode_events(), "teleop, expert, policy"));
    rows.push(row(&action_chunk(), "policy"));
    rows.push(row(&skill_choice(), "policy"));
    rows.push(row(&attention(), "policy"));
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_namespaced_by_robot() {
        assert_eq!(joint_states().key("ur3"), "fiveshot/ur3/joint_states");
        assert_eq!(
            image(Camera::Wrist).key("lab1"),
            "fiveshot/lab1/camera/wrist/image"
        );
        assert_eq!(
            camera_info(Camera::Front).key("ur3"),
            "fiveshot/ur3/camera/front/camera_info"
        );
        assert_eq!(target().key("ur3"), "fiveshot/ur3/target");
        assert_eq!(
            episode_events().type_name(),
            "fiveshot_msgs/msg/EpisodeEvent"
        );
    }

    #[test]
    fn suffixes_are_unique() {
        let rows = table();
        let mut suffixes: Vec<_> = rows.iter().map(|r| r.suffix.as_str()).collect();
        suffixes.sort_unstable();
        suffixes.dedup();
        assert_eq!(suffixes.len(), rows.len());
    }

    /// docs/BUS.md documents every key with its type; keep the two in step.
    #[test]
    fn bus_doc_lists_every_key() {
        let doc_path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/BUS.md");
        let doc = std::fs::read_to_string(doc_path).expect("docs/BUS.md");
        for row in table() {
            let line = format!("| `{}` | `{}` |", row.suffix, row.type_name);
            assert!(
                doc.contains(&line),
                "docs/BUS.md lacks the row starting {line}"
            );
        }
    }
}
