//! `tf2_msgs`: transform trees.

use serde::{Deserialize, Serialize};

use crate::geometry_msgs::{TRANSFORM_STAMPED, TransformStamped};

/// `tf2_msgs/msg/TFMessage`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}
crate::ros_message!(
    TfMessage,
    TF_MESSAGE,
    "tf2_msgs/msg/TFMessage",
    [TRANSFORM_STAMPED],
    "geometry_msgs/TransformStamped[] transforms\n"
);
