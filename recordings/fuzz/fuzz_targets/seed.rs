//! Writes the fuzzer's seed corpus: small real episodes from the episode writer (a finished
//! file with its summary, chunked and flushed as the recorder does, with raw and JPEG frames;
//! the same episode's interrupted part; and one with uncompressed chunks), so the fuzzer starts
//! from the format's structure instead of discovering the magic bytes.
//!
//!   cargo run --manifest-path recordings/fuzz/Cargo.toml --bin seed -- recordings/fuzz/corpus/episode

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use fiveshot_msgs::fiveshot_msgs::{EpisodeEvent, GripperState, Target};
use fiveshot_msgs::geometry_msgs::{Pose, PoseStamped};
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{EpisodeMeta, EpisodeWriter, Label, WriterOptions, format};

const MS: i64 = 1_000_000;
const LOG0: i64 = 1_797_216_540_000_000_000;

fn write(dir: &Path, name: &str, zstd_level: u32, finish: bool) -> std::io::Result<()> {
    let final_path = dir.join(format!("{name}.mcap"));
    let meta = EpisodeMeta {
        task_id: "seed".into(),
        image_formats: BTreeMap::from([
            ("front".into(), "raw".into()),
            ("wrist".into(), "jpeg".into()),
        ]),
        ..EpisodeMeta::default()
    };
    let options = WriterOptions {
        chunk_size_bytes: 2048,
        flush_interval: Duration::from_millis(100),
        zstd_level,
        sync_to_disk: false,
        ..WriterOptions::default()
    };
    let err = |e: fiveshot_recordings::RecordingError| std::io::Error::other(e.to_string());
    let mut w = EpisodeWriter::create(&final_path, meta, &[], options).map_err(err)?;
    let joints: Vec<String> = fiveshot_robot::JOINT_NAMES.map(String::from).to_vec();
    let mut pose = Pose::default();
    pose.orientation.w = 1.0;
    w.write(
        format::EPISODE_EVENTS_TOPIC,
        LOG0,
        Some(0),
        &EpisodeEvent {
            header: Header::new(0, ""),
            kind: EpisodeEvent::START,
            ..Default::default()
        },
    )
    .map_err(err)?;
    for i in 0..25i64 {
        let stamp = i * 8 * MS;
        let js = JointState {
            header: Header::new(stamp, "base_link"),
            name: joints.clone(),
            position: vec![0.1 * i as f64; 6],
            velocity: vec![0.0; 6],
            effort: vec![0.0; 6],
        };
        w.write("/joint_states", LOG0 + stamp, Some(stamp), &js)
            .map_err(err)?;
        let tcp = PoseStamped {
            header: Header::new(stamp, "base_link"),
            pose: pose.clone(),
        };
        w.write("/tcp_pose", LOG0 + stamp, Some(stamp), &tcp)
            .map_err(err)?;
        let g = GripperState {
            header: Header::new(stamp, "base_link"),
            opening_m: 0.05,
            ..Default::default()
        };
        w.write("/gripper/state", LOG0 + stamp, Some(stamp), &g)
            .map_err(err)?;
        if i % 4 == 0 {
            let img = Image::rgb8(Header::new(stamp, "cam"), 4, 3, vec![(i * 9) as u8; 36]);
            w.write("/camera/front/image", LOG0 + stamp, Some(stamp), &img)
                .map_err(err)?;
            let c = images::compress(&img, ImageFormat::Jpeg, 80).map_err(std::io::Error::other)?;
            w.write(
                "/camera/wrist/image/compressed",
                LOG0 + stamp,
                Some(stamp),
                &c,
            )
            .map_err(err)?;
            let t = Target {
                header: Header::new(stamp, "base_link"),
                mode: Target::MODE_TCP_POSE,
                tcp_pose: pose.clone(),
                has_gripper: true,
                gripper_opening_m: 0.02,
                ..Default::default()
            };
            w.write("/target", LOG0 + stamp, Some(stamp), &t)
                .map_err(err)?;
        }
        w.flush_if_due().map_err(err)?;
    }
    if finish {
        w.finish(Label::Success, "seed", LOG0 + 200 * MS, &[])
            .map_err(err)?;
    } else {
        w.flush().map_err(err)?;
        // What a crash leaves: the part as flushed, never renamed.
        let part = w.abandon();
        std::fs::rename(&part, dir.join(format!("{name}.part")))?;
    }
    Ok(())
}

fn main() -> std::io::Result<()> {
    let out = std::env::args_os()
        .nth(1)
        .map(std::path::PathBuf::from)
        .ok_or_else(|| std::io::Error::other("usage: seed OUT_DIR"))?;
    std::fs::create_dir_all(&out)?;
    write(&out, "finished", 1, true)?;
    write(&out, "interrupted", 1, false)?;
    write(&out, "finished-level19", 19, true)?;
    // Files are named by content in a libFuzzer corpus; these names only make them readable.
    for entry in std::fs::read_dir(&out)? {
        let path = entry?.path();
        println!(
            "{} ({} bytes)",
            path.display(),
            std::fs::metadata(&path)?.len()
        );
    }
    Ok(())
}
