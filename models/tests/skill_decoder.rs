//! Stage II's frozen copy of the Stage I action decoder: it is Stage I's `D_act` mapped into the
//! policy's normalisation, the policy head adds to it, training leaves it alone, and it survives
//! a save and load.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use fiveshot_models::stage1::SkillEncoder;
use fiveshot_models::stage2::{SkillSource, Stage2, Stage2Config, Stage2Trainer, codebooks};
use fiveshot_models::train::OptimConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// A random Stage I encoder and a Stage II config whose task tokens and decoder fit it.
fn setup() -> (SkillEncoder, HashMap<String, Tensor>, Stage2Config) {
    let s1 = common::stage1_config();
    let varmap = VarMap::new();
    let encoder = SkillEncoder::new(
        &s1,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let decoder: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .unwrap()
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix("decoder.")
                .map(|k| (k.to_string(), v.as_tensor().copy().unwrap()))
        })
        .collect();
    assert!(decoder.len() >= 6, "{:?}", decoder.keys());
    let mut cfg = common::stage2_config(true, SkillSource::Prior);
    cfg.task_tokens = s1.queries;
    cfg.task_dim = s1.width;
    cfg.code_dim = s1.rvq.dim;
    cfg.codes = s1.rvq.codes;
    cfg.horizon = s1.horizon;
    cfg.action_dim = s1.action_dim;
    cfg.decoder_hidden = s1.hidden;
    (encoder, decoder, cfg)
}

fn trainer(cfg: &Stage2Config, encoder: &SkillEncoder) -> Stage2Trainer {
    Stage2Trainer::new(
        cfg,
        Some(&codebooks(encoder.rvq()).unwrap()),
        &OptimConfig::default(),
        10,
        0,
        &Device::Cpu,
    )
    .unwrap()
}

#[test]
fn the_policy_refines_stage1s_decoder_mapped_into_its_normalisation() {
    let (encoder, decoder, cfg) = setup();
    let mut t = trainer(&cfg, &encoder);
    let dev = Device::Cpu;
    let scale = Tensor::new(&[2.0f32, 0.5, 1.0], &dev).unwrap();
    let shift = Tensor::new(&[0.1f32, -0.3, 0.0], &dev).unwrap();
    t.set_decoder(&decoder, &scale, &shift).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let batch = common::policy_batch(&cfg, 5, &mut rng);
    let model = t.model();

    // Stage I's own decoder on the same skill vectors and the last step's task tokens.
    let task = batch.obs.task.as_ref().unwrap();
    let now = task
        .narrow(1, cfg.history - 1, 1)
        .unwrap()
        .squeeze(1)
        .unwrap();
    let z = model.skill_vector(&batch.labels).unwrap();
    let expected = encoder
        .decode(&z, &now)
        .unwrap()
        .broadcast_mul(&scale)
        .unwrap()
        .broadcast_add(&shift)
        .unwrap();
    let chunk = model
        .decoder_chunk(&batch.obs, &batch.labels)
        .unwrap()
        .unwrap();
    assert_eq!(chunk.dims(), &[5, cfg.horizon, cfg.action_dim]);
    assert!(common::max_diff(&chunk, &expected) < 1e-5);

    // The policy's chunk is the head's plus the decoder's: moving the decoder's shift moves
    // the policy's output by exactly that much.
    let before = model.act_with(&batch.obs, Some(&batch.labels)).unwrap();
    let moved = Tensor::new(&[1.1f32, -0.3, 0.5], &dev).unwrap();
    t.set_decoder(&decoder, &scale, &moved).unwrap();
    let after = t.model().act_with(&batch.obs, Some(&batch.labels)).unwrap();
    let delta = (&after - &before).unwrap();
    let want = Tensor::new(&[1.0f32, 0.0, 0.5], &dev)
        .unwrap()
        .broadcast_as(delta.shape())
        .unwrap();
    assert!(common::max_diff(&delta, &want) < 1e-5);

    // Training moves the policy, never the decoder.
    let frozen = t
        .model()
        .decoder_chunk(&batch.obs, &batch.labels)
        .unwrap()
        .unwrap();
    for _ in 0..3 {
        t.step(&batch).unwrap();
    }
    let trained = t.model();
    assert_eq!(
        common::max_diff(
            &trained
                .decoder_chunk(&batch.obs, &batch.labels)
                .unwrap()
                .unwrap(),
            &frozen
        ),
        0.0
    );
    assert!(
        common::max_diff(
            &trained.act_with(&batch.obs, Some(&batch.labels)).unwrap(),
            &after
        ) > 0.0
    );

    // Save and load: the decoder and its map travel in the Stage II checkpoint.
    let dir = tempfile::tempdir().unwrap();
    t.save(dir.path()).unwrap();
    let loaded = Stage2::load(dir.path(), &dev).unwrap();
    assert_eq!(loaded.config().decoder_hidden, cfg.decoder_hidden);
    assert_eq!(
        common::max_diff(
            &loaded.act_with(&batch.obs, Some(&batch.labels)).unwrap(),
            &t.model().act_with(&batch.obs, Some(&batch.labels)).unwrap()
        ),
        0.0
    );
}

#[test]
fn a_decoder_that_does_not_fit_is_refused_naming_the_tensor() {
    let (encoder, mut decoder, cfg) = setup();
    let dev = Device::Cpu;
    let ones = Tensor::ones(cfg.action_dim, DType::F32, &dev).unwrap();
    let zeros = Tensor::zeros(cfg.action_dim, DType::F32, &dev).unwrap();

    let mut t = trainer(&cfg, &encoder);
    let mut missing = decoder.clone();
    missing.remove("mlp.fc2.weight");
    let err = t
        .set_decoder(&missing, &ones, &zeros)
        .unwrap_err()
        .to_string();
    assert!(err.contains("decoder.mlp.fc2.weight"), "{err}");

    decoder.insert(
        "context.bias".into(),
        Tensor::zeros(7, DType::F32, &dev).unwrap(),
    );
    let err = t
        .set_decoder(&decoder, &ones, &zeros)
        .unwrap_err()
        .to_string();
    assert!(err.contains("skill_decoder.context.bias"), "{err}");

    // Without task tokens there is no `(f_vl)_t` to decode from.
    let mut no_tokens = cfg.clone();
    no_tokens.task_tokens = 0;
    let err = no_tokens.validate().unwrap_err();
    assert!(err.contains("decoder_hidden"), "{err}");
    // Without a decoder, set_decoder says so.
    let mut plain = cfg;
    plain.decoder_hidden = 0;
    let err = trainer(&plain, &encoder)
        .set_decoder(&missing, &ones, &zeros)
        .unwrap_err()
        .to_string();
    assert!(err.contains("decoder_hidden = 0"), "{err}");
}
