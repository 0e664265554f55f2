//! A small CNN trained from scratch with the policy (the paper's ablation used a ResNet-34 from
//! scratch). Built to train correctly in candle: downsampling by strided 3x3 convs (candle's
//! pooling backward only works when kernel == stride), GroupNorm (a composite op with a
//! backward pass, unlike the fused LayerNorm), ReLU, and residual 3x3 convs.

use candle_core::{Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, GroupNorm, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::VisionBackbone;

/// Shape of the scratch CNN.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScratchCnnConfig {
    /// Square input side in px; must be divisible by `2^channels.len()`.
    pub input_size: usize,
    /// Output channels of each stage; every stage halves the resolution.
    pub channels: Vec<usize>,
    /// GroupNorm groups (each stage's channels must be divisible by it).
    pub groups: usize,
}

impl Default for ScratchCnnConfig {
    /// The default input size (96 px), five stages to 3x3 = 9 tokens of width 256: the
    /// EfficientNet token grid.
    fn default() -> Self {
        Self {
            input_size: crate::DEFAULT_INPUT_SIZE,
            channels: vec![32, 64, 128, 256, 256],
            groups: 8,
        }
    }
}

#[derive(Debug, Clone)]
struct Stage {
    down: Conv2d,
    norm1: GroupNorm,
    conv: Conv2d,
    norm2: GroupNorm,
}

impl Stage {
    fn new(
        cin: usize,
        cout: usize,
        groups: usize,
        vb: &VarBuilder<'_>,
    ) -> candle_core::Result<Self> {
        let down_cfg = Conv2dConfig {
            padding: 1,
            stride: 2,
            ..Default::default()
        };
        let same = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Ok(Self {
            down: candle_nn::conv2d_no_bias(cin, cout, 3, down_cfg, vb.pp("down"))?,
            norm1: candle_nn::group_norm(groups, cout, 1e-5, vb.pp("norm1"))?,
            conv: candle_nn::conv2d_no_bias(cout, cout, 3, same, vb.pp("conv"))?,
            norm2: candle_nn::group_norm(groups, cout, 1e-5, vb.pp("norm2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.norm1.forward(&self.down.forward(x)?)?.relu()?;
        let r = self.norm2.forward(&self.conv.forward(&h)?)?;
        (h + r)?.relu()
    }
}

/// The scratch CNN: `[B, 3, S, S]` in 0..1 to `[B, (S / 2^stages)^2, channels.last()]`.
#[derive(Debug, Clone)]
pub struct ScratchCnn {
    stages: Vec<Stage>,
    cfg: ScratchCnnConfig,
}

impl ScratchCnn {
    /// Creates (or, from a loaded VarMap, reuses) the variables under `vb`.
    #[allow(clippy::needless_pass_by_value)] // candle's convention: builders take the VarBuilder
    pub fn new(vb: VarBuilder<'_>, cfg: ScratchCnnConfig) -> candle_core::Result<Self> {
        let Some(&_last) = cfg.channels.last() else {
            candle_core::bail!("scratch CNN needs at least one stage");
        };
        let down = 1usize << cfg.channels.len();
        if cfg.input_size == 0 || !cfg.input_size.is_multiple_of(down) {
            candle_core::bail!(
                "scratch CNN input {} px is not divisible by {down}",
                cfg.input_size
            );
        }
        if cfg.groups == 0 || cfg.channels.iter().any(|c| c % cfg.groups != 0) {
            candle_core::bail!(
                "scratch CNN channels {:?} not divisible by {} groups",
                cfg.channels,
                cfg.groups
            );
        }
        let mut stages = Vec::new();
        let mut cin = 3;
        for (i, &c) in cfg.channels.iter().enumerate() {
            stages.push(Stage::new(cin, c, cfg.groups, &vb.pp(format!("stage{i}")))?);
            cin = c;
        }
        Ok(Self { stages, cfg })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &ScratchCnnConfig {
        &self.cfg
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
        self.cfg.channels.last().copied().unwrap_or(0)
    }

    fn num_tokens(&self) -> usize {
        (self.cfg.input_size >> self.cfg.channels.len()).pow(2)
    }

    fn encode(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = images.dims4()?;
        let s = self.cfg.input_size;
        if h != s || w != s {
            candle_core::bail!("scratch CNN is set up for {s}x{s} input, got {h}x{w}");
        }
        // Centre the input; the network learns the rest.
        let mut x = images.affine(2.0, -1.0)?;
        for stage in &self.stages {
            x = stage.forward(&x)?;
        }
        // [B, C, H, W] -> [B, H*W, C], tokens row-major.
        x.flatten_from(2)?.transpose(1, 2)?.contiguous()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    #[test]
    fn every_variable_gets_a_nonzero_gradient() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let cfg = ScratchCnnConfig {
            input_size: 32,
            channels: vec![8, 16, 16],
            groups: 4,
        };
        let cnn = ScratchCnn::new(vb, cfg)?;
        assert_eq!((cnn.num_tokens(), cnn.token_dim()), (16, 16));
        let images = Tensor::rand(0f32, 1f32, (2, 3, 32, 32), &dev)?;
        let tokens = cnn.encode(&images)?;
        assert_eq!(tokens.dims(), &[2, 16, 16]);
        // A loss that depends on every token and channel unevenly.
        let target = Tensor::randn(0f32, 1f32, tokens.shape(), &dev)?;
        let loss = (tokens - target)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        let vars: Vec<(String, Var)> = varmap
            .data()
            .lock()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        assert_eq!(
            vars.len(),
            3 * 6,
            "3 stages x (2 convs + 2 norms x (weight, bias))"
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
}
