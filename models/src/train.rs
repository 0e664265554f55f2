//! Optimisation helpers candle does not ship: parameter groups by name, global-norm gradient
//! clipping, and a warm-up + cosine learning-rate schedule.

use candle_core::backprop::GradStore;
use candle_core::{Result, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use serde::{Deserialize, Serialize};

/// Optimiser settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    pub lr: f64,
    pub weight_decay: f64,
    /// Linear warm-up steps, then cosine decay to `lr * final_lr_ratio` at `total_steps`.
    pub warmup_steps: usize,
    pub final_lr_ratio: f64,
    /// Global gradient-norm clip (0 = off).
    pub clip_norm: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: 3e-4,
            weight_decay: 1e-4,
            warmup_steps: 50,
            final_lr_ratio: 0.1,
            clip_norm: 1.0,
        }
    }
}

impl OptimConfig {
    /// Learning rate at `step` of `total_steps`.
    pub fn lr_at(&self, step: usize, total_steps: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let progress = ((step - self.warmup_steps) as f64 / span).min(1.0);
        let floor = self.lr * self.final_lr_ratio;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }

    pub fn adamw(&self, vars: Vec<Var>) -> Result<AdamW> {
        AdamW::new(
            vars,
            ParamsAdamW {
                lr: self.lr,
                weight_decay: self.weight_decay,
                ..ParamsAdamW::default()
            },
        )
    }
}

/// The variables whose name starts with one of `prefixes` (`"task"` matches `task.*`), sorted
/// by name so optimiser state order is reproducible.
pub fn vars_with_prefix(varmap: &VarMap, prefixes: &[&str]) -> Result<Vec<Var>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap poisoned".into()))?;
    let mut named: Vec<(&String, &Var)> = data
        .iter()
        .filter(|(name, _)| prefixes.iter().any(|p| name.starts_with(&format!("{p}."))))
        .collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    Ok(named.into_iter().map(|(_, v)| v.clone()).collect())
}

/// Scales all gradients of `vars` so their global L2 norm is at most `max_norm`; returns the
/// norm before clipping.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64> {
    let mut total = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            total += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
    }
    let norm = total.sqrt();
    if max_norm > 0.0 && norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// Parameter count of a VarMap (optionally only names with a prefix).
pub fn parameter_count(varmap: &VarMap, prefixes: &[&str]) -> usize {
    let Ok(data) = varmap.data().lock() else {
        return 0;
    };
    data.iter()
        .filter(|(name, _)| {
            prefixes.is_empty() || prefixes.iter().any(|p| name.starts_with(&format!("{p}.")))
        })
        .map(|(_, v)| v.elem_count())
        .sum()
}

/// A group of variables with its own AdamW.
#[derive(Debug)]
pub struct Group {
    pub vars: Vec<Var>,
    pub opt: AdamW,
}

impl Group {
    pub fn new(varmap: &VarMap, prefixes: &[&str], config: &OptimConfig) -> Result<Self> {
        let vars = vars_with_prefix(varmap, prefixes)?;
        if vars.is_empty() {
            candle_core::bail!("no variables under {prefixes:?}");
        }
        let opt = config.adamw(vars.clone())?;
        Ok(Self { vars, opt })
    }

    /// Sets the learning rate, clips and applies the gradients; returns the pre-clip norm.
    pub fn step(&mut self, grads: &mut GradStore, lr: f64, clip: f64) -> Result<f64> {
        self.opt.set_learning_rate(lr);
        let norm = clip_grad_norm(grads, &self.vars, clip)?;
        self.opt.step(grads)?;
        Ok(norm)
    }
}
