//! What the simulated driver publishes, as messages: built here once, so that `fiveshot sim` on
//! the bus and in-process recorders (`fiveshot corpus`) cannot drift apart. Every message is
//! stamped with simulation time.

use fiveshot_bus::Camera;
use fiveshot_motion::MotionState;
use fiveshot_msgs::builtin_interfaces::Time;
use fiveshot_msgs::fiveshot_msgs::{GripperState, RobotStatus};
use fiveshot_msgs::geometry_msgs::{Pose, PoseStamped, Transform, TransformStamped};
use fiveshot_msgs::rosgraph_msgs::Clock;
use fiveshot_msgs::sensor_msgs::{CameraInfo, Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_msgs::tf2_msgs::TfMessage;
use fiveshot_robot::JOINT_NAMES;
use nalgebra::Isometry3;

use crate::scene::{FRONT_FOVY_DEG, WRIST_FOVY_DEG};
use crate::sim::{Frame, RobotState, Sim};

/// Simulated seconds between two `status` messages.
pub const STATUS_PERIOD_S: f64 = 0.5;

/// The messages published after every controller cycle.
#[derive(Clone, Debug, PartialEq)]
pub struct CycleMessages {
    pub clock: Clock,
    pub joint_states: JointState,
    pub gripper: GripperState,
    pub tcp_pose: PoseStamped,
}

/// The messages published for one rendered camera frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameMessages {
    pub camera: Camera,
    pub info: CameraInfo,
    pub image: Image,
}

/// `<camera>_camera_color_optical_frame`.
pub fn camera_frame_id(camera: Camera) -> String {
    format!("{camera}_camera_color_optical_frame")
}

/// Clock, joint states, gripper state and TCP pose for the measured `state`.
pub fn cycle_messages(sim: &Sim, state: &RobotState) -> CycleMessages {
    let t = state.stamp_s;
    let commanded = sim
        .last_setpoint()
        .map_or(state.gripper_opening_m, |s| s.gripper_opening_m);
    CycleMessages {
        clock: Clock {
            clock: Time::from_secs_f64(t),
        },
        joint_states: JointState {
            header: Header::at_secs(t, "base_link"),
            name: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
            position: state.position_rad.to_vec(),
            velocity: state.velocity_rad_s.to_vec(),
            effort: state.effort_nm.to_vec(),
        },
        gripper: GripperState {
            header: Header::at_secs(t, "tool0"),
            opening_m: state.gripper_opening_m,
            velocity_m_s: state.gripper_velocity_m_s,
            commanded_opening_m: commanded,
            force_n: 0.0,
            // Stopped well short of a closing command: something is between the pads.
            object_detected: commanded < state.gripper_opening_m - 0.003
                && state.gripper_velocity_m_s.abs() < 1e-3,
        },
        tcp_pose: PoseStamped {
            header: Header::at_secs(t, "base_link"),
            pose: Pose::from_isometry(&state.base_link_from_tcp),
        },
    }
}

/// The pinhole `CameraInfo` of `camera` at `width` x `height`, stamped `stamp_s`.
pub fn camera_info(camera: Camera, stamp_s: f64, width: u32, height: u32) -> CameraInfo {
    let fovy_deg = match camera {
        Camera::Front => FRONT_FOVY_DEG,
        Camera::Wrist => WRIST_FOVY_DEG,
    };
    CameraInfo::pinhole(
        Header::at_secs(stamp_s, camera_frame_id(camera)),
        width,
        height,
        fovy_deg.to_radians(),
    )
}

/// Camera info and the rgb8 image of one frame, both stamped with the frame's instant.
pub fn frame_messages(frame: Frame) -> FrameMessages {
    let info = camera_info(frame.camera, frame.stamp_s, frame.width, frame.height);
    FrameMessages {
        camera: frame.camera,
        image: Image::rgb8(info.header.clone(), frame.width, frame.height, frame.rgb),
        info,
    }
}

fn transform(stamp_s: f64, child: String, pose: &Isometry3<f64>) -> TransformStamped {
    TransformStamped {
        header: Header::at_secs(stamp_s, "base_link"),
        child_frame_id: child,
        transform: Transform::from_isometry(pose),
    }
}

/// The TCP and both camera optical frames in base_link, at the frame instant (link frames follow
/// from joint_states and the URDF, as robot_state_publisher does).
pub fn transforms(sim: &Sim, state: &RobotState) -> TfMessage {
    let t = state.stamp_s;
    let mut transforms = vec![transform(t, "tcp".into(), &state.base_link_from_tcp)];
    for camera in Camera::ALL {
        if let Some(pose) = sim.camera_pose(camera) {
            transforms.push(transform(t, camera_frame_id(camera), &pose));
        }
    }
    TfMessage { transforms }
}

/// The driver status; `real_time_factor` is simulated over wall seconds so far.
pub fn status(sim: &Sim, real_time_factor: f64) -> RobotStatus {
    let state = match sim.last_setpoint().map(|s| s.state) {
        Some(MotionState::Tracking) => "tracking",
        Some(MotionState::Stopping) => "stopping",
        _ => "holding",
    };
    RobotStatus {
        header: Header::at_secs(sim.time_s(), "base_link"),
        robot_model: sim.config().model.name().into(),
        driver: "sim".into(),
        motion_state: state.into(),
        motion_enabled: true,
        program_running: true,
        safety_mode: "NORMAL".into(),
        speed_scaling: 1.0,
        real_time_factor,
    }
}
