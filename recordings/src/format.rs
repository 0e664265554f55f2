//! The episode file format: MCAP in the ROS 2 profile, plus fiveshot metadata records.
//!
//! docs/RECORDING.md describes the layout; the names here are its single source.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::RecordingError;

/// MCAP header profile: what rosbag2 writes.
pub const PROFILE: &str = "ros2";
/// Channel message encoding.
pub const MESSAGE_ENCODING: &str = "cdr";
/// Schema encoding: the `.msg` text with dependencies after `===` / `MSG:` lines.
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// Version of the fiveshot layout on top of MCAP (metadata names and keys).
pub const FORMAT_VERSION: &str = "1";

/// Metadata record written first: who, what, when. Present in interrupted files too.
pub const META_EPISODE: &str = "fiveshot.episode";
/// Metadata record written when the episode ends: label, duration.
pub const META_RESULT: &str = "fiveshot.result";
/// Metadata record with the sync report (flat keys for humans plus `json` for tools).
pub const META_SYNC: &str = "fiveshot.sync";

/// Attachment: the robot's URDF.
pub const ATTACHMENT_URDF: &str = "robot.urdf";
/// Attachment name of a camera's calibration: `camera/<name>/calibration.yaml`.
pub fn calibration_attachment(camera: &str) -> String {
    format!("camera/{camera}/calibration.yaml")
}

/// File extension of an episode.
pub const EXTENSION: &str = "mcap";
/// Suffix of an episode still being written (or interrupted): `NAME.mcap.part`.
pub const PART_SUFFIX: &str = ".part";

/// The QoS rosbag2 records for a reliable, volatile topic (YAML, as in its `offered_qos_profiles`
/// channel metadata), so `ros2 bag play` republishes with a matching profile.
pub const OFFERED_QOS_RELIABLE: &str = "- history: 3
  depth: 0
  reliability: 1
  durability: 2
  deadline:
    sec: 2147483647
    nsec: 4294967295
  lifespan:
    sec: 2147483647
    nsec: 4294967295
  liveliness: 1
  liveliness_lease_duration:
    sec: 2147483647
    nsec: 4294967295
  avoid_ros_namespace_conventions: false";

/// The ROS `camera_calibration` YAML for `info` (what camera_info_manager reads).
pub fn calibration_yaml(camera: &str, info: &fiveshot_msgs::sensor_msgs::CameraInfo) -> String {
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: {camera}\nframe_id: {}\n\
camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{}]\n\
distortion_model: {}\ndistortion_coefficients:\n  rows: 1\n  cols: {}\n  data: [{}]\n\
rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [{}]\n\
projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}]\n",
        info.width,
        info.height,
        info.header.frame_id,
        list(&info.k),
        info.distortion_model,
        info.d.len(),
        list(&info.d),
        list(&info.r),
        list(&info.p),
    )
}

/// The MCAP topic of a bus key suffix: ROS 2 style with a leading slash (`/joint_states`).
pub fn mcap_topic(suffix: &str) -> String {
    format!("/{suffix}")
}

/// The MCAP topic of the episode events (the bus key `episode/events`; the recorder's tests
/// check the two agree): verification reads the episode's span from it.
pub const EPISODE_EVENTS_TOPIC: &str = "/episode/events";

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Label {
    /// The operator marked the demonstration successful.
    Success,
    /// The operator marked it failed (kept: failures are useful negatives).
    Failure,
    /// Ended without a verdict (recorder stopped or quit while recording).
    Unlabeled,
    /// The recorder died mid-episode; the file was rebuilt by `recover`.
    Interrupted,
}

impl Label {
    pub const ALL: [Label; 4] = [
        Label::Success,
        Label::Failure,
        Label::Unlabeled,
        Label::Interrupted,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Label::Success => "success",
            Label::Failure => "failure",
            Label::Unlabeled => "unlabeled",
            Label::Interrupted => "interrupted",
        }
    }
}

impl fmt::Display for Label {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Label {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Label::ALL
            .into_iter()
            .find(|l| l.name() == s)
            .ok_or_else(|| format!("unknown label {s:?}"))
    }
}

/// The `fiveshot.episode` record: written when the episode starts.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub task_id: String,
    pub instruction: String,
    pub episode_index: u32,
    /// The bus robot name (`--robot`).
    pub robot: String,
    /// `ur3` or `ur3e`.
    pub robot_model: String,
    /// Controller serial number on hardware; `sim` in the simulator.
    pub robot_serial: String,
    /// `sim` or `ros2`, from the driver's status.
    pub driver: String,
    pub operator: String,
    /// Scene seed in the simulator, 0 on hardware.
    pub seed: u64,
    /// Layout tier of the simulated scene (`paper`, `wide`); empty on hardware and in files
    /// written before tiers.
    pub tier: String,
    /// `fiveshot <version>` of the recorder.
    pub software_version: String,
    /// Wall-clock start, nanoseconds since the Unix epoch (UTC).
    pub start_time_ns: i64,
    /// How each camera's frames are stored: `raw`, `jpeg` or `png`.
    pub image_formats: BTreeMap<String, String>,
}

impl EpisodeMeta {
    /// The metadata record's string map.
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_owned(), v);
        };
        put("format_version", FORMAT_VERSION.into());
        put("task_id", self.task_id.clone());
        put("instruction", self.instruction.clone());
        put("episode_index", self.episode_index.to_string());
        put("robot", self.robot.clone());
        put("robot_model", self.robot_model.clone());
        put("robot_serial", self.robot_serial.clone());
        put("driver", self.driver.clone());
        put("operator", self.operator.clone());
        put("seed", self.seed.to_string());
        if !self.tier.is_empty() {
            put("tier", self.tier.clone());
        }
        put("software_version", self.software_version.clone());
        put("start_time_ns", self.start_time_ns.to_string());
        put("start_time", rfc3339_utc(self.start_time_ns));
        for (camera, format) in &self.image_formats {
            put(&format!("image_format.{camera}"), format.clone());
        }
        m
    }

    /// Parses the record of `path`; errors name the missing or bad key.
    pub fn from_map(path: &Path, m: &BTreeMap<String, String>) -> Result<Self, RecordingError> {
        let get = |key: &str| field(path, META_EPISODE, m, key);
        Ok(Self {
            task_id: get("task_id")?.to_owned(),
            instruction: get("instruction")?.to_owned(),
            episode_index: parse(path, META_EPISODE, m, "episode_index")?,
            robot: get("robot")?.to_owned(),
            robot_model: get("robot_model")?.to_owned(),
            robot_serial: get("robot_serial")?.to_owned(),
            driver: m.get("driver").cloned().unwrap_or_default(),
            operator: get("operator")?.to_owned(),
            seed: parse(path, META_EPISODE, m, "seed")?,
            tier: m.get("tier").cloned().unwrap_or_default(),
            software_version: get("software_version")?.to_owned(),
            start_time_ns: parse(path, META_EPISODE, m, "start_time_ns")?,
            image_formats: m
                .iter()
                .filter_map(|(k, v)| {
                    k.strip_prefix("image_format.")
                        .map(|c| (c.to_owned(), v.clone()))
                })
                .collect(),
        })
    }
}

/// The `fiveshot.result` record: written when the episode ends (or by `recover`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub label: Label,
    /// Wall-clock end, nanoseconds since the Unix epoch.
    pub end_time_ns: i64,
    /// Log-time span of the recorded messages.
    pub duration_s: f64,
    pub messages: u64,
    /// Free text from the END event (or the recovery summary).
    pub note: String,
}

impl EpisodeResult {
    pub fn to_map(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("label".to_owned(), self.label.to_string()),
            ("end_time_ns".to_owned(), self.end_time_ns.to_string()),
            ("end_time".to_owned(), rfc3339_utc(self.end_time_ns)),
            ("duration_s".to_owned(), format!("{:.3}", self.duration_s)),
            ("messages".to_owned(), self.messages.to_string()),
            ("note".to_owned(), self.note.clone()),
        ])
    }

    pub fn from_map(path: &Path, m: &BTreeMap<String, String>) -> Result<Self, RecordingError> {
        Ok(Self {
            label: parse(path, META_RESULT, m, "label")?,
            end_time_ns: parse(path, META_RESULT, m, "end_time_ns")?,
            duration_s: parse(path, META_RESULT, m, "duration_s")?,
            messages: parse(path, META_RESULT, m, "messages")?,
            note: m.get("note").cloned().unwrap_or_default(),
        })
    }
}

fn field<'a>(
    path: &Path,
    record: &str,
    m: &'a BTreeMap<String, String>,
    key: &str,
) -> Result<&'a str, RecordingError> {
    m.get(key)
        .map(String::as_str)
        .ok_or_else(|| RecordingError::Metadata {
            path: path.to_owned(),
            record: record.to_owned(),
            reason: format!("missing key {key:?}"),
        })
}

fn parse<T: FromStr>(
    path: &Path,
    record: &str,
    m: &BTreeMap<String, String>,
    key: &str,
) -> Result<T, RecordingError>
where
    T::Err: fmt::Display,
{
    let raw = field(path, record, m, key)?;
    raw.parse().map_err(|e: T::Err| RecordingError::Metadata {
        path: path.to_owned(),
        record: record.to_owned(),
        reason: format!("key {key:?} = {raw:?}: {e}"),
    })
}

/// `NAME.mcap.part` for `NAME.mcap`.
pub fn part_path(final_path: &Path) -> PathBuf {
    let mut s = final_path.as_os_str().to_owned();
    s.push(PART_SUFFIX);
    PathBuf::from(s)
}

/// `NAME.mcap` for `NAME.mcap.part`, or `None` if `path` is not a part file.
pub fn final_path_of_part(path: &Path) -> Option<PathBuf> {
    let s = path.to_str()?;
    s.strip_suffix(PART_SUFFIX)
        .filter(|f| f.ends_with(&format!(".{EXTENSION}")))
        .map(PathBuf::from)
}

/// A file name chunk from free text: letters, digits, `-` and `_`, everything else `_`.
pub fn file_stem_chunk(text: &str) -> String {
    let s: String = text
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() { "episode".into() } else { s }
}

/// The file name of episode `index` of `task_id`: `TASK_0003.mcap`.
pub fn episode_file_name(task_id: &str, index: u32) -> String {
    format!("{}_{index:04}.{EXTENSION}", file_stem_chunk(task_id))
}

/// Wall-clock time now, nanoseconds since the Unix epoch.
pub fn unix_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX))
}

/// `2026-12-14T02:49:00.123Z` for nanoseconds since the Unix epoch.
pub fn rfc3339_utc(ns: i64) -> String {
    let secs = ns.div_euclid(1_000_000_000);
    let millis = ns.rem_euclid(1_000_000_000) / 1_000_000;
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{millis:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// The capture stamp of a CDR payload whose type starts with a `std_msgs/Header` (or is a
/// `rosgraph_msgs/Clock`), read from its first 8 body bytes without decoding the rest.
pub fn cdr_stamp_ns(def: &fiveshot_msgs::MsgDef, cdr: &[u8]) -> Option<i64> {
    if !stamp_first(def) {
        return None;
    }
    let body = cdr.get(4..12)?;
    let little = *cdr.get(1)? == 1;
    let word = |b: &[u8]| -> [u8; 4] { [b[0], b[1], b[2], b[3]] };
    let (sec, nanosec) = if little {
        (
            i32::from_le_bytes(word(&body[..4])),
            u32::from_le_bytes(word(&body[4..])),
        )
    } else {
        (
            i32::from_be_bytes(word(&body[..4])),
            u32::from_be_bytes(word(&body[4..])),
        )
    };
    Some(i64::from(sec) * 1_000_000_000 + i64::from(nanosec))
}

/// Rewrites the capture stamp of a CDR message whose first field is a header or a time (as
/// [`cdr_stamp_ns`] reads it); `false` (and `cdr` unchanged) for other types or a short buffer.
pub fn set_cdr_stamp_ns(def: &fiveshot_msgs::MsgDef, cdr: &mut [u8], stamp_ns: i64) -> bool {
    if !stamp_first(def) || cdr.len() < 12 {
        return false;
    }
    let little = cdr[1] == 1;
    let t = fiveshot_msgs::builtin_interfaces::Time::from_nanos(stamp_ns);
    let (sec, nanosec) = if little {
        (t.sec.to_le_bytes(), t.nanosec.to_le_bytes())
    } else {
        (t.sec.to_be_bytes(), t.nanosec.to_be_bytes())
    };
    cdr[4..8].copy_from_slice(&sec);
    cdr[8..12].copy_from_slice(&nanosec);
    true
}

/// Whether the type's first field is a `std_msgs/Header` or a `builtin_interfaces/Time`.
fn stamp_first(def: &fiveshot_msgs::MsgDef) -> bool {
    let first_field = def
        .text
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with('#') && !l.contains('='));
    matches!(
        first_field.and_then(|f| f.split_whitespace().next()),
        Some("std_msgs/Header" | "builtin_interfaces/Time")
    )
}

/// The fiveshot definition of a ROS 2 type name.
pub fn definition(type_name: &str) -> Option<&'static fiveshot_msgs::MsgDef> {
    fiveshot_msgs::all_definitions()
        .into_iter()
        .find(|d| d.name == type_name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_matches_known_dates() {
        assert_eq!(rfc3339_utc(0), "1970-01-01T00:00:00.000Z");
        // 2000-02-29T12:34:56.789Z
        assert_eq!(
            rfc3339_utc(951_827_696_789_000_000),
            "2000-02-29T12:34:56.789Z"
        );
        assert_eq!(
            rfc3339_utc(1_797_216_540_000_000_000),
            "2026-12-14T02:49:00.000Z"
        );
    }

    #[test]
    fn metadata_round_trips_and_names_missing_keys() {
        let meta = EpisodeMeta {
            task_id: "pick_cube".into(),
            instruction: "pick up the red cube".into(),
            episode_index: 3,
            robot: "ur3".into(),
            robot_model: "ur3".into(),
            robot_serial: "sim".into(),
            driver: "sim".into(),
            operator: "ada".into(),
            seed: 42,
            tier: "paper".into(),
            software_version: "fiveshot 0.1.0".into(),
            start_time_ns: 1_797_216_540_000_000_000,
            image_formats: BTreeMap::from([("front".into(), "jpeg".into())]),
        };
        let path = Path::new("x.mcap");
        let map = meta.to_map();
        assert_eq!(EpisodeMeta::from_map(path, &map).unwrap(), meta);
        // Files from before tiers have no `tier` key.
        let mut old = map.clone();
        old.remove("tier");
        assert_eq!(EpisodeMeta::from_map(path, &old).unwrap().tier, "");
        let mut broken = map.clone();
        broken.remove("seed");
        let err = EpisodeMeta::from_map(path, &broken)
            .unwrap_err()
            .to_string();
        assert!(err.contains("x.mcap") && err.contains("seed"), "{err}");
        broken.insert("seed".into(), "many".into());
        let err = EpisodeMeta::from_map(path, &broken)
            .unwrap_err()
            .to_string();
        assert!(err.contains("many"), "{err}");
    }

    #[test]
    fn part_paths_map_back_and_names_are_safe() {
        let f = Path::new("/d/pick_0001.mcap");
        let p = part_path(f);
        assert_eq!(p, Path::new("/d/pick_0001.mcap.part"));
        assert_eq!(final_path_of_part(&p).as_deref(), Some(f));
        assert_eq!(final_path_of_part(f), None);
        assert_eq!(episode_file_name("pick cube/1", 7), "pick_cube_1_0007.mcap");
        assert_eq!(episode_file_name("", 0), "episode_0000.mcap");
    }

    #[test]
    fn stamps_are_read_from_headers_and_clocks_only() {
        use fiveshot_msgs::Message;
        use fiveshot_msgs::rosgraph_msgs::Clock;
        use fiveshot_msgs::sensor_msgs::JointState;
        use fiveshot_msgs::std_msgs::Header;
        use fiveshot_msgs::tf2_msgs::TfMessage;
        let js = JointState {
            header: Header::new(12_345_678_901, "base_link"),
            ..Default::default()
        };
        let cdr = fiveshot_msgs::encode(&js).unwrap();
        assert_eq!(cdr_stamp_ns(JointState::DEF, &cdr), Some(12_345_678_901));
        let clock = Clock {
            clock: fiveshot_msgs::builtin_interfaces::Time::from_nanos(7),
        };
        let cdr = fiveshot_msgs::encode(&clock).unwrap();
        assert_eq!(cdr_stamp_ns(Clock::DEF, &cdr), Some(7));
        let cdr = fiveshot_msgs::encode(&TfMessage::default()).unwrap();
        assert_eq!(cdr_stamp_ns(TfMessage::DEF, &cdr), None);
        assert_eq!(cdr_stamp_ns(JointState::DEF, &[0, 1, 0, 0, 1]), None);
    }
}
