//! A small convolutional network trained from scratch with the policy: the paper's
//! scratch-backbone ablation (there a ResNet-34 trained from scratch), sized for a CPU.
//!
//! Every convolution has kernel == stride (a patchify stem, then 2x2 patch merging, as in the
//! stems of ConvNeXt and Swin), followed by a per-token LayerNorm, ReLU and a residual
//! pointwise MLP. A convolution whose windows do not overlap is one reshape and one matmul on
//! channel-last tensors, forward and backward. The alternative measured first, 3x3 ResNet
//! stages, took 4.1 s per training step of 128 images at 64 px on our 2-core CPU (candle's
//! `conv2d` and an im2col in tensor ops alike): 2,000 steps would be 2.3 hours per policy.
//! docs/BACKBONES.md has both figures.
//!
//! The convolution weights are stored as candle's `Conv2d` weights `[out, in, k, k]` (no bias;
//! the norm follows), so [`ScratchCnn::encode_candle_conv`] computes the same function with
//! candle's `conv2d` for the tests and the bench.

use candle_core::{D, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::VisionBackbone;

/// Shape of the scratch network.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScratchCnnConfig {
    /// Square input side in px; must be divisible by `patch * 2^(channels.len() - 1)`.
    pub input_size: usize,
    /// Side of the stem's patches (its kernel and stride).
    pub patch: usize,
    /// Channels of each stage: the stem's, then one per 2x2 merge.
    pub channels: Vec<usize>,
}

impl Default for ScratchCnnConfig {
    /// The default input size (96 px) to 3x3 = 9 tokens of width 256: the EfficientNet token
    /// grid.
    fn default() -> Self {
        Self {
            input_size: crate::DEFAULT_INPUT_SIZE,
            patch: 4,
            channels: vec![32, 64, 128, 256],
        }
    }
}

impl ScratchCnnConfig {
    /// What `fiveshot adapt --backbone scratch` trains: 64 px, 8 px patches of 64 channels,
    /// one 2x2 merge to 4x4 = 16 tokens of width 128 (about 2 M multiply-adds per image).
    pub fn adapt() -> Self {
        Self {
            input_size: 64,
            patch: 8,
            channels: vec![64, 128],
        }
    }

    /// Side of the last feature map.
    fn grid(&self) -> usize {
        match self.channels.len() {
            0 => 0,
            n => self.input_size / (self.patch << (n - 1)),
        }
    }

    /// Tokens per image: the cells of the last feature map, row-major.
    pub fn num_tokens(&self) -> usize {
        self.grid().pow(2)
    }

    /// Token width: the last stage's channels.
    pub fn token_dim(&self) -> usize {
        self.channels.last().copied().unwrap_or(0)
    }

    fn validate(&self) -> candle_core::Result<()> {
        if self.channels.is_empty() || self.channels.contains(&0) || self.patch == 0 {
            candle_core::bail!(
                "scratch CNN needs a patch > 0 and stages with channels > 0, got patch {} and {:?}",
                self.patch,
                self.channels
            );
        }
        let down = self.patch << (self.channels.len() - 1);
        if self.input_size == 0 || !self.input_size.is_multiple_of(down) {
            candle_core::bail!(
                "scratch CNN input {} px is not divisible by {down} (patch {} x 2^{} merges)",
                self.input_size,
                self.patch,
                self.channels.len() - 1
            );
        }
        Ok(())
    }
}

const LAYER_NORM_EPS: f64 = 1e-5;

/// Convolution with kernel == stride == `k` (no padding, no bias) of channel-last `x` `[B, H,
/// W, Cin]` by `weight` `[Cout, Cin, k, k]`: every `k x k` patch flattened, times the weight as
/// a `[k k Cin, Cout]` matrix. `H` and `W` must be multiples of `k`.
pub fn patch_conv_nhwc(x: &Tensor, weight: &Tensor, k: usize) -> candle_core::Result<Tensor> {
    let (b, h, w, cin) = x.dims4()?;
    let cout = weight.dim(0)?;
    if weight.dims() != [cout, cin, k, k] {
        candle_core::bail!(
            "patch conv: weight {:?} for {cin} input channels and kernel {k}",
            weight.dims()
        );
    }
    if k == 0 || !h.is_multiple_of(k) || !w.is_multiple_of(k) {
        candle_core::bail!("patch conv: kernel {k} on {h}x{w}");
    }
    let (ho, wo) = (h / k, w / k);
    let patches = x
        .reshape((b, ho, k, wo, k, cin))?
        .permute((0, 1, 3, 2, 4, 5))?
        .contiguous()?
        .reshape((b * ho * wo, k * k * cin))?;
    // [Cout, Cin, ky, kx] -> [ky, kx, Cin, Cout]: the order of a flattened patch.
    let matrix = weight
        .permute((2, 3, 1, 0))?
        .contiguous()?
        .reshape((k * k * cin, cout))?;
    patches.matmul(&matrix)?.reshape((b, ho, wo, cout))
}

/// LayerNorm over the last dimension in tensor ops (candle's fused one has no backward).
#[derive(Debug, Clone)]
struct Norm {
    weight: Tensor,
    bias: Tensor,
}

impl Norm {
    fn new(c: usize, vb: &VarBuilder<'_>) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(c, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(c, "bias", Init::Const(0.0))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        centred
            .broadcast_div(&(var + LAYER_NORM_EPS)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// One stage: a patch convolution (the stem's `patch`, then 2x2), norm, ReLU, and a residual
/// pointwise MLP. ReLU, not GELU: candle's GELU backward costs 9x ReLU's here.
#[derive(Debug, Clone)]
struct Stage {
    conv: Tensor,
    kernel: usize,
    norm: Norm,
    fc1: Linear,
    fc2: Linear,
}

impl Stage {
    fn new(
        cin: usize,
        cout: usize,
        kernel: usize,
        vb: &VarBuilder<'_>,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            conv: vb.pp("conv").get_with_hints(
                (cout, cin, kernel, kernel),
                "weight",
                candle_nn::init::DEFAULT_KAIMING_NORMAL,
            )?,
            kernel,
            norm: Norm::new(cout, &vb.pp("norm"))?,
            fc1: candle_nn::linear(cout, 2 * cout, vb.pp("fc1"))?,
            fc2: candle_nn::linear(2 * cout, cout, vb.pp("fc2"))?,
        })
    }

    /// After the convolution, on `[B, H, W, C]`.
    fn rest(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, hh, w, c) = x.dims4()?;
        // Tokens as rows: candle's `Linear` on a 4-d input is a broadcast matmul, 1.8x slower
        // forward and backward.
        let h = self.norm.forward(&x.reshape((b * hh * w, c))?)?.relu()?;
        let mlp = self.fc2.forward(&self.fc1.forward(&h)?.relu()?)?;
        (h + mlp)?.reshape((b, hh, w, c))
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.rest(&patch_conv_nhwc(x, &self.conv, self.kernel)?)
    }

    fn forward_candle_conv(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let nchw = x.permute((0, 3, 1, 2))?.contiguous()?;
        let y = nchw.conv2d(&self.conv, 0, self.kernel, 1, 1)?;
        self.rest(&y.permute((0, 2, 3, 1))?.contiguous()?)
    }
}

/// The scratch network: `[B, 3, S, S]` in 0..1 to `[B, grid^2, channels.last()]`.
#[derive(Debug, Clone)]
pub struct ScratchCnn {
    stages: Vec<Stage>,
    cfg: ScratchCnnConfig,
}

impl ScratchCnn {
    /// Creates (or, from a loaded VarMap, reuses) the variables under `vb`:
    /// `stage{i}.{conv,norm,fc1,fc2}`.
    #[allow(clippy::needless_pass_by_value)] // candle's convention: builders take the VarBuilder
    pub fn new(vb: VarBuilder<'_>, cfg: ScratchCnnConfig) -> candle_core::Result<Self> {
        cfg.validate()?;
        let mut stages = Vec::new();
        let mut cin = 3;
        for (i, &c) in cfg.channels.iter().enumerate() {
            let kernel = if i == 0 { cfg.patch } else { 2 };
            stages.push(Stage::new(cin, c, kernel, &vb.pp(format!("stage{i}")))?);
            cin = c;
        }
        Ok(Self { stages, cfg })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &ScratchCnnConfig {
        &self.cfg
    }

    /// Centred, channel-last input.
    fn input(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = images.dims4()?;
        let s = self.cfg.input_size;
        if h != s || w != s {
            candle_core::bail!("scratch CNN is set up for {s}x{s} input, got {h}x{w}");
        }
        images
            .affine(2.0, -1.0)?
            .permute((0, 2, 3, 1))?
            .contiguous()
    }

    fn tokens(x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        x.reshape((b, h * w, c))
    }

    /// [`VisionBackbone::encode`] with every convolution through candle's `conv2d`: the same
    /// function of the same variables. For the tests and the bench.
    pub fn encode_candle_conv(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = self.input(images)?;
        for stage in &self.stages {
            x = stage.forward_candle_conv(&x)?;
        }
        Self::tokens(&x)
    }
}

impl VisionBackbone for ScratchCnn {
    fn name(&self) -> &str {
        "scratch-cnn"
    }

    fn input_size(&self) -> usize {
        self.cfg.input_size
    }

    fn token_dim(&self) -> usize {
        self.cfg.token_dim()
    }

    fn num_tokens(&self) -> usize {
        self.cfg.num_tokens()
    }

    fn encode(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = self.input(images)?;
        for stage in &self.stages {
            x = stage.forward(&x)?;
        }
        Self::tokens(&x)
    }
}
/// The frames themselves as "tokens": `[B, 3, S, S]` to `[B, 3, S * S]`. `fiveshot adapt
/// --backbone scratch` stores its demonstrations' (augmented) frames through this, with the
/// same cache and views as a frozen backbone's tokens, and the trainer runs the scratch CNN on
/// them at every step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelInput {
    pub input_size: usize,
}

impl PixelInput {
    /// Back from tokens `[n, 3, S * S]` to images `[n, 3, S, S]`.
    pub fn images(&self, tokens: &Tensor) -> candle_core::Result<Tensor> {
        let n = tokens.dim(0)?;
        let s = self.input_size;
        tokens.reshape((n, 3, s, s))
    }
}

impl VisionBackbone for PixelInput {
    fn name(&self) -> &str {
        "pixels"
    }

    fn input_size(&self) -> usize {
        self.input_size
    }

    fn token_dim(&self) -> usize {
        self.input_size * self.input_size
    }

    fn num_tokens(&self) -> usize {
        3
    }

    fn encode(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        if c != 3 || h != self.input_size || w != self.input_size {
            candle_core::bail!(
                "pixel input is set up for [B, 3, {s}, {s}], got [{b}, {c}, {h}, {w}]",
                s = self.input_size
            );
        }
        images.reshape((b, 3, h * w))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    fn small() -> ScratchCnnConfig {
        ScratchCnnConfig {
            input_size: 32,
            patch: 4,
            channels: vec![8, 16],
        }
    }

    fn vars(varmap: &VarMap) -> Vec<(String, Var)> {
        let mut v: Vec<(String, Var)> = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        crate::max_abs_diff(a, b).unwrap()
    }

    #[test]
    fn patch_conv_matches_candle_conv2d() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1f32, (2, 5, 8, 12), &dev)?;
        for k in [1, 2, 4] {
            let w = Tensor::randn(0f32, 1f32, (7, 5, k, k), &dev)?;
            let want = x.conv2d(&w, 0, k, 1, 1)?;
            let got = patch_conv_nhwc(&x.permute((0, 2, 3, 1))?.contiguous()?, &w, k)?
                .permute((0, 3, 1, 2))?;
            assert_eq!(got.dims(), want.dims(), "kernel {k}");
            let d = max_diff(&got, &want);
            assert!(d < 1e-4, "kernel {k}: {d}");
        }
        let w = Tensor::zeros((7, 5, 3, 3), DType::F32, &dev)?;
        assert!(patch_conv_nhwc(&x.permute((0, 2, 3, 1))?, &w, 3).is_err());
        Ok(())
    }

    #[test]
    fn shapes_follow_the_config_and_bad_ones_are_refused() {
        assert_eq!(
            (
                ScratchCnnConfig::default().num_tokens(),
                ScratchCnnConfig::default().token_dim()
            ),
            (9, 256)
        );
        assert_eq!(
            (
                ScratchCnnConfig::adapt().num_tokens(),
                ScratchCnnConfig::adapt().token_dim()
            ),
            (16, 128)
        );
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        let bad = ScratchCnnConfig {
            input_size: 36,
            ..ScratchCnnConfig::adapt()
        };
        let err = ScratchCnn::new(vb, bad).unwrap_err().to_string();
        assert!(err.contains("36 px is not divisible by 16"), "{err}");
    }

    #[test]
    fn both_paths_compute_the_same_tokens_and_gradients() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let cnn = ScratchCnn::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), small())?;
        // Norm weights away from their 1 / 0 init, so a mix-up of channels would show.
        for (name, var) in vars(&varmap) {
            if name.contains("norm") {
                var.set(&Tensor::randn(0.5f32, 0.3, var.shape(), &dev)?)?;
            }
        }
        let images = Tensor::rand(0f32, 1f32, (3, 3, 32, 32), &dev)?;
        let target = Tensor::randn(0f32, 1f32, (3, 16, 16), &dev)?;
        let fast = cnn.encode(&images)?;
        let reference = cnn.encode_candle_conv(&images)?;
        assert_eq!(fast.dims(), &[3, 16, 16]);
        let d = max_diff(&fast, &reference);
        assert!(d < 1e-4, "tokens differ by {d}");
        let loss = |t: &Tensor| (t - &target)?.sqr()?.mean_all();
        let g_fast = loss(&fast)?.backward()?;
        let g_ref = loss(&reference)?.backward()?;
        for (name, var) in vars(&varmap) {
            let a = g_fast.get(var.as_tensor()).expect("gradient");
            let b = g_ref.get(var.as_tensor()).expect("gradient");
            let scale = crate::max_abs(b)?.max(1e-6);
            let d = max_diff(a, b) / scale;
            assert!(d < 1e-3, "{name}: gradients differ by {d} of their size");
        }
        Ok(())
    }

    #[test]
    fn every_variable_gets_a_nonzero_gradient() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let cnn = ScratchCnn::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), small())?;
        assert_eq!((cnn.num_tokens(), cnn.token_dim()), (16, 16));
        let images = Tensor::rand(0f32, 1f32, (2, 3, 32, 32), &dev)?;
        let tokens = cnn.encode(&images)?;
        assert_eq!(tokens.dims(), &[2, 16, 16]);
        // A loss that depends on every token and channel unevenly.
        let target = Tensor::randn(0f32, 1f32, tokens.shape(), &dev)?;
        let loss = (tokens - target)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        let vars = vars(&varmap);
        assert_eq!(
            vars.len(),
            2 * 7,
            "2 stages x (conv + norm weight, bias + 2 linears x (weight, bias))"
        );
        for (name, var) in vars {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let norm = g.sqr()?.sum_all()?.to_scalar::<f32>()?;
            assert!(
                norm > 0.0 && norm.is_finite(),
                "{name}: gradient norm {norm}"
            );
        }
        Ok(())
    }

    #[test]
    fn pixel_tokens_round_trip_and_check_their_size() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let px = PixelInput { input_size: 8 };
        let images = Tensor::rand(0f32, 1f32, (2, 3, 8, 8), &dev)?;
        let tokens = px.encode(&images)?;
        assert_eq!(tokens.dims(), &[2, px.num_tokens(), px.token_dim()]);
        assert_eq!(max_diff(&px.images(&tokens)?, &images), 0.0);
        let err = px
            .encode(&Tensor::zeros((1, 3, 8, 9), DType::F32, &dev)?)
            .unwrap_err();
        assert!(err.to_string().contains("[B, 3, 8, 8]"), "{err}");
        Ok(())
    }
}
