//! Any bytes, as any message type: decoding never panics, and whatever decodes re-encodes to
//! bytes that decode to the same encoding (the round trip is stable). Images are also
//! validated, the check every reader applies to an external frame's sizes.
//!
//! The first byte picks the type, the rest is the CDR payload (encapsulation header included).
#![no_main]

use fiveshot_msgs::builtin_interfaces::Time;
use fiveshot_msgs::fiveshot_msgs::{
    ActionChunk, Attention, EpisodeEvent, GripperState, RobotStatus, SafetyEvent, SkillChoice,
    Target,
};
use fiveshot_msgs::geometry_msgs::{
    Point, Pose, PoseStamped, Quaternion, Transform, TransformStamped, Twist, TwistStamped,
    Vector3,
};
use fiveshot_msgs::rosgraph_msgs::Clock;
use fiveshot_msgs::sensor_msgs::{CameraInfo, CompressedImage, Image, JointState, RegionOfInterest};
use fiveshot_msgs::std_msgs::{
    Bool, Float64, Float64MultiArray, Header, MultiArrayDimension, MultiArrayLayout, StringMsg,
};
use fiveshot_msgs::tf2_msgs::TfMessage;
use fiveshot_msgs::{Message, decode, encode};
use libfuzzer_sys::fuzz_target;

fn round_trip<M: Message>(bytes: &[u8]) -> Option<M> {
    let msg: M = decode(bytes).ok()?;
    let again = encode(&msg).expect("a decoded message encodes");
    let back: M = decode(&again).expect("a re-encoded message decodes");
    assert_eq!(
        encode(&back).expect("encodes"),
        again,
        "{} round trip is not stable",
        M::type_name()
    );
    Some(msg)
}

macro_rules! by_index {
    ($pick:expr, $bytes:expr, [$($ty:ty),* $(,)?]) => {{
        let types: &[fn(&[u8])] = &[$(|b| { let _ = round_trip::<$ty>(b); }),*];
        types[usize::from($pick) % types.len()]($bytes);
    }};
}

fuzz_target!(|data: &[u8]| {
    let Some((&pick, bytes)) = data.split_first() else {
        return;
    };
    match pick {
        0 => {
            if let Some(img) = round_trip::<Image>(bytes) {
                let _ = img.validate();
            }
        }
        _ => by_index!(pick - 1, bytes, [
            Time, Header, Bool, Float64, Float64MultiArray, MultiArrayDimension, MultiArrayLayout,
            StringMsg, Point, Quaternion, Vector3, Pose, PoseStamped, Twist, TwistStamped,
            Transform, TransformStamped, TfMessage, Clock, JointState, CompressedImage, CameraInfo,
            RegionOfInterest, Target, GripperState, EpisodeEvent, ActionChunk, SafetyEvent,
            RobotStatus, SkillChoice, Attention,
        ]),
    }
});
