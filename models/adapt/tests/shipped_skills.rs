//! The shipped Stage I checkpoint (`models/skills/boost-stage1`, docs/RESULTS.md says how it was
//! made): it loads with the shape the embedded backbones give, stays within the repository's
//! size budget, and labels real episodes: a pressing episode and a pick-and-place episode get
//! different skill sequences. The Stage II pretrained beside it is the multi-task policy
//! `adapt` fine-tunes by default.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::atomic::AtomicBool;

use candle_core::{Device, Tensor};
use fiveshot_adapt::adapt::shipped_skills;
use fiveshot_adapt::features::{Augment, episode_features};

use fiveshot_corpus::{CorpusArgs, generate};
use fiveshot_models::stage1::SkillEncoder;
use fiveshot_recordings::dataset::{Dataset, DatasetConfig};

#[test]
fn shipped_skills_load_and_label_real_episodes() {
    let dir = shipped_skills();
    // Stage I and the Stage II pretrained beside it: 30 MB in all at most.
    let size = tree_size(&dir);
    assert!(size <= 30 << 20, "{} is {size} bytes", dir.display());
    let dev = Device::Cpu;
    let encoder = SkillEncoder::load(&dir, &dev).unwrap();
    // The corpus's action statistics, which `adapt` maps Stage I's decoder through.
    let stats: fiveshot_models::norm::Normalizer = serde_json::from_str(
        &std::fs::read_to_string(dir.join(fiveshot_adapt::adapt::SKILL_ACTIONS_FILE)).unwrap(),
    )
    .unwrap();
    assert_eq!(stats.mean.len(), encoder.config().action_dim);
    assert!(
        stats
            .std
            .iter()
            .all(|s| *s >= fiveshot_adapt::data::MIN_STD)
    );
    // The frozen backbone the skills were pretrained on, at their input size and tap.
    let record = fiveshot_adapt::adapt::SkillBackbone::read(&dir).unwrap();
    let frozen =
        fiveshot_adapt::load::Frozen::load(&record, &dev).expect("embedded weights: run .ci/setup");
    let (vision, text) = (frozen.vision(), frozen.text());
    let c = encoder.config();
    assert_eq!(c.vision_dim, vision.token_dim());
    assert_eq!(c.vision_tokens, 2 * vision.num_tokens());
    assert_eq!(c.text_dim, text.dim());
    assert_eq!((c.rvq.codes, c.rvq.levels, c.horizon), (16, 2, 10));

    // Two held-out episodes (corpus seeds far past the shipped corpus' episodes per task).
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("episodes");
    let args = CorpusArgs {
        tasks: vec!["press_blue_button".into(), "bowl_blue_block".into()],
        episodes_per_task: 1,
        seed_offset: 9_000,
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
    assert_eq!(dataset.episodes.len(), 2);
    let mut sequences = Vec::new();
    for ep in &dataset.episodes {
        let f = episode_features(ep, vision, None, Augment::NONE, &dev).unwrap();
        let n = f.len();
        let emb = text.embed(&[f.instruction.as_str()]).unwrap();
        let now: Vec<Tensor> = (0..n)
            .map(|k| f.vision.get(k).unwrap().flatten(0, 1).unwrap())
            .collect();
        let fut: Vec<Tensor> = (0..n)
            .map(|k| {
                f.vision
                    .get((k + c.horizon).min(n - 1))
                    .unwrap()
                    .flatten(0, 1)
                    .unwrap()
            })
            .collect();
        let labels: Vec<Vec<u32>> = encoder
            .labels(
                &Tensor::stack(&now, 0).unwrap(),
                &Tensor::stack(&fut, 0).unwrap(),
                &emb.repeat((n, 1)).unwrap(),
            )
            .unwrap()
            .to_vec2()
            .unwrap();
        assert!(
            labels
                .iter()
                .all(|z| z.len() == 2 && z.iter().all(|c| *c < 16))
        );
        sequences.push(labels.iter().map(|z| z[0]).collect::<Vec<u32>>());
    }
    let distinct = |s: &[u32]| s.iter().collect::<std::collections::BTreeSet<_>>().len();
    assert!(
        sequences.iter().all(|s| distinct(s) >= 2),
        "an episode is one skill throughout: {sequences:?}"
    );
    // Pressing and pick-and-place use their skills in different proportions.
    let hist = |s: &[u32]| {
        let mut h = [0.0f64; 16];
        for c in s {
            h[*c as usize] += 1.0 / s.len() as f64;
        }
        h
    };
    let (a, b) = (hist(&sequences[0]), hist(&sequences[1]));
    let tv: f64 = 0.5 * a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>();
    assert!(tv > 0.2, "total variation {tv:.2}: {sequences:?}");

    // The Stage II pretrained on the skills' corpus: multi-task, none of the evaluation tasks,
    // trained on these very skills, and what `adapt` fine-tunes when told nothing else.
    let stage2 = dir.join(fiveshot_adapt::adapt::PRETRAINED_STAGE2_DIR);
    let info = fiveshot_adapt::adapt::PolicyInfo::load(&stage2).unwrap();
    let tasks = info.task_ids();
    assert!(tasks.len() >= 20, "{tasks:?}");
    let registry = fiveshot_tasks::Registry::embedded().unwrap();
    for task in registry.split(fiveshot_tasks::Split::Eval) {
        assert!(
            !tasks.contains(&task.id().to_owned()),
            "{} in the corpus",
            task.id()
        );
    }
    assert_eq!(
        std::fs::read(stage2.join("skills").join("weights.safetensors")).unwrap(),
        std::fs::read(dir.join("weights.safetensors")).unwrap(),
        "the pretrained Stage II's task tokens come from other skills"
    );
    let policy = tmp.path().join("policy");
    fiveshot_adapt::adapt::run(&fiveshot_adapt::adapt::AdaptArgs {
        minutes: 5.0,
        max_steps: 2,
        batch: 4,
        views: 0,
        threads: Some(1),
        ..fiveshot_adapt::adapt::AdaptArgs::new(
            vec![dataset.episodes[0].path.clone()],
            policy.clone(),
        )
    })
    .unwrap();
    let tuned = fiveshot_adapt::adapt::PolicyInfo::load(&policy).unwrap();
    assert_eq!(tuned.init.as_deref(), Some(stage2.as_path()));
    assert_eq!(
        tuned.actions, info.actions,
        "the corpus's normalisation is kept"
    );

    // The control: behaviour cloning pretrained on the same corpus, no skills.
    let bc_dir = dir.join(fiveshot_adapt::adapt::PRETRAINED_BC_DIR);
    let bc = fiveshot_adapt::adapt::PolicyInfo::load(&bc_dir).unwrap();
    assert_eq!(bc.skills, None);
    assert_eq!(bc.task_ids(), tasks);
    assert_eq!(bc.train_steps, info.train_steps, "the same budget");
}

/// Bytes of the files under `dir`, sub-folders included.
fn tree_size(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            if e.file_type().unwrap().is_dir() {
                tree_size(&e.path())
            } else {
                e.metadata().unwrap().len()
            }
        })
        .sum()
}
