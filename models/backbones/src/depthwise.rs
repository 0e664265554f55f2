//! Depthwise convolution in NHWC layout, with the folded BatchNorm bias and ReLU6 fused in.
//!
//! candle's grouped `conv2d` splits the input into one convolution per group and concatenates
//! the results, so a depthwise conv over 1152 channels is 1152 tiny convolutions (measured in
//! docs/BACKBONES.md). Here one pass walks the output pixels and, for each kernel tap, adds
//! `input[pixel, :] * weight[tap, :]` over the contiguous channel axis, which the compiler
//! vectorises. Forward only: the backbone is frozen. On devices other than the CPU the same
//! result comes from candle's grouped conv.

use candle_core::{CpuStorage, CustomOp3, Layout, Module, Result, Shape, Tensor, bail};

/// TF "SAME" padding (as in the reference `Conv2dStaticSamePadding`): the output has
/// `ceil(input / stride)` pixels and the extra pad goes to the bottom/right.
pub fn same_padding(input: usize, kernel: usize, stride: usize) -> (usize, usize, usize) {
    let out = input.div_ceil(stride);
    let total = ((out - 1) * stride + kernel).saturating_sub(input);
    (out, total / 2, total - total / 2)
}

/// A depthwise KxK convolution with bias, optionally followed by ReLU6, on `[B, H, W, C]` input.
#[derive(Debug, Clone)]
pub struct DepthwiseConv {
    /// `[K, K, C]`, contiguous.
    weight: Tensor,
    /// `[C]`.
    bias: Tensor,
    /// candle layout `[C, 1, K, K]` of the same weights, for the non-CPU path.
    weight_oihw: Tensor,
    kernel: usize,
    stride: usize,
    relu6: bool,
}

impl DepthwiseConv {
    /// `weight_oihw`: `[C, 1, K, K]` as stored by PyTorch; `bias`: `[C]`.
    pub fn new(weight_oihw: Tensor, bias: Tensor, stride: usize, relu6: bool) -> Result<Self> {
        let (c, one, k, k2) = weight_oihw.dims4()?;
        if one != 1 || k != k2 || bias.dims() != [c] {
            bail!(
                "depthwise weight {:?} / bias {:?} do not describe a KxK depthwise conv",
                weight_oihw.dims(),
                bias.dims()
            );
        }
        let weight = weight_oihw.reshape((c, k * k))?.t()?.reshape((k, k, c))?.contiguous()?;
        Ok(Self {
            weight,
            bias: bias.contiguous()?,
            weight_oihw: weight_oihw.contiguous()?,
            kernel: k,
            stride,
            relu6,
        })
    }

    /// Forward through candle's grouped conv (the reference, and the path on GPUs).
    pub fn forward_grouped(&self, x: &Tensor) -> Result<Tensor> {
        let (_, h, w, c) = x.dims4()?;
        let (_, top, bottom) = same_padding(h, self.kernel, self.stride);
        let (_, left, right) = same_padding(w, self.kernel, self.stride);
        let nchw = x.permute((0, 3, 1, 2))?;
        let padded = nchw.pad_with_zeros(2, top, bottom)?.pad_with_zeros(3, left, right)?;
        let y = padded.conv2d(&self.weight_oihw, 0, self.stride, 1, c)?;
        let y = y.broadcast_add(&self.bias.reshape((1, c, 1, 1))?)?;
        let y = if self.relu6 { y.clamp(0f32, 6f32)? } else { y };
        y.permute((0, 2, 3, 1))?.contiguous()
    }
}

impl Module for DepthwiseConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() {
            let x = x.contiguous()?;
            x.apply_op3_no_bwd(&self.weight, &self.bias, self)
        } else {
            self.forward_grouped(x)
        }
    }
}

impl CustomOp3 for DepthwiseConv {
    fn name(&self) -> &'static str {
        "depthwise-conv-nhwc"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, h, w, c) = l1.shape().dims4()?;
        let k = self.kernel;
        let (x, w_all, bias) = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(wt), CpuStorage::F32(bi)) => (x, wt, bi),
            _ => bail!("depthwise conv: f32 only"),
        };
        let (Some((x0, x1)), Some((w0, w1)), Some((b0, b1))) = (
            l1.contiguous_offsets(),
            l2.contiguous_offsets(),
            l3.contiguous_offsets(),
        ) else {
            bail!("depthwise conv: inputs must be contiguous")
        };
        let x = &x[x0..x1];
        let wt = &w_all[w0..w1];
        let bias = &bias[b0..b1];
        if wt.len() != k * k * c || bias.len() != c {
            bail!("depthwise conv: weight/bias do not match {c} channels");
        }
        let (oh, top, _) = same_padding(h, k, self.stride);
        let (ow, left, _) = same_padding(w, k, self.stride);
        let mut out = vec![0f32; b * oh * ow * c];
        for (bi, out_b) in out.chunks_exact_mut(oh * ow * c).enumerate() {
            let x_b = &x[bi * h * w * c..(bi + 1) * h * w * c];
            for oy in 0..oh {
                for ox in 0..ow {
                    let acc = &mut out_b[(oy * ow + ox) * c..(oy * ow + ox + 1) * c];
                    acc.copy_from_slice(bias);
                    for ky in 0..k {
                        let Some(iy) = (oy * self.stride + ky).checked_sub(top) else {
                            continue;
                        };
                        if iy >= h {
                            continue;
                        }
                        for kx in 0..k {
                            let Some(ix) = (ox * self.stride + kx).checked_sub(left) else {
                                continue;
                            };
                            if ix >= w {
                                continue;
                            }
                            let xs = &x_b[(iy * w + ix) * c..(iy * w + ix + 1) * c];
                            let ws = &wt[(ky * k + kx) * c..(ky * k + kx + 1) * c];
                            for ((a, xv), wv) in acc.iter_mut().zip(xs).zip(ws) {
                                *a += xv * wv;
                            }
                        }
                    }
                    if self.relu6 {
                        for a in acc.iter_mut() {
                            *a = a.clamp(0.0, 6.0);
                        }
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, oh, ow, c))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn same_padding_matches_the_tf_rule() {
        assert_eq!(same_padding(224, 3, 2), (112, 0, 1));
        assert_eq!(same_padding(56, 5, 2), (28, 1, 2));
        assert_eq!(same_padding(14, 5, 1), (14, 2, 2));
        assert_eq!(same_padding(7, 3, 2), (4, 1, 1));
    }

    #[test]
    fn fused_cpu_path_equals_candle_grouped_conv() -> Result<()> {
        let dev = Device::Cpu;
        for (k, stride, h, w) in [(3, 1, 8, 8), (3, 2, 8, 8), (5, 2, 9, 7), (5, 1, 6, 5)] {
            let c = 13;
            let x = Tensor::randn(0f32, 1f32, (2, h, w, c), &dev)?;
            let weight = Tensor::randn(0f32, 1f32, (c, 1, k, k), &dev)?;
            let bias = Tensor::randn(0f32, 1f32, c, &dev)?;
            for relu6 in [false, true] {
                let conv = DepthwiseConv::new(weight.clone(), bias.clone(), stride, relu6)?;
                let fast = conv.forward(&x)?;
                let slow = conv.forward_grouped(&x)?;
                assert_eq!(fast.dims(), slow.dims());
                let diff = (fast - slow)?.abs()?.max_all()?.to_scalar::<f32>()?;
                assert!(diff < 1e-5, "k={k} s={stride} {h}x{w}: max diff {diff}");
            }
        }
        Ok(())
    }
}
