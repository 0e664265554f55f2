//! The offline half of five-shot adaptation on real parts: a MuJoCo corpus episode, the real
//! EfficientNet-Lite0 and MiniLM weights (`.ci/setup`), the feature cache, Stage I training on
//! its batches, the frozen encoder's labels, Stage II training.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;
use std::sync::atomic::AtomicBool;

use candle_core::Device;
use fiveshot_adapt::actions::{ACTION_DIM, PROPRIO_DIM};
use fiveshot_adapt::data::{Corpus, Stage1Sampler, Stage2Sampler};
use fiveshot_adapt::features::{Augment, episode_features};
use fiveshot_backbones::{DefaultWeights, TextEncoder, VisionBackbone};
use fiveshot_corpus::{CorpusArgs, generate};
use fiveshot_models::stage1::{Stage1Config, Stage1Trainer};
use fiveshot_models::stage2::{Stage2Config, Stage2Trainer, codebooks};
use fiveshot_models::train::OptimConfig;
use fiveshot_recordings::dataset::{Dataset, DatasetConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[test]
fn corpus_to_features_to_stage1_labels_to_stage2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("corpus");
    let args = CorpusArgs {
        tasks: vec!["press_blue_button".into()],
        episodes_per_task: 1,
        image_size: 64,
        jobs: Some(1),
        ..CorpusArgs::new(&out)
    };
    generate(&args.config().unwrap(), &AtomicBool::new(false)).unwrap();
    let cfg = DatasetConfig {
        front_size: None,
        wrist_size: None,
        ..DatasetConfig::default()
    };
    let dataset = Dataset::load(std::slice::from_ref(&out), &cfg).unwrap();
    assert_eq!(dataset.episodes.len(), 1);

    let dev = Device::Cpu;
    let weights = DefaultWeights::find(None).expect("embedded weights: run .ci/setup");
    let (vision, text) = weights.load(&dev).unwrap();
    let cache = dir.path().join("cache");
    let ep = &dataset.episodes[0];
    let features = episode_features(ep, &vision, Some(&cache), Augment::NONE, &dev).unwrap();
    let n = ep.samples.len();
    assert!(n > 20, "{n} samples");
    assert_eq!(
        features.vision.dims(),
        &[n, 2, vision.num_tokens(), vision.token_dim()]
    );
    assert_eq!(features.actions[0].len(), cfg.horizon);
    // The cache answers the second time with the same tokens.
    assert_eq!(std::fs::read_dir(&cache).unwrap().count(), 1);
    let again = episode_features(ep, &vision, Some(&cache), Augment::NONE, &dev).unwrap();
    let diff = (&again.vision - &features.vision)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(diff, 0.0);
    // Tokens differ between the two cameras and over time (the arm moves).
    let spread = features
        .vision
        .flatten_all()
        .unwrap()
        .var(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(spread > 1e-4, "constant tokens ({spread})");

    let embedding = text
        .embed(&[features.instruction.as_str()])
        .unwrap()
        .get(0)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let corpus = Corpus {
        text: HashMap::from([(features.instruction.clone(), embedding)]),
        episodes: vec![features],
    };
    let (action_norm, proprio_norm) = corpus.fit_normalizers().unwrap();
    assert_eq!(
        (action_norm.dim(), proprio_norm.dim()),
        (ACTION_DIM, PROPRIO_DIM)
    );

    let mut s1 = Stage1Config::new(
        vision.token_dim(),
        2 * vision.num_tokens(),
        text.dim(),
        ACTION_DIM,
    );
    s1.horizon = cfg.horizon;
    let sampler = Stage1Sampler::new(&corpus, s1.horizon, action_norm.clone());
    assert!(sampler.len() + s1.horizon <= n && !sampler.is_empty());
    let mut trainer = Stage1Trainer::new(&s1, &OptimConfig::default(), 4, 0, &dev).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for _ in 0..4 {
        let step = trainer
            .step(&sampler.batch(16, &mut rng, &dev).unwrap())
            .unwrap();
        assert!(step.total.is_finite(), "{step:?}");
    }

    let mut s2 = Stage2Config::new(
        vision.num_tokens(),
        vision.token_dim(),
        text.dim(),
        PROPRIO_DIM,
        ACTION_DIM,
        s1.rvq.dim,
    );
    s2.horizon = cfg.horizon;
    s2.task_tokens = s1.queries;
    s2.task_dim = s1.width;
    let sampler2 = Stage2Sampler::new(
        &corpus,
        Some(trainer.model()),
        s2.history,
        action_norm,
        proprio_norm,
        &dev,
    )
    .unwrap()
    .with_task_tokens(trainer.model(), &dev)
    .unwrap();
    assert_eq!(sampler2.len(), n);
    assert_eq!(sampler2.label_histogram(16).iter().sum::<usize>(), n);
    let cb = codebooks(trainer.model().rvq()).unwrap();
    let mut policy =
        Stage2Trainer::new(&s2, Some(&cb), &OptimConfig::default(), 4, 0, &dev).unwrap();
    for _ in 0..4 {
        let step = policy
            .step(&sampler2.batch(16, &mut rng, &dev).unwrap())
            .unwrap();
        assert!(
            step.total.is_finite() && step.action_mse.is_finite(),
            "{step:?}"
        );
    }
}

/// One policy step on uniform grey `side` x `side` camera frames at a fixed arm pose.
fn step_on_grey_frames(
    runner: &mut fiveshot_adapt::runtime::PolicyRunner,
    side: usize,
) -> fiveshot_adapt::runtime::Chunk {
    let grey = vec![128u8; side * side * 3];
    let frame = fiveshot_backbones::RgbFrame {
        data: &grey,
        width: side,
        height: side,
    };
    runner
        .step(
            &fiveshot_adapt::runtime::LiveObservation {
                front: frame,
                wrist: frame,
                joints: [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
                tcp: nalgebra::Isometry3::translation(0.3, 0.0, 0.2),
                gripper_opening_m: 0.08,
            },
            0.0,
        )
        .unwrap()
}

#[test]
fn pretrain_and_adapt_commands_write_loadable_folders() {
    use fiveshot_adapt::adapt::{AdaptArgs, PolicyInfo};
    use fiveshot_adapt::pretrain::PretrainArgs;
    use fiveshot_models::stage1::SkillEncoder;
    use fiveshot_models::stage2::Stage2;

    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    let args = CorpusArgs {
        tasks: vec!["press_green_button".into()],
        episodes_per_task: 1,
        image_size: 64,
        jobs: Some(1),
        ..CorpusArgs::new(&corpus)
    };
    generate(&args.config().unwrap(), &AtomicBool::new(false)).unwrap();

    let skills = dir.path().join("skills");
    let mut pre = PretrainArgs {
        corpus: vec![corpus.clone()],
        out: skills.clone(),
        backbone: Default::default(),
        clip_dir: None,
        image_size: fiveshot_backbones::DEFAULT_INPUT_SIZE,
        tap: Default::default(),
        action_frame: Default::default(),
        sample_stride: 1,
        steps: 6,
        batch: 8,
        lr: 3e-4,
        checkpoint_every: 3,
        seed: 0,
        resume: false,
        stats_only: false,
    };
    let summary = fiveshot_adapt::pretrain::run(&pre).unwrap();
    assert_eq!(summary.steps, 6);
    let every_sample = summary.samples;
    SkillEncoder::load(&skills, &Device::Cpu).unwrap();
    let logged = std::fs::read_to_string(skills.join("train.jsonl")).unwrap();
    assert!(logged.contains("\"codebook\""), "{logged}");
    // The corpus's action statistics, which the decoder's outputs are in.
    let stats: fiveshot_models::norm::Normalizer = serde_json::from_str(
        &std::fs::read_to_string(skills.join(fiveshot_adapt::adapt::SKILL_ACTIONS_FILE)).unwrap(),
    )
    .unwrap();
    assert_eq!(stats.mean.len(), ACTION_DIM);
    assert!(
        stats
            .std
            .iter()
            .all(|s| *s >= fiveshot_adapt::data::MIN_STD)
    );
    // --resume continues the step count.
    pre.resume = true;
    pre.steps = 8;
    assert_eq!(fiveshot_adapt::pretrain::run(&pre).unwrap().steps, 8);

    // `fiveshot review --skills`: every sample of an episode labelled, with its stamp.
    let episode = fiveshot_recordings::episode_paths(&corpus).unwrap()[0].clone();
    let labelled = fiveshot_adapt::probe::episode_skills(&skills, &episode, false).unwrap();
    let labels = &labelled.labels;
    let samples = fiveshot_recordings::dataset::load_episode(
        &episode,
        0,
        &fiveshot_adapt::load::dataset_config(),
    )
    .unwrap()
    .samples;
    assert_eq!(labels.len(), samples.len());
    assert!(
        labels
            .iter()
            .zip(&samples)
            .all(|((t, _), s)| *t == s.stamp_ns)
    );
    assert!(labels.iter().all(|(_, c)| c.iter().all(|&code| code < 16)));
    // The task-aware encoder's attention at each sample, stamped with it: per camera a square
    // token grid per query, each query's weights over both cameras summing to 1.
    assert_eq!(labelled.attention.len(), samples.len());
    for (a, s) in labelled.attention.iter().zip(&samples) {
        assert_eq!(a.header.stamp.to_nanos(), s.stamp_ns);
        assert_eq!(a.cameras, ["front", "wrist"]);
        assert!(a.queries > 0 && a.rows == a.cols && a.is_consistent());
        for q in 0..a.queries as usize {
            let sum: f32 = (0..2)
                .map(|c| a.grid(c, q).unwrap().iter().sum::<f32>())
                .sum();
            assert!((sum - 1.0).abs() < 1e-4, "query {q}: {sum}");
        }
    }

    let policy = dir.path().join("policy");
    let mut adapt = AdaptArgs {
        skills: Some(skills.clone()),
        minutes: 5.0,
        max_steps: 4,
        batch: 8,
        views: 1,
        ..AdaptArgs::new(vec![corpus.clone()], policy.clone())
    };
    let summary = fiveshot_adapt::adapt::run(&adapt).unwrap();
    assert_eq!(summary.steps, 4);
    assert_eq!(
        summary.label_histogram.iter().sum::<usize>(),
        summary.samples
    );
    let model = Stage2::load(&policy, &Device::Cpu).unwrap();
    assert!(model.config().use_skills);
    // BooST's task tokens come with their own copy of the Stage I encoder, and by default the
    // policy refines the frozen Stage I decoder's chunk.
    assert_eq!(model.config().task_tokens, 4);
    assert_eq!(model.config().decoder_hidden, 256);
    assert!(
        policy
            .join("skills")
            .join(fiveshot_adapt::adapt::SKILL_ACTIONS_FILE)
            .exists()
    );
    SkillEncoder::load(&policy.join("skills"), &Device::Cpu).unwrap();
    let info = PolicyInfo::load(&policy).unwrap();
    let frame = (info.image_width, info.image_height);
    assert!(frame.0 > 0 && frame.1 > 0);
    assert_eq!(info.augment_views, 1);
    assert!(info.adapt_wall_s >= info.train_wall_s);
    assert_eq!(info.task_id, "press_green_button");
    assert_eq!(info.instruction_embedding.len(), 384);
    assert_eq!(info.skills.as_deref(), Some(skills.as_path()));
    assert_eq!(info.task_ids(), ["press_green_button"]);

    // Demonstrations of two tasks train one policy that follows each task's instruction, and
    // refuses a task it never saw.
    let other = dir.path().join("corpus-blue");
    let other_args = CorpusArgs {
        tasks: vec!["press_blue_button".into()],
        ..CorpusArgs::new(&other)
    };
    generate(
        &CorpusArgs {
            episodes_per_task: 1,
            image_size: 64,
            jobs: Some(1),
            ..other_args
        }
        .config()
        .unwrap(),
        &AtomicBool::new(false),
    )
    .unwrap();
    // Streamed, as the corpus-pretrained Stage II is trained: one episode at a time, half
    // precision tokens, no views.
    let multi = AdaptArgs {
        demos: vec![corpus.clone(), other.clone()],
        out: dir.path().join("multi"),
        stream: true,
        views: 0,
        ..adapt.clone()
    };
    fiveshot_adapt::adapt::run(&multi).unwrap();
    let info = PolicyInfo::load(&multi.out).unwrap();
    // Streamed, the frame size comes from the first episode's camera_info: the same.
    assert_eq!((info.image_width, info.image_height), frame);
    let mut tasks = info.task_ids();
    tasks.sort();
    assert_eq!(tasks, ["press_blue_button", "press_green_button"]);
    assert_eq!(info.demo_task_ids.len(), 2);
    for task in &tasks {
        assert_eq!(info.demo_seeds_of(task).len(), 1, "{task}");
    }
    let mut runner = fiveshot_adapt::runtime::PolicyRunner::load(&multi.out, None, 0).unwrap();
    let blue = runner.condition("press_blue_button", None).unwrap();
    let green = runner.condition("press_green_button", None).unwrap();
    assert!(
        blue.contains("blue") && green.contains("green"),
        "{blue} / {green}"
    );
    // The exact sentence it was trained on is kept; an unseen one falls back to the task's.
    let trained = &info.instructions[0];
    assert_eq!(
        runner
            .condition(&trained.task_id, Some(&trained.instruction))
            .unwrap(),
        trained.instruction
    );
    let err = format!(
        "{:#}",
        runner.condition("bowl_red_block", None).unwrap_err()
    );
    assert!(
        err.contains("press_blue_button") && err.contains("press_green_button"),
        "{err}"
    );
    let chunk = step_on_grey_frames(&mut runner, 64);
    assert!(chunk.actions.iter().flatten().all(|v| v.is_finite()));

    // Fine-tuning the multi-task policy on one task's demonstrations keeps its normalisation
    // and records where it came from; another method is refused before anything is encoded.
    let tuned = AdaptArgs {
        demos: vec![other.clone()],
        out: dir.path().join("tuned"),
        init: Some(multi.out.clone()),
        skills: None,
        max_steps: 2,
        ..adapt.clone()
    };
    fiveshot_adapt::adapt::run(&tuned).unwrap();
    let tuned_info = PolicyInfo::load(&tuned.out).unwrap();
    assert_eq!(tuned_info.init.as_deref(), Some(multi.out.as_path()));
    assert_eq!(tuned_info.actions, info.actions);
    assert_eq!(tuned_info.proprio, info.proprio);
    assert_eq!(tuned_info.skills.as_deref(), Some(skills.as_path()));
    let err = format!(
        "{:#}",
        fiveshot_adapt::adapt::run(&AdaptArgs {
            bc: true,
            out: dir.path().join("tuned-bc"),
            ..tuned.clone()
        })
        .unwrap_err()
    );
    assert!(err.contains("same method"), "{err}");

    // Skills that ship a pretrained Stage II: BooST fine-tunes it unless told --from-scratch.
    let shipped = skills.join(fiveshot_adapt::adapt::PRETRAINED_STAGE2_DIR);
    copy_dir(&multi.out, &shipped);
    let default = AdaptArgs {
        demos: vec![other.clone()],
        out: dir.path().join("default"),
        init: None,
        skills: Some(skills.clone()),
        max_steps: 2,
        ..adapt.clone()
    };
    fiveshot_adapt::adapt::run(&default).unwrap();
    let default_info = PolicyInfo::load(&default.out).unwrap();
    assert_eq!(default_info.init.as_deref(), Some(shipped.as_path()));
    assert_eq!(
        default_info.actions, info.actions,
        "the corpus's normalisation"
    );
    let scratch_stage2 = AdaptArgs {
        out: dir.path().join("scratch-stage2"),
        from_scratch: true,
        ..default.clone()
    };
    fiveshot_adapt::adapt::run(&scratch_stage2).unwrap();
    assert_eq!(PolicyInfo::load(&scratch_stage2.out).unwrap().init, None);
    let err = format!(
        "{:#}",
        fiveshot_adapt::adapt::run(&AdaptArgs {
            init: Some(multi.out.clone()),
            ..scratch_stage2.clone()
        })
        .unwrap_err()
    );
    assert!(err.contains("--from-scratch"), "{err}");
    // An ablation's networks differ from the pretrained one: it trains from random weights.
    let ablation = AdaptArgs {
        out: dir.path().join("ablation"),
        no_task_tokens: true,
        ..default.clone()
    };
    fiveshot_adapt::adapt::run(&ablation).unwrap();
    assert_eq!(PolicyInfo::load(&ablation.out).unwrap().init, None);
    std::fs::remove_dir_all(&shipped).unwrap();

    adapt.bc = true;
    adapt.skills = None;
    adapt.out = dir.path().join("bc");
    fiveshot_adapt::adapt::run(&adapt).unwrap();
    let bc = Stage2::load(&adapt.out, &Device::Cpu).unwrap();
    assert!(!bc.config().use_skills);
    assert_eq!(bc.config().task_tokens, 0, "BC uses nothing from Stage I");
    assert!(!adapt.out.join("skills").exists());

    // The ablation: BooST without task tokens.
    adapt.bc = false;
    adapt.skills = Some(skills.clone());
    adapt.no_task_tokens = true;
    adapt.out = dir.path().join("boost-no-task-tokens");
    fiveshot_adapt::adapt::run(&adapt).unwrap();
    let plain = Stage2::load(&adapt.out, &Device::Cpu).unwrap();
    assert!(plain.config().use_skills);
    assert_eq!(plain.config().task_tokens, 0);
    assert_eq!(
        plain.config().decoder_hidden,
        0,
        "the decoder reads task tokens"
    );
    adapt.no_task_tokens = false;

    // The paper's policy: the head predicts the chunk alone.
    adapt.no_skill_decoder = true;
    adapt.out = dir.path().join("boost-no-decoder");
    fiveshot_adapt::adapt::run(&adapt).unwrap();
    let head_only = Stage2::load(&adapt.out, &Device::Cpu).unwrap();
    assert!(head_only.config().use_skills);
    assert_eq!(head_only.config().decoder_hidden, 0);
    adapt.no_skill_decoder = false;

    // The scratch-backbone ablation: the policy's own CNN, trained with it, saved in its
    // checkpoint, and run by the runtime from there (no task tokens, no decoder).
    adapt.backbone = Some(fiveshot_backbones::BackboneKind::Scratch);
    adapt.out = dir.path().join("boost-scratch");
    fiveshot_adapt::adapt::run(&adapt).unwrap();
    let scratch = Stage2::load(&adapt.out, &Device::Cpu).unwrap();
    let cnn = fiveshot_backbones::ScratchCnnConfig::adapt();
    assert!(scratch.config().use_skills);
    assert_eq!(
        (
            scratch.config().vision_tokens,
            scratch.config().vision_dim,
            scratch.config().task_tokens,
            scratch.config().decoder_hidden
        ),
        (cnn.num_tokens(), cnn.token_dim(), 0, 0)
    );
    let info = PolicyInfo::load(&adapt.out).unwrap();
    assert_eq!(info.backbone, fiveshot_backbones::BackboneKind::Scratch);
    assert_eq!(info.scratch_cnn.as_ref(), Some(&cnn));
    assert_eq!(info.backbone_input_size, cnn.input_size);
    let mut runner = fiveshot_adapt::runtime::PolicyRunner::load(&adapt.out, None, 0).unwrap();
    let chunk = step_on_grey_frames(&mut runner, 128);
    assert_eq!(chunk.actions.len(), scratch.config().horizon);
    assert!(chunk.skill.is_some());

    // Behaviour cloning on the scratch CNN has no skills to label, so it encodes nothing with
    // the frozen backbone (no feature cache).
    adapt.bc = true;
    adapt.skills = None;
    adapt.out = dir.path().join("bc-scratch");
    fiveshot_adapt::adapt::run(&adapt).unwrap();
    assert!(!adapt.out.join("features").exists());
    let bc_scratch = Stage2::load(&adapt.out, &Device::Cpu).unwrap();
    assert!(!bc_scratch.config().use_skills);
    assert_eq!(bc_scratch.config().vision_tokens, cnn.num_tokens());
    let mut runner = fiveshot_adapt::runtime::PolicyRunner::load(&adapt.out, None, 0).unwrap();
    let chunk = step_on_grey_frames(&mut runner, 128);
    assert!(chunk.skill.is_none());
    adapt.bc = false;
    adapt.skills = Some(skills.clone());
    adapt.backbone = None;

    // A Stage I checkpoint without its action statistics is refused, naming the file and the
    // fixes.
    std::fs::remove_file(skills.join(fiveshot_adapt::adapt::SKILL_ACTIONS_FILE)).unwrap();
    adapt.out = dir.path().join("boost-old-skills");
    let err = format!("{:#}", fiveshot_adapt::adapt::run(&adapt).unwrap_err());
    assert!(
        err.contains("actions.json")
            && err.contains("--stats-only")
            && err.contains("--no-skill-decoder"),
        "{err}"
    );

    adapt.bc = false;
    adapt.skills = Some(dir.path().join("no-such-skills"));
    let err = format!("{:#}", fiveshot_adapt::adapt::run(&adapt).unwrap_err());
    assert!(err.contains("no-such-skills"), "{err}");

    // CLIP (a tiny random one in the Hugging Face layout: no real weights can be had here):
    // pretrain records the backbone, adapt encodes with it, execution loads it from the folder
    // the policy names.
    let clip = dir.path().join("clip");
    fiveshot_backbones::tiny_clip::write_random(&clip).unwrap();
    pre.backbone = fiveshot_backbones::BackboneKind::Clip;
    pre.resume = false;
    pre.clip_dir = None;
    pre.out = dir.path().join("skills-clip");
    let err = format!("{:#}", fiveshot_adapt::pretrain::run(&pre).unwrap_err());
    assert!(err.contains("--clip-dir"), "{err}");
    pre.clip_dir = Some(clip.clone());
    fiveshot_adapt::pretrain::run(&pre).unwrap();
    let record = fiveshot_adapt::adapt::SkillBackbone::read(&pre.out).unwrap();
    assert_eq!(record.backbone, fiveshot_backbones::BackboneKind::Clip);
    let encoder = SkillEncoder::load(&pre.out, &Device::Cpu).unwrap();
    assert_eq!(
        encoder.config().vision_dim,
        fiveshot_backbones::tiny_clip::VISION_WIDTH
    );
    // Resuming on another backbone is refused.
    pre.resume = true;
    pre.backbone = fiveshot_backbones::BackboneKind::EfficientnetMinilm;
    pre.clip_dir = None;
    let err = format!("{:#}", fiveshot_adapt::pretrain::run(&pre).unwrap_err());
    assert!(err.contains("\"backbone\":\"clip\""), "{err}");

    adapt.skills = Some(pre.out.clone());
    adapt.out = dir.path().join("boost-clip");
    adapt.backbone = Some(fiveshot_backbones::BackboneKind::EfficientnetMinilm);
    let err = format!("{:#}", fiveshot_adapt::adapt::run(&adapt).unwrap_err());
    assert!(err.contains("were pretrained on clip"), "{err}");
    adapt.backbone = None;
    fiveshot_adapt::adapt::run(&adapt).unwrap();
    let info = PolicyInfo::load(&adapt.out).unwrap();
    assert_eq!(info.backbone, fiveshot_backbones::BackboneKind::Clip);
    assert_eq!(
        info.backbone_input_size,
        fiveshot_backbones::tiny_clip::IMAGE
    );
    assert_eq!(
        info.instruction_embedding.len(),
        fiveshot_backbones::tiny_clip::PROJECTION
    );
    assert_eq!(info.clip_dir.as_deref(), Some(clip.as_path()));
    let mut runner = fiveshot_adapt::runtime::PolicyRunner::load(&adapt.out, None, 0).unwrap();
    let chunk = step_on_grey_frames(&mut runner, 64);
    assert!(chunk.actions.iter().flatten().all(|v| v.is_finite()));

    // Finer tokens and tool-frame actions: pretrain records both, adapt takes them from the
    // skills, and the runtime encodes and decodes the same way.
    pre.backbone = fiveshot_backbones::BackboneKind::EfficientnetMinilm;
    pre.resume = false;
    pre.out = dir.path().join("skills-s16-tool");
    pre.image_size = 64;
    pre.tap = fiveshot_backbones::EfficientNetTap::Stride16;
    pre.action_frame = fiveshot_adapt::actions::ActionFrame::Tool;
    // Every other sample: half the Stage I samples (their future frame still a kept one).
    pre.sample_stride = 2;
    let strided = fiveshot_adapt::pretrain::run(&pre).unwrap();
    assert!(
        strided.samples.abs_diff(every_sample / 2) <= 6,
        "{} samples at stride 2, {every_sample} at 1",
        strided.samples
    );
    pre.sample_stride = 3;
    let err = format!("{:#}", fiveshot_adapt::pretrain::run(&pre).unwrap_err());
    assert!(err.contains("--sample-stride 3"), "{err}");
    pre.sample_stride = 2;
    let record = fiveshot_adapt::adapt::SkillBackbone::read(&pre.out).unwrap();
    assert_eq!(
        (record.input_size, record.tap, record.action_frame),
        (
            64,
            fiveshot_backbones::EfficientNetTap::Stride16,
            fiveshot_adapt::actions::ActionFrame::Tool
        )
    );
    let encoder = SkillEncoder::load(&pre.out, &Device::Cpu).unwrap();
    // 4 x 4 tokens of 112 channels per camera at 64 px.
    assert_eq!(
        (encoder.config().vision_tokens, encoder.config().vision_dim),
        (32, 112)
    );
    // Resuming with another frame is refused.
    pre.resume = true;
    pre.action_frame = fiveshot_adapt::actions::ActionFrame::Base;
    let err = format!("{:#}", fiveshot_adapt::pretrain::run(&pre).unwrap_err());
    assert!(err.contains("\"action_frame\":\"tool\""), "{err}");
    adapt.skills = Some(pre.out.clone());
    adapt.out = dir.path().join("boost-s16-tool");
    fiveshot_adapt::adapt::run(&adapt).unwrap();
    let info = PolicyInfo::load(&adapt.out).unwrap();
    assert_eq!(
        (
            info.backbone_input_size,
            info.backbone_tap,
            info.action_frame
        ),
        (
            64,
            fiveshot_backbones::EfficientNetTap::Stride16,
            fiveshot_adapt::actions::ActionFrame::Tool
        )
    );
    let mut runner = fiveshot_adapt::runtime::PolicyRunner::load(&adapt.out, None, 0).unwrap();
    let chunk = step_on_grey_frames(&mut runner, 64);
    assert!(chunk.actions.iter().flatten().all(|v| v.is_finite()));
    // The chunk's targets are its (base-frame) steps applied at the TCP.
    let tcp = nalgebra::Isometry3::translation(0.3, 0.0, 0.2);
    for (a, (target, _)) in chunk.actions.iter().zip(&chunk.targets) {
        let (expected, _) = fiveshot_adapt::actions::decode_action(&tcp, a);
        assert!((expected.translation.vector - target.translation.vector).norm() < 1e-9);
    }
}

/// Copies the folder `from` (files and sub-folders) to `to`.
fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}
