//! `fiveshot review --skills --compare`: the contact sheet of where each skill code starts,
//! on episodes written with the recorder's writer and labels with known changes.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use fiveshot_msgs::geometry_msgs::{Pose, PoseStamped};
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::dataset::{Dataset, DatasetConfig};
use fiveshot_recordings::{EpisodeMeta, EpisodeWriter, Label, WriterOptions};
use fiveshot_review::SkillTrack;
use fiveshot_review::compare::{THUMB_PX, compare_sheet};

const MS: i64 = 1_000_000;

/// 3 s: joints and TCP at 125 Hz, both cameras at 30 Hz, every frame one solid colour that
/// encodes the episode and the frame number.
fn write(dir: &Path, index: u32) -> PathBuf {
    let path = dir.join(format!("task{index}_0000.mcap"));
    let meta = EpisodeMeta {
        task_id: format!("task{index}"),
        image_formats: BTreeMap::from([
            ("front".into(), "raw".into()),
            ("wrist".into(), "raw".into()),
        ]),
        ..EpisodeMeta::default()
    };
    let mut w = EpisodeWriter::create(&path, meta, &[], WriterOptions::default()).unwrap();
    let mut t = 0;
    while t <= 3000 * MS {
        let js = JointState {
            header: Header::new(t, "base_link"),
            name: fiveshot_robot::JOINT_NAMES
                .iter()
                .map(|n| (*n).to_owned())
                .collect(),
            position: vec![0.1; 6],
            ..Default::default()
        };
        w.write("/joint_states", t, Some(t), &js).unwrap();
        let mut pose = Pose::default();
        pose.orientation.w = 1.0;
        let tcp = PoseStamped {
            header: Header::new(t, "base_link"),
            pose,
        };
        w.write("/tcp_pose", t, Some(t), &tcp).unwrap();
        t += 8 * MS;
    }
    for n in 0..=90i64 {
        let t = n * 1000 * MS / 30;
        let colour = [(n * 2) as u8, (index * 100) as u8, 77];
        let img = Image::rgb8(Header::new(t, "cam"), 32, 24, colour.repeat(32 * 24));
        w.write("/camera/front/image", t, Some(t), &img).unwrap();
        w.write("/camera/wrist/image", t, Some(t), &img).unwrap();
    }
    w.finish(Label::Success, "", 3000 * MS, &[]).unwrap();
    path
}

#[test]
fn each_code_gets_a_row_of_its_starts_taking_turns_across_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = [write(dir.path(), 0), write(dir.path(), 1)];
    // Labels on the dataset reader's samples: level 1 changes every 5 samples through 0, 1, 2.
    let cfg = DatasetConfig {
        horizon: 1,
        front_size: Some((THUMB_PX, THUMB_PX)),
        wrist_size: Some((8, 8)),
        ..DatasetConfig::default()
    };
    let set = Dataset::load(&episodes, &cfg).unwrap();
    let tracks: BTreeMap<PathBuf, SkillTrack> = episodes
        .iter()
        .zip(&set.episodes)
        .map(|(path, e)| {
            let samples = e
                .samples
                .iter()
                .enumerate()
                .map(|(k, s)| (s.stamp_ns, vec![((k / 5) % 3) as u32, 9]))
                .collect();
            (
                path.clone(),
                SkillTrack {
                    source: "skills".into(),
                    samples,
                    attention: Vec::new(),
                },
            )
        })
        .collect();
    let sheet = compare_sheet(&tracks, 3, false).unwrap();
    assert_eq!(
        sheet.rows.iter().map(|r| r.code).collect::<Vec<_>>(),
        [0, 1, 2]
    );
    let n = set.episodes[0].samples.len();
    for row in &sheet.rows {
        assert_eq!(row.episodes, 2);
        assert_eq!(row.shown.len(), 3);
        // Episodes take turns: the first two thumbnails come from different episodes.
        assert_ne!(row.shown[0].0, row.shown[1].0);
        // Code c starts at samples 5c, 5c + 15, ... of each episode.
        let per_episode = (0..n)
            .filter(|k| k % 5 == 0 && (k / 5) % 3 == row.code as usize)
            .count();
        assert_eq!(row.starts, 2 * per_episode, "code {}", row.code);
    }
    // The sheet's cells are those samples' front frames.
    let img = image::load_from_memory(&sheet.png).unwrap().to_rgb8();
    assert_eq!((img.width(), img.height()), (sheet.width, sheet.height));
    assert_eq!(sheet.width, 4 + 3 * (THUMB_PX + 4));
    assert_eq!(sheet.height, 4 + 3 * (THUMB_PX + 4));
    for (r, row) in sheet.rows.iter().enumerate() {
        for (c, (path, t)) in row.shown.iter().enumerate() {
            let e = episodes.iter().position(|p| p == path).unwrap();
            let sample = set.episodes[e]
                .samples
                .iter()
                .find(|s| (s.time_s - t).abs() < 1e-9)
                .unwrap();
            let x = 4 + c as u32 * (THUMB_PX + 4) + THUMB_PX / 2;
            let y = 4 + r as u32 * (THUMB_PX + 4) + THUMB_PX / 2;
            assert_eq!(
                img.get_pixel(x, y).0,
                sample.front.get_pixel(THUMB_PX / 2, THUMB_PX / 2).0,
                "row {r} col {c}"
            );
        }
    }
    assert!(sheet.legend().contains("code 2 starts"));
}
