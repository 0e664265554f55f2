//! Entity paths and timelines of a reviewed episode: one place, shared by the logger, the
//! blueprint, the tests and docs/REVIEW.md.

/// Capture time: the header stamp of each message (the driver's clock; simulation time in the
/// simulator, so a duration from 0; Unix time on hardware, so a timestamp).
pub const TIMELINE_CAPTURE: &str = "capture_time";
/// Frame index: the number of primary-camera frames (front, else the first camera) seen so far,
/// set on every message, so stepping the frame timeline steps camera frame by camera frame.
pub const TIMELINE_FRAME: &str = "frame";
/// Session time (live review only): time since the review started, at each message's
/// arrival. Monotonic across `sim/reset`s, which restart capture time at 0 for every episode,
/// so a whole session (five demonstrations and the rollouts of `fiveshot demo`) scrubs in
/// order; the live layout's time panel opens on it.
pub const TIMELINE_SESSION: &str = "session_time";
/// Segment (live review only): how many times the robot's clock restarted (scene resets) so
/// far: segment `n` is the `n`-th scene of the session, whose capture times start again.
pub const TIMELINE_SEGMENT: &str = "segment";

/// Camera images: `cameras/<name>` (raw `Image` or JPEG/PNG `EncodedImage`).
pub fn camera(name: &str) -> String {
    format!("cameras/{name}")
}

/// Measured joint positions, rad: `plots/joints/position/<joint>`.
pub fn joint_position(joint: &str) -> String {
    format!("plots/joints/position/{joint}")
}

/// Measured joint velocities, rad/s: `plots/joints/velocity/<joint>`.
pub fn joint_velocity(joint: &str) -> String {
    format!("plots/joints/velocity/{joint}")
}

/// Commanded joint positions (MODE_JOINTS targets), rad: beside the measured ones.
pub fn joint_command(joint: &str) -> String {
    format!("plots/joints/position/{joint}_commanded")
}

/// Measured gripper opening, m.
pub const GRIPPER_OPENING: &str = "plots/gripper/opening_m";
/// Gripper opening the driver was told to reach (`GripperState.commanded_opening_m`), m.
pub const GRIPPER_COMMANDED: &str = "plots/gripper/commanded_m";
/// Gripper opening in the targets (`Target.gripper_opening_m` where `has_gripper`), m.
pub const GRIPPER_TARGET: &str = "plots/gripper/target_m";
/// Measured TCP position, m, per axis: `plots/tcp/<x|y|z>`.
pub fn tcp_axis(axis: &str) -> String {
    format!("plots/tcp/{axis}")
}
/// Commanded TCP position (MODE_TCP_POSE targets), m, per axis, beside the measured one.
pub fn tcp_target_axis(axis: &str) -> String {
    format!("plots/tcp/{axis}_commanded")
}
/// The first action of each policy action chunk, per action dimension.
pub fn policy_action(name: &str) -> String {
    format!("plots/policy/{name}")
}

/// The 3D scene. The URDF goes under `world/<robot name>` (Rerun's URDF importer layout).
pub const WORLD: &str = "world";
/// Per-joint transforms of the URDF, one entity per joint, animated by the joint states.
pub fn joint_transform(joint: &str) -> String {
    format!("world/joint_transforms/{joint}")
}
/// The measured TCP path (FK of the joint states), in `base_link`: a growing line strip.
pub const TCP_PATH: &str = "world/tcp/measured";
/// The current measured TCP position, in `base_link`.
pub const TCP_NOW: &str = "world/tcp/now";
/// Commanded TCP poses (MODE_TCP_POSE targets), in `base_link`: points.
pub const TCP_TARGETS: &str = "world/tcp/commanded";
/// The latest policy action chunk's predicted TCP positions, in `base_link`: a line strip from
/// the TCP the chunk was predicted at through each step's position, logged at the chunk's
/// stamp (so scrubbing shows where the policy meant to go next, beside where it went).
pub const TCP_PREDICTED: &str = "world/tcp/predicted";

/// Episode events, safety events, driver status changes: a text log.
pub const EVENTS: &str = "events";
/// Episode metadata (`fiveshot.episode` + `fiveshot.result`) as a markdown document.
pub const METADATA: &str = "episode/metadata";
/// The sync report (`fiveshot.sync`) as a markdown document.
pub const SYNC: &str = "episode/sync";

/// The model's side: skill codes and attention grids (below; the attention overlays sit under
/// the cameras, [`attention_overlay`]).
pub const POLICY: &str = "policy";

/// One residual-VQ level's code over time (level 1 the coarse one): `source` is `prior` (the
/// codes a rollout's skill prior chose, recorded in its action chunks) or `encoder` (the
/// frozen Stage I encoder's labels of every sample, `--skills`).
pub fn skill_level(source: &str, level: usize) -> String {
    format!("policy/skill/{source}/level_{level}")
}

/// The prior's probability of its level-`level` code (level 2 given level 1), 0-1, from a
/// rollout's `/policy/skill`: beside, not inside, the codes' plot (another scale).
pub fn skill_probability(level: usize) -> String {
    format!("policy/skill_probability/level_{level}")
}

/// The task-aware encoder's attention over camera `camera`'s tokens, as a heat overlay above
/// the image: `cameras/<camera>/attention` (a child of the camera, so its view shows both).
pub fn attention_overlay(camera: &str) -> String {
    format!("cameras/{camera}/attention")
}

/// The same per instruction query, as a tensor `[queries, rows, cols]`:
/// `policy/attention/<camera>`.
pub fn attention_grid(camera: &str) -> String {
    format!("policy/attention/{camera}")
}

/// The encoder's label where it changes, as text (`skill 3·7`).
pub const SKILL_TEXT: &str = "policy/skill/encoder/changes";
