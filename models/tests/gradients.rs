//! Every variable a step means to train gets a non-zero gradient; nothing else does.
#![allow(clippy::unwrap_used)]

mod common;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use fiveshot_models::stage1::{Pathway, SkillEncoder, groups};
use fiveshot_models::stage2::{self, SkillSource, Stage2, Stage2Trainer};
use fiveshot_models::train::{OptimConfig, vars_with_prefix};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn check(
    varmap: &VarMap,
    grads: &candle_core::backprop::GradStore,
    trained: &[&str],
    frozen: &[&str],
) {
    let data = varmap.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut checked = 0;
    for name in names {
        let var = &data[name];
        let g = grads.get(var.as_tensor());
        let nonzero = g.is_some_and(|g| {
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        });
        if trained.iter().any(|p| name.starts_with(&format!("{p}."))) {
            assert!(nonzero, "`{name}` gets no gradient");
            checked += 1;
        }
        if frozen.iter().any(|p| name.starts_with(&format!("{p}."))) {
            assert!(
                !nonzero,
                "`{name}` should be frozen in this step but gets a gradient"
            );
        }
    }
    assert!(checked >= 8, "only {checked} variables checked");
}

#[test]
fn stage1_each_pathway_trains_its_own_groups() {
    let cfg = common::stage1_config();
    let varmap = VarMap::new();
    let model = SkillEncoder::new(
        &cfg,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let (batch, _) = common::Synthetic::new(&cfg, 0).batch(16);
    let vl = model
        .losses(&batch, Pathway::VisuoLinguistic, true)
        .unwrap();
    let grads = vl.total.backward().unwrap();
    check(
        &varmap,
        &grads,
        &[groups::TASK, groups::TRANS, groups::DECODER],
        &[groups::ACT, groups::RVQ],
    );
    let act = model.losses(&batch, Pathway::Action, true).unwrap();
    let grads = act.total.backward().unwrap();
    check(
        &varmap,
        &grads,
        &[groups::ACT, groups::DECODER],
        &[groups::TASK, groups::TRANS, groups::RVQ],
    );
}

#[test]
fn stage2_prior_and_policy_get_gradients_and_codebook_stays_frozen() {
    let mut with_decoder = common::stage2_config(true, SkillSource::Prior);
    with_decoder.decoder_hidden = 24;
    let configs = [
        common::stage2_config(true, SkillSource::Prior),
        common::stage2_config(true, SkillSource::Encoder),
        with_decoder,
    ];
    for cfg in configs {
        let varmap = VarMap::new();
        let model = Stage2::new(
            &cfg,
            VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        )
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch = common::policy_batch(&cfg, 8, &mut rng);
        let losses = model.losses(&batch, true, &mut rng).unwrap();
        let grads = losses.total.backward().unwrap();
        check(
            &varmap,
            &grads,
            &[stage2::groups::PRIOR, stage2::groups::POLICY],
            &[stage2::groups::CODEBOOK, stage2::groups::DECODER],
        );
        // Stop-gradient: the policy loss alone reaches no prior weight.
        let grads = losses.policy_nll.backward().unwrap();
        check(
            &varmap,
            &grads,
            &[stage2::groups::POLICY],
            &[
                stage2::groups::PRIOR,
                stage2::groups::CODEBOOK,
                stage2::groups::DECODER,
            ],
        );
    }
}

/// Data-parallel steps: the gradients of a batch split into shards (equal and unequal sizes,
/// more shards than samples) are the whole batch's, and so are the reported losses.
#[test]
fn sharded_gradients_equal_the_whole_batch() {
    // Teacher forcing and no dropout: the losses are deterministic.
    let cfg = common::stage2_config(true, SkillSource::Encoder);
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
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let batch = common::policy_batch(&cfg, 7, &mut rng);
    let (whole, whole_losses) = trainer.gradients(&batch).unwrap();
    let vars = vars_with_prefix(
        trainer.varmap(),
        &[stage2::groups::PRIOR, stage2::groups::POLICY],
    )
    .unwrap();
    assert!(vars.len() >= 8);
    for shards in [2, 3, 7, 12] {
        trainer.set_shards(shards);
        let (sharded, losses) = trainer.gradients(&batch).unwrap();
        for var in &vars {
            let a = whole.get(var.as_tensor()).expect("whole-batch gradient");
            let b = sharded.get(var.as_tensor()).expect("sharded gradient");
            let scale = a
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(
                common::max_diff(a, b) <= 1e-4 * (scale + 1e-3),
                "{shards} shards: a gradient differs by {} (scale {scale})",
                common::max_diff(a, b)
            );
        }
        for (name, x, y) in [
            ("total", losses.total, whole_losses.total),
            ("prior_ce", losses.prior_ce, whole_losses.prior_ce),
            ("action_mse", losses.action_mse, whole_losses.action_mse),
            (
                "accuracy",
                losses.prior_accuracy,
                whole_losses.prior_accuracy,
            ),
        ] {
            assert!(
                (x - y).abs() <= 1e-4 * (y.abs() + 1.0),
                "{shards} shards: {name} {x} vs {y}"
            );
        }
    }
}

/// The scratch-backbone path: an image encoder built in the trainer's variables gets gradients
/// from the prior's and the policy's losses through pixels in `obs.vision` (also when the batch
/// is sharded), its weights move with a step, and the saved checkpoint loads for inference
/// with its variables left aside.
#[test]
fn a_trained_image_encoder_gets_gradients_and_is_saved_beside_the_policy() {
    let cfg = common::stage2_config(true, SkillSource::Prior);
    let cb = common::codebook(&cfg);
    let side = 4;
    let (tokens, dim) = (cfg.vision_tokens, cfg.vision_dim);
    let mut trainer = Stage2Trainer::new(
        &cfg,
        Some(&cb),
        &OptimConfig::default(),
        10,
        0,
        &Device::Cpu,
    )
    .unwrap()
    .with_image_encoder(side, &Device::Cpu, |vb| {
        let w = vb.get_with_hints(
            (3 * side * side, tokens * dim),
            "proj",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        Ok(Box::new(move |x: &candle_core::Tensor| {
            let n = x.dim(0)?;
            x.flatten_from(1)?.matmul(&w)?.reshape((n, tokens, dim))
        }))
    })
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut batch = common::policy_batch(&cfg, 6, &mut rng);
    batch.obs.vision = candle_core::Tensor::rand(
        0f32,
        1.0,
        (6, cfg.history, cfg.cameras, 3, side * side),
        &Device::Cpu,
    )
    .unwrap();
    let proj = vars_with_prefix(trainer.varmap(), &[stage2::groups::VISION]).unwrap();
    assert_eq!(proj.len(), 1);
    for shards in [1, 2] {
        trainer.set_shards(shards);
        let (grads, _) = trainer.gradients(&batch).unwrap();
        check(
            trainer.varmap(),
            &grads,
            &[
                stage2::groups::VISION,
                stage2::groups::PRIOR,
                stage2::groups::POLICY,
            ],
            &[stage2::groups::CODEBOOK],
        );
    }
    let before = proj[0].as_tensor().copy().unwrap();
    trainer.step(&batch).unwrap();
    assert!(common::max_diff(&before, proj[0].as_tensor()) > 0.0);
    // A batch of tokens instead of pixels is refused, naming the shape it wanted.
    let tokens_batch = common::policy_batch(&cfg, 2, &mut rng);
    let err = trainer.gradients(&tokens_batch).unwrap_err().to_string();
    assert!(err.contains("pixels [b, l, cams, 3, 16]"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    trainer.save(dir.path()).unwrap();
    let saved = candle_core::safetensors::load(
        dir.path().join(fiveshot_models::checkpoint::WEIGHTS_FILE),
        &Device::Cpu,
    )
    .unwrap();
    assert!(saved.contains_key("vision.proj"));
    Stage2::load(dir.path(), &Device::Cpu).unwrap();
}
