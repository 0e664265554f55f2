//! Seeded weight initialisation.
//!
//! candle's CPU device cannot be seeded (`Device::Cpu.set_seed` fails), so a `VarMap` draws every
//! initial weight from the thread's random generator and two trainings with the same `--seed`
//! start from different weights. [`seeded_builder`] is a `VarBuilder` over a `VarMap` that draws
//! each new variable from its own ChaCha8 stream, keyed by the seed and the variable's name: the
//! same seed gives the same initial weights, whatever order the modules are built in, on every
//! device. The distributions are candle's own (`candle_nn::Init`, including Kaiming's fan and
//! gain), so models built either way train alike.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A `VarBuilder` that creates missing variables in `varmap` from `seed`.
pub fn seeded_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(SeededVarMap {
            varmap: varmap.clone(),
            seed,
        }),
        dtype,
        device.clone(),
    )
}

struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

/// FNV-1a: a stable hash of the variable name (std's hasher is not stable across releases).
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The values candle's `init.var(shape)` would draw, from `rng`.
fn draw(init: Init, shape: &Shape, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n = shape.elem_count();
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..up) as f32).collect()
    };
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> Vec<f32> {
        // Box-Muller; 1 - u keeps the log finite.
        (0..n)
            .map(|_| {
                let u: f64 = 1.0 - rng.random::<f64>();
                let v: f64 = rng.random::<f64>();
                (mean + std * (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
            })
            .collect()
    };
    match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => uniform(rng, lo, up),
        Init::Randn { mean, stdev } => normal(rng, mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(rng, -bound, bound)
                }
                candle_nn::init::NormalOrUniform::Normal => normal(rng, 0.0, std),
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("the VarMap lock is poisoned".into()))?;
        if let Some(var) = data.get(name) {
            let t = var.as_tensor();
            if t.shape() != &shape {
                candle_core::bail!(
                    "variable {name}: shape {:?} already created, now asked for {shape:?}",
                    t.shape()
                );
            }
            return Ok(t.clone());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ name_hash(name));
        let values = draw(init, &shape, &mut rng);
        let tensor = Tensor::from_vec(values, shape, &Device::Cpu)?
            .to_dtype(dtype)?
            .to_device(device)?;
        let var = Var::from_tensor(&tensor)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_owned(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _device: &Device) -> Result<Tensor> {
        candle_core::bail!("variable {name}: a seeded VarMap creates variables, it needs a shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .is_ok_and(|d| d.contains_key(name))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(seed: u64, order_ab: bool) -> (Vec<f32>, Vec<f32>) {
        let varmap = VarMap::new();
        let vb = seeded_builder(&varmap, seed, DType::F32, &Device::Cpu);
        let mk = |name: &str| {
            vb.get_with_hints((64, 32), name, candle_nn::init::DEFAULT_KAIMING_NORMAL)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        if order_ab {
            let a = mk("a");
            (a, mk("b"))
        } else {
            let b = mk("b");
            (mk("a"), b)
        }
    }

    #[test]
    fn same_seed_same_weights_in_any_build_order() {
        let (a1, b1) = build(7, true);
        let (a2, b2) = build(7, false);
        assert_eq!(a1, a2);
        assert_eq!(b1, b2);
        assert_ne!(a1, b1, "two variables must not share a stream");
        let (a3, _) = build(8, true);
        assert_ne!(a1, a3, "another seed, other weights");
    }

    #[test]
    fn draws_follow_candle_init_distributions() {
        let shape = Shape::from((256, 128));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let moments = |v: &[f32]| {
            let n = v.len() as f64;
            let m = v.iter().map(|x| f64::from(*x)).sum::<f64>() / n;
            let var = v.iter().map(|x| (f64::from(*x) - m).powi(2)).sum::<f64>() / n;
            (m, var.sqrt(), v.iter().fold(0f32, |a, x| a.max(x.abs())))
        };
        // Kaiming normal, fan-in 128, ReLU gain: std sqrt(2 / 128) = 0.125.
        let (m, s, _) = moments(&draw(
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
            &shape,
            &mut rng,
        ));
        assert!(m.abs() < 0.005 && (s - 0.125).abs() < 0.003, "{m} {s}");
        // Kaiming uniform: bound sqrt(3) * 0.125.
        let (m, s, max) = moments(&draw(
            candle_nn::init::DEFAULT_KAIMING_UNIFORM,
            &shape,
            &mut rng,
        ));
        let bound = 3f64.sqrt() * 0.125;
        assert!(m.abs() < 0.005 && (s - 0.125).abs() < 0.003, "{m} {s}");
        assert!(f64::from(max) <= bound && f64::from(max) > 0.99 * bound);
        let (m, s, _) = moments(&draw(
            Init::Randn {
                mean: 1.0,
                stdev: 0.5,
            },
            &shape,
            &mut rng,
        ));
        assert!((m - 1.0).abs() < 0.01 && (s - 0.5).abs() < 0.01, "{m} {s}");
        assert_eq!(
            draw(Init::Const(0.25), &shape, &mut rng),
            vec![0.25; 256 * 128]
        );
    }

    #[test]
    fn a_second_request_returns_the_same_variable_or_names_the_shape_clash() {
        let varmap = VarMap::new();
        let vb = seeded_builder(&varmap, 0, DType::F32, &Device::Cpu);
        let a = vb.get((3, 4), "w").unwrap();
        let b = vb.get((3, 4), "w").unwrap();
        assert_eq!(a.id(), b.id());
        let err = vb.get((4, 3), "w").unwrap_err().to_string();
        assert!(err.contains("variable w"), "{err}");
        assert_eq!(varmap.all_vars().len(), 1);
    }
}
