//! Residual vector quantisation with the rotation trick and EMA codebooks.
//!
//! - Residual VQ (SoundStream, VQ-BeT): `r_0 = e`, `c_i = nearest(r_i)`, `r_{i+1} = r_i - sg(c_i)`,
//!   output `sum_i q_i`. BooST uses K = 16 codes and 2 levels.
//! - Rotation trick (Fifty et al. 2024): `q_i = sg(lambda R) r_i`, whose value is `c_i` and whose
//!   gradient is `lambda R^T g` instead of the straight-through identity. `R` rotates `r_i`'s
//!   direction onto `c_i`'s; `lambda = |c_i| / |r_i|`.
//! - Codebooks learn by exponential moving averages of the residuals assigned to each code (no
//!   gradient reaches them); the encoder is pulled to its codes by a commitment loss. Codes whose
//!   EMA usage falls below a threshold are re-seeded from residuals of the current batch, so a
//!   collapsed code comes back into use. [`RvqTrainer::update`] reports usage and perplexity per
//!   level so collapse is visible in training logs.

use candle_core::{D, DType, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Residual VQ settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RvqConfig {
    /// Quantisation levels (BooST: 2).
    pub levels: usize,
    /// Codes per level (BooST: 16).
    pub codes: usize,
    /// Code vector width.
    pub dim: usize,
    /// EMA decay of code usage and sums.
    pub ema_decay: f64,
    /// A code whose EMA usage (assignments per batch) drops below this is re-seeded. Capped at a
    /// quarter of the uniform share (`batch / codes / 4`), so small batches do not re-seed codes
    /// that are merely unlucky.
    pub dead_threshold: f64,
    /// Use the rotation trick (else the straight-through estimator).
    pub rotation_trick: bool,
}

impl Default for RvqConfig {
    fn default() -> Self {
        Self {
            levels: 2,
            codes: 16,
            dim: 64,
            ema_decay: 0.99,
            dead_threshold: 1.0,
            rotation_trick: true,
        }
    }
}

/// The rotation trick: a tensor whose value is `q` and whose gradient with respect to `e` is
/// `lambda R^T g`. Rows of `e` and `q` (`[b, d]`) are handled independently.
pub fn rotate_to(e: &Tensor, q: &Tensor) -> Result<Tensor> {
    let eps = 1e-8;
    let e_d = e.detach();
    let q_d = q.detach();
    let e_norm = (e_d.sqr()?.sum_keepdim(D::Minus1)?.sqrt()? + eps)?;
    let q_norm = q_d.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?;
    let e_hat = e_d.broadcast_div(&e_norm)?;
    let q_hat = q_d.broadcast_div(&(&q_norm + eps)?)?;
    let r = (&e_hat + &q_hat)?;
    let r = r.broadcast_div(&(r.sqr()?.sum_keepdim(D::Minus1)?.sqrt()? + eps)?)?;
    let lambda = q_norm.broadcast_div(&e_norm)?;
    // R e = e - 2 r (r . e) + 2 q_hat (e_hat . e), with r, q_hat, e_hat and lambda constants.
    let r_dot = (e * &r)?.sum_keepdim(D::Minus1)?;
    let h_dot = (e * &e_hat)?.sum_keepdim(D::Minus1)?;
    let rotated =
        ((e - (r.broadcast_mul(&r_dot)? * 2.0)?)? + (q_hat.broadcast_mul(&h_dot)? * 2.0)?)?;
    rotated.broadcast_mul(&lambda)
}

/// Index of the nearest code (squared Euclidean) for each row: `[b, d]` x `[k, d]` -> `[b]` u32.
pub fn nearest_code(x: &Tensor, codebook: &Tensor) -> Result<Tensor> {
    let x2 = x.sqr()?.sum_keepdim(1)?;
    let c2 = codebook.sqr()?.sum_keepdim(1)?.t()?;
    let dist = x2
        .broadcast_add(&c2)?
        .broadcast_sub(&(x.matmul(&codebook.t()?)? * 2.0)?)?;
    dist.argmin_keepdim(1)?.squeeze(1)
}

/// The sum over levels of the codes `indices` (`[b, levels]` u32) picks from each level's
/// codebook (`[codes, dim]`), without gradient: `[b, dim]`.
pub fn sum_codes(codebooks: impl IntoIterator<Item = Tensor>, indices: &Tensor) -> Result<Tensor> {
    let mut total: Option<Tensor> = None;
    for (level, codebook) in codebooks.into_iter().enumerate() {
        let idx = indices.narrow(1, level, 1)?.squeeze(1)?.contiguous()?;
        let code = codebook.detach().index_select(&idx, 0)?;
        total = Some(match total {
            Some(t) => (t + code)?,
            None => code,
        });
    }
    total.ok_or_else(|| candle_core::Error::Msg("no code levels".into()))
}

/// The result of quantising a batch.
#[derive(Debug, Clone)]
pub struct Quantized {
    /// `[b, dim]`: the sum of the chosen codes (value), gradient to the input via the estimator.
    pub quantized: Tensor,
    /// `[b, levels]` u32 code indices.
    pub indices: Tensor,
    /// Mean squared distance between each level's residual and its code (encoder side only).
    pub commitment: Tensor,
    /// The residual each level quantised (detached), for the EMA update.
    pub residuals: Vec<Tensor>,
}

/// A residual quantiser. Its codebooks live in the model's `VarMap` (so checkpoints carry them)
/// but are never given to an optimiser.
#[derive(Debug, Clone)]
pub struct ResidualVq {
    codebooks: Vec<Tensor>,
    config: RvqConfig,
}

impl ResidualVq {
    pub fn new(config: &RvqConfig, vb: VarBuilder<'_>) -> Result<Self> {
        if config.levels == 0 || config.codes < 2 {
            candle_core::bail!("rvq needs at least 1 level and 2 codes, got {config:?}");
        }
        let mut codebooks = Vec::with_capacity(config.levels);
        for level in 0..config.levels {
            let vb = vb.pp(format!("level{level}"));
            let init = candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            };
            codebooks.push(vb.get_with_hints((config.codes, config.dim), "codebook", init)?);
            // EMA state: in the VarMap for checkpoints and resume, unused at inference.
            vb.get_with_hints(config.codes, "ema_count", candle_nn::Init::Const(0.0))?;
            vb.get_with_hints(
                (config.codes, config.dim),
                "ema_sum",
                candle_nn::Init::Const(0.0),
            )?;
        }
        vb.get_with_hints(1, "initialized", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            codebooks,
            config: config.clone(),
        })
    }

    pub fn config(&self) -> &RvqConfig {
        &self.config
    }

    /// Level `level`'s codebook `[codes, dim]`.
    pub fn codebook(&self, level: usize) -> &Tensor {
        &self.codebooks[level]
    }

    /// Quantises `e` (`[b, dim]`).
    pub fn forward(&self, e: &Tensor) -> Result<Quantized> {
        let mut residual = e.clone();
        let mut out: Option<Tensor> = None;
        let mut commitment: Option<Tensor> = None;
        let mut indices = Vec::with_capacity(self.codebooks.len());
        let mut residuals = Vec::with_capacity(self.codebooks.len());
        for codebook in &self.codebooks {
            let r_d = residual.detach();
            let idx = nearest_code(&r_d, codebook)?;
            let code = codebook.detach().index_select(&idx, 0)?;
            let q = if self.config.rotation_trick {
                rotate_to(&residual, &code)?
            } else {
                (&residual + (&code - &residual)?.detach())?
            };
            let c = (&residual - &code)?.sqr()?.mean_all()?;
            commitment = Some(match commitment {
                Some(total) => (total + c)?,
                None => c,
            });
            out = Some(match out {
                Some(total) => (total + q)?,
                None => q,
            });
            residuals.push(r_d);
            indices.push(idx.unsqueeze(1)?);
            residual = (residual - code)?;
        }
        let (Some(quantized), Some(commitment)) = (out, commitment) else {
            candle_core::bail!("rvq has no levels");
        };
        Ok(Quantized {
            quantized,
            indices: Tensor::cat(&indices, 1)?,
            commitment,
            residuals,
        })
    }

    /// The code vector sum for given indices `[b, levels]` u32 -> `[b, dim]`.
    pub fn lookup(&self, indices: &Tensor) -> Result<Tensor> {
        sum_codes(self.codebooks.iter().cloned(), indices)
    }
}

/// Per-level codebook health for one update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LevelStats {
    /// Distinct codes used in the batch.
    pub used: usize,
    /// exp(entropy) of the batch's code histogram (1 = collapsed, `codes` = uniform).
    pub perplexity: f64,
    /// Codes re-seeded from the batch in this update.
    pub reseeded: usize,
}

/// EMA codebook learning over the `VarMap` that holds a [`ResidualVq`].
#[derive(Debug)]
pub struct RvqTrainer {
    codebook: Vec<Var>,
    count: Vec<Var>,
    sum: Vec<Var>,
    initialized: Var,
    config: RvqConfig,
    rng: ChaCha8Rng,
}

/// A `[rows, cols]` tensor from row vectors.
pub(crate) fn matrix(rows: &[Vec<f32>], device: &candle_core::Device) -> Result<Tensor> {
    let cols = rows.first().map_or(0, Vec::len);
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Tensor::from_vec(flat, (rows.len(), cols), device)
}

fn var(varmap: &VarMap, name: &str) -> Result<Var> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
    data.get(name)
        .cloned()
        .ok_or_else(|| candle_core::Error::Msg(format!("rvq state `{name}` missing")))
}

impl RvqTrainer {
    /// `prefix` is the VarBuilder path the [`ResidualVq`] was built under (e.g. `"rvq"`).
    pub fn new(varmap: &VarMap, prefix: &str, config: &RvqConfig, seed: u64) -> Result<Self> {
        let mut codebook = Vec::new();
        let mut count = Vec::new();
        let mut sum = Vec::new();
        for level in 0..config.levels {
            codebook.push(var(varmap, &format!("{prefix}.level{level}.codebook"))?);
            count.push(var(varmap, &format!("{prefix}.level{level}.ema_count"))?);
            sum.push(var(varmap, &format!("{prefix}.level{level}.ema_sum"))?);
        }
        let initialized = var(varmap, &format!("{prefix}.initialized"))?;
        Ok(Self {
            codebook,
            count,
            sum,
            initialized,
            config: config.clone(),
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// Names of the VarMap entries this trainer owns: keep them away from the optimiser.
    pub fn is_state(name: &str, prefix: &str) -> bool {
        name.starts_with(&format!("{prefix}."))
    }

    /// Seeds every level's codebook from the batch (`e`: `[b, dim]`), level by level, the first
    /// time it is called; later calls do nothing. Data-dependent initialisation keeps codes near
    /// the encoder's outputs from the first step.
    pub fn init_from(&mut self, rvq: &ResidualVq, e: &Tensor) -> Result<()> {
        if self
            .initialized
            .as_tensor()
            .flatten_all()?
            .to_vec1::<f32>()?[0]
            > 0.5
        {
            return Ok(());
        }
        let mut residual: Vec<Vec<f32>> = e.detach().to_dtype(DType::F32)?.to_vec2()?;
        for level in 0..self.config.levels {
            let rows = self.pick_rows(&residual, self.config.codes);
            let cb = matrix(&rows, e.device())?;
            self.codebook[level].set(&cb)?;
            self.sum[level].set(&cb)?;
            self.count[level].set(&Tensor::ones(self.config.codes, DType::F32, e.device())?)?;
            let idx = nearest_code(&matrix(&residual, e.device())?, rvq.codebook(level))?
                .to_vec1::<u32>()?;
            for (r, &k) in residual.iter_mut().zip(&idx) {
                for (x, c) in r.iter_mut().zip(&rows[k as usize]) {
                    *x -= c;
                }
            }
        }
        self.initialized
            .set(&Tensor::ones(1, DType::F32, e.device())?)?;
        Ok(())
    }

    fn pick_rows(&mut self, rows: &[Vec<f32>], n: usize) -> Vec<Vec<f32>> {
        (0..n)
            .map(|i| {
                let base = &rows[if i < rows.len() {
                    i
                } else {
                    self.rng.random_range(0..rows.len())
                }];
                // Tiny jitter so duplicate rows still give distinct codes.
                base.iter()
                    .map(|x| x + self.rng.random_range(-1e-3..1e-3))
                    .collect()
            })
            .collect()
    }

    /// One EMA step from a forward pass's residuals and indices; re-seeds dead codes.
    pub fn update(&mut self, q: &Quantized) -> Result<Vec<LevelStats>> {
        let device = q.indices.device().clone();
        let indices: Vec<Vec<u32>> = q.indices.to_vec2()?;
        let k = self.config.codes;
        let d = self.config.dim;
        let decay = self.config.ema_decay as f32;
        let mut stats = Vec::with_capacity(self.config.levels);
        for level in 0..self.config.levels {
            let residual: Vec<Vec<f32>> = q.residuals[level].to_dtype(DType::F32)?.to_vec2()?;
            let mut counts = vec![0f32; k];
            let mut sums = vec![vec![0f32; d]; k];
            for (row, idx) in residual.iter().zip(&indices) {
                let c = idx[level] as usize;
                counts[c] += 1.0;
                for (s, x) in sums[c].iter_mut().zip(row) {
                    *s += x;
                }
            }
            let mut ema_count: Vec<f32> = self.count[level].as_tensor().to_vec1()?;
            let mut ema_sum: Vec<Vec<f32>> = self.sum[level].as_tensor().to_vec2()?;
            for c in 0..k {
                ema_count[c] = decay * ema_count[c] + (1.0 - decay) * counts[c];
                for (s, x) in ema_sum[c].iter_mut().zip(&sums[c]) {
                    *s = decay * *s + (1.0 - decay) * x;
                }
            }
            let total: f32 = ema_count.iter().sum();
            let eps = 1e-5;
            let mut codebook: Vec<Vec<f32>> = (0..k)
                .map(|c| {
                    let smoothed = (ema_count[c] + eps) / (total + k as f32 * eps) * total;
                    ema_sum[c].iter().map(|s| s / smoothed.max(1e-12)).collect()
                })
                .collect();
            let mut reseeded = 0;
            let threshold = self
                .config
                .dead_threshold
                .min(0.25 * residual.len() as f64 / k as f64);
            for c in 0..k {
                if f64::from(ema_count[c]) < threshold && !residual.is_empty() {
                    let row = residual[self.rng.random_range(0..residual.len())].clone();
                    ema_sum[c] = row.clone();
                    codebook[c] = row;
                    ema_count[c] = 1.0;
                    reseeded += 1;
                }
            }
            self.count[level].set(&Tensor::new(ema_count, &device)?)?;
            self.sum[level].set(&matrix(&ema_sum, &device)?)?;
            self.codebook[level].set(&matrix(&codebook, &device)?)?;
            let n: f32 = counts.iter().sum();
            let entropy: f64 = counts
                .iter()
                .filter(|&&c| c > 0.0)
                .map(|&c| {
                    let p = f64::from(c / n);
                    -p * p.ln()
                })
                .sum();
            stats.push(LevelStats {
                used: counts.iter().filter(|&&c| c > 0.0).count(),
                perplexity: entropy.exp(),
                reseeded,
            });
        }
        Ok(stats)
    }
}
