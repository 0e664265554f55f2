//! Episode files on disk: write, read back, check the ROS 2 profile, verify, and the bad inputs
//! (corrupt, truncated, foreign) that must give an error naming the file.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use fiveshot_msgs::Message;
use fiveshot_msgs::fiveshot_msgs::GripperState;
use fiveshot_msgs::geometry_msgs::PoseStamped;
use fiveshot_msgs::sensor_msgs::{CameraInfo, CompressedImage, Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::format::{self, META_EPISODE, META_RESULT, META_SYNC};
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{
    Attachment, EpisodeFile, EpisodeMeta, EpisodeWriter, Label, WriterOptions, verify,
};

const MS: i64 = 1_000_000;
const T0: i64 = 1_797_216_540_000_000_000;

fn meta() -> EpisodeMeta {
    EpisodeMeta {
        task_id: "pick_cube".into(),
        instruction: "pick up the red cube".into(),
        episode_index: 1,
        robot: "ur3".into(),
        robot_model: "ur3".into(),
        robot_serial: "sim".into(),
        driver: "sim".into(),
        operator: "ada".into(),
        seed: 7,
        tier: String::new(),
        software_version: "fiveshot test".into(),
        start_time_ns: T0,
        image_formats: BTreeMap::from([
            ("front".into(), "raw".into()),
            ("wrist".into(), "jpeg".into()),
        ]),
    }
}

fn frame(i: i64, camera: &str) -> Image {
    let (w, h) = (32u32, 24u32);
    let data = (0..w * h * 3)
        .map(|p| ((i64::from(p) + i * 7) % 251) as u8)
        .collect();
    Image::rgb8(
        Header::new(i * 33 * MS, format!("{camera}_camera")),
        w,
        h,
        data,
    )
}

fn joint_state(i: i64) -> JointState {
    JointState {
        header: Header::new(i * 8 * MS, "base_link"),
        name: (1..=6).map(|j| format!("joint_{j}")).collect(),
        position: vec![i as f64 * 1e-3; 6],
        velocity: vec![0.1; 6],
        effort: vec![0.0; 6],
    }
}

/// Writes 1 s of joint states (125 Hz), gripper, TCP pose and two 30 Hz cameras (front raw,
/// wrist JPEG), plus camera info; returns the finished path.
fn write_episode(dir: &Path, options: WriterOptions) -> PathBuf {
    let path = dir.join(format::episode_file_name("pick_cube", 1));
    let urdf = Attachment {
        name: format::ATTACHMENT_URDF.into(),
        media_type: "application/xml".into(),
        data: b"<robot name=\"ur3\"/>".to_vec(),
    };
    let mut w = EpisodeWriter::create(&path, meta(), &[urdf], options).unwrap();
    assert!(w.part_path().exists() && !path.exists());
    let info = CameraInfo::pinhole(Header::new(0, "front_camera"), 32, 24, 1.0);
    w.write("/camera/front/camera_info", T0, Some(0), &info)
        .unwrap();
    for i in 0..125 {
        let log = T0 + i * 8 * MS;
        let js = joint_state(i);
        w.write("/joint_states", log, Some(js.header.stamp.to_nanos()), &js)
            .unwrap();
        let g = GripperState {
            header: js.header.clone(),
            opening_m: 0.085 - i as f64 * 1e-4,
            ..Default::default()
        };
        w.write("/gripper/state", log, Some(js.header.stamp.to_nanos()), &g)
            .unwrap();
        let p = PoseStamped {
            header: js.header.clone(),
            ..Default::default()
        };
        w.write("/tcp_pose", log, Some(js.header.stamp.to_nanos()), &p)
            .unwrap();
    }
    for i in 0..30 {
        let log = T0 + i * 33 * MS + MS;
        let front = frame(i, "front");
        w.write(
            "/camera/front/image",
            log,
            Some(front.header.stamp.to_nanos()),
            &front,
        )
        .unwrap();
        let wrist = images::compress(&frame(i, "wrist"), ImageFormat::Jpeg, 90).unwrap();
        w.write(
            "/camera/wrist/image/compressed",
            log,
            Some(wrist.header.stamp.to_nanos()),
            &wrist,
        )
        .unwrap();
    }
    let calib = Attachment {
        name: format::calibration_attachment("front"),
        media_type: "application/yaml".into(),
        data: b"image_width: 32\n".to_vec(),
    };
    let done = w
        .finish(Label::Success, "clean grasp", T0 + 1000 * MS, &[calib])
        .unwrap();
    assert_eq!(done.path, path);
    assert!(path.exists() && !format::part_path(&path).exists());
    assert!(
        done.save_time < Duration::from_secs(1),
        "{:?}",
        done.save_time
    );
    path
}

#[test]
fn round_trip_keeps_the_ros2_profile_metadata_and_every_message() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_episode(dir.path(), WriterOptions::default());

    // Raw MCAP level: header profile, schemas as ros2msg text, channels as cdr.
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    for channel in summary.channels.values() {
        assert_eq!(channel.message_encoding, "cdr", "{}", channel.topic);
        let schema = channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "ros2msg");
        let def = format::definition(&schema.name).unwrap();
        assert_eq!(schema.data.as_ref(), def.schema_text().as_bytes());
        assert!(channel.metadata.contains_key("offered_qos_profiles"));
    }
    let mut js = 0;
    let mut wrist = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        match m.channel.topic.as_str() {
            "/joint_states" => {
                let msg: JointState = fiveshot_msgs::decode(&m.data).unwrap();
                assert_eq!(msg, joint_state(js));
                assert_eq!(
                    m.log_time as i64,
                    T0 + js * 8 * MS,
                    "log time = receive time"
                );
                js += 1;
            }
            "/camera/wrist/image/compressed" => {
                let msg: CompressedImage = fiveshot_msgs::decode(&m.data).unwrap();
                assert_eq!(msg.format, "jpeg");
                assert_eq!(
                    msg.header.stamp.to_nanos(),
                    wrist * 33 * MS,
                    "capture stamp kept"
                );
                assert_eq!(images::decompress(&msg).unwrap().dimensions(), (32, 24));
                wrist += 1;
            }
            _ => {}
        }
    }
    assert_eq!((js, wrist), (125, 30));
    let header = mcap::read::LinearReader::new(&bytes)
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    match header {
        mcap::records::Record::Header(h) => assert_eq!(h.profile, "ros2"),
        other => panic!("first record {other:?}"),
    }

    // Our reader.
    let ep = EpisodeFile::open(&path).unwrap();
    assert!(ep.complete);
    assert_eq!(ep.meta, meta());
    let result = ep.result.clone().unwrap();
    assert_eq!(result.label, Label::Success);
    assert_eq!(result.note, "clean grasp");
    assert_eq!(result.messages, 1 + 125 * 3 + 60);
    for name in [META_EPISODE, META_RESULT, META_SYNC] {
        assert!(ep.metadata.contains_key(name), "{name}");
    }
    let names: Vec<_> = ep.attachments.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["robot.urdf", "camera/front/calibration.yaml"]);
    assert_eq!(ep.frames_per_camera()["front"], 30);
    assert_eq!(ep.frames_per_camera()["wrist"], 30);
    let sync = ep.sync.clone().unwrap();
    assert!(sync.warnings.is_empty(), "{:?}", sync.warnings);
    let rate = sync.topic("/joint_states").unwrap().rate_hz;
    assert!((rate - 125.0).abs() < 0.5, "{rate}");
    let info: CameraInfo = ep.first("/camera/front/camera_info").unwrap().unwrap();
    assert_eq!(info.width, 32);

    let v = verify(&path);
    assert!(v.ok(), "{:?}", v.problems);
    assert_eq!(v.messages, result.messages);
}

/// A file as the recorder wrote them before 2026-12-25: a START at 1 s and an END at 2 s, a
/// latched status from before a reset (18.2 s) followed by the episode's own, joint states
/// from before the START and, after the END, the next scene's (stamped 8 ms) with a log time
/// that runs backwards. `verify` names each topic with its counts.
#[test]
fn verify_reports_messages_outside_the_span_and_stamps_that_run_backwards() {
    use fiveshot_msgs::fiveshot_msgs::{EpisodeEvent, RobotStatus};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format::episode_file_name("pick_cube", 1));
    let mut w = EpisodeWriter::create(&path, meta(), &[], WriterOptions::default()).unwrap();
    let event = |kind, ns| EpisodeEvent {
        header: Header::new(ns, "base_link"),
        kind,
        ..Default::default()
    };
    let status = |ns| RobotStatus {
        header: Header::new(ns, "base_link"),
        ..Default::default()
    };
    let js = |ns: i64| JointState {
        header: Header::new(ns, "base_link"),
        ..joint_state(0)
    };
    let log = |ms: i64| T0 + ms * MS;
    w.write(
        "/episode/events",
        log(0),
        Some(1000 * MS),
        &event(EpisodeEvent::START, 1000 * MS),
    )
    .unwrap();
    w.write("/status", log(0), Some(18_200 * MS), &status(18_200 * MS))
        .unwrap();
    w.write("/status", log(500), Some(1500 * MS), &status(1500 * MS))
        .unwrap();
    for ms in [990, 995] {
        w.write("/joint_states", log(0), Some(ms * MS), &js(ms * MS))
            .unwrap();
    }
    for ms in (1000..=2000).step_by(8) {
        w.write("/joint_states", log(ms - 1000), Some(ms * MS), &js(ms * MS))
            .unwrap();
    }
    w.write(
        "/episode/events",
        log(1000),
        Some(2000 * MS),
        &event(EpisodeEvent::END_SUCCESS, 2000 * MS),
    )
    .unwrap();
    w.write("/joint_states", log(999), Some(8 * MS), &js(8 * MS))
        .unwrap();
    w.finish(Label::Success, "", log(1100), &[]).unwrap();

    let v = verify(&path);
    let has = |needle: &str| v.problems.iter().any(|p| p.contains(needle));
    assert!(
        has(
            "/status: 1 messages stamped outside the episode (START 1.000 s, END 2.000 s), the first at 18.200 s"
        ),
        "{:?}",
        v.problems
    );
    assert!(
        has(
            "/joint_states: 3 messages stamped outside the episode (START 1.000 s, END 2.000 s), the first at 0.990 s"
        ),
        "{:?}",
        v.problems
    );
    assert!(
        has("/status: capture stamps run backwards 1 times, the first from 18.200 s to 1.500 s"),
        "{:?}",
        v.problems
    );
    assert!(
        has(
            "/joint_states: capture stamps run backwards 1 times, the first from 2.000 s to 0.008 s"
        ),
        "{:?}",
        v.problems
    );
    assert!(
        has("/joint_states: log times run backwards 1 times"),
        "{:?}",
        v.problems
    );
    assert!(
        v.problems
            .iter()
            .all(|p| p.contains(&*path.to_string_lossy()))
    );
}

#[test]
fn corrupt_truncated_and_foreign_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_episode(dir.path(), WriterOptions::default());
    let bytes = std::fs::read(&path).unwrap();

    let not_mcap = dir.path().join("notes.mcap");
    std::fs::write(&not_mcap, b"hello, this is not an mcap file at all").unwrap();
    let err = EpisodeFile::open(&not_mcap).unwrap_err().to_string();
    assert!(
        err.contains("notes.mcap") && err.contains("not an MCAP file"),
        "{err}"
    );

    let empty = dir.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let err = EpisodeFile::open(&empty).unwrap_err().to_string();
    assert!(err.contains("empty.mcap") && err.contains("empty"), "{err}");

    // A flipped byte in the middle of a chunk: the summary still opens, verify catches it.
    let corrupt = dir.path().join("corrupt.mcap");
    let mut bad = bytes.clone();
    let mid = bad.len() / 2;
    for b in &mut bad[mid..mid + 16] {
        *b ^= 0x5a;
    }
    std::fs::write(&corrupt, &bad).unwrap();
    let v = verify(&corrupt);
    assert!(!v.ok());
    assert!(
        v.problems.iter().all(|p| p.contains("corrupt.mcap")),
        "{:?}",
        v.problems
    );

    // Cut anywhere: never a panic, always an error or an incomplete file naming it.
    for cut in [9, 40, 200, bytes.len() / 3, bytes.len() - 30] {
        let truncated = dir.path().join(format!("cut{cut}.mcap"));
        std::fs::write(&truncated, &bytes[..cut]).unwrap();
        match EpisodeFile::open(&truncated) {
            Ok(ep) => assert!(!ep.complete, "cut at {cut}"),
            Err(e) => assert!(e.to_string().contains(&format!("cut{cut}.mcap")), "{e}"),
        }
        let v = verify(&truncated);
        assert!(!v.ok(), "cut at {cut}");
        assert!(
            v.problems[0].contains(&format!("cut{cut}.mcap")),
            "{:?}",
            v.problems
        );
    }

    // Many cuts and flipped bytes through reader, verify and recover: errors, never a panic.
    let step = (bytes.len() / 37).max(1);
    for (n, at) in (8..bytes.len()).step_by(step).enumerate() {
        let cut = dir.path().join(format!("fuzz{n}.mcap.part"));
        let mut b = bytes[..at].to_vec();
        if n % 2 == 1 {
            b[at / 2] ^= 0xff;
            b.extend_from_slice(&bytes[at..]);
        }
        std::fs::write(&cut, &b).unwrap();
        let _ = EpisodeFile::open(&cut);
        let _ = verify(&cut);
        let out = dir.path().join(format!("fuzz{n}.out.mcap"));
        if let Ok(r) = fiveshot_recordings::recover(&cut, Some(&out), true) {
            assert!(r.messages <= 1 + 125 * 3 + 60);
            let ep = EpisodeFile::open(&out).unwrap();
            assert_eq!(ep.result.unwrap().label, Label::Interrupted);
        }
        std::fs::remove_file(&cut).unwrap();
        let _ = std::fs::remove_file(&out);
    }

    // Valid MCAP that is not a fiveshot episode.
    let foreign = dir.path().join("foreign.mcap");
    {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .create(std::io::BufWriter::new(
                std::fs::File::create(&foreign).unwrap(),
            ))
            .unwrap();
        let schema = w
            .add_schema(
                JointState::DEF.name,
                "ros2msg",
                JointState::DEF.schema_text().as_bytes(),
            )
            .unwrap();
        let ch = w
            .add_channel(schema, "/joint_states", "cdr", &BTreeMap::new())
            .unwrap();
        let cdr = fiveshot_msgs::encode(&joint_state(0)).unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: 0,
                log_time: 1,
                publish_time: 1,
            },
            &cdr,
        )
        .unwrap();
        w.finish().unwrap();
    }
    let err = EpisodeFile::open(&foreign).unwrap_err().to_string();
    assert!(
        err.contains("foreign.mcap") && err.contains("not a fiveshot episode"),
        "{err}"
    );

    // The CLI's list shows the bad files with their errors and the good one, without failing.
    let table = fiveshot_recordings::list_table(dir.path()).unwrap();
    assert!(
        table.contains("pick_cube_0001.mcap") && table.contains("success"),
        "{table}"
    );
    assert!(
        table.contains("notes.mcap") && table.contains("ERROR"),
        "{table}"
    );
}

#[test]
fn discard_removes_the_part_and_a_stale_part_is_kept_aside() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t_0000.mcap");
    let w = EpisodeWriter::create(&path, meta(), &[], WriterOptions::default()).unwrap();
    let part = w.part_path().to_owned();
    w.discard().unwrap();
    assert!(!part.exists() && !path.exists());

    // A part left by a crash is never overwritten by a new take of the same episode.
    let w = EpisodeWriter::create(&path, meta(), &[], WriterOptions::default()).unwrap();
    let stale = w.abandon();
    let w = EpisodeWriter::create(&path, meta(), &[], WriterOptions::default()).unwrap();
    let parts: Vec<_> = fiveshot_recordings::episode_paths(dir.path())
        .unwrap()
        .into_iter()
        .filter(|p| p != w.part_path())
        .collect();
    assert_eq!(parts.len(), 1, "{parts:?}");
    assert!(
        parts[0].to_string_lossy().contains("interrupted-"),
        "{parts:?}"
    );
    assert!(!stale.exists() || stale == w.part_path());
    w.discard().unwrap();
}
