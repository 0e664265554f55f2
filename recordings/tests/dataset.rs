//! The dataset reader on episodes with jitter and dropped frames: the alignment rule and its
//! tolerances, checked sample by sample.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use fiveshot_msgs::fiveshot_msgs::{GripperState, Target};
use fiveshot_msgs::geometry_msgs::{Pose, PoseStamped};
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::dataset::{Dataset, DatasetConfig, load_episode};
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{EpisodeMeta, EpisodeWriter, Label, WriterOptions};

const MS: i64 = 1_000_000;
const LOG0: i64 = 1_797_216_540_000_000_000;

/// Deterministic jitter in [-amp, amp] ns.
fn jitter(i: i64, amp: i64) -> i64 {
    ((i * 7919 + 13) % (2 * amp + 1)) - amp
}

/// The arm's joint names sorted alphabetically (a ROS bag's order), `shoulder_pan_joint` third.
fn alphabetical_joints() -> Vec<String> {
    let mut names: Vec<String> = fiveshot_robot::JOINT_NAMES
        .iter()
        .map(|n| (*n).to_owned())
        .collect();
    names.sort();
    assert_eq!(names[2], "shoulder_pan_joint");
    names
}

/// A frame whose pixel value encodes its number, so a test can tell which frame a sample used.
fn frame(n: i64, stamp: i64) -> Image {
    let v = (n % 250) as u8;
    Image::rgb8(Header::new(stamp, "cam"), 16, 12, vec![v; 16 * 12 * 3])
}

fn tcp_pose(x: f64) -> Pose {
    let mut p = Pose::default();
    p.position.x = x;
    p.orientation.w = 1.0;
    p
}

/// 2 s: joints and TCP at 125 Hz with +-1 ms jitter, cameras at 30 Hz with +-3 ms jitter, front
/// frames 20..=22 dropped, targets at 50 Hz with x = stamp in seconds.
fn write(dir: &Path, wrist_format: ImageFormat) -> PathBuf {
    let path = dir.join("jitter_0000.mcap");
    let meta = EpisodeMeta {
        task_id: "jitter".into(),
        image_formats: BTreeMap::from([
            ("front".into(), "raw".into()),
            ("wrist".into(), wrist_format.name().into()),
        ]),
        ..EpisodeMeta::default()
    };
    let mut w = EpisodeWriter::create(&path, meta, &[], WriterOptions::default()).unwrap();
    let mut t = 0;
    let end = 2000 * MS;
    let mut i = 0;
    while t <= end {
        let stamp = (t + jitter(i, MS)).max(0);
        // Joints in a ROS bag's alphabetical order: the reader finds them by name.
        let js = JointState {
            header: Header::new(stamp, "base_link"),
            name: alphabetical_joints(),
            position: [0.5, 0.4, stamp as f64 * 1e-9, 0.3, 0.2, 0.1].to_vec(),
            velocity: vec![1.0; 6],
            effort: vec![0.0; 6],
        };
        w.write("/joint_states", LOG0 + t, Some(stamp), &js)
            .unwrap();
        let pose = PoseStamped {
            header: Header::new(stamp, "base_link"),
            pose: tcp_pose(-(stamp as f64) * 1e-9),
        };
        w.write("/tcp_pose", LOG0 + t, Some(stamp), &pose).unwrap();
        let g = GripperState {
            header: Header::new(stamp, "base_link"),
            opening_m: 0.05,
            ..Default::default()
        };
        w.write("/gripper/state", LOG0 + t, Some(stamp), &g)
            .unwrap();
        i += 1;
        t += 8 * MS;
    }
    for n in 0..=60i64 {
        let nominal = n * 1000 * MS / 30;
        if !(20..=22).contains(&n) {
            let s = (nominal + jitter(n, 3 * MS)).max(0);
            w.write("/camera/front/image", LOG0 + nominal, Some(s), &frame(n, s))
                .unwrap();
        }
        let s = (nominal + jitter(n + 5, 3 * MS)).max(0);
        let img = frame(n, s);
        if wrist_format == ImageFormat::Raw {
            w.write("/camera/wrist/image", LOG0 + nominal, Some(s), &img)
                .unwrap();
        } else {
            let c = images::compress(&img, wrist_format, 95).unwrap();
            w.write(
                "/camera/wrist/image/compressed",
                LOG0 + nominal,
                Some(s),
                &c,
            )
            .unwrap();
        }
    }
    for k in 0..=100i64 {
        let s = k * 20 * MS;
        let target = Target {
            header: Header::new(s, "base_link"),
            mode: Target::MODE_TCP_POSE,
            tcp_pose: tcp_pose(s as f64 * 1e-9),
            has_gripper: true,
            gripper_opening_m: 0.01 * k as f64,
            ..Default::default()
        };
        w.write("/target", LOG0 + s, Some(s), &target).unwrap();
    }
    w.finish(Label::Success, "", LOG0 + end, &[]).unwrap();
    path
}

#[test]
fn samples_follow_the_alignment_rule_and_skip_dropped_frames() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), ImageFormat::Png);
    let cfg = DatasetConfig {
        rate_hz: 10.0,
        horizon: 5,
        front_size: None,
        wrist_size: Some((8, 6)),
        ..DatasetConfig::default()
    };
    let ep = load_episode(&path, 0, &cfg).unwrap();
    let s = &ep.stats;
    // t0 is the latest first stamp (<= 3 ms), the end the earliest last stamp (~2 s): 20 slots.
    assert!((19..=21).contains(&s.candidates), "{s:?}");
    // Front frames 20..=22 (667..733 ms) are missing: the 700 ms slot has no frame within 20 ms.
    assert_eq!(s.no_front_frame, 1, "{s:?}");
    assert_eq!(s.no_wrist_frame, 0);
    assert_eq!(s.stale_state, 0);
    assert_eq!(s.kept, s.candidates - 1);
    assert!(
        ep.samples
            .iter()
            .all(|x| (x.stamp_ns - 700 * MS).abs() > 20 * MS)
    );

    for x in &ep.samples {
        // The nearest front frame: its number is in the pixels, its nominal time n/30 s.
        let n = i64::from(x.front.get_pixel(0, 0).0[0]);
        let nominal = n * 1000 * MS / 30;
        assert!(
            (nominal - x.stamp_ns).abs() <= 20 * MS,
            "frame {n} for {}",
            x.stamp_ns
        );
        assert_eq!(x.front.dimensions(), (16, 12));
        assert_eq!(x.wrist.dimensions(), (8, 6));
        // Proprioception: the latest joint state at or before t, never from the future; the
        // joints in JOINT_NAMES order, whatever the message's order.
        assert_eq!(&x.joint_positions[1..], &[0.4, 0.5, 0.3, 0.2, 0.1]);
        let q = x.joint_positions[0];
        assert!(
            q * 1e9 <= x.stamp_ns as f64 + 1.0,
            "{q} after {}",
            x.stamp_ns
        );
        assert!(x.stamp_ns as f64 - q * 1e9 <= 10.0 * MS as f64);
        // Action j: the latest target at or before t + j * 100 ms (targets every 20 ms, x = s).
        for (j, a) in x.actions.iter().enumerate() {
            let tj = x.stamp_ns + (j as i64 + 1) * 100 * MS;
            if x.action_valid[j] {
                let expected = (tj / (20 * MS)) * 20 * MS;
                assert!((a[0] * 1e9 - expected as f64).abs() < 1e3, "{a:?} at {tj}");
                assert!((a[7] - 0.01 * (expected / (20 * MS)) as f64).abs() < 1e-9);
                assert_eq!(a[6], 1.0);
            }
        }
    }
    // Chunks reaching past the end are padded and marked.
    let last = ep.samples.last().unwrap();
    assert!(!last.action_valid[4]);
    assert_eq!(last.actions[4], last.actions[3]);
    assert!(ep.samples[0].action_valid.iter().all(|&v| v));
    // The last sample's chunk starts past the episode's end (the next slot would be after it):
    // it is padded with the hold target at t (the latest target at or before it), not zeros.
    assert!(!last.action_valid[0], "{:?}", last.action_valid);
    let hold = (last.stamp_ns / (20 * MS)) * 20 * MS;
    for a in &last.actions {
        assert!(
            (a[0] * 1e9 - hold as f64).abs() < 1e3,
            "{a:?} for t {}",
            last.stamp_ns
        );
        assert_eq!(a[6], 1.0, "{a:?}");
        assert!(
            (a[7] - 0.01 * (hold / (20 * MS)) as f64).abs() < 1e-9,
            "{a:?}"
        );
    }
}

#[test]
fn tolerances_decide_what_is_skipped_and_folders_load() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), ImageFormat::Raw);
    // 80 ms tolerance bridges the three dropped front frames (a 133 ms hole): nothing skipped.
    let loose = DatasetConfig {
        rate_hz: 10.0,
        horizon: 2,
        front_size: Some((4, 4)),
        wrist_size: Some((4, 4)),
        image_tolerance_ms: 80.0,
        ..DatasetConfig::default()
    };
    let ds = Dataset::load(&[dir.path().to_owned()], &loose).unwrap();
    assert_eq!(ds.episodes.len(), 1);
    let st = &ds.episodes[0].stats;
    assert_eq!(st.no_front_frame, 0, "{st:?}");
    assert_eq!(ds.len(), st.candidates);
    // A state tolerance below the jitter makes every slot stale.
    let strict = DatasetConfig {
        state_tolerance_ms: 0.0,
        ..loose
    };
    let ds = Dataset::load(&[dir.path().to_owned()], &strict).unwrap();
    assert!(
        ds.len() < ds.episodes[0].stats.candidates / 2,
        "{:?}",
        ds.episodes[0].stats
    );
    assert!(ds.samples().all(|s| s.front.dimensions() == (4, 4)));
}

/// A joint state without one of the arm's joints is refused with the file, topic and field
/// named: the reader never fills a joint in with 0 or takes joints by position.
#[test]
fn a_joint_state_missing_an_arm_joint_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("missing_0000.mcap");
    let mut w = EpisodeWriter::create(&path, EpisodeMeta::default(), &[], WriterOptions::default())
        .unwrap();
    let mut names = alphabetical_joints();
    names.retain(|n| n != "wrist_2_joint");
    let js = JointState {
        header: Header::new(MS, "base_link"),
        name: names,
        position: vec![0.0; 5],
        velocity: vec![],
        effort: vec![],
    };
    w.write("/joint_states", LOG0 + MS, Some(MS), &js).unwrap();
    w.finish(Label::Success, "", LOG0 + 2 * MS, &[]).unwrap();
    let err = load_episode(&path, 0, &DatasetConfig::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("missing_0000.mcap")
            && err.contains("/joint_states")
            && err.contains("position")
            && err.contains("wrist_2_joint"),
        "{err}"
    );
}

/// A file `fiveshot episodes verify` rejects is refused by name, not trained on silently; with
/// `allow_damaged` its readable part loads, and the episode says how much that was.
#[test]
fn a_damaged_file_is_refused_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), ImageFormat::Raw);
    let whole = Dataset::load(std::slice::from_ref(&path), &DatasetConfig::default()).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let err = Dataset::load(std::slice::from_ref(&path), &DatasetConfig::default()).unwrap_err();
    let text = err.to_string();
    assert!(
        matches!(err, fiveshot_recordings::RecordingError::Refused { .. }),
        "{err:?}"
    );
    assert!(text.contains("jitter_0000.mcap"), "{text}");
    assert!(text.contains("--allow-damaged"), "{text}");

    let allowed = DatasetConfig {
        allow_damaged: true,
        ..DatasetConfig::default()
    };
    let part = Dataset::load(std::slice::from_ref(&path), &allowed).unwrap();
    let note = part.episodes[0].damage.as_deref().unwrap();
    assert!(
        note.contains("jitter_0000.mcap") && note.contains("messages readable"),
        "{note}"
    );
    // The part that reads is used: at most the whole file's samples, from fewer messages.
    assert!(
        part.len() <= whole.len(),
        "{} of {} samples",
        part.len(),
        whole.len()
    );
    let messages = fiveshot_recordings::verify(&path).messages;
    assert!(
        note.contains(&format!("{messages} messages readable")),
        "{note}"
    );
    assert!(whole.episodes[0].damage.is_none());
}
