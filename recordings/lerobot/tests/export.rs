//! `fiveshot export lerobot` on recorded episodes, checked by the libraries LeRobot reads a
//! dataset with: pyarrow for the tables and PyAV for the videos (`check_lerobot.py`), against
//! the fiveshot dataset reader's own samples. Both codecs. The Python packages come from
//! `.ci/setup` (`.deps/py`), ffmpeg from Debian's package.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use fiveshot_lerobot::{Codec, ExportArgs, export, state_names};
use fiveshot_msgs::fiveshot_msgs::{GripperState, Target};
use fiveshot_msgs::geometry_msgs::{Pose, PoseStamped};
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::dataset::{Dataset, DatasetConfig};
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{EpisodeMeta, EpisodeWriter, Label, WriterOptions};
use serde_json::json;

const MS: i64 = 1_000_000;
const LOG0: i64 = 1_797_216_540_000_000_000;
const W: u32 = 128;
const H: u32 = 96;

fn python() -> PathBuf {
    std::env::var_os("FIVESHOT_PYTHON").map_or_else(
        || {
            PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../.deps/py/bin/python3"
            ))
        },
        PathBuf::from,
    )
}

fn pose(x: f64, y: f64) -> Pose {
    let mut p = Pose::default();
    p.position.x = x;
    p.position.y = y;
    p.position.z = 0.2;
    p.orientation.w = 1.0;
    p
}

/// A camera picture that changes smoothly with time: a gradient and a square moving across
/// it, the kind of content a video codec keeps well (so the PSNR bound means something).
fn picture(t_s: f64, shade: u8, stamp: i64) -> Image {
    let cx = (16.0 + 30.0 * t_s) as i64;
    let data = (0..i64::from(H))
        .flat_map(|y| {
            (0..i64::from(W)).flat_map(move |x| {
                let inside = (x - cx).abs() < 12 && (y - 48).abs() < 12;
                if inside {
                    [200, 90, 60]
                } else {
                    [(x * 3 / 2) as u8, (y * 2) as u8, shade]
                }
            })
        })
        .collect();
    Image::rgb8(Header::new(stamp, "cam"), W, H, data)
}

/// `seconds` of a recorded episode: joints, TCP and gripper at 125 Hz, both cameras at 30 Hz
/// (the wrist JPEG, as the recorder stores it; front frames in `dropped` left out, as a stalled
/// camera would), TCP-pose targets with the gripper at 50 Hz.
fn write(
    dir: &Path,
    index: u32,
    instruction: &str,
    seconds: i64,
    dropped: std::ops::Range<i64>,
) -> PathBuf {
    let path = dir.join(format!("stack_{index:04}.mcap"));
    let meta = EpisodeMeta {
        task_id: "stack".into(),
        instruction: instruction.into(),
        episode_index: index,
        robot_model: "ur3".into(),
        image_formats: BTreeMap::from([
            ("front".into(), "raw".into()),
            ("wrist".into(), "jpeg".into()),
        ]),
        ..EpisodeMeta::default()
    };
    let mut w = EpisodeWriter::create(&path, meta, &[], WriterOptions::default()).unwrap();
    let end = seconds * 1000 * MS;
    let mut t = 0;
    while t <= end {
        let s = t as f64 * 1e-9;
        let js = JointState {
            header: Header::new(t, "base_link"),
            name: fiveshot_robot::JOINT_NAMES
                .iter()
                .map(|n| (*n).to_owned())
                .collect(),
            position: (0..6).map(|j| 0.1 * f64::from(j) + 0.3 * s).collect(),
            velocity: vec![0.3; 6],
            effort: vec![0.0; 6],
        };
        w.write("/joint_states", LOG0 + t, Some(t), &js).unwrap();
        let tcp = PoseStamped {
            header: Header::new(t, "base_link"),
            pose: pose(0.3 + 0.05 * s, -0.1),
        };
        w.write("/tcp_pose", LOG0 + t, Some(t), &tcp).unwrap();
        let g = GripperState {
            header: Header::new(t, "base_link"),
            opening_m: 0.085 - 0.02 * s,
            ..Default::default()
        };
        w.write("/gripper/state", LOG0 + t, Some(t), &g).unwrap();
        t += 8 * MS;
    }
    for n in 0..=(seconds * 30) {
        let t = n * 1000 * MS / 30;
        let s = t as f64 * 1e-9;
        if !dropped.contains(&n) {
            w.write("/camera/front/image", LOG0 + t, Some(t), &picture(s, 60, t))
                .unwrap();
        }
        let wrist = images::compress(&picture(s, 160, t), ImageFormat::Jpeg, 95).unwrap();
        w.write("/camera/wrist/image/compressed", LOG0 + t, Some(t), &wrist)
            .unwrap();
    }
    for k in 0..=(seconds * 50) {
        let t = k * 20 * MS;
        let s = t as f64 * 1e-9;
        let target = Target {
            header: Header::new(t, "base_link"),
            mode: Target::MODE_TCP_POSE,
            tcp_pose: pose(0.31 + 0.05 * s, -0.1 + 0.01 * s),
            has_gripper: true,
            gripper_opening_m: 0.08 - 0.03 * s,
            ..Default::default()
        };
        w.write("/target", LOG0 + t, Some(t), &target).unwrap();
    }
    w.finish(Label::Success, "", LOG0 + end, &[]).unwrap();
    path
}

/// What the fiveshot dataset reader makes of the episodes at `fps`: the values the export must
/// hold, and a few frames to compare the decoded video with.
fn expected(dir: &Path, episodes: &[PathBuf], fps: u32) -> PathBuf {
    let cfg = DatasetConfig {
        rate_hz: f64::from(fps),
        horizon: 1,
        front_size: None,
        wrist_size: None,
        ..DatasetConfig::default()
    };
    let set = Dataset::load(episodes, &cfg).unwrap();
    let mut tasks: Vec<String> = Vec::new();
    let mut frames = Vec::new();
    let mut probes = Vec::new();
    let mut rows = Vec::new();
    for (e, ep) in set.episodes.iter().enumerate() {
        if !tasks.contains(&ep.meta.instruction) {
            tasks.push(ep.meta.instruction.clone());
        }
        rows.push(json!({"length": ep.samples.len(), "task": ep.meta.instruction}));
        for (k, s) in ep.samples.iter().enumerate() {
            let index = frames.len();
            let mut state = s.joint_positions.clone();
            state.push(s.gripper_opening_m);
            frames.push(json!({
                "episode_index": e,
                "frame_index": k,
                "state": state,
                "action": s.actions[0].to_vec(),
            }));
            // The first, a middle and the last frame of each episode, both cameras.
            if k == 0 || k == ep.samples.len() / 2 || k + 1 == ep.samples.len() {
                for (camera, img) in [("front", &s.front), ("wrist", &s.wrist)] {
                    let rgb = dir.join(format!("probe-{camera}-{index}.rgb"));
                    std::fs::write(&rgb, img.as_raw()).unwrap();
                    probes.push(json!({
                        "camera": camera, "index": index, "rgb": rgb,
                        "width": img.width(), "height": img.height(),
                    }));
                }
            }
        }
    }
    let path = dir.join("expected.json");
    let value = json!({
        "fps": fps,
        "tasks": tasks,
        "episodes": rows,
        "frames": frames,
        "probes": probes,
        "state_names": state_names(),
        // Lossy video of a synthetic scene: 30 dB is "the same picture" to a policy (x264 at
        // CRF 23 gave 33.1 dB on it, SVT-AV1 at CRF 30 32.7 dB; yuv420p halves the chroma).
        "min_psnr_db": 30.0,
    });
    std::fs::write(&path, serde_json::to_vec(&value).unwrap()).unwrap();
    path
}

#[test]
fn an_export_reads_back_in_pyarrow_and_pyav_as_the_dataset_reader_sees_it() {
    let py = python();
    assert!(
        py.exists(),
        "{} missing: run .ci/setup (it installs pyarrow and av from PyPI)",
        py.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let episodes = vec![
        write(
            dir.path(),
            0,
            "stack the blue block on the red block",
            2,
            0..0,
        ),
        write(
            dir.path(),
            1,
            "put the blue block on top of the red one",
            3,
            0..0,
        ),
    ];
    let expected = expected(dir.path(), &episodes, 10);
    for codec in [Codec::H264, Codec::Av1] {
        let out = dir.path().join(format!("lerobot-{}", codec.name()));
        let done = export(&ExportArgs {
            episodes: episodes.clone(),
            out: out.clone(),
            fps: 10,
            codec,
            robot_type: None,
            allow_damaged: false,
        })
        .unwrap();
        assert_eq!(done.episodes, 2);
        assert_eq!(done.tasks.len(), 2);
        assert_eq!(done.image_sizes["front"], (W, H));
        let check = Command::new(&py)
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tests/check_lerobot.py"
            ))
            .arg(&out)
            .arg(&expected)
            .output()
            .unwrap();
        assert!(
            check.status.success(),
            "{codec:?}: {}{}",
            String::from_utf8_lossy(&check.stdout),
            String::from_utf8_lossy(&check.stderr)
        );
        println!(
            "{codec:?}: {}",
            String::from_utf8_lossy(&check.stdout).trim()
        );
    }
}

#[test]
fn bad_input_is_refused_naming_it_and_writes_nothing_into_a_used_folder() {
    let dir = tempfile::tempdir().unwrap();
    let episode = write(dir.path(), 0, "stack", 1, 0..0);
    let args = |out: PathBuf| ExportArgs {
        episodes: vec![episode.clone()],
        out,
        fps: 10,
        codec: Codec::H264,
        robot_type: None,
        allow_damaged: false,
    };
    // A folder that already holds something is never written into.
    let used = dir.path().join("used");
    std::fs::create_dir_all(&used).unwrap();
    std::fs::write(used.join("keep.txt"), "mine").unwrap();
    let err = export(&args(used.clone())).unwrap_err().to_string();
    assert!(err.contains("not empty"), "{err}");
    assert_eq!(std::fs::read_dir(&used).unwrap().count(), 1);

    // A truncated episode is named, and refused without --allow-damaged.
    let bytes = std::fs::read(&episode).unwrap();
    let broken = dir.path().join("broken_0000.mcap");
    std::fs::write(&broken, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let mut a = args(dir.path().join("out"));
    a.episodes = vec![broken.clone()];
    let err = format!("{:#}", export(&a).unwrap_err());
    assert!(err.contains("broken_0000.mcap"), "{err}");

    // An episode whose front camera stalled for 200 ms has samples without a frame: a LeRobot
    // episode has no holes, so it is refused, named, with the count.
    let stalled = write(dir.path(), 3, "stack", 2, 20..26);
    let mut a = args(dir.path().join("out-stalled"));
    a.episodes = vec![stalled];
    let err = format!("{:#}", export(&a).unwrap_err());
    assert!(
        err.contains("stack_0003.mcap") && err.contains("no holes"),
        "{err}"
    );
    assert!(err.contains("without a front frame"), "{err}");
    // Nothing half-written is left: the good episode before it had started the videos.
    let mut a = args(dir.path().join("out-partial"));
    a.episodes = vec![episode.clone(), dir.path().join("stack_0003.mcap")];
    assert!(export(&a).is_err());
    assert!(!dir.path().join("out-partial").exists());
}
