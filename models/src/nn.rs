//! Small transformer building blocks with a backward pass everywhere.
//!
//! candle's fused `LayerNorm`, `RmsNorm` and `softmax_last_dim` have no backward: trained weights
//! behind them silently get no gradient (candle's fused CPU kernels define no backward). Everything here
//! uses the composed ops instead (`layer_norm_slow`, `ops::softmax`), and the gradient tests in
//! `tests/gradients.rs` check that every variable of every model receives a non-zero gradient.
//!
//! [`gelu`] is the exception the other way: candle's own GELU has a backward, but one built from
//! a dozen tensor ops (two `powf`, a `tanh`, each a full pass and an allocation), which made
//! GELU about a quarter of a Stage II training step on the CPU. Ours is one pass each way.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, D, DType, Device, Layout, Module, Result, Shape, Tensor,
};
use candle_nn::{Dropout, Linear, VarBuilder, linear};

/// Layer norm through composed ops (trainable, with backward).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub fn new(dim: usize, vb: VarBuilder<'_>) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        candle_nn::ops::layer_norm_slow(xs, &self.weight, &self.bias, 1e-5)
    }
}

/// Two-layer perceptron with GELU.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(input: usize, hidden: usize, output: usize, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            fc1: linear(input, hidden, vb.pp("fc1"))?,
            fc2: linear(hidden, output, vb.pp("fc2"))?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&gelu(&self.fc1.forward(xs)?)?)
    }
}

/// GELU, the tanh approximation (the same function as candle's `Tensor::gelu`, to float
/// rounding), with a fused one-pass forward and backward for f32 tensors on the CPU. Other
/// devices and dtypes use candle's.
pub fn gelu(xs: &Tensor) -> Result<Tensor> {
    if xs.device().is_cpu() && xs.dtype() == DType::F32 {
        xs.contiguous()?.apply_op1(FusedGelu)
    } else {
        xs.gelu()
    }
}

const SQRT_TWO_OVER_PI: f32 = 0.797_884_6;
const GELU_CUBIC: f32 = 0.044_715;

/// `tanh` through one `exp`: glibc's `tanhf` (through `expm1f`) was most of GELU's cost. The
/// absolute error stays below 1e-7, which is all GELU needs (it uses `1 + tanh`).
fn tanh_fast(u: f32) -> f32 {
    let e = (2.0 * u.abs()).exp();
    (1.0 - 2.0 / (e + 1.0)).copysign(u)
}

/// The `tanh` term of the approximation, shared by the value and the derivative.
fn gelu_tanh(x: f32) -> f32 {
    tanh_fast(SQRT_TWO_OVER_PI * x * (1.0 + GELU_CUBIC * x * x))
}

fn gelu_f32(x: f32) -> f32 {
    0.5 * x * (1.0 + gelu_tanh(x))
}

fn gelu_grad_f32(x: f32) -> f32 {
    let t = gelu_tanh(x);
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * SQRT_TWO_OVER_PI * (1.0 + 3.0 * GELU_CUBIC * x * x)
}

/// The f32 elements of a contiguous `storage` (the callers make their inputs contiguous).
fn f32_elements<'a>(storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("fused gelu: expected a contiguous input"),
    }
}

struct FusedGelu;

impl CustomOp1 for FusedGelu {
    fn name(&self) -> &'static str {
        "fused-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_elements(storage, layout)?;
        let y = x.iter().map(|&v| gelu_f32(v)).collect();
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(
            &grad_res.contiguous()?,
            &FusedGeluGrad,
        )?))
    }
}

/// `grad * gelu'(x)` in one pass (no second-order gradient: nothing here needs one).
struct FusedGeluGrad;

impl CustomOp2 for FusedGeluGrad {
    fn name(&self) -> &'static str {
        "fused-gelu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!(
                "fused-gelu-grad: input {:?} and gradient {:?} differ in shape",
                l1.shape(),
                l2.shape()
            );
        }
        let x = f32_elements(s1, l1)?;
        let g = f32_elements(s2, l2)?;
        let out = x
            .iter()
            .zip(g.iter())
            .map(|(&x, &g)| g * gelu_grad_f32(x))
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// L2-normalises the last dimension.
pub fn l2_normalize(xs: &Tensor) -> Result<Tensor> {
    let norm = (xs.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    xs.broadcast_div(&norm)
}

/// Additive causal mask `[t, t]`: 0 on and below the diagonal, a large negative value above.
pub fn causal_mask(t: usize, device: &Device) -> Result<Tensor> {
    let mask: Vec<f32> = (0..t)
        .flat_map(|i| (0..t).map(move |j| if j > i { -1e9 } else { 0.0 }))
        .collect();
    Tensor::from_vec(mask, (t, t), device)
}

/// Multi-head self-attention.
#[derive(Debug, Clone)]
pub struct SelfAttention {
    qkv: Linear,
    out: Linear,
    heads: usize,
    dropout: Dropout,
}

impl SelfAttention {
    pub fn new(dim: usize, heads: usize, dropout: f32, vb: VarBuilder<'_>) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            candle_core::bail!("attention width {dim} is not divisible by {heads} heads");
        }
        Ok(Self {
            qkv: linear(dim, 3 * dim, vb.pp("qkv"))?,
            out: linear(dim, dim, vb.pp("out"))?,
            heads,
            dropout: Dropout::new(dropout),
        })
    }

    /// `xs`: `[b, t, dim]`; `mask`: an additive `[t, t]` mask or none.
    pub fn forward(&self, xs: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let (b, t, dim) = xs.dims3()?;
        let head_dim = dim / self.heads;
        let qkv = self
            .qkv
            .forward(xs)?
            .reshape((b, t, 3, self.heads, head_dim))?;
        let q = qkv
            .narrow(2, 0, 1)?
            .squeeze(2)?
            .transpose(1, 2)?
            .contiguous()?;
        let k = qkv
            .narrow(2, 1, 1)?
            .squeeze(2)?
            .transpose(1, 2)?
            .contiguous()?;
        let v = qkv
            .narrow(2, 2, 1)?
            .squeeze(2)?
            .transpose(1, 2)?
            .contiguous()?;
        let mut scores = (q.matmul(&k.t()?)? / (head_dim as f64).sqrt())?;
        if let Some(mask) = mask {
            scores = scores.broadcast_add(mask)?;
        }
        let attn = self
            .dropout
            .forward(&candle_nn::ops::softmax(&scores, D::Minus1)?, train)?;
        let ys = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, t, dim))?;
        self.out.forward(&ys)
    }
}

/// Pre-norm transformer block.
#[derive(Debug, Clone)]
pub struct Block {
    ln1: LayerNorm,
    attn: SelfAttention,
    ln2: LayerNorm,
    mlp: Mlp,
    dropout: Dropout,
}

impl Block {
    pub fn new(dim: usize, heads: usize, dropout: f32, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            ln1: LayerNorm::new(dim, vb.pp("ln1"))?,
            attn: SelfAttention::new(dim, heads, dropout, vb.pp("attn"))?,
            ln2: LayerNorm::new(dim, vb.pp("ln2"))?,
            mlp: Mlp::new(dim, 4 * dim, dim, vb.pp("mlp"))?,
            dropout: Dropout::new(dropout),
        })
    }

    pub fn forward(&self, xs: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let xs = (xs
            + self.dropout.forward(
                &self.attn.forward(&self.ln1.forward(xs)?, mask, train)?,
                train,
            )?)?;
        &xs + self
            .dropout
            .forward(&self.mlp.forward(&self.ln2.forward(&xs)?)?, train)?
    }
}

/// A stack of blocks and a final layer norm; causal or bidirectional.
#[derive(Debug, Clone)]
pub struct Transformer {
    blocks: Vec<Block>,
    ln: LayerNorm,
    causal: bool,
}

impl Transformer {
    pub fn new(
        dim: usize,
        layers: usize,
        heads: usize,
        dropout: f32,
        causal: bool,
        vb: VarBuilder<'_>,
    ) -> Result<Self> {
        let blocks = (0..layers)
            .map(|i| Block::new(dim, heads, dropout, vb.pp(format!("block{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            blocks,
            ln: LayerNorm::new(dim, vb.pp("ln"))?,
            causal,
        })
    }

    pub fn forward(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        let mask = if self.causal {
            Some(causal_mask(xs.dim(1)?, xs.device())?)
        } else {
            None
        };
        let mut xs = xs.clone();
        for block in &self.blocks {
            xs = block.forward(&xs, mask.as_ref(), train)?;
        }
        self.ln.forward(&xs)
    }
}

/// A learned parameter initialised with small normal noise (embeddings, tokens).
pub fn param(vb: &VarBuilder<'_>, shape: impl Into<Shape>, name: &str) -> Result<Tensor> {
    vb.get_with_hints(
        shape,
        name,
        candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        },
    )
}

/// Mean squared error over all elements.
pub fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    (a - b)?.sqr()?.mean_all()
}

/// Scalar value of a 0-d tensor as f32.
pub fn scalar(t: &Tensor) -> Result<f32> {
    t.to_dtype(DType::F32)?.to_scalar::<f32>()
}

/// Largest absolute element-wise difference of two same-shape tensors (for checks and tests).
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    scalar(&(a - b)?.abs()?.max_all()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        max_abs_diff(a, b).unwrap()
    }

    /// Inputs over GELU's whole interesting range, plus the tails where `exp` overflows.
    fn inputs() -> Tensor {
        let mut v: Vec<f32> = (-1200..=1200).map(|i| i as f32 / 100.0).collect();
        v.extend([
            -100.0,
            -50.0,
            -1e-7,
            0.0,
            1e-7,
            50.0,
            100.0,
            f32::MIN_POSITIVE,
        ]);
        Tensor::from_vec(v.clone(), v.len(), &Device::Cpu).unwrap()
    }

    #[test]
    fn fused_gelu_matches_candle() {
        let x = inputs();
        assert!(max_diff(&gelu(&x).unwrap(), &x.gelu().unwrap()) < 1e-6);
        // A strided (transposed) input gives the same values as its contiguous copy.
        let m = Tensor::randn(0f32, 3.0, (7, 5), &Device::Cpu).unwrap();
        let t = m.t().unwrap();
        assert!(!t.is_contiguous());
        let fused = gelu(&t).unwrap();
        assert_eq!(fused.dims(), &[5, 7]);
        assert!(max_diff(&fused, &t.contiguous().unwrap().gelu().unwrap()) < 1e-6);
    }

    #[test]
    fn fused_gelu_gradient_matches_candle_and_finite_differences() {
        let x = Var::from_tensor(&inputs()).unwrap();
        // A non-uniform upstream gradient, so a wrong broadcast or order would show.
        let w = Tensor::randn(0f32, 1.0, x.dims(), &Device::Cpu).unwrap();
        let grad = |y: Tensor| {
            let g = (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
            g.get(x.as_tensor()).unwrap().clone()
        };
        let fused = grad(gelu(x.as_tensor()).unwrap());
        let reference = grad(x.as_tensor().gelu().unwrap());
        assert!(max_diff(&fused, &reference) < 1e-5);
        // Central differences in f64 on a few points, against the derivative itself.
        for &v in &[-3.0f32, -0.7, 0.0, 0.4, 1.3, 5.0] {
            let h = 1e-3f64;
            let f = |x: f64| {
                let c = f64::from(SQRT_TWO_OVER_PI);
                0.5 * x * (1.0 + (c * x * (1.0 + f64::from(GELU_CUBIC) * x * x)).tanh())
            };
            let numeric = (f(f64::from(v) + h) - f(f64::from(v) - h)) / (2.0 * h);
            assert!(
                (f64::from(gelu_grad_f32(v)) - numeric).abs() < 1e-5,
                "at {v}"
            );
        }
    }
}
