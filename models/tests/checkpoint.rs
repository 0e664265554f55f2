//! Save -> load gives identical outputs; configs round-trip; broken checkpoints name the problem.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use fiveshot_models::checkpoint::{CONFIG_FILE, WEIGHTS_FILE};
use fiveshot_models::stage1::{Pathway, SkillEncoder, Stage1Config, Stage1Trainer};
use fiveshot_models::stage2::{SkillSource, Stage2, Stage2Config, Stage2Trainer};
use fiveshot_models::train::OptimConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn trained_stage1(dir: &std::path::Path) -> (Stage1Trainer, common::Synthetic) {
    let cfg = common::stage1_config();
    let mut trainer =
        Stage1Trainer::new(&cfg, &OptimConfig::default(), 10, 0, &Device::Cpu).unwrap();
    let mut data = common::Synthetic::new(&cfg, 3);
    for _ in 0..6 {
        trainer.step(&data.batch(16).0).unwrap();
    }
    trainer.save(dir).unwrap();
    (trainer, data)
}

#[test]
fn stage1_save_load_is_identical_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let (trainer, mut data) = trained_stage1(dir.path());
    let loaded = SkillEncoder::load(dir.path(), &Device::Cpu).unwrap();
    let (batch, _) = data.batch(32);
    for pathway in [Pathway::VisuoLinguistic, Pathway::Action] {
        let a = trainer.model().reconstruct(&batch, pathway).unwrap();
        let b = loaded.reconstruct(&batch, pathway).unwrap();
        assert_eq!(
            common::max_diff(&a, &b),
            0.0,
            "{pathway:?} reconstruction differs after load"
        );
    }
    let la = trainer
        .model()
        .labels(&batch.vision_now, &batch.vision_future, &batch.text)
        .unwrap();
    let lb = loaded
        .labels(&batch.vision_now, &batch.vision_future, &batch.text)
        .unwrap();
    assert_eq!(la.to_vec2::<u32>().unwrap(), lb.to_vec2::<u32>().unwrap());
    let resumed =
        Stage1Trainer::resume(dir.path(), &OptimConfig::default(), 10, 0, &Device::Cpu).unwrap();
    assert_eq!(resumed.steps_done(), 6);
    assert_eq!(
        common::max_diff(
            &resumed
                .model()
                .reconstruct(&batch, Pathway::Action)
                .unwrap(),
            &trainer
                .model()
                .reconstruct(&batch, Pathway::Action)
                .unwrap()
        ),
        0.0
    );
}

#[test]
fn stage2_save_load_is_identical() {
    let cfg = common::stage2_config(true, SkillSource::Prior);
    let cb = common::codebook(&cfg);
    let mut trainer = Stage2Trainer::new(
        &cfg,
        Some(&cb),
        &OptimConfig::default(),
        10,
        0,
        &Device::Cpu,
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for _ in 0..4 {
        trainer
            .step(&common::policy_batch(&cfg, 8, &mut rng))
            .unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    trainer.save(dir.path()).unwrap();
    let loaded = Stage2::load(dir.path(), &Device::Cpu).unwrap();
    let obs = common::policy_batch(&cfg, 4, &mut rng).obs;
    let (a, za) = trainer
        .model()
        .act(&obs, &mut ChaCha8Rng::seed_from_u64(1))
        .unwrap();
    let (b, zb) = loaded.act(&obs, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
    assert_eq!(common::max_diff(&a, &b), 0.0);
    let (za, zb) = (za.unwrap(), zb.unwrap());
    assert_eq!(
        za.probabilities.to_vec2::<f32>().unwrap(),
        zb.probabilities.to_vec2::<f32>().unwrap()
    );
    assert_eq!(
        za.codes.to_vec2::<u32>().unwrap(),
        zb.codes.to_vec2::<u32>().unwrap()
    );
    // Each probability is the prior's own softmax at the code it picked (level 2 given the
    // picked level 1).
    let prior = loaded.prior().unwrap();
    let z1 = za.codes.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let (l1, l2) = prior.logits(&obs, &z1, false).unwrap();
    let softmax = |l: &Tensor| {
        candle_nn::ops::softmax_last_dim(l)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
    };
    let (p1, p2) = (softmax(&l1), softmax(&l2));
    let codes = za.codes.to_vec2::<u32>().unwrap();
    let probabilities = za.probabilities.to_vec2::<f32>().unwrap();
    for (i, (z, p)) in codes.iter().zip(&probabilities).enumerate() {
        assert!((p1[i][z[0] as usize] - p[0]).abs() < 1e-6, "{i}: {p:?}");
        assert!((p2[i][z[1] as usize] - p[1]).abs() < 1e-6, "{i}: {p:?}");
        assert!(p.iter().all(|v| *v > 0.0 && *v <= 1.0), "{p:?}");
    }
}

#[test]
fn configs_round_trip_through_json() {
    let c1 = common::stage1_config();
    let back: Stage1Config = serde_json::from_str(&serde_json::to_string(&c1).unwrap()).unwrap();
    assert_eq!(back, c1);
    let c2 = common::stage2_config(true, SkillSource::Encoder);
    let back: Stage2Config = serde_json::from_str(&serde_json::to_string(&c2).unwrap()).unwrap();
    assert_eq!(back, c2);
}

fn rewrite_weights(dir: &std::path::Path, edit: impl FnOnce(&mut HashMap<String, Tensor>)) {
    let path = dir.join(WEIGHTS_FILE);
    let mut tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    edit(&mut tensors);
    candle_core::safetensors::save(&tensors, &path).unwrap();
}

#[test]
fn broken_checkpoints_name_the_file_and_tensor() {
    let dir = tempfile::tempdir().unwrap();
    trained_stage1(dir.path());
    let name = "trans.out.weight";

    let missing = tempfile::tempdir().unwrap();
    for f in [CONFIG_FILE, WEIGHTS_FILE] {
        std::fs::copy(dir.path().join(f), missing.path().join(f)).unwrap();
    }
    rewrite_weights(missing.path(), |t| {
        t.remove(name);
    });
    let err = SkillEncoder::load(missing.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("missing tensor `trans.out.weight`") && err.contains(WEIGHTS_FILE),
        "{err}"
    );

    rewrite_weights(missing.path(), |t| {
        t.insert(
            name.into(),
            Tensor::zeros((3, 3), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let err = SkillEncoder::load(missing.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("`trans.out.weight` has shape [3, 3]"), "{err}");

    rewrite_weights(missing.path(), |t| {
        t.insert(
            name.into(),
            Tensor::zeros((16, 32), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
        t.insert(
            "extra.weight".into(),
            Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let err = SkillEncoder::load(missing.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("unexpected tensor `extra.weight`"), "{err}");

    // A config that disagrees with the weights: the first mismatching tensor is named.
    let config = std::fs::read_to_string(dir.path().join(CONFIG_FILE)).unwrap();
    std::fs::write(
        dir.path().join(CONFIG_FILE),
        config.replace("\"width\": 32", "\"width\": 48"),
    )
    .unwrap();
    let err = SkillEncoder::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("has shape") && err.contains("the model expects"),
        "{err}"
    );

    // Unknown field and wrong kind name the file.
    std::fs::write(
        dir.path().join(CONFIG_FILE),
        config.replace("\"width\": 32", "\"widht\": 32"),
    )
    .unwrap();
    let err = SkillEncoder::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains(CONFIG_FILE) && err.contains("widht"), "{err}");
    std::fs::write(
        dir.path().join(CONFIG_FILE),
        config.replace("boost-stage1", "boost-stage2"),
    )
    .unwrap();
    let err = SkillEncoder::load(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("`boost-stage2` checkpoint, expected `boost-stage1`"),
        "{err}"
    );
    let err = SkillEncoder::load(&dir.path().join("nope"), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope"), "{err}");
}
