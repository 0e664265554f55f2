//! Stage I and Stage II learn the synthetic problems: losses fall, codes separate motion types,
//! the prior predicts the encoder's labels.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;

use candle_core::Device;
use fiveshot_models::stage1::{Pathway, Stage1Trainer};
use fiveshot_models::stage2::{SkillSource, Stage2Trainer};
use fiveshot_models::train::OptimConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn mean(xs: &[f32]) -> f32 {
    xs.iter().sum::<f32>() / xs.len() as f32
}

/// Fraction of samples whose code is dominated by their own motion kind.
fn purity(codes: &[u32], kinds: &[usize]) -> f64 {
    let mut table: HashMap<u32, [usize; common::MOTIONS]> = HashMap::new();
    for (&c, &k) in codes.iter().zip(kinds) {
        table.entry(c).or_default()[k] += 1;
    }
    let majority: usize = table
        .values()
        .map(|row| row.iter().copied().max().unwrap_or(0))
        .sum();
    majority as f64 / codes.len() as f64
}

#[test]
fn stage1_learns_distinct_codes_for_distinct_motions() {
    let cfg = common::stage1_config();
    let steps = 400;
    let optim = OptimConfig {
        lr: 2e-3,
        warmup_steps: 20,
        ..OptimConfig::default()
    };
    let mut trainer = Stage1Trainer::new(&cfg, &optim, steps, 0, &Device::Cpu).unwrap();
    let mut data = common::Synthetic::new(&cfg, 42);
    let mut vl = Vec::new();
    let mut act = Vec::new();
    for _ in 0..steps {
        let (batch, _) = data.batch(64);
        let s = trainer.step(&batch).unwrap();
        match s.pathway {
            Pathway::VisuoLinguistic => vl.push(s.recon),
            Pathway::Action => act.push(s.recon),
        }
    }
    let first = |v: &[f32]| mean(&v[..10]);
    let last = |v: &[f32]| mean(&v[v.len() - 10..]);
    assert!(
        last(&vl) < 0.3 * first(&vl),
        "vl reconstruction {} -> {}",
        first(&vl),
        last(&vl)
    );
    assert!(
        last(&act) < 0.3 * first(&act),
        "action reconstruction {} -> {}",
        first(&act),
        last(&act)
    );

    let (batch, kinds) = data.batch(256);
    let labels: Vec<Vec<u32>> = trainer
        .model()
        .labels(&batch.vision_now, &batch.vision_future, &batch.text)
        .unwrap()
        .to_vec2()
        .unwrap();
    let level1: Vec<u32> = labels.iter().map(|l| l[0]).collect();
    let p = purity(&level1, &kinds);
    // Chance with four equally likely kinds is about 0.25-0.4; the action pathway, which sees the
    // motion itself, separates them almost perfectly.
    assert!(
        p > 0.7,
        "visuo-linguistic level-1 codes mix motion kinds: purity {p:.2}"
    );
    let act = trainer.model().encode_act(&batch.actions).unwrap();
    let act_codes: Vec<u32> = trainer
        .model()
        .rvq()
        .forward(&act)
        .unwrap()
        .indices
        .to_vec2::<u32>()
        .unwrap()
        .iter()
        .map(|l| l[0])
        .collect();
    let pa = purity(&act_codes, &kinds);
    assert!(
        pa > 0.9,
        "action-pathway level-1 codes mix motion kinds: purity {pa:.2}"
    );
    println!("level-1 purity: visuo-linguistic {p:.2}, action {pa:.2}");
    let used: std::collections::HashSet<u32> = level1.iter().copied().collect();
    assert!(
        used.len() >= common::MOTIONS,
        "only {} level-1 codes for {} motions",
        used.len(),
        common::MOTIONS
    );
}

#[test]
fn stage2_prior_learns_labels_and_policy_learns_actions() {
    for (use_skills, source) in [
        (true, SkillSource::Prior),
        (true, SkillSource::PriorPick),
        (true, SkillSource::Encoder),
        (false, SkillSource::Prior),
    ] {
        let cfg = common::stage2_config(use_skills, source);
        let steps = 150;
        let optim = OptimConfig {
            lr: 2e-3,
            warmup_steps: 10,
            ..OptimConfig::default()
        };
        let cb = common::codebook(&cfg);
        let mut trainer =
            Stage2Trainer::new(&cfg, Some(&cb), &optim, steps, 1, &Device::Cpu).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut mse = Vec::new();
        let mut acc = Vec::new();
        for _ in 0..steps {
            let batch = common::policy_batch(&cfg, 32, &mut rng);
            let s = trainer.step(&batch).unwrap();
            mse.push(s.action_mse);
            acc.push(s.prior_accuracy);
        }
        let head = mean(&mse[..10]);
        let tail = mean(&mse[mse.len() - 10..]);
        assert!(
            tail < 0.2 * head,
            "{use_skills} {source:?}: action mse {head} -> {tail}"
        );
        if use_skills {
            let a = mean(&acc[acc.len() - 10..]);
            assert!(a > 0.9, "{source:?}: prior accuracy {a}");
        }
    }
}

/// The seed fixes the initial weights too (candle's CPU generator cannot be seeded; `init`
/// draws them from the seed), so two trainings with one seed take identical steps.
#[test]
fn one_seed_trains_identically() {
    let cfg = common::stage1_config();
    let run = |seed| {
        let mut trainer =
            Stage1Trainer::new(&cfg, &OptimConfig::default(), 10, seed, &Device::Cpu).unwrap();
        let mut data = common::Synthetic::new(&cfg, 5);
        (0..6)
            .map(|_| trainer.step(&data.batch(32).0).unwrap().recon)
            .collect::<Vec<f32>>()
    };
    let a = run(3);
    assert_eq!(a, run(3));
    assert_ne!(a, run(4));
}

/// Fine-tuning starts where the checkpoint ended: a trainer initialised from a trained Stage II
/// (another seed, so other initial weights) takes its first step at the trained loss, not at a
/// fresh network's; a checkpoint of another config is refused, naming the field, one trained
/// with another skill source is not.
#[test]
fn stage2_fine_tunes_from_a_trained_checkpoint() {
    let cfg = common::stage2_config(true, SkillSource::Prior);
    let optim = OptimConfig {
        lr: 2e-3,
        warmup_steps: 10,
        ..OptimConfig::default()
    };
    let cb = common::codebook(&cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let batches: Vec<_> = (0..100)
        .map(|_| common::policy_batch(&cfg, 32, &mut rng))
        .collect();
    let mut pretrained = Stage2Trainer::new(&cfg, Some(&cb), &optim, 100, 1, &Device::Cpu).unwrap();
    let trained: Vec<f32> = batches
        .iter()
        .map(|b| pretrained.step(b).unwrap().action_mse)
        .collect();
    let dir = tempfile::tempdir().unwrap();
    pretrained.save(dir.path()).unwrap();

    let first_step = |init: bool| {
        let mut t = Stage2Trainer::new(&cfg, Some(&cb), &optim, 100, 2, &Device::Cpu).unwrap();
        if init {
            t.init_from(dir.path(), &Device::Cpu).unwrap();
        }
        t.step(&batches[0]).unwrap().action_mse
    };
    let (fresh, tuned) = (first_step(false), first_step(true));
    let end = mean(&trained[trained.len() - 10..]);
    assert!(
        tuned < 2.0 * end && tuned < 0.3 * fresh,
        "first step: fine-tuned {tuned}, fresh {fresh}; end of pretraining {end}"
    );

    let mut other = cfg.clone();
    other.history += 1;
    let mut t = Stage2Trainer::new(&other, Some(&cb), &optim, 100, 2, &Device::Cpu).unwrap();
    let err = t
        .init_from(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("history"), "{err}");

    // The training skill's source shapes no weight: another one fine-tunes the same checkpoint.
    let mut teacher = cfg.clone();
    teacher.skill_source = SkillSource::PriorPick;
    Stage2Trainer::new(&teacher, Some(&cb), &optim, 100, 2, &Device::Cpu)
        .unwrap()
        .init_from(dir.path(), &Device::Cpu)
        .unwrap();
}
