//! Rotation trick and residual VQ.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use fiveshot_models::rvq::{ResidualVq, RvqConfig, RvqTrainer, rotate_to};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rows(t: &Tensor) -> Vec<Vec<f64>> {
    t.to_dtype(DType::F64).unwrap().to_vec2().unwrap()
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// R = I - 2 r r^T + 2 q_hat e_hat^T and lambda, computed independently in f64.
fn rotation(e: &[f64], q: &[f64]) -> (Vec<Vec<f64>>, f64) {
    let d = e.len();
    let eh: Vec<f64> = e.iter().map(|x| x / norm(e)).collect();
    let qh: Vec<f64> = q.iter().map(|x| x / norm(q)).collect();
    let r: Vec<f64> = eh.iter().zip(&qh).map(|(a, b)| a + b).collect();
    let r: Vec<f64> = r.iter().map(|x| x / norm(&r)).collect();
    let mut m = vec![vec![0.0; d]; d];
    for i in 0..d {
        for j in 0..d {
            m[i][j] = f64::from(u8::from(i == j)) - 2.0 * r[i] * r[j] + 2.0 * qh[i] * eh[j];
        }
    }
    (m, norm(q) / norm(e))
}

#[test]
fn rotation_trick_forward_is_the_code_and_gradient_is_lambda_r_transpose_g() {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (b, d) = (5, 8);
    let rnd = |rng: &mut ChaCha8Rng| {
        (0..b * d)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect::<Vec<_>>()
    };
    let e = Var::from_tensor(&Tensor::from_vec(rnd(&mut rng), (b, d), &dev).unwrap()).unwrap();
    let q = Tensor::from_vec(rnd(&mut rng), (b, d), &dev).unwrap();
    let g = Tensor::from_vec(rnd(&mut rng), (b, d), &dev).unwrap();

    let out = rotate_to(e.as_tensor(), &q).unwrap();
    for (o, want) in rows(&out).iter().zip(rows(&q)) {
        for (x, y) in o.iter().zip(&want) {
            assert!((x - y).abs() < 1e-5, "forward value {x} != code {y}");
        }
    }

    let grads = (&out * &g).unwrap().sum_all().unwrap().backward().unwrap();
    let grad = rows(grads.get(e.as_tensor()).unwrap());
    let (e_rows, q_rows, g_rows) = (rows(e.as_tensor()), rows(&q), rows(&g));
    for i in 0..b {
        let (r, lambda) = rotation(&e_rows[i], &q_rows[i]);
        // R is orthogonal and maps e_hat onto q_hat.
        for a in 0..d {
            for c in 0..d {
                let dot: f64 = (0..d).map(|k| r[a][k] * r[c][k]).sum();
                assert!(
                    (dot - f64::from(u8::from(a == c))).abs() < 1e-9,
                    "R R^T != I"
                );
            }
            let re: f64 = (0..d).map(|k| r[a][k] * e_rows[i][k]).sum::<f64>() / norm(&e_rows[i]);
            assert!(
                (re - q_rows[i][a] / norm(&q_rows[i])).abs() < 1e-9,
                "R e_hat != q_hat"
            );
        }
        // Analytic lambda R^T g.
        let want: Vec<f64> = (0..d)
            .map(|k| lambda * (0..d).map(|a| r[a][k] * g_rows[i][a]).sum::<f64>())
            .collect();
        // Finite differences of the surrogate e -> g . (lambda R e) with R, lambda frozen at e.
        let f = |x: &[f64]| -> f64 {
            (0..d)
                .map(|a| g_rows[i][a] * lambda * (0..d).map(|k| r[a][k] * x[k]).sum::<f64>())
                .sum()
        };
        for k in 0..d {
            let h = 1e-6;
            let mut plus = e_rows[i].clone();
            let mut minus = e_rows[i].clone();
            plus[k] += h;
            minus[k] -= h;
            let fd = (f(&plus) - f(&minus)) / (2.0 * h);
            assert!(
                (fd - want[k]).abs() < 1e-6,
                "finite difference {fd} != lambda R^T g {}",
                want[k]
            );
            assert!(
                (grad[i][k] - want[k]).abs() < 1e-4,
                "autograd {} != lambda R^T g {}",
                grad[i][k],
                want[k]
            );
        }
    }
}

fn clustered(
    rng: &mut ChaCha8Rng,
    centers: &[Vec<f32>],
    b: usize,
    noise: f32,
) -> (Tensor, Vec<usize>) {
    let d = centers[0].len();
    let mut data = Vec::with_capacity(b * d);
    let mut kinds = Vec::with_capacity(b);
    for _ in 0..b {
        let k = rng.random_range(0..centers.len());
        data.extend(
            centers[k]
                .iter()
                .map(|c| c + rng.random_range(-noise..noise)),
        );
        kinds.push(k);
    }
    (Tensor::from_vec(data, (b, d), &Device::Cpu).unwrap(), kinds)
}

fn build(cfg: &RvqConfig) -> (VarMap, ResidualVq, RvqTrainer) {
    let varmap = VarMap::new();
    let rvq = ResidualVq::new(
        cfg,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu).pp("rvq"),
    )
    .unwrap();
    let trainer = RvqTrainer::new(&varmap, "rvq", cfg, 3).unwrap();
    (varmap, rvq, trainer)
}

#[test]
fn ema_codebook_finds_clusters_and_reseeds_dead_codes() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let d = 6;
    let centers: Vec<Vec<f32>> = (0..4)
        .map(|_| (0..d).map(|_| rng.random_range(-3.0..3.0)).collect())
        .collect();
    let cfg = RvqConfig {
        levels: 1,
        codes: 8,
        dim: d,
        ema_decay: 0.8,
        dead_threshold: 0.5,
        rotation_trick: true,
    };
    let (_vm, rvq, mut trainer) = build(&cfg);
    let (first, _) = clustered(&mut rng, &centers, 64, 0.1);
    trainer.init_from(&rvq, &first).unwrap();
    let mut reseeded = 0;
    let mut last = None;
    for _ in 0..60 {
        let (x, _) = clustered(&mut rng, &centers, 64, 0.1);
        let q = rvq.forward(&x).unwrap();
        let stats = trainer.update(&q).unwrap();
        reseeded += stats[0].reseeded;
        last = Some(stats[0].clone());
    }
    let last = last.unwrap();
    // 4 clusters, 8 codes: the batch histogram's perplexity approaches 4 or more.
    assert!(last.perplexity > 3.0, "perplexity {}", last.perplexity);
    // Every cluster centre has a code next to it.
    let cb = rows(rvq.codebook(0));
    for c in &centers {
        let best = cb
            .iter()
            .map(|code| {
                code.iter()
                    .zip(c)
                    .map(|(a, b)| (a - f64::from(*b)).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(f64::MAX, f64::min);
        assert!(
            best < 0.2,
            "no code within 0.2 of a cluster centre (nearest {best})"
        );
    }
    // The same data from a collapsed start: every code at one point; the dead ones get re-seeded.
    let (_vm, rvq, mut trainer) = build(&cfg);
    let (first, _) = clustered(&mut rng, &[centers[0].clone()], 64, 0.01);
    trainer.init_from(&rvq, &first).unwrap();
    let mut used_at_end = 0;
    for _ in 0..60 {
        let (x, _) = clustered(&mut rng, &centers, 64, 0.1);
        let stats = trainer.update(&rvq.forward(&x).unwrap()).unwrap();
        reseeded += stats[0].reseeded;
        used_at_end = stats[0].used;
    }
    assert!(reseeded > 0, "no dead code was re-seeded");
    assert!(
        used_at_end >= 4,
        "only {used_at_end} codes in use after re-seeding"
    );
}

#[test]
fn second_level_quantises_the_residual() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let d = 4;
    let centers: Vec<Vec<f32>> = (0..16)
        .map(|_| (0..d).map(|_| rng.random_range(-2.0..2.0)).collect())
        .collect();
    let cfg = RvqConfig {
        levels: 2,
        codes: 4,
        dim: d,
        ema_decay: 0.8,
        dead_threshold: 0.5,
        rotation_trick: false,
    };
    let (_vm, rvq, mut trainer) = build(&cfg);
    let (x, _) = clustered(&mut rng, &centers, 256, 0.2);
    trainer.init_from(&rvq, &x).unwrap();
    for _ in 0..40 {
        let (x, _) = clustered(&mut rng, &centers, 256, 0.2);
        trainer.update(&rvq.forward(&x).unwrap()).unwrap();
    }
    let (x, _) = clustered(&mut rng, &centers, 256, 0.2);
    let q = rvq.forward(&x).unwrap();
    assert_eq!(q.indices.dims(), &[256, 2]);
    // The output is the sum of the chosen codes of both levels.
    let looked_up = rvq.lookup(&q.indices).unwrap();
    let diff = (&q.quantized - &looked_up)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff < 1e-5, "quantized != code sum ({diff})");
    // Level 2 reduces the error left by level 1.
    let idx1 = q
        .indices
        .narrow(1, 0, 1)
        .unwrap()
        .squeeze(1)
        .unwrap()
        .contiguous()
        .unwrap();
    let level1 = rvq.codebook(0).index_select(&idx1, 0).unwrap();
    let err = |y: &Tensor| {
        (&x - y)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let (e1, e2) = (err(&level1), err(&q.quantized));
    assert!(
        e2 < 0.8 * e1,
        "level 2 error {e2} not below level 1 error {e1}"
    );
}
