//! Offline diagnostics against expert episodes a model was not trained on: R^2 per action
//! dimension (dx dy dz rx ry rz grip; 1 = exact, 0 = no better than the episodes' mean).
//!
//! - `decoder SKILLS EPISODES...`: the frozen Stage I decoder `D_act(z, (f_vl)_t)` in the
//!   corpus's normalised action space, with the skill from the visuo-linguistic pathway (an
//!   oracle: it sees `I_{t+H}`) or from the action pathway; a third row decodes the same skills
//!   with another sample's `(f_vl)_t` (shuffled context), so the gap shows how much the decoder
//!   reads the scene from the context.
//! - `policy POLICY EPISODES...`: an adapted policy in its own normalised action space, with the
//!   prior's skill and with the encoder's label (an oracle), the frozen decoder's chunk alone
//!   when the policy has one, and the prior's accuracy against the labels.
//!
//! ```sh
//! cargo run --profile dev --example probe -- decoder models/skills/boost-stage1 heldout/
//! cargo run --profile dev --example probe -- policy policy/ heldout/
//! ```

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use candle_core::{D, DType, Device, Tensor};
use fiveshot_adapt::adapt::{PolicyInfo, SkillBackbone, TASK_ENCODER_DIR};
use fiveshot_adapt::data::{Stage1Sampler, Stage2Sampler};
use fiveshot_adapt::features::Augment;
use fiveshot_backbones::BackboneKind;
use fiveshot_models::norm::Normalizer;
use fiveshot_models::stage1::SkillEncoder;
use fiveshot_models::stage2::Stage2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// `1 - SSE / SST` per dimension of `[n, horizon, dims]` tensors.
fn r2(pred: &Tensor, target: &Tensor) -> anyhow::Result<Vec<f64>> {
    let dims = target.dim(D::Minus1)?;
    let p: Vec<f32> = pred.flatten_all()?.to_vec1()?;
    let t: Vec<f32> = target.flatten_all()?.to_vec1()?;
    let mut out = Vec::with_capacity(dims);
    for d in 0..dims {
        let (mut se, mut n, mut sum, mut sq) = (0.0, 0.0, 0.0, 0.0);
        for (a, b) in p.iter().zip(&t).skip(d).step_by(dims) {
            se += f64::from(a - b).powi(2);
            sum += f64::from(*b);
            sq += f64::from(*b).powi(2);
            n += 1.0;
        }
        let var = sq / n - (sum / n).powi(2);
        out.push(1.0 - se / n / var.max(1e-12));
    }
    Ok(out)
}

/// `dataset` through the frozen backbone `backbone`, cached in the temp dir's `cache`.
fn encode(
    dataset: &fiveshot_recordings::dataset::Dataset,
    backbone: &SkillBackbone,
    cache: &str,
    device: &Device,
) -> anyhow::Result<fiveshot_adapt::data::Corpus> {
    if backbone.backbone == BackboneKind::Scratch {
        bail!("the probe reads policies on a frozen backbone; this one trained its own CNN");
    }
    let frozen = fiveshot_adapt::load::Frozen::load(
        backbone.backbone,
        backbone.clip_dir.as_deref(),
        device,
    )?;
    let cache = std::env::temp_dir().join(cache);
    fiveshot_adapt::load::encode(dataset, &cache, Augment::NONE, &frozen, device)
}

fn decoder(skills: &Path, episodes: &[PathBuf]) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let model = SkillEncoder::load(skills, &device)?;
    let stats_path = skills.join(fiveshot_adapt::adapt::SKILL_ACTIONS_FILE);
    let stats: Normalizer = serde_json::from_str(
        &std::fs::read_to_string(&stats_path)
            .with_context(|| format!("reading {}", stats_path.display()))?,
    )?;
    let dataset = fiveshot_adapt::load::load_dataset(episodes, "the episodes")?;
    let backbone = SkillBackbone::read(skills)?;
    let corpus = encode(&dataset, &backbone, "fiveshot-decoder-probe", &device)?;
    let sampler = Stage1Sampler::new(&corpus, model.config().horizon, stats);
    let picks: Vec<usize> = (0..sampler.len()).collect();
    let mut rows: Vec<(&str, Vec<Tensor>)> = vec![
        ("vl", vec![]),
        ("vl, shuffled context", vec![]),
        ("act", vec![]),
    ];
    let mut targets = Vec::new();
    for part in picks.chunks(256) {
        let batch = sampler.batch_of(part, &device)?;
        let (f_vl, f_now) =
            model.encode_vl(&batch.vision_now, &batch.vision_future, &batch.text, false)?;
        let z = model.rvq().forward(&f_vl)?.quantized;
        rows[0].1.push(model.decode(&z, &f_now)?);
        let n = f_now.dim(0)?;
        let shift = (n / 2).max(1);
        let rolled = Tensor::cat(
            &[
                f_now.narrow(0, shift, n - shift)?,
                f_now.narrow(0, 0, shift)?,
            ],
            0,
        )?;
        rows[1].1.push(model.decode(&z, &rolled)?);
        let za = model
            .rvq()
            .forward(&model.encode_act(&batch.actions)?)?
            .quantized;
        rows[2].1.push(model.decode(&za, &f_now)?);
        targets.push(batch.actions);
    }
    let target = Tensor::cat(&targets, 0)?;
    println!(
        "{} episodes, {} samples; R^2 per action dim (dx dy dz rx ry rz grip)",
        corpus.episodes.len(),
        sampler.len()
    );
    for (name, preds) in rows {
        let r = r2(&Tensor::cat(&preds, 0)?, &target)?;
        let s: Vec<String> = r.iter().map(|v| format!("{v:.3}")).collect();
        println!("{name:>22}: {}", s.join(" "));
    }
    Ok(())
}

fn policy(policy: &Path, episodes: &[PathBuf]) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let info = PolicyInfo::load(policy)?;
    let model = Stage2::load(policy, &device)?;
    let skills = policy.join(TASK_ENCODER_DIR);
    let encoder = if model.prior().is_some() {
        Some(SkillEncoder::load(&skills, &device).with_context(|| skills.display().to_string())?)
    } else {
        None
    };
    let dataset = fiveshot_adapt::load::load_dataset(episodes, "the episodes")?;
    let backbone = SkillBackbone {
        backbone: info.backbone,
        clip_dir: info.clip_dir.clone(),
    };
    let corpus = encode(&dataset, &backbone, "fiveshot-policy-probe", &device)?;
    let mut sampler = Stage2Sampler::new(
        &corpus,
        encoder.as_ref(),
        model.config().history,
        info.actions.clone(),
        info.proprio.clone(),
        &device,
    )?;
    if let Some(enc) = encoder.as_ref().filter(|_| model.config().task_tokens > 0) {
        sampler = sampler.with_task_tokens(enc, &device)?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (mut prior, mut oracle, mut decoder, mut target) = (vec![], vec![], vec![], vec![]);
    let (mut hit1, mut hit2, mut n) = (0.0, 0.0, 0.0);
    let picks: Vec<(usize, usize)> = (0..sampler.len()).map(|i| (i, 0)).collect();
    for part in picks.chunks(128) {
        let batch = sampler.batch_of(part, &device)?;
        let (chunk, z) = model.act(&batch.obs, &mut rng)?;
        prior.push(chunk);
        if let Some(z) = z {
            oracle.push(model.act_with(&batch.obs, Some(&batch.labels))?);
            if let Some(d) = model.decoder_chunk(&batch.obs, &z)? {
                decoder.push(d);
            }
            let same = z.eq(&batch.labels)?.to_dtype(DType::F32)?;
            hit1 += same.narrow(1, 0, 1)?.sum_all()?.to_scalar::<f32>()?;
            hit2 += same.min(1)?.sum_all()?.to_scalar::<f32>()?;
            n += part.len() as f32;
        }
        target.push(batch.actions);
    }
    let target = Tensor::cat(&target, 0)?;
    println!(
        "{}: {} episodes, {} samples; R^2 per action dim (dx dy dz rx ry rz grip), policy normalisation",
        policy.display(),
        corpus.episodes.len(),
        sampler.len()
    );
    let mut rows = vec![("policy, prior's skill", prior)];
    if !oracle.is_empty() {
        rows.push(("policy, encoder's label", oracle));
    }
    if !decoder.is_empty() {
        rows.push(("decoder alone, prior's", decoder));
    }
    for (name, preds) in rows {
        let r = r2(&Tensor::cat(&preds, 0)?, &target)?;
        let s: Vec<String> = r.iter().map(|v| format!("{v:.3}")).collect();
        println!("{name:>24}: {}", s.join(" "));
    }
    if n > 0.0 {
        println!(
            "prior accuracy vs the encoder's labels: level 1 {:.2}, both {:.2}",
            hit1 / n,
            hit2 / n
        );
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: probe decoder SKILLS EPISODES... | probe policy POLICY EPISODES...";
    let (mode, rest) = args.split_first().context(usage)?;
    let paths: Vec<PathBuf> = rest.iter().map(PathBuf::from).collect();
    let (dir, episodes) = paths.split_first().context(usage)?;
    match mode.as_str() {
        "decoder" => decoder(dir, episodes),
        "policy" => policy(dir, episodes),
        _ => bail!("{usage}"),
    }
}
