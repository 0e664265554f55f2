//! Small transformer building blocks with a backward pass everywhere.
//!
//! candle's fused `LayerNorm`, `RmsNorm` and `softmax_last_dim` have no backward: trained weights
//! behind them silently get no gradient (`../shared/reference/candle-notes.md`). Everything here
//! uses the composed ops instead (`layer_norm_slow`, `ops::softmax`), and the gradient tests in
//! `tests/gradients.rs` check that every variable of every model receives a non-zero gradient.

use candle_core::{D, DType, Device, Module, Result, Tensor};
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
        self.fc2.forward(&self.fc1.forward(xs)?.gelu()?)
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
pub fn param(
    vb: &VarBuilder<'_>,
    shape: impl Into<candle_core::Shape>,
    name: &str,
) -> Result<Tensor> {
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
