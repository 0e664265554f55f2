//! ROS 2 message types carried on the fiveshot bus.
//!
//! Every payload on the bus is a ROS 2 message serialized as CDR exactly as DDS and the zenoh
//! ROS 2 bridge carry it: a 4-byte encapsulation header (`00 01 00 00` for little-endian CDR)
//! followed by the CDR body, aligned relative to the end of the header. So a fiveshot topic can be
//! bridged to ROS 2 unchanged, and the same bytes go into MCAP files with `cdr` encoding.
//!
//! - [`Message`] ties a Rust type to its ROS 2 type name and `ros2msg` definition ([`MsgDef`]),
//!   which the recorder writes as the MCAP schema ([`MsgDef::schema_text`]).
//! - [`encode`] / [`decode`] are the one entry point for bytes; decoding never panics and returns
//!   a [`DecodeError`] that names the type.
//! - Modules follow ROS packages: [`builtin_interfaces`], [`std_msgs`], [`geometry_msgs`],
//!   [`sensor_msgs`], [`tf2_msgs`], [`rosgraph_msgs`], plus our own [`fiveshot_msgs`].

pub mod builtin_interfaces;
mod cdr;
pub mod fiveshot_msgs;
pub mod geometry_msgs;
pub mod rosgraph_msgs;
pub mod sensor_msgs;
pub mod std_msgs;
pub mod tf2_msgs;

pub use cdr::{DecodeError, DecodeErrorKind, EncodeError, decode, encode, encode_into};

/// A ROS 2 message definition: the full type name and the `.msg` text.
#[derive(Debug)]
pub struct MsgDef {
    /// Full ROS 2 type name, e.g. `sensor_msgs/msg/JointState`.
    pub name: &'static str,
    /// The `.msg` text of this type alone (nested types referenced by name).
    pub text: &'static str,
    /// Message types this definition refers to.
    pub deps: &'static [&'static MsgDef],
    /// Decodes a payload as this type, discarding the value: what a reader that knows only
    /// the type name (an MCAP schema's) needs to check a message.
    pub check: fn(&[u8]) -> Result<(), DecodeError>,
}

impl MsgDef {
    /// `sensor_msgs/JointState`: the form used in `MSG:` lines and nested field types.
    pub fn short_name(&self) -> String {
        self.name.replacen("/msg/", "/", 1)
    }

    /// The DDS topic type name, e.g. `sensor_msgs::msg::dds_::JointState_`.
    pub fn dds_type_name(&self) -> String {
        match self.name.rsplit_once('/') {
            Some((package_path, ty)) => format!("{}::dds_::{ty}_", package_path.replace('/', "::")),
            None => self.name.to_owned(),
        }
    }

    /// The `ros2msg` schema as rosbag2 writes it into MCAP: this type's text, then every
    /// dependency once, each after a line of 80 `=` and a `MSG: pkg/Type` line.
    pub fn schema_text(&self) -> String {
        let mut seen: Vec<&'static str> = vec![self.name];
        let mut order = Vec::new();
        collect_deps(self, &mut seen, &mut order);
        let mut out = self.text.trim_end().to_owned();
        out.push('\n');
        for dep in order {
            out.push_str(&"=".repeat(80));
            out.push_str("\nMSG: ");
            out.push_str(&dep.short_name());
            out.push('\n');
            out.push_str(dep.text.trim_end());
            out.push('\n');
        }
        out
    }
}

fn collect_deps(def: &MsgDef, seen: &mut Vec<&'static str>, order: &mut Vec<&'static MsgDef>) {
    for dep in def.deps {
        if !seen.contains(&dep.name) {
            seen.push(dep.name);
            order.push(dep);
            collect_deps(dep, seen, order);
        }
    }
}

/// A Rust type that is a ROS 2 message.
pub trait Message: serde::Serialize + serde::de::DeserializeOwned + Send + Sync + 'static {
    /// Its definition.
    const DEF: &'static MsgDef;

    /// Full ROS 2 type name, e.g. `sensor_msgs/msg/JointState`.
    fn type_name() -> &'static str {
        Self::DEF.name
    }
}

/// Declares a message type's [`MsgDef`] and its [`Message`] impl.
macro_rules! ros_message {
    ($ty:ty, $def:ident, $name:literal, [$($dep:path),* $(,)?], $text:literal) => {
        #[doc = concat!("Definition of `", $name, "`.")]
        pub static $def: $crate::MsgDef = $crate::MsgDef {
            name: $name,
            text: $text,
            deps: &[$(&$dep),*],
            check: |bytes| $crate::decode::<$ty>(bytes).map(drop),
        };
        impl $crate::Message for $ty {
            const DEF: &'static $crate::MsgDef = &$def;
        }
    };
}
pub(crate) use ros_message;

/// Every message type fiveshot uses, for schema registries and tests.
pub fn all_definitions() -> Vec<&'static MsgDef> {
    vec![
        &builtin_interfaces::TIME,
        &std_msgs::HEADER,
        &std_msgs::BOOL,
        &std_msgs::FLOAT64,
        &std_msgs::STRING,
        &std_msgs::MULTI_ARRAY_DIMENSION,
        &std_msgs::MULTI_ARRAY_LAYOUT,
        &std_msgs::FLOAT64_MULTI_ARRAY,
        &geometry_msgs::POINT,
        &geometry_msgs::QUATERNION,
        &geometry_msgs::VECTOR3,
        &geometry_msgs::POSE,
        &geometry_msgs::POSE_STAMPED,
        &geometry_msgs::TWIST,
        &geometry_msgs::TWIST_STAMPED,
        &geometry_msgs::TRANSFORM,
        &geometry_msgs::TRANSFORM_STAMPED,
        &sensor_msgs::JOINT_STATE,
        &sensor_msgs::IMAGE,
        &sensor_msgs::COMPRESSED_IMAGE,
        &sensor_msgs::REGION_OF_INTEREST,
        &sensor_msgs::CAMERA_INFO,
        &tf2_msgs::TF_MESSAGE,
        &rosgraph_msgs::CLOCK,
        &fiveshot_msgs::TARGET,
        &fiveshot_msgs::GRIPPER_STATE,
        &fiveshot_msgs::EPISODE_EVENT,
        &fiveshot_msgs::ACTION_CHUNK,
        &fiveshot_msgs::SKILL_CHOICE,
        &fiveshot_msgs::ATTENTION,
        &fiveshot_msgs::SAFETY_EVENT,
        &fiveshot_msgs::ROBOT_STATUS,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_text_concatenates_dependencies_once() {
        let text = sensor_msgs::CAMERA_INFO.schema_text();
        assert!(text.starts_with("std_msgs/Header header\n"));
        assert_eq!(text.matches("MSG: std_msgs/Header").count(), 1);
        assert_eq!(text.matches("MSG: builtin_interfaces/Time").count(), 1);
        assert_eq!(text.matches("MSG: sensor_msgs/RegionOfInterest").count(), 1);
        let sep = format!("{}\nMSG: ", "=".repeat(80));
        assert_eq!(text.matches(&sep).count(), 3);
    }

    #[test]
    fn dds_type_names_are_the_standard_ones() {
        assert_eq!(
            sensor_msgs::JOINT_STATE.dds_type_name(),
            "sensor_msgs::msg::dds_::JointState_"
        );
        assert_eq!(
            fiveshot_msgs::TARGET.dds_type_name(),
            "fiveshot_msgs::msg::dds_::Target_"
        );
    }

    /// Every field type named in a definition is either a primitive or a declared dependency, so
    /// the schema text a reader gets is complete.
    #[test]
    fn definitions_are_closed_over_their_dependencies() {
        const PRIMITIVES: &[&str] = &[
            "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
            "uint64", "float32", "float64", "string",
        ];
        for def in all_definitions() {
            let package = def.name.split('/').next().unwrap_or_default();
            for line in def.text.lines() {
                let line = line.trim();
                if line.is_empty() || line.starts_with('#') {
                    continue;
                }
                let ty = line.split_whitespace().next().unwrap_or_default();
                let base = ty.split('[').next().unwrap_or_default();
                if PRIMITIVES.contains(&base) || line.contains('=') {
                    continue;
                }
                let full = if base.contains('/') {
                    base.replacen('/', "/msg/", 1)
                } else {
                    format!("{package}/msg/{base}")
                };
                assert!(
                    def.deps.iter().any(|d| d.name == full),
                    "{}: field type {base} is not among its deps",
                    def.name
                );
            }
        }
    }
}
