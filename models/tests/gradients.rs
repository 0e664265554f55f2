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
