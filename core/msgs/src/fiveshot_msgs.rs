//! `fiveshot_msgs`: our own few types. Their definitions are written as ROS 2 `.msg` files would
//! be, so a ROS 2 package with these files can decode the same bytes.

use serde::{Deserialize, Serialize};

use crate::geometry_msgs::{POSE, Pose, TWIST, Twist};
use crate::std_msgs::{HEADER, Header};

/// `fiveshot_msgs/msg/Target`: what teleop devices, experts and policies send to the driver's
/// motion layer, which does IK, limits and smoothing.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Target {
    pub header: Header,
    pub mode: u8,
    pub joint_names: Vec<String>,
    pub joint_positions: Vec<f64>,
    pub tcp_pose: Pose,
    pub tcp_twist: Twist,
    pub has_gripper: bool,
    pub gripper_opening_m: f64,
    pub source: String,
}
crate::ros_message!(Target, TARGET, "fiveshot_msgs/msg/Target", [HEADER, POSE, TWIST],
"# A motion target for the driver's motion layer (Ruckig + safety limits), plus a gripper command.
# The driver holds the last valid target and stops the arm if no target arrives for 100 ms.
uint8 MODE_JOINTS=0
uint8 MODE_TCP_POSE=1
uint8 MODE_TCP_TWIST=2
uint8 MODE_STOP=3
uint8 MODE_GRIPPER_ONLY=4
std_msgs/Header header            # stamp: when the command was issued; frame_id: base_link
uint8 mode
string[] joint_names              # MODE_JOINTS: names of joint_positions (empty: driver order)
float64[] joint_positions         # MODE_JOINTS: rad
geometry_msgs/Pose tcp_pose       # MODE_TCP_POSE: base_link_from_tcp
geometry_msgs/Twist tcp_twist     # MODE_TCP_TWIST: TCP velocity in base_link, m/s and rad/s
bool has_gripper                  # whether gripper_opening_m is a command
float64 gripper_opening_m         # 0 closed .. 0.085 open
string source                     # sending app: teleop/keyboard, expert, policy, ...
");

impl Target {
    pub const MODE_JOINTS: u8 = 0;
    pub const MODE_TCP_POSE: u8 = 1;
    pub const MODE_TCP_TWIST: u8 = 2;
    pub const MODE_STOP: u8 = 3;
    pub const MODE_GRIPPER_ONLY: u8 = 4;

    /// A TCP-pose target (`base_link_from_tcp`) with a gripper command, issued at `stamp_s` by
    /// `source`: what teleop devices, the expert and policies send.
    pub fn tcp_pose(
        base_from_tcp: &nalgebra::Isometry3<f64>,
        gripper_opening_m: f64,
        stamp_s: f64,
        source: &str,
    ) -> Self {
        Self {
            header: Header::at_secs(stamp_s, "base_link"),
            mode: Self::MODE_TCP_POSE,
            tcp_pose: Pose::from_isometry(base_from_tcp),
            has_gripper: true,
            gripper_opening_m,
            source: source.to_owned(),
            ..Self::default()
        }
    }
}

/// `fiveshot_msgs/msg/GripperState`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GripperState {
    pub header: Header,
    pub opening_m: f64,
    pub velocity_m_s: f64,
    pub commanded_opening_m: f64,
    pub force_n: f64,
    pub object_detected: bool,
}
crate::ros_message!(
    GripperState,
    GRIPPER_STATE,
    "fiveshot_msgs/msg/GripperState",
    [HEADER],
    "# Parallel-jaw gripper state (Robotiq 2F-85 style).
std_msgs/Header header
float64 opening_m                 # distance between the pads
float64 velocity_m_s
float64 commanded_opening_m
float64 force_n                   # grip force, 0 when unknown
bool object_detected              # fingers stopped before reaching the command
"
);

/// `fiveshot_msgs/msg/EpisodeEvent`: recording controls from teleop devices, for the recorder.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEvent {
    pub header: Header,
    pub kind: u8,
    pub episode_index: u32,
    pub task_id: String,
    pub instruction: String,
    pub seed: u64,
    /// Layout tier of the simulated scene (`paper`, `wide`), empty on hardware.
    pub tier: String,
    pub operator_name: String,
    pub note: String,
}
crate::ros_message!(
    EpisodeEvent,
    EPISODE_EVENT,
    "fiveshot_msgs/msg/EpisodeEvent",
    [HEADER],
    "# Recording control, published by teleop (or the expert / policy runner) for the recorder.
uint8 START=0
uint8 END_SUCCESS=1
uint8 END_FAILURE=2
uint8 DISCARD=3
uint8 NEXT_TASK=4
uint8 QUIT=5
std_msgs/Header header
uint8 kind
uint32 episode_index
string task_id
string instruction
uint64 seed                       # scene seed (simulation), 0 on hardware
string tier                       # layout tier of the simulated scene (paper, wide), empty on hardware
string operator_name
string note
"
);

impl EpisodeEvent {
    pub const START: u8 = 0;
    pub const END_SUCCESS: u8 = 1;
    pub const END_FAILURE: u8 = 2;
    pub const DISCARD: u8 = 3;
    pub const NEXT_TASK: u8 = 4;
    pub const QUIT: u8 = 5;
}

/// `fiveshot_msgs/msg/ActionChunk`: a policy's predicted chunk of future actions.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    pub header: Header,
    pub dt_s: f64,
    pub horizon: u32,
    pub action_dim: u32,
    pub action_names: Vec<String>,
    pub actions: Vec<f64>,
    pub skill_codes: Vec<i32>,
}
crate::ros_message!(
    ActionChunk,
    ACTION_CHUNK,
    "fiveshot_msgs/msg/ActionChunk",
    [HEADER],
    "# H future actions predicted at header.stamp, dt_s apart.
std_msgs/Header header
float64 dt_s
uint32 horizon
uint32 action_dim
string[] action_names             # one per action dimension
float64[] actions                 # row-major, horizon x action_dim
int32[] skill_codes               # residual-VQ indices chosen by the skill prior, coarse first
"
);

/// `fiveshot_msgs/msg/SkillChoice`: the skill a policy's prior chose at one policy step, and
/// how sure it was.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SkillChoice {
    pub header: Header,
    pub codes: Vec<i32>,
    pub probabilities: Vec<f32>,
}
crate::ros_message!(
    SkillChoice,
    SKILL_CHOICE,
    "fiveshot_msgs/msg/SkillChoice",
    [HEADER],
    "# The skill a policy's skill prior chose for the observation at header.stamp (the stamp of
# the action chunk it conditioned).
std_msgs/Header header
int32[] codes                     # residual-VQ indices, coarse first
float32[] probabilities           # the prior's probability of each code (level n given the codes before it), 0-1
"
);

/// `fiveshot_msgs/msg/Attention`: where a policy's task-aware encoder looked: the attention of
/// each instruction query over each camera's grid of visual tokens (the paper's eq. 3).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Attention {
    pub header: Header,
    pub cameras: Vec<String>,
    pub queries: u32,
    pub rows: u32,
    pub cols: u32,
    pub weights: Vec<f32>,
}
crate::ros_message!(
    Attention,
    ATTENTION,
    "fiveshot_msgs/msg/Attention",
    [HEADER],
    "# Where a policy's task-aware encoder looked for the observation at header.stamp: the
# softmax attention of each instruction query over every camera's rows x cols visual tokens
# (token (r, c) covers that cell of the camera image, row 0 at the top).
std_msgs/Header header
string[] cameras                  # camera names, in weight order
uint32 queries
uint32 rows
uint32 cols
float32[] weights                 # [camera][query][row][col]; each query sums to 1 over all cameras
"
);

impl Attention {
    /// Camera `camera`'s weights of query `query` (`rows * cols`, row-major), if in range.
    pub fn grid(&self, camera: usize, query: usize) -> Option<&[f32]> {
        let cells = self.rows as usize * self.cols as usize;
        let start = (camera * self.queries as usize + query) * cells;
        self.weights.get(start..start + cells)
    }

    /// Whether `weights` holds exactly `cameras x queries x rows x cols` values.
    pub fn is_consistent(&self) -> bool {
        self.cameras.len() as u64
            * u64::from(self.queries)
            * u64::from(self.rows)
            * u64::from(self.cols)
            == self.weights.len() as u64
    }
}

/// `fiveshot_msgs/msg/SafetyEvent`: a target rejected or a stop triggered by the motion layer.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SafetyEvent {
    pub header: Header,
    pub rule: String,
    pub message: String,
    pub joint: String,
    pub value: f64,
    pub limit: f64,
    pub action: u8,
}
crate::ros_message!(SafetyEvent, SAFETY_EVENT, "fiveshot_msgs/msg/SafetyEvent", [HEADER],
"# A safety rule fired in the driver's motion layer.
uint8 REJECTED=0                  # the target was refused; the arm keeps the last valid one
uint8 STOPPED=1                   # the arm performed a controlled stop and holds
std_msgs/Header header
string rule                       # out_of_limit, workspace, below_floor, non_finite, ik, watchdog, ...
string message                    # human-readable explanation
string joint                      # joint or axis concerned, empty if none
float64 value
float64 limit
uint8 action
");

impl SafetyEvent {
    pub const REJECTED: u8 = 0;
    pub const STOPPED: u8 = 1;
}

/// `fiveshot_msgs/msg/RobotStatus`: driver health, for teleop status lines and the recorder.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RobotStatus {
    pub header: Header,
    pub robot_model: String,
    pub driver: String,
    pub motion_state: String,
    pub motion_enabled: bool,
    pub program_running: bool,
    pub safety_mode: String,
    pub speed_scaling: f64,
    pub real_time_factor: f64,
}
crate::ros_message!(
    RobotStatus,
    ROBOT_STATUS,
    "fiveshot_msgs/msg/RobotStatus",
    [HEADER],
    "# Driver health, published at a few Hz.
std_msgs/Header header
string robot_model                # ur3, ur3e
string driver                     # sim, ros2
string motion_state               # tracking, stopping, holding
bool motion_enabled               # false while the driver refuses targets
bool program_running              # hardware: External Control running; sim: true
string safety_mode                # NORMAL, PROTECTIVE_STOP, ...
float64 speed_scaling             # 0..1
float64 real_time_factor          # sim: simulated seconds per wall second; hardware: 1
"
);
