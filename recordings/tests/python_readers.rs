//! Readable by standard tools: the Python `mcap` reader with `mcap-ros2-support` (what
//! Foxglove's and ROS 2's tooling build on) decodes every message of an episode from its
//! `ros2msg` schema alone, and sees our metadata and attachments.
//!
//! The Python packages are installed by `.ci/setup` into `.deps/py`; `FIVESHOT_PYTHON` points
//! elsewhere if needed.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;

use fiveshot_msgs::sensor_msgs::{CameraInfo, Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{Attachment, EpisodeMeta, EpisodeWriter, Label, WriterOptions};

const MS: i64 = 1_000_000;

fn python() -> PathBuf {
    std::env::var_os("FIVESHOT_PYTHON").map_or_else(
        || {
            PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../.deps/py/bin/python3"
            ))
        },
        PathBuf::from,
    )
}

#[test]
fn python_mcap_ros2_decodes_every_message() {
    let py = python();
    assert!(
        py.exists(),
        "{} missing: run .ci/setup (it installs mcap and mcap-ros2-support from PyPI)",
        py.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("py_0000.mcap");
    let meta = EpisodeMeta {
        task_id: "py".into(),
        instruction: "be readable".into(),
        image_formats: BTreeMap::from([
            ("front".into(), "raw".into()),
            ("wrist".into(), "png".into()),
        ]),
        ..EpisodeMeta::default()
    };
    let urdf = Attachment {
        name: "robot.urdf".into(),
        media_type: "application/xml".into(),
        data: b"<robot name=\"ur3\"/>".to_vec(),
    };
    let mut w = EpisodeWriter::create(&path, meta, &[urdf], WriterOptions::default()).unwrap();
    let info = CameraInfo::pinhole(Header::new(0, "front_camera"), 16, 12, 1.0);
    w.write("/camera/front/camera_info", 0, Some(0), &info)
        .unwrap();
    for i in 0..50i64 {
        let js = JointState {
            header: Header::new(1_000_000_000 + i * 10 * MS, "base_link"),
            name: vec!["shoulder_pan_joint".into(), "elbow_joint".into()],
            position: vec![0.5 + i as f64, -1.25],
            velocity: vec![0.0, 0.0],
            effort: vec![],
        };
        w.write(
            "/joint_states",
            i * 10 * MS,
            Some(js.header.stamp.to_nanos()),
            &js,
        )
        .unwrap();
        if i % 3 == 0 {
            let img = Image::rgb8(
                Header::new(i * 10 * MS, "cam"),
                16,
                12,
                vec![9; 16 * 12 * 3],
            );
            w.write("/camera/front/image", i * 10 * MS, None, &img)
                .unwrap();
            let png = images::compress(&img, ImageFormat::Png, 90).unwrap();
            w.write("/camera/wrist/image/compressed", i * 10 * MS, None, &png)
                .unwrap();
        }
    }
    w.finish(Label::Success, "", 500 * MS, &[]).unwrap();

    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/read_episode.py");
    let out = Command::new(&py).arg(script).arg(&path).output().unwrap();
    assert!(
        out.status.success(),
        "python reader failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["profile"], "ros2");
    assert_eq!(v["counts"]["/joint_states"], 50);
    assert_eq!(v["counts"]["/camera/front/image"], 17);
    assert_eq!(v["counts"]["/camera/wrist/image/compressed"], 17);
    assert_eq!(
        v["schemas"]["/joint_states"],
        serde_json::json!(["sensor_msgs/msg/JointState", "ros2msg", "cdr"])
    );
    let js = &v["first"]["/joint_states"];
    assert_eq!(js["stamp_ns"], 1_000_000_000i64);
    assert_eq!(js["position"], serde_json::json!([0.5, -1.25]));
    assert_eq!(js["name"][1], "elbow_joint");
    assert_eq!(v["first"]["/camera/front/image"]["bytes"], 16 * 12 * 3);
    assert_eq!(v["first"]["/camera/front/image"]["encoding"], "rgb8");
    assert_eq!(
        v["first"]["/camera/wrist/image/compressed"]["format"],
        "png"
    );
    assert_eq!(v["first"]["/camera/front/camera_info"]["k"][0], info.k[0]);
    assert_eq!(
        v["metadata"]["fiveshot.episode"]["instruction"],
        "be readable"
    );
    assert_eq!(v["metadata"]["fiveshot.result"]["label"], "success");
    assert!(v["metadata"]["fiveshot.sync"]["json"].is_string());
    assert_eq!(v["attachments"][0][0], "robot.urdf");
}
