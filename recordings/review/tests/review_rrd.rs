//! `fiveshot review` end to end at the library level: an episode written with the recorder's
//! writer, reviewed into an .rrd, read back with Rerun's own decoder; and bad inputs.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::io::BufReader;
use std::path::{Path, PathBuf};

use common::entity_chunks;
use fiveshot_msgs::fiveshot_msgs::{
    ActionChunk, Attention, EpisodeEvent, GripperState, SafetyEvent, SkillChoice, Target,
};
use fiveshot_msgs::geometry_msgs::{Point, Pose};
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::format;
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{Attachment, EpisodeMeta, EpisodeWriter, Label, WriterOptions};
use fiveshot_review::{ReviewArgs, ReviewError, SkillTrack, paths};
use fiveshot_robot::{JOINT_NAMES, RobotDescription, RobotModel};
use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};

const MS: i64 = 1_000_000;
const T0: i64 = 1_797_216_540_000_000_000;
const JOINT_STATES: i64 = 125; // 1 s at 125 Hz, 8 ms apart
const FRAMES: i64 = 30;
const JOINT_TARGETS: i64 = 20;
const TCP_TARGETS: i64 = 15;
const CHUNKS: i64 = 10;
/// Each chunk replays the episode's own motion: `CHUNK_STEPS` steps `CHUNK_STRIDE` joint
/// states (40 ms) apart, predicted at joint state `12 + 10 i` and published 20 ms later.
const CHUNK_STEPS: i64 = 4;
const CHUNK_STRIDE: i64 = 5;

fn joint_sample(i: i64) -> [f64; 6] {
    std::array::from_fn(|j| -1.0 + j as f64 * 0.3 + i as f64 * 1e-3)
}

/// The measured TCP at joint state `i` (fiveshot-robot's kinematics, as the review uses).
fn tcp_sample(i: i64) -> [f64; 3] {
    let p = RobotDescription::new(RobotModel::Ur3)
        .fk_tcp(&joint_sample(i))
        .translation
        .vector;
    [p.x, p.y, p.z]
}

fn chunk_origin(i: i64) -> i64 {
    12 + 10 * i
}

fn meta() -> EpisodeMeta {
    EpisodeMeta {
        task_id: "pick_cube".into(),
        instruction: "pick up the red cube".into(),
        episode_index: 3,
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

/// Where a policy looked at `stamp`: one query over 2 x 2 tokens per camera, most of it on
/// the front camera's bottom-right token.
fn attention(stamp: i64) -> Attention {
    Attention {
        header: Header::new(stamp, "tcp"),
        cameras: vec!["front".into(), "wrist".into()],
        queries: 1,
        rows: 2,
        cols: 2,
        weights: vec![0.05, 0.05, 0.05, 0.45, 0.1, 0.1, 0.1, 0.1],
    }
}

/// The overlays logged on `entity`, decoded: (width, height, alpha at the bottom-right and at
/// the top-left pixel).
fn overlays(path: &Path, entity: &str) -> Vec<(u32, u32, u8, u8)> {
    let mut out = Vec::new();
    for chunk in entity_chunks(path, entity) {
        for row in chunk.iter_component::<rerun::components::Blob>(
            rerun::EncodedImage::descriptor_blob().component,
        ) {
            for blob in row.iter() {
                let img = image::load_from_memory(&blob.0).unwrap().to_rgba8();
                let (w, h) = img.dimensions();
                out.push((
                    w,
                    h,
                    img.get_pixel(w - 1, h - 1).0[3],
                    img.get_pixel(0, 0).0[3],
                ));
            }
        }
    }
    out
}

/// An episode as the recorder writes it, with the real UR3 URDF attached.
fn write_episode(dir: &Path) -> PathBuf {
    let path = dir.join(format::episode_file_name("pick_cube", 3));
    let urdf = Attachment {
        name: format::ATTACHMENT_URDF.into(),
        media_type: "application/xml".into(),
        data: RobotDescription::new(RobotModel::Ur3).urdf().into_bytes(),
    };
    let mut w = EpisodeWriter::create(&path, meta(), &[urdf], WriterOptions::default()).unwrap();
    let start = EpisodeEvent {
        header: Header::new(0, ""),
        kind: EpisodeEvent::START,
        episode_index: 3,
        task_id: "pick_cube".into(),
        instruction: "pick up the red cube".into(),
        ..Default::default()
    };
    w.write("/episode/events", T0, Some(0), &start).unwrap();
    for i in 0..JOINT_STATES {
        let stamp = i * 8 * MS;
        let js = JointState {
            header: Header::new(stamp, "base_link"),
            name: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
            position: joint_sample(i).to_vec(),
            velocity: vec![0.125; 6],
            effort: vec![0.0; 6],
        };
        w.write("/joint_states", T0 + stamp, Some(stamp), &js)
            .unwrap();
        let g = GripperState {
            header: js.header.clone(),
            opening_m: 0.085 - i as f64 * 1e-4,
            commanded_opening_m: 0.04,
            ..Default::default()
        };
        w.write("/gripper/state", T0 + stamp, Some(stamp), &g)
            .unwrap();
    }
    for i in 0..JOINT_TARGETS {
        let stamp = i * 40 * MS;
        let t = Target {
            header: Header::new(stamp, "base_link"),
            mode: Target::MODE_JOINTS,
            joint_positions: vec![0.5; 6],
            source: "expert".into(),
            ..Default::default()
        };
        w.write("/target", T0 + stamp, Some(stamp), &t).unwrap();
    }
    for i in 0..TCP_TARGETS {
        let stamp = 800 * MS + i * 10 * MS;
        let t = Target {
            header: Header::new(stamp, "base_link"),
            mode: Target::MODE_TCP_POSE,
            tcp_pose: Pose {
                position: Point {
                    x: 0.3,
                    y: 0.01 * i as f64,
                    z: 0.2,
                },
                ..Default::default()
            },
            has_gripper: true,
            gripper_opening_m: 0.02,
            source: "teleop/keyboard".into(),
            ..Default::default()
        };
        w.write("/target", T0 + stamp, Some(stamp), &t).unwrap();
    }
    // Camera frames first: the recorder writes in arrival order, and a policy step follows
    // the frames it saw.
    for i in 0..FRAMES {
        let log = T0 + i * 33 * MS + MS;
        let front = frame(i, "front");
        let stamp = front.header.stamp.to_nanos();
        w.write("/camera/front/image", log, Some(stamp), &front)
            .unwrap();
        let wrist = images::compress(&frame(i, "wrist"), ImageFormat::Jpeg, 90).unwrap();
        w.write("/camera/wrist/image/compressed", log, Some(stamp), &wrist)
            .unwrap();
    }
    for i in 0..CHUNKS {
        // A replayed demonstration chunk: each step the episode's own later TCP, as an offset
        // in the base frame from the TCP the chunk was predicted at, gripper absolute.
        let k = chunk_origin(i);
        let stamp = k * 8 * MS;
        let origin = tcp_sample(k);
        let actions = (1..=CHUNK_STEPS)
            .flat_map(|j| {
                let p = tcp_sample(k + j * CHUNK_STRIDE);
                [
                    p[0] - origin[0],
                    p[1] - origin[1],
                    p[2] - origin[2],
                    0.0,
                    0.0,
                    0.0,
                    0.04,
                ]
            })
            .collect();
        let chunk = ActionChunk {
            header: Header::new(stamp, "tcp"),
            dt_s: 0.04,
            horizon: CHUNK_STEPS as u32,
            action_dim: 7,
            action_names: ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
                .map(str::to_owned)
                .to_vec(),
            actions,
            skill_codes: vec![(i % 3) as i32, 5],
        };
        w.write(
            "/policy/action_chunk",
            T0 + stamp + 20 * MS,
            Some(stamp),
            &chunk,
        )
        .unwrap();
        let skill = SkillChoice {
            header: Header::new(stamp, "tcp"),
            codes: chunk.skill_codes.clone(),
            probabilities: vec![0.9, 0.5],
        };
        w.write("/policy/skill", T0 + stamp + 20 * MS, Some(stamp), &skill)
            .unwrap();
        w.write(
            "/policy/attention",
            T0 + stamp + 20 * MS,
            Some(stamp),
            &attention(stamp),
        )
        .unwrap();
    }
    let safety = SafetyEvent {
        header: Header::new(500 * MS, "base_link"),
        rule: "workspace".into(),
        message: "target outside the workspace".into(),
        ..Default::default()
    };
    w.write("/safety/events", T0 + 500 * MS, Some(500 * MS), &safety)
        .unwrap();
    let end = EpisodeEvent {
        header: Header::new(999 * MS, ""),
        kind: EpisodeEvent::END_SUCCESS,
        episode_index: 3,
        note: "clean grasp".into(),
        ..Default::default()
    };
    w.write("/episode/events", T0 + 999 * MS, Some(999 * MS), &end)
        .unwrap();
    w.finish(Label::Success, "clean grasp", T0 + 1000 * MS, &[])
        .unwrap()
        .path
}

/// Per entity path of the recording store: temporal rows, static rows, timelines (with the
/// largest value seen on each).
#[derive(Debug, Default)]
struct Entity {
    rows: usize,
    static_rows: usize,
    timelines: BTreeMap<String, i64>,
}

fn read_rrd(path: &Path) -> (BTreeMap<String, Entity>, usize) {
    let file = std::fs::File::open(path).unwrap();
    let mut entities: BTreeMap<String, Entity> = BTreeMap::new();
    let mut blueprint_msgs = 0;
    for msg in DecoderApp::decode_lazy(BufReader::new(file)) {
        let LogMsg::ArrowMsg(store, arrow) = msg.unwrap() else {
            continue;
        };
        if store.kind() != rerun::StoreKind::Recording {
            blueprint_msgs += 1;
            continue;
        }
        let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
        let e = entities.entry(chunk.entity_path().to_string()).or_default();
        if chunk.is_static() {
            e.static_rows += chunk.num_rows();
        } else {
            e.rows += chunk.num_rows();
        }
        for (name, column) in chunk.timelines() {
            let max = column.times_raw().iter().copied().max().unwrap_or(0);
            let seen = e.timelines.entry(name.as_str().to_owned()).or_insert(max);
            *seen = (*seen).max(max);
        }
    }
    (entities, blueprint_msgs)
}

/// Every line strip logged on `entity` in the .rrd, in the order logged.
fn strips(path: &Path, entity: &str) -> Vec<Vec<[f32; 3]>> {
    let mut out = Vec::new();
    for chunk in entity_chunks(path, entity) {
        for row in chunk.iter_component::<rerun::components::LineStrip3D>(
            rerun::LineStrips3D::descriptor_strips().component,
        ) {
            out.extend(
                row.iter()
                    .map(|strip| strip.0.iter().map(|v| v.0).collect::<Vec<_>>()),
            );
        }
    }
    out
}

fn args(inputs: Vec<PathBuf>, save: PathBuf) -> ReviewArgs {
    ReviewArgs {
        inputs,
        save: Some(save),
        spawn: false,
        connect: None,
        live: None,
        bus_connect: Vec::new(),
        bus_config: None,
        insecure_network: false,
        robot_model: "ur3".into(),
        memory_limit: "2GB".into(),
        allow_damaged: false,
        duration_s: None,
        skills: None,
        compare: None,
        per_code: 8,
    }
}

#[test]
fn an_episode_becomes_an_rrd_with_every_stream_on_both_timelines() {
    let dir = tempfile::tempdir().unwrap();
    let episode = write_episode(dir.path());
    let rrd = dir.path().join("out.rrd");
    let reviewed = fiveshot_review::review(&args(vec![episode.clone()], rrd.clone())).unwrap();
    assert_eq!(reviewed.len(), 1);
    let logged = &reviewed[0].logged;
    assert_eq!(reviewed[0].rrd.as_deref(), Some(rrd.as_path()));
    assert_eq!(logged.urdf_source, "attachment robot.urdf");
    assert_eq!(logged.truncated, None);

    let (entities, blueprint_msgs) = read_rrd(&rrd);
    assert!(blueprint_msgs > 0, "no blueprint in the .rrd");
    let get = |path: &str| {
        entities
            .get(&format!("/{path}"))
            .unwrap_or_else(|| panic!("no entity /{path} in {:?}", entities.keys()))
    };
    let both = BTreeSet::from([paths::TIMELINE_CAPTURE, paths::TIMELINE_FRAME]);
    let temporal = |path: &str, rows: i64| {
        let e = get(path);
        assert_eq!(e.rows as i64, rows, "{path}: {e:?}");
        let timelines: BTreeSet<&str> = e.timelines.keys().map(String::as_str).collect();
        assert_eq!(timelines, both, "{path}");
    };

    // Cameras: raw and JPEG, one row per frame; the frame timeline counts front frames.
    temporal(&paths::camera("front"), FRAMES);
    temporal(&paths::camera("wrist"), FRAMES);
    assert_eq!(
        get(&paths::camera("front")).timelines[paths::TIMELINE_FRAME],
        FRAMES
    );
    // Capture time is the header stamp (simulation time: a duration from 0), in ns.
    assert_eq!(
        get(&paths::camera("front")).timelines[paths::TIMELINE_CAPTURE],
        (FRAMES - 1) * 33 * MS
    );
    assert_eq!(logged.camera_frames["front"], FRAMES as u64);

    // Joint states, gripper, commands.
    for joint in JOINT_NAMES {
        temporal(&paths::joint_position(joint), JOINT_STATES);
        temporal(&paths::joint_velocity(joint), JOINT_STATES);
        temporal(&paths::joint_command(joint), JOINT_TARGETS);
    }
    temporal(paths::GRIPPER_OPENING, JOINT_STATES);
    temporal(paths::GRIPPER_COMMANDED, JOINT_STATES);
    temporal(paths::GRIPPER_TARGET, TCP_TARGETS);
    for axis in ["x", "y", "z"] {
        temporal(&paths::tcp_target_axis(axis), TCP_TARGETS);
    }

    // The 3D model: joint states 8 ms apart animate at most every 10 ms, so every other one.
    let animated = (JOINT_STATES + 1) / 2;
    assert_eq!(logged.animated_states as i64, animated);
    for joint in JOINT_NAMES {
        temporal(&paths::joint_transform(joint), animated);
    }
    temporal(paths::TCP_NOW, animated);
    for axis in ["x", "y", "z"] {
        temporal(&paths::tcp_axis(axis), animated);
    }
    // Fingers follow every gripper state; fixed joints are static.
    temporal(
        &paths::joint_transform("gripper_finger_joint"),
        JOINT_STATES,
    );
    let robot = RobotDescription::new(RobotModel::Ur3).urdf();
    let fixed: Vec<&str> = robot
        .lines()
        .filter(|l| l.contains("type=\"fixed\""))
        .filter_map(|l| l.split('"').nth(1))
        .collect();
    assert!(!fixed.is_empty());
    for joint in fixed {
        assert_eq!(
            get(&paths::joint_transform(joint)).static_rows,
            1,
            "{joint}"
        );
    }
    // URDF geometry from Rerun's importer under world/ur3, static.
    let geometry = entities
        .iter()
        .filter(|(p, e)| p.starts_with("/world/ur3/") && e.static_rows > 0)
        .count();
    assert!(geometry >= 6, "URDF entities: {geometry}");
    assert!(get(paths::TCP_PATH).static_rows >= 2); // frame + strip
    assert!(get(paths::TCP_TARGETS).static_rows >= 2);

    // Events: START, the safety event, END_SUCCESS, the end label line, one per sync warning.
    let reviewed_sync_warnings = fiveshot_recordings::EpisodeFile::open(&episode)
        .unwrap()
        .sync
        .unwrap()
        .warnings
        .len() as i64;
    temporal(paths::EVENTS, 4 + reviewed_sync_warnings);
    assert_eq!(get(paths::METADATA).static_rows, 1);
    assert_eq!(get(paths::SYNC).static_rows, 1);
}

#[test]
fn skill_codes_of_the_prior_and_of_the_encoder_go_on_the_timeline() {
    let dir = tempfile::tempdir().unwrap();
    let episode = write_episode(dir.path());
    let rrd = dir.path().join("skills.rrd");
    // 20 samples 50 ms apart, level 1 changing every 5: four changes of the pair.
    let track = SkillTrack {
        source: "skills".into(),
        samples: (0..20)
            .map(|i| (i * 50 * MS, vec![(i / 5) as u32, 7]))
            .collect(),
        attention: (0..20).map(|i| attention(i * 50 * MS)).collect(),
    };
    let mut review_args = args(vec![episode.clone()], rrd.clone());
    review_args.skills = Some("skills".into());
    let labelled = BTreeMap::from([(episode.clone(), track)]);
    let reviewed = fiveshot_review::review_labelled(&review_args, &labelled).unwrap();
    assert_eq!(reviewed[0].logged.skill_labels, 20);
    assert_eq!(reviewed[0].logged.prior_skills, CHUNKS as u64);
    assert_eq!(reviewed[0].logged.skill_choices, CHUNKS as u64);

    let (entities, _) = read_rrd(&rrd);
    let get = |path: &str| {
        entities
            .get(&format!("/{path}"))
            .unwrap_or_else(|| panic!("no entity /{path} in {:?}", entities.keys()))
    };
    for level in [1, 2] {
        // The encoder's labels: on the capture timeline only (a label is no camera frame).
        let e = get(&paths::skill_level("encoder", level));
        assert_eq!(e.rows, 20, "level {level}");
        assert_eq!(
            e.timelines.keys().map(String::as_str).collect::<Vec<_>>(),
            [paths::TIMELINE_CAPTURE]
        );
        assert_eq!(e.timelines[paths::TIMELINE_CAPTURE], 19 * 50 * MS);
        // The prior's, from the rollout's own chunks, beside its messages.
        let p = get(&paths::skill_level("prior", level));
        assert_eq!(p.rows as i64, CHUNKS, "level {level}");
        assert!(p.timelines.contains_key(paths::TIMELINE_FRAME));
        // And its probability of each, from the rollout's `/policy/skill`.
        let p = get(&paths::skill_probability(level));
        assert_eq!(p.rows as i64, CHUNKS, "level {level}");
    }
    assert_eq!(get(paths::SKILL_TEXT).rows, 4);

    // Where it looked, from the rollout's `/policy/attention` and from the labels' attention:
    // an overlay of the camera's own size per sample and camera (front frames are 32 x 24 raw,
    // wrist frames JPEG), brightest on the token it looked at most; each query's grid too.
    assert_eq!(
        reviewed[0].logged.attention_overlays,
        2 * (CHUNKS as u64 + 20)
    );
    for camera in ["front", "wrist"] {
        let shown = overlays(&rrd, &paths::attention_overlay(camera));
        assert_eq!(shown.len() as i64, CHUNKS + 20, "{camera}");
        assert!(
            shown.iter().all(|&(w, h, _, _)| (w, h) == (32, 24)),
            "{camera}: {shown:?}"
        );
        assert_eq!(get(&paths::attention_grid(camera)).rows as i64, CHUNKS + 20);
    }
    let front = overlays(&rrd, &paths::attention_overlay("front"));
    assert!(front.iter().all(|&(_, _, br, tl)| br > tl), "{front:?}");

    // Without the labels the fiveshot binary makes, --skills is an error that says so.
    let err = fiveshot_review::run_labelled(&review_args, &BTreeMap::new())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("--skills") && err.contains("fiveshot"),
        "{err}"
    );
}

#[test]
fn a_replayed_chunk_is_drawn_on_the_episodes_own_tcp_path() {
    let dir = tempfile::tempdir().unwrap();
    let episode = write_episode(dir.path());
    let rrd = dir.path().join("predicted.rrd");
    let reviewed = fiveshot_review::review(&args(vec![episode], rrd.clone())).unwrap();
    assert_eq!(reviewed[0].logged.predicted_paths, CHUNKS as u64);

    // The fixture tells a right origin from a wrong one: the arm moves more than a
    // millimetre in the 20 ms between a chunk's observation and its publication.
    let moved =
        |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
    assert!(moved(tcp_sample(12), tcp_sample(15)) > 1e-3);

    let strips = strips(&rrd, paths::TCP_PREDICTED);
    assert_eq!(strips.len() as i64, CHUNKS);
    for (i, strip) in strips.iter().enumerate() {
        let k = chunk_origin(i as i64);
        assert_eq!(strip.len() as i64, CHUNK_STEPS + 1, "chunk {i}");
        // From the TCP it was predicted at, through the episode's own later positions.
        for (j, point) in strip.iter().enumerate() {
            let expected = tcp_sample(k + j as i64 * CHUNK_STRIDE);
            let error = moved(point.map(f64::from), expected);
            assert!(
                error < 1e-5,
                "chunk {i} step {j}: {point:?} vs {expected:?} ({error} m)"
            );
        }
    }
    let e = read_rrd(&rrd)
        .0
        .remove(&format!("/{}", paths::TCP_PREDICTED))
        .unwrap();
    assert!(e.timelines.contains_key(paths::TIMELINE_CAPTURE));
    assert!(e.static_rows >= 1, "the strip's coordinate frame");
}

#[test]
fn a_folder_gives_one_rrd_per_episode_and_a_generated_urdf_without_attachment() {
    let dir = tempfile::tempdir().unwrap();
    let episodes = dir.path().join("episodes");
    std::fs::create_dir(&episodes).unwrap();
    // No URDF attachment: the model comes from fiveshot-robot.
    let path = episodes.join(format::episode_file_name("stack", 0));
    let mut w = EpisodeWriter::create(&path, meta(), &[], WriterOptions::default()).unwrap();
    let js = JointState {
        header: Header::new(0, "base_link"),
        name: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
        position: vec![0.0; 6],
        ..Default::default()
    };
    w.write("/joint_states", T0, Some(0), &js).unwrap();
    w.finish(Label::Failure, "", T0 + MS, &[]).unwrap();
    write_episode(&episodes);
    let out = dir.path().join("rrd");
    let reviewed = fiveshot_review::review(&args(vec![episodes.clone()], out.clone())).unwrap();
    let names: Vec<String> = reviewed
        .iter()
        .map(|r| {
            r.rrd
                .as_ref()
                .unwrap()
                .file_name()
                .unwrap()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    assert_eq!(names, ["pick_cube_0003.rrd", "stack_0000.rrd"]);
    assert_eq!(
        reviewed[1].logged.urdf_source,
        "generated by fiveshot-robot for ur3"
    );
    let (entities, _) = read_rrd(&out.join("stack_0000.rrd"));
    assert_eq!(
        entities[&format!("/{}", paths::joint_position("elbow_joint"))].rows,
        1
    );

    // A session's demos/ and rollouts/ both hold `pick_cube_0003.mcap`: each keeps its own
    // .rrd, named after its folder, and neither overwrites the other.
    let rollouts = dir.path().join("rollouts");
    std::fs::create_dir(&rollouts).unwrap();
    write_episode(&rollouts);
    let out = dir.path().join("both");
    let reviewed = fiveshot_review::review(&args(
        vec![episodes.join("pick_cube_0003.mcap"), rollouts.clone()],
        out.clone(),
    ))
    .unwrap();
    let saved: Vec<PathBuf> = reviewed.iter().map(|r| r.rrd.clone().unwrap()).collect();
    assert_eq!(
        saved,
        [
            out.join("episodes-pick_cube_0003.rrd"),
            out.join("rollouts-pick_cube_0003.rrd")
        ]
    );
    assert!(saved.iter().all(|p| p.exists()));
}

#[test]
fn a_corrupt_or_foreign_file_is_an_error_naming_it_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let corrupt = dir.path().join("corrupt.mcap");
    std::fs::write(&corrupt, b"this is not an episode at all").unwrap();
    let rrd = dir.path().join("out.rrd");
    let err = fiveshot_review::review(&args(vec![corrupt.clone()], rrd.clone())).unwrap_err();
    assert!(matches!(err, ReviewError::Recording(_)), "{err:?}");
    let text = err.to_string();
    assert!(text.contains(&corrupt.display().to_string()), "{text}");
    assert!(text.contains("not an MCAP file"), "{text}");
    assert!(!rrd.exists());

    // Valid MCAP, but not ours: no ROS 2 profile, no episode metadata.
    let foreign = dir.path().join("foreign.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&foreign).unwrap());
        let mut w = mcap::Writer::new(file).unwrap();
        w.finish().unwrap();
    }
    let err = fiveshot_review::review(&args(vec![foreign.clone()], rrd.clone())).unwrap_err();
    let text = err.to_string();
    assert!(text.contains(&foreign.display().to_string()), "{text}");
    assert!(text.contains("not a fiveshot episode"), "{text}");
    assert!(!rrd.exists());

    // A folder with nothing to review.
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = fiveshot_review::review(&args(vec![empty.clone()], rrd.clone())).unwrap_err();
    assert!(err.to_string().contains("no episode files"), "{err}");
}

/// A file `fiveshot episodes verify` rejects (here cut short, as by a crash without recovery)
/// is refused, naming it and the problem; `--allow-damaged` reviews the part that reads and
/// says how much that is.
#[test]
fn a_damaged_episode_is_refused_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_episode(dir.path());
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let rrd = dir.path().join("cut.rrd");
    let err = fiveshot_review::review(&args(vec![cut.clone()], rrd.clone())).unwrap_err();
    let text = err.to_string();
    assert!(
        matches!(
            err,
            ReviewError::Recording(fiveshot_recordings::RecordingError::Refused { .. })
        ),
        "{err:?}"
    );
    assert!(text.contains(&cut.display().to_string()), "{text}");
    assert!(text.contains("--allow-damaged"), "{text}");
    assert!(!rrd.exists());

    let allowed = ReviewArgs {
        allow_damaged: true,
        ..args(vec![cut.clone()], rrd.clone())
    };
    let reviewed = fiveshot_review::review(&allowed).unwrap();
    let note = reviewed[0].damage.as_deref().unwrap();
    assert!(note.contains("messages readable"), "{note}");
    let logged = &reviewed[0].logged;
    let frames: u64 = logged.camera_frames.values().sum();
    assert!(logged.joint_states > 0);
    assert!(
        logged.joint_states + frames < JOINT_STATES as u64 + 2 * FRAMES as u64,
        "{logged:?}"
    );
    assert!(rrd.exists());
}
