//! `rosgraph_msgs`: the clock topic.

use serde::{Deserialize, Serialize};

use crate::builtin_interfaces::{TIME, Time};

/// `rosgraph_msgs/msg/Clock`: the simulator publishes its time here; every process uses it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Clock {
    pub clock: Time,
}
crate::ros_message!(
    Clock,
    CLOCK,
    "rosgraph_msgs/msg/Clock",
    [TIME],
    "builtin_interfaces/Time clock\n"
);
