//! Real MuJoCo corpora, small: two short (press) tasks x one episode at tiny images. The files
//! must pass the episode verifier, load as training samples with both cameras and actions, say
//! what they are in their metadata, carry exactly the channels a live recording of the
//! simulator carries, resume, and be deterministic.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use fiveshot_corpus::{CORPUS_SEED_BASE, CorpusArgs, CorpusError, MANIFEST, generate};
use fiveshot_msgs::sensor_msgs::JointState;
use fiveshot_recordings::dataset::{Dataset, DatasetConfig};
use fiveshot_recordings::{EpisodeFile, Label, verify};
use fiveshot_tasks::Registry;

const PRESS: [&str; 2] = ["press_blue_button", "press_green_button"];

fn args(out: &Path, tasks: &[&str]) -> CorpusArgs {
    CorpusArgs {
        tasks: tasks.iter().map(|t| (*t).to_owned()).collect(),
        episodes_per_task: 1,
        image_size: 32,
        jobs: Some(2),
        ..CorpusArgs::new(out)
    }
}

fn episode_files(dir: &Path) -> Vec<PathBuf> {
    fiveshot_recordings::episode_paths(dir).unwrap()
}

/// `(topic, type)` of every channel.
fn channels(path: &Path) -> BTreeSet<(String, String)> {
    EpisodeFile::open(path)
        .unwrap()
        .channels
        .iter()
        .map(|c| (c.topic.clone(), c.type_name.clone()))
        .collect()
}

#[test]
fn corpus_episodes_verify_load_as_samples_and_resume() {
    let dir = tempfile::tempdir().unwrap();
    let stop = AtomicBool::new(false);
    let config = args(dir.path(), &PRESS).config().unwrap();
    let manifest = generate(&config, &stop).unwrap();
    let t = &manifest.totals;
    assert_eq!((t.planned, t.generated, t.failures), (2, 2, 0), "{t:?}");
    assert!(t.sim_s > 4.0 && t.real_time_factor > 0.0, "{t:?}");
    assert!(dir.path().join(MANIFEST).is_file());

    let files = episode_files(dir.path());
    assert_eq!(files.len(), 2, "{files:?}");
    let registry = Registry::embedded().unwrap();
    for (path, task) in files.iter().zip(PRESS) {
        assert_eq!(
            path.file_name().unwrap().to_str().unwrap(),
            format!("{task}_0000.mcap")
        );
        let v = verify(path);
        assert!(v.ok(), "{}: {:?}", path.display(), v.problems);
        let ep = v.episode.unwrap();
        let seed = CORPUS_SEED_BASE;
        assert_eq!(ep.meta.task_id, task);
        assert_eq!(ep.meta.seed, seed);
        assert_eq!(
            ep.meta.instruction,
            config
                .episode
                .variation
                .episode(
                    registry.task(task).unwrap(),
                    seed,
                    fiveshot_robot::HOME_JOINTS
                )
                .unwrap()
                .layout
                .instruction
        );
        assert_eq!(
            (ep.meta.driver.as_str(), ep.meta.robot_serial.as_str()),
            ("sim", "sim")
        );
        assert_eq!(ep.meta.image_formats["front"], "raw");
        assert_eq!(ep.result.as_ref().unwrap().label, Label::Success);
        let names: Vec<&str> = ep.attachments.iter().map(|a| a.name.as_str()).collect();
        assert!(
            names.contains(&"robot.urdf")
                && names.contains(&"camera/front/calibration.yaml")
                && names.contains(&"camera/wrist/calibration.yaml"),
            "{names:?}"
        );
        // 10 Hz cameras over the episode, both cameras at the same instants.
        let frames = ep.frames_per_camera();
        let duration = ep.duration_s().unwrap();
        assert!(
            (frames["front"] as f64 - duration * 10.0).abs() < 2.0,
            "{frames:?} in {duration} s"
        );
        assert_eq!(frames["front"], frames["wrist"]);
    }

    // The channels of a live `fiveshot sim` + expert + `fiveshot record` episode with raw
    // frames (the recorder names a channel `/` + bus key and gives it the key's type; the
    // simulator publishes no compressed frames, an expert no action chunks, and a clean
    // episode has no safety events).
    let table: BTreeSet<(String, String)> = fiveshot_bus::topics::table()
        .into_iter()
        .map(|row| (format!("/{}", row.suffix), row.type_name.to_owned()))
        .collect();
    let expected: BTreeSet<(String, String)> = [
        "joint_states",
        "gripper/state",
        "tcp_pose",
        "tf",
        "clock",
        "status",
        "target",
        "episode/events",
        "camera/front/image",
        "camera/wrist/image",
        "camera/front/camera_info",
        "camera/wrist/camera_info",
    ]
    .into_iter()
    .map(|suffix| {
        let topic = format!("/{suffix}");
        let row = table.iter().find(|(t, _)| *t == topic).unwrap();
        row.clone()
    })
    .collect();
    for path in &files {
        assert_eq!(channels(path), expected, "{}", path.display());
    }

    let dataset = Dataset::load(&[dir.path().to_owned()], &DatasetConfig::default()).unwrap();
    assert_eq!(dataset.episodes.len(), 2);
    for ep in &dataset.episodes {
        // Stamps are the sim clock: every 10 Hz sample finds both frames and fresh state.
        assert!(ep.samples.len() > 40, "{:?}", ep.stats);
        assert_eq!(ep.stats.kept, ep.stats.candidates, "{:?}", ep.stats);
        let s = &ep.samples[0];
        assert_eq!(s.front.dimensions(), (128, 128));
        assert_eq!(s.wrist.dimensions(), (128, 128));
        assert_eq!(s.joint_positions.len(), 6);
        assert_eq!(s.actions.len(), 10);
        assert!(s.action_valid.iter().all(|v| *v));
        // The expert's targets, not the measured pose: the first action differs from the TCP.
        let moved = ep
            .samples
            .iter()
            .any(|s| (s.actions[0][2] - s.tcp[2]).abs() > 1e-3);
        assert!(moved, "actions never lead the measured TCP");
    }

    // Resume: complete episodes are skipped; an interrupted part of a planned one is removed.
    let before: Vec<i64> = files
        .iter()
        .map(|f| EpisodeFile::open(f).unwrap().meta.start_time_ns)
        .collect();
    let part = dir.path().join("press_blue_button_0000.mcap.part");
    std::fs::write(&part, b"interrupted").unwrap();
    let again = generate(&config, &stop).unwrap();
    assert_eq!(
        (again.totals.existing, again.totals.generated),
        (2, 0),
        "{:?}",
        again.totals
    );
    assert!(!part.exists());
    let after: Vec<i64> = files
        .iter()
        .map(|f| EpisodeFile::open(f).unwrap().meta.start_time_ns)
        .collect();
    assert_eq!(before, after, "existing episodes were rewritten");
    assert!(again.episodes.iter().all(|e| e.status == "existing"));
}

fn joint_states(path: &Path) -> Vec<JointState> {
    EpisodeFile::open(path)
        .unwrap()
        .messages()
        .unwrap()
        .map(Result::unwrap)
        .filter(|m| m.channel.topic == "/joint_states")
        .map(|m| fiveshot_msgs::decode(&m.data).unwrap())
        .collect()
}

#[test]
fn same_task_and_seed_give_identical_joint_states() {
    let stop = AtomicBool::new(false);
    let runs: Vec<Vec<JointState>> = (0..2)
        .map(|_| {
            let dir = tempfile::tempdir().unwrap();
            let config = CorpusArgs {
                image_size: 16,
                jobs: Some(1),
                ..args(dir.path(), &PRESS[..1])
            }
            .config()
            .unwrap();
            generate(&config, &stop).unwrap();
            joint_states(&episode_files(dir.path())[0])
        })
        .collect();
    assert!(runs[0].len() > 500, "{} joint states", runs[0].len());
    // Stamps every 8 ms of simulation time (UR3 CB3, 125 Hz), from the first cycle.
    assert_eq!(runs[0][0].header.stamp.to_nanos(), 8_000_000);
    assert_eq!(runs[0][1].header.stamp.to_nanos(), 16_000_000);
    assert_eq!(runs[0], runs[1]);
}

/// A press task that cannot be finished in its time limit.
const HOPELESS: &str = r#"
id = "press_blue_button_in_a_second"
split = "pretrain"
instructions = ["press the blue button at once"]
time_limit_s = 1

[[objects]]
name = "blue_button"
kind = "button"
size_m = [0.04, 0.008]
color = "blue"
x_m = [0.22, 0.38]
y_m = [-0.2, 0.2]

[[success]]
kind = "pressed"
button = "blue_button"

[expert]
skill = "press"
button = "blue_button"
"#;

#[test]
fn failed_expert_episodes_are_discarded_unless_kept() {
    let tasks = tempfile::tempdir().unwrap();
    std::fs::write(tasks.path().join("hopeless.toml"), HOPELESS).unwrap();
    let stop = AtomicBool::new(false);
    for keep in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let config = CorpusArgs {
            tasks_dir: Some(tasks.path().to_owned()),
            keep_failures: keep,
            image_size: 16,
            jobs: Some(1),
            ..args(dir.path(), &["press_blue_button_in_a_second"])
        }
        .config()
        .unwrap();
        let manifest = generate(&config, &stop).unwrap();
        assert_eq!(manifest.totals.failures, 1, "{:?}", manifest.totals);
        let files = episode_files(dir.path());
        let entry = &manifest.episodes[0];
        assert!(entry.failure.as_deref().unwrap().contains("not solved"));
        if keep {
            assert_eq!(files.len(), 1);
            assert_eq!(entry.status, "generated");
            let v = verify(&files[0]);
            assert!(v.ok(), "{:?}", v.problems);
            assert_eq!(v.episode.unwrap().result.unwrap().label, Label::Failure);
        } else {
            assert!(files.is_empty(), "{files:?}");
            assert_eq!(entry.status, "discarded");
        }
    }
}

#[test]
fn bad_input_is_refused_naming_the_task_folder_or_file() {
    let dir = tempfile::tempdir().unwrap();
    let err = args(dir.path(), &["press_blue_button", "no_such_task"])
        .config()
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no_such_task") && err.contains("press_blue_button"),
        "{err}"
    );

    let missing = dir.path().join("no_tasks_here");
    let err = CorpusArgs {
        tasks_dir: Some(missing.clone()),
        ..CorpusArgs::new(dir.path())
    }
    .config()
    .unwrap_err()
    .to_string();
    assert!(err.contains(&missing.display().to_string()), "{err}");

    let err = CorpusArgs {
        camera_hz: 0.0,
        ..CorpusArgs::new(dir.path())
    }
    .config()
    .unwrap_err()
    .to_string();
    assert!(err.contains("--camera-hz"), "{err}");

    let file = dir.path().join("a_file");
    std::fs::write(&file, b"x").unwrap();
    let config = args(&file, &PRESS).config().unwrap();
    let err = generate(&config, &AtomicBool::new(false)).unwrap_err();
    assert!(matches!(err, CorpusError::Io { .. }), "{err}");
    assert!(err.to_string().contains("a_file"), "{err}");

    // A file of a planned name that is another episode is not overwritten.
    let out = dir.path().join("corpus");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("press_blue_button_0000.mcap"), b"not mcap").unwrap();
    let config = args(&out, &PRESS).config().unwrap();
    let err = generate(&config, &AtomicBool::new(false)).unwrap_err();
    assert!(
        matches!(err, CorpusError::Clash { .. }) && err.to_string().contains("_0000.mcap"),
        "{err}"
    );
}

#[test]
fn variation_is_seeded_names_no_evaluation_sentence_and_swaps_colour_roles() {
    use fiveshot_corpus::vary::{EXTRA_DISTRACTOR, paraphrases};
    use fiveshot_tasks::{Color, PALETTE, Split};

    let dir = tempfile::tempdir().unwrap();
    let config = CorpusArgs::new(dir.path()).config().unwrap();
    let pool = &config.episode.variation;
    let registry = Registry::embedded().unwrap();
    let eval: BTreeSet<String> = registry
        .split(Split::Eval)
        .into_iter()
        .flat_map(|t| t.file.instructions.clone())
        .collect();
    let colour_of = |rgba: [f64; 4]| {
        PALETTE
            .iter()
            .find(|(_, c)| *c == rgba)
            .map(|(n, _)| (*n).to_string())
    };
    let home = fiveshot_robot::HOME_JOINTS;
    let (mut as_target, mut as_distractor) = (BTreeSet::new(), BTreeSet::new());
    let mut sentences = BTreeSet::new();
    for task in &config.tasks {
        assert!(paraphrases(task).len() >= 5, "{}", task.id());
        let named: BTreeSet<String> = task
            .file
            .objects
            .iter()
            .filter(|o| !o.distractor)
            .filter_map(|o| match &o.color {
                Color::Name(n) => Some(n.clone()),
                Color::Rgba(_) => None,
            })
            .collect();
        // Bowls are never named by colour.
        as_target.extend(
            task.file
                .objects
                .iter()
                .zip(&task.kinds)
                .filter(|(o, k)| {
                    !o.distractor && !matches!(k, fiveshot_tasks::ObjectKind::Bowl { .. })
                })
                .filter_map(|(o, _)| match &o.color {
                    Color::Name(n) => Some(n.clone()),
                    Color::Rgba(_) => None,
                }),
        );
        for seed in CORPUS_SEED_BASE..CORPUS_SEED_BASE + 30 {
            let v = pool.episode(task, seed, home).unwrap();
            assert_eq!(v, pool.episode(task, seed, home).unwrap(), "seeded");
            assert!(
                !eval.contains(&v.layout.instruction),
                "{:?}",
                v.layout.instruction
            );
            sentences.insert(v.layout.instruction.clone());
            for (q, h) in v.initial_joints.iter().zip(home) {
                assert!((q - h).abs() <= 0.15 + 1e-12);
            }
            assert!((0.0..=0.01).contains(&v.dart_sigma_m));
            // The task's own objects keep their places; distractors never take a named colour.
            let plain = task.layout(seed).unwrap();
            for (a, b) in plain.objects.iter().zip(&v.layout.objects) {
                assert_eq!(a.position_m, b.position_m);
            }
            let distractors = task
                .file
                .objects
                .iter()
                .zip(&v.layout.objects)
                .filter(|(o, _)| o.distractor)
                .map(|(_, s)| s)
                .chain(
                    v.layout
                        .objects
                        .iter()
                        .filter(|s| s.name == EXTRA_DISTRACTOR),
                );
            for d in distractors {
                let c = colour_of(d.rgba).unwrap();
                assert!(!named.contains(&c), "{}: distractor in {c}", task.id());
                as_distractor.insert(c);
            }
        }
    }
    // Every colour an instruction names is a distractor elsewhere, and the other way round.
    assert_eq!(as_target, as_distractor);
    assert!(as_target.len() >= 6, "{as_target:?}");
    // Several sentences per task on average.
    assert!(
        sentences.len() > 4 * config.tasks.len(),
        "{}",
        sentences.len()
    );
    // --plain is the task files alone.
    let plain = CorpusArgs {
        plain: true,
        ..CorpusArgs::new(dir.path())
    }
    .config()
    .unwrap();
    let task = &plain.tasks[0];
    let v = plain
        .episode
        .variation
        .episode(task, CORPUS_SEED_BASE, home)
        .unwrap();
    assert_eq!(v.layout, task.layout(CORPUS_SEED_BASE).unwrap());
    assert_eq!((v.initial_joints, v.dart_sigma_m), (home, 0.0));
}

#[test]
fn dart_noise_moves_the_arm_off_the_plain_path() {
    let stop = AtomicBool::new(false);
    let run = |dart: f64| {
        let dir = tempfile::tempdir().unwrap();
        let config = CorpusArgs {
            image_size: 16,
            jobs: Some(1),
            dart_noise_m: dart,
            ..args(dir.path(), &PRESS[..1])
        }
        .config()
        .unwrap();
        let manifest = generate(&config, &stop).unwrap();
        assert_eq!(manifest.totals.generated, 1, "{:?}", manifest.episodes);
        (
            manifest.episodes[0].dart_sigma_m.unwrap(),
            joint_states(&episode_files(dir.path())[0]),
        )
    };
    let (sigma0, clean) = run(0.0);
    let (sigma, noisy) = run(0.01);
    assert_eq!(sigma0, 0.0);
    assert!(sigma > 0.0);
    // Same seed, same start pose and scene: only the executed targets differ.
    assert_eq!(clean[0], noisy[0]);
    let apart = clean
        .iter()
        .zip(&noisy)
        .map(|(a, b)| (a.position[0] - b.position[0]).abs())
        .fold(0.0, f64::max);
    assert!(
        apart > 0.005,
        "the base joint moved at most {apart} rad apart"
    );
}

#[test]
fn evaluation_tasks_are_never_varied() {
    let dir = tempfile::tempdir().unwrap();
    let config = CorpusArgs {
        split: fiveshot_corpus::SplitChoice::Eval,
        ..CorpusArgs::new(dir.path())
    }
    .config()
    .unwrap();
    for task in &config.tasks {
        for seed in CORPUS_SEED_BASE..CORPUS_SEED_BASE + 5 {
            let v = config
                .episode
                .variation
                .episode(task, seed, fiveshot_robot::HOME_JOINTS)
                .unwrap();
            assert_eq!(v.layout, task.layout(seed).unwrap(), "{}", task.id());
            assert_eq!(
                (v.initial_joints, v.dart_sigma_m),
                (fiveshot_robot::HOME_JOINTS, 0.0)
            );
        }
    }
}
