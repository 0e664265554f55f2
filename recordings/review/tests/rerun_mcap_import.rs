//! What Rerun 0.36's own MCAP importer (the one behind `rerun episode.mcap`) makes of an episode,
//! for the comparison in docs/REVIEW.md.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::collections::BTreeMap;
use std::io::BufReader;

use fiveshot_msgs::fiveshot_msgs::GripperState;
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::format;
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{Attachment, EpisodeMeta, EpisodeWriter, Label, WriterOptions};
use fiveshot_robot::{JOINT_NAMES, RobotDescription, RobotModel};
use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};

const MS: i64 = 1_000_000;

#[test]
fn rerun_alone_imports_topics_but_no_robot_model() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format::episode_file_name("pick_cube", 0));
    let meta = EpisodeMeta {
        task_id: "pick_cube".into(),
        robot_model: "ur3".into(),
        image_formats: BTreeMap::from([("wrist".into(), "jpeg".into())]),
        ..Default::default()
    };
    let urdf = Attachment {
        name: format::ATTACHMENT_URDF.into(),
        media_type: "application/xml".into(),
        data: RobotDescription::new(RobotModel::Ur3).urdf().into_bytes(),
    };
    let mut w = EpisodeWriter::create(&path, meta, &[urdf], WriterOptions::default()).unwrap();
    for i in 0..20 {
        let stamp = i * 10 * MS;
        let js = JointState {
            header: Header::new(stamp, "base_link"),
            name: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
            position: vec![0.01 * i as f64; 6],
            velocity: vec![0.0; 6],
            effort: vec![0.0; 6],
        };
        w.write("/joint_states", 1_000 + stamp, Some(stamp), &js)
            .unwrap();
        let g = GripperState {
            header: js.header.clone(),
            opening_m: 0.05,
            ..Default::default()
        };
        w.write("/gripper/state", 1_000 + stamp, Some(stamp), &g)
            .unwrap();
        let img = Image::rgb8(
            Header::new(stamp, "wrist_camera"),
            16,
            8,
            vec![90; 16 * 8 * 3],
        );
        let jpeg = images::compress(&img, ImageFormat::Jpeg, 90).unwrap();
        w.write(
            "/camera/wrist/image/compressed",
            1_000 + stamp,
            Some(stamp),
            &jpeg,
        )
        .unwrap();
    }
    w.finish(Label::Success, "", 1_000 + 200 * MS, &[]).unwrap();

    let rrd = dir.path().join("imported.rrd");
    let rec = rerun::RecordingStreamBuilder::new("rerun_mcap_import")
        .save(&rrd)
        .unwrap();
    rec.log_file_from_path(&path, None, false).unwrap();
    rec.flush_blocking().unwrap();
    drop(rec);

    let mut entities = BTreeMap::<String, usize>::new();
    for msg in DecoderApp::decode_lazy(BufReader::new(std::fs::File::open(&rrd).unwrap())) {
        if let LogMsg::ArrowMsg(_, arrow) = msg.unwrap() {
            let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
            *entities.entry(chunk.entity_path().to_string()).or_default() += chunk.num_rows();
        }
    }
    println!("{entities:#?}");
    assert!(
        entities.keys().any(|e| e.starts_with("/joint_states")),
        "{entities:?}"
    );
    assert!(
        entities
            .keys()
            .any(|e| e.starts_with("/camera/wrist/image/compressed")),
        "{entities:?}"
    );
    // The URDF attachment is kept as an attachment, not turned into link geometry.
    assert!(
        entities.keys().any(|e| e.contains("__mcap_attachments")),
        "{entities:?}"
    );
    assert!(
        !entities.keys().any(|e| e.contains("shoulder_link")),
        "{entities:?}"
    );
}
