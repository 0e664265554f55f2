//! An adapted policy in the loop, on real parts: MuJoCo corpus episodes of an evaluation task as
//! the demonstrations, the real EfficientNet-Lite0 / MiniLM weights (`.ci/setup`), a (briefly
//! trained) Stage I encoder and Stage II policy, then `eval` in lockstep with the simulator and
//! `execute` against `fiveshot sim` on a real zenoh bus (loopback), recorded by the recorder.
//! The policies are barely trained: these tests check the loop (rates, targets, fail-safe,
//! records), not success; docs/RESULTS.md measures success.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use fiveshot_adapt::adapt::{AdaptArgs, PolicyInfo};
use fiveshot_adapt::pretrain::PretrainArgs;
use fiveshot_bus::BusArgs;
use fiveshot_corpus::{CorpusArgs, generate};
use fiveshot_execute::eval::{EVAL_SEED_BASE, EvalArgs};
use fiveshot_execute::execute::ExecuteArgs;
use fiveshot_integration::free_port;
use fiveshot_msgs::fiveshot_msgs::{ActionChunk, Attention, SkillChoice};
use fiveshot_recordings::EpisodeFile;

const TASK: &str = "press_red_button";

/// The tests here run one at a time: the bus test is real time, and on CI's two cores a
/// lockstep simulation beside it (plus candle's inference) starved the simulator enough for
/// 100 ms of simulated time to pass without a target, and the watchdog stopped the arm.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Two demonstrations of the evaluation task (corpus seeds), Stage I for a few steps, Stage II
/// for a few steps: a skill-conditioned policy folder.
fn policy(dir: &Path) -> PathBuf {
    let demos = dir.join("demos");
    let args = CorpusArgs {
        tasks: vec![TASK.into()],
        episodes_per_task: 2,
        image_size: 64,
        jobs: Some(1),
        // Demonstrations of an evaluation task look like its evaluation scenes.
        plain: true,
        ..CorpusArgs::new(&demos)
    };
    generate(&args.config().unwrap(), &AtomicBool::new(false)).unwrap();
    let skills = dir.join("skills");
    fiveshot_adapt::pretrain::run(&PretrainArgs {
        corpus: vec![demos.clone()],
        out: skills.clone(),
        backbone: Default::default(),
        clip_dir: None,
        image_size: fiveshot_backbones::DEFAULT_INPUT_SIZE,
        tap: Default::default(),
        action_frame: Default::default(),
        sample_stride: 1,
        steps: 4,
        batch: 8,
        lr: 3e-4,
        checkpoint_every: 4,
        seed: 0,
        resume: false,
        stats_only: false,
    })
    .unwrap();
    let policy = dir.join("policy");
    fiveshot_adapt::adapt::run(&AdaptArgs {
        skills: Some(skills),
        minutes: 5.0,
        max_steps: 4,
        batch: 8,
        cache: Some(dir.join("cache")),
        views: 0,
        ..AdaptArgs::new(vec![demos], policy.clone())
    })
    .unwrap();
    policy
}

#[test]
fn eval_runs_the_policy_in_lockstep_and_refuses_demo_seeds() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let dir = tempfile::tempdir().unwrap();
    let policy = policy(dir.path());
    let info = PolicyInfo::load(&policy).unwrap();
    assert_eq!((info.image_width, info.image_height), (64, 64));
    assert_eq!(info.demo_seeds.len(), 2);

    // Lockstep evaluation: one rollout runs to the task's time limit (or success) with a policy
    // step every 0.1 s of simulated time and targets accepted by the motion layer.
    let mut eval = EvalArgs {
        policy: policy.clone(),
        task: None,
        rollouts: 1,
        seed: EVAL_SEED_BASE,
        aggregation: 0.01,
        on_demo_seeds: false,
        json: true,
        out: Some(dir.path().join("eval.json")),
        tasks: Default::default(),
    };
    let report = fiveshot_execute::eval::evaluate(&eval, |_| {}).unwrap();
    assert_eq!(report.task, TASK);
    let r = &report.rollouts[0];
    let expected = (r.duration_s * 10.0).round() as usize;
    assert!(
        r.policy_steps.abs_diff(expected) <= 2,
        "{} policy steps in {:.2} s",
        r.policy_steps,
        r.duration_s
    );
    assert!(r.error.is_none(), "{:?}", r.error);
    assert!(r.inference_ms_p50 > 0.0);
    assert_eq!(r.skills_used.iter().sum::<usize>(), r.policy_steps);
    assert!(report.ci95[0] <= report.success_rate && report.success_rate <= report.ci95[1]);

    // The demonstrations' own seeds are refused.
    eval.seed = info.demo_seeds[0];
    let err = fiveshot_execute::eval::evaluate(&eval, |_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("demonstration seeds"), "{err}");
}

/// On the bus: `fiveshot sim` in a thread, the policy streaming targets, the recorder saving the
/// rollout with its action chunks and skill codes. Real time: the driver's 100 ms watchdog
/// stops the arm if targets come late, and more than three such stops end the rollout, which
/// fails the `stopped_by` check below. It was ignored for that on 2026-12-16 (4 of 10 runs
/// passed); after the policy step got cheaper no watchdog stop was seen in 22 runs on the
/// 2-core machine, idle or with two or three busy loops beside it (2026-12-18, docs/ADAPT.md).
#[test]
fn execute_drives_the_simulator_over_the_bus_and_records() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let dir = tempfile::tempdir().unwrap();
    let policy = policy(dir.path());
    let port = free_port();
    let sim_bus = BusArgs::loopback("exec_test", Some(port), &[]);
    let sim_args = fiveshot_sim::SimArgs {
        model: fiveshot_robot::RobotModel::Ur3,
        fast: false,
        speed: 1.0,
        width: 64,
        height: 64,
        fps: 10.0,
        quality: fiveshot_sim::scene::Quality::Fast,
        no_cameras: false,
        duration_s: Some(30.0),
        mjcf: None,
        task: None,
        seed: 0,
        viewer: false,
        tasks_dir: None,
        tier: fiveshot_tasks::Tier::Wide,
    };
    let sim_stop = Arc::new(AtomicBool::new(false));
    let driver = {
        let stop = sim_stop.clone();
        std::thread::spawn(move || fiveshot_sim::run(&sim_bus, &sim_args, &stop).map(drop))
    };
    let rollouts_dir = dir.path().join("rollouts");
    let execute = ExecuteArgs {
        policy: policy.clone(),
        task: Some(TASK.into()),
        seed: EVAL_SEED_BASE,
        rollouts: 1,
        timeout_s: Some(3.0),
        aggregation: 0.01,
        record: Some(rollouts_dir.clone()),
        no_keys: true,
        motion_config: None,
        tasks: Default::default(),
    };
    let bus = BusArgs::loopback("exec_test", None, &[port]);
    let result = fiveshot_execute::execute::run(&bus, &execute, &Arc::new(AtomicBool::new(false)));
    sim_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    driver.join().unwrap().unwrap();
    let rollouts = result.unwrap();
    let r = &rollouts[0];
    assert_eq!(r.seed, Some(EVAL_SEED_BASE), "the simulator was reset");
    assert!(
        r.stopped_by == "success" || r.stopped_by.starts_with("time limit"),
        "{}",
        r.stopped_by
    );
    // The policy steps on new frame pairs, never faster than its 10 Hz data rate; how close it
    // comes to 10 Hz is the machine's (docs/BENCHMARKS.md measures it): with both cores taken
    // by other work a step took 120-170 ms here, 6 steps/s.
    assert!(
        r.policy_steps as f64 >= 0.3 * 10.0 * r.duration_s
            && r.policy_steps as f64 <= 10.0 * r.duration_s + 2.0,
        "{} steps in {:.1} s",
        r.policy_steps,
        r.duration_s
    );
    // The target stream does not wait for inference: about 50 targets per second whatever a
    // step costs (it sent 45-50/s in the run above).
    assert!(
        r.targets_sent as f64 >= 0.7 * 50.0 * (r.duration_s - 0.5),
        "{} targets in {:.1} s",
        r.targets_sent,
        r.duration_s
    );

    let episodes = fiveshot_recordings::episode_paths(&rollouts_dir).unwrap();
    assert_eq!(episodes.len(), 1, "{episodes:?}");
    let file = EpisodeFile::open(&episodes[0]).unwrap();
    let mut chunks = BTreeMap::new();
    let mut skills = Vec::new();
    let mut attention = Vec::new();
    for m in file.messages().unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/policy/action_chunk" {
            let c: ActionChunk = fiveshot_msgs::decode(&m.data).unwrap();
            assert_eq!(c.skill_codes.len(), 2);
            assert_eq!(c.actions.len(), (c.horizon * c.action_dim) as usize);
            chunks.insert(c.header.stamp.to_nanos(), c.skill_codes);
        }
        if m.channel.topic == "/policy/skill" {
            skills.push(fiveshot_msgs::decode::<SkillChoice>(&m.data).unwrap());
        }
        if m.channel.topic == "/policy/attention" {
            attention.push(fiveshot_msgs::decode::<Attention>(&m.data).unwrap());
        }
    }
    // The prior's choice at every step, on a topic of its own: the codes of the chunk of the
    // same stamp, each with a probability.
    let mut matched = 0usize;
    for s in &skills {
        assert_eq!(s.probabilities.len(), 2);
        assert!(
            s.probabilities.iter().all(|p| *p > 0.0 && *p <= 1.0),
            "{s:?}"
        );
        if let Some(codes) = chunks.get(&s.header.stamp.to_nanos()) {
            assert_eq!(&s.codes, codes, "{s:?}");
            matched += 1;
        }
    }
    assert!(
        matched as f64 >= 0.7 * r.policy_steps as f64,
        "{matched} skills recorded beside their chunks of {}",
        r.policy_steps
    );
    // Where its task-aware encoder looked, every step: both cameras' token grids, each query's
    // weights summing to 1 over them.
    assert!(
        attention.len() as f64 >= 0.7 * r.policy_steps as f64,
        "{} attention maps of {} steps",
        attention.len(),
        r.policy_steps
    );
    for a in &attention {
        assert!(
            a.is_consistent() && a.cameras == ["front", "wrist"],
            "{a:?}"
        );
        let sum: f32 = (0..2)
            .map(|c| a.grid(c, 0).unwrap().iter().sum::<f32>())
            .sum();
        assert!((sum - 1.0).abs() < 1e-4, "{sum}");
    }
    let chunks = chunks.len();
    assert!(
        chunks as f64 >= 0.7 * r.policy_steps as f64,
        "{chunks} chunks recorded of {}",
        r.policy_steps
    );
    let verification = fiveshot_recordings::verify(&episodes[0]);
    assert!(verification.ok(), "{:?}", verification.problems);
}

/// The execution path without a model: a demonstration's own chunks, re-applied at the live TCP
/// through the ensemble, the 50 Hz interpolated targets and the motion layer, on the
/// demonstration's own seed, redo the task. If this fails, no policy can succeed.
#[test]
fn replaying_a_demonstrations_chunks_redoes_the_task() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    use fiveshot_execute::eval::{Replay, rollout};
    use fiveshot_recordings::dataset::{Dataset, DatasetConfig};

    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    let task_id = "bowl_red_block";
    let args = CorpusArgs {
        tasks: vec![task_id.into()],
        episodes_per_task: 1,
        image_size: 32,
        jobs: Some(1),
        // Demonstrations of an evaluation task look like its evaluation scenes.
        plain: true,
        ..CorpusArgs::new(&demos)
    };
    generate(&args.config().unwrap(), &AtomicBool::new(false)).unwrap();
    let cfg = DatasetConfig {
        front_size: None,
        wrist_size: None,
        ..DatasetConfig::default()
    };
    let dataset = Dataset::load(std::slice::from_ref(&demos), &cfg).unwrap();
    let episode = &dataset.episodes[0];
    let registry = fiveshot_tasks::Registry::embedded().unwrap();
    let task = registry.task(task_id).unwrap();
    let base = fiveshot_sim::SimConfig {
        image_width: 32,
        image_height: 32,
        camera_fps: cfg.rate_hz,
        ..fiveshot_sim::SimConfig::default()
    };
    for m in [0.01, 0.5] {
        let mut replay = Replay::new(episode, cfg.rate_hz);
        let r = rollout(
            &mut replay,
            task,
            episode.meta.seed,
            &base,
            m,
            |_, _| Ok(()),
        )
        .unwrap();
        assert!(
            r.success,
            "aggregation {m}: {:?} {:?} after {} steps",
            r.verdicts, r.motion_events, r.policy_steps
        );
        assert_eq!(r.targets_refused, 0, "{:?}", r.motion_events);
    }
}
