//! `std_msgs`: headers and plain values.

use serde::{Deserialize, Serialize};

use crate::builtin_interfaces::{TIME, Time};

/// `std_msgs/msg/Header`: capture stamp and the frame the data is expressed in.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl Header {
    /// A header stamped at `stamp_ns` in `frame_id`.
    pub fn new(stamp_ns: i64, frame_id: impl Into<String>) -> Self {
        Self {
            stamp: Time::from_nanos(stamp_ns),
            frame_id: frame_id.into(),
        }
    }

    /// A header stamped at `stamp_s` seconds (rounded to the nanosecond) in `frame_id`.
    pub fn at_secs(stamp_s: f64, frame_id: impl Into<String>) -> Self {
        Self {
            stamp: Time::from_secs_f64(stamp_s),
            frame_id: frame_id.into(),
        }
    }
}

crate::ros_message!(
    Header,
    HEADER,
    "std_msgs/msg/Header",
    [TIME],
    "# Standard metadata for higher-level stamped data types.\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
);

/// `std_msgs/msg/Bool`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Bool {
    pub data: bool,
}
crate::ros_message!(Bool, BOOL, "std_msgs/msg/Bool", [], "bool data\n");

/// `std_msgs/msg/Float64`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64 {
    pub data: f64,
}
crate::ros_message!(
    Float64,
    FLOAT64,
    "std_msgs/msg/Float64",
    [],
    "float64 data\n"
);

/// `std_msgs/msg/String`.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StringMsg {
    pub data: String,
}
crate::ros_message!(
    StringMsg,
    STRING,
    "std_msgs/msg/String",
    [],
    "string data\n"
);

/// `std_msgs/msg/MultiArrayDimension`.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MultiArrayDimension {
    pub label: String,
    pub size: u32,
    pub stride: u32,
}
crate::ros_message!(
    MultiArrayDimension,
    MULTI_ARRAY_DIMENSION,
    "std_msgs/msg/MultiArrayDimension",
    [],
    "string label\nuint32 size\nuint32 stride\n"
);

/// `std_msgs/msg/MultiArrayLayout`.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MultiArrayLayout {
    pub dim: Vec<MultiArrayDimension>,
    pub data_offset: u32,
}
crate::ros_message!(
    MultiArrayLayout,
    MULTI_ARRAY_LAYOUT,
    "std_msgs/msg/MultiArrayLayout",
    [MULTI_ARRAY_DIMENSION],
    "MultiArrayDimension[] dim\nuint32 data_offset\n"
);

/// `std_msgs/msg/Float64MultiArray`: what `forward_position_controller/commands` takes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64MultiArray {
    pub layout: MultiArrayLayout,
    pub data: Vec<f64>,
}
crate::ros_message!(
    Float64MultiArray,
    FLOAT64_MULTI_ARRAY,
    "std_msgs/msg/Float64MultiArray",
    [MULTI_ARRAY_LAYOUT],
    "MultiArrayLayout layout\nfloat64[] data\n"
);
