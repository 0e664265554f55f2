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
    max_threads: usize,
}

impl DepthwiseConv {
    /// `weight_oihw`: `[C, 1, K, K]` as stored by PyTorch; `bias`: `[C]`.
    pub fn new(weight_oihw: &Tensor, bias: &Tensor, stride: usize, relu6: bool) -> Result<Self> {
        let (c, one, k, k2) = weight_oihw.dims4()?;
        if one != 1 || k != k2 || bias.dims() != [c] {
            bail!(
                "depthwise weight {:?} / bias {:?} do not describe a KxK depthwise conv",
                weight_oihw.dims(),
                bias.dims()
            );
        }
        let weight = weight_oihw
            .reshape((c, k * k))?
            .t()?
            .reshape((k, k, c))?
            .contiguous()?;
        Ok(Self {
            weight,
            bias: bias.contiguous()?,
            weight_oihw: weight_oihw.contiguous()?,
            kernel: k,
            stride,
            relu6,
            max_threads: 1,
        })
    }

    /// Lets the CPU path split large convs over up to `max_threads` cores (default 1: on our
    /// shared 2-core machines two threads were 2x slower, competing with gemm's own threads and
    /// other processes; see docs/BACKBONES.md).
    pub fn with_max_threads(mut self, max_threads: usize) -> Self {
        self.max_threads = max_threads.max(1);
        self
    }

    /// Forward through candle's grouped conv (the reference, and the path on GPUs).
    pub fn forward_grouped(&self, x: &Tensor) -> Result<Tensor> {
        let (_, h, w, c) = x.dims4()?;
        let (_, top, bottom) = same_padding(h, self.kernel, self.stride);
        let (_, left, right) = same_padding(w, self.kernel, self.stride);
        let nchw = x.permute((0, 3, 1, 2))?;
        let padded = nchw
            .pad_with_zeros(2, top, bottom)?
            .pad_with_zeros(3, left, right)?;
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
        let geom = Geometry {
            h,
            w,
            c,
            k,
            stride: self.stride,
            top,
            left,
            oh,
            ow,
            relu6: self.relu6,
        };
        let mut out = vec![0f32; b * oh * ow * c];
        // Output rows (batch x oh) may be split over cores when there is enough work.
        let rows = b * oh;
        let threads = if rows * ow * c * k * k >= PARALLEL_MIN_MACS {
            std::thread::available_parallelism()
                .map_or(1, |n| n.get())
                .min(rows)
                .min(self.max_threads)
        } else {
            1
        };
        let per = rows.div_ceil(threads.max(1));
        std::thread::scope(|scope| {
            let mut rest: &mut [f32] = &mut out;
            let mut first = 0;
            let mut handles = Vec::new();
            while first < rows {
                let n = per.min(rows - first);
                let (chunk, tail) = rest.split_at_mut(n * ow * c);
                rest = tail;
                let range = first..first + n;
                if first + n < rows {
                    handles.push(scope.spawn(move || geom.rows(x, wt, bias, range, chunk)));
                } else {
                    geom.rows(x, wt, bias, range, chunk);
                }
                first += n;
            }
            for handle in handles {
                // A panic in a worker is a bug in `rows`; surface it here.
                if let Err(e) = handle.join() {
                    std::panic::resume_unwind(e);
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, oh, ow, c))))
    }
}

/// Below this many multiply-adds one core does the whole depthwise conv (thread start-up would
/// cost more than it saves).
const PARALLEL_MIN_MACS: usize = 1 << 18;

#[derive(Debug, Clone, Copy)]
struct Geometry {
    h: usize,
    w: usize,
    c: usize,
    k: usize,
    stride: usize,
    top: usize,
    left: usize,
    oh: usize,
    ow: usize,
    relu6: bool,
}

impl Geometry {
    /// Computes output rows `rows` (indices over batch x oh) into `out` (those rows only).
    fn rows(
        &self,
        x: &[f32],
        wt: &[f32],
        bias: &[f32],
        rows: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        let Geometry {
            h,
            w,
            c,
            k,
            stride,
            top,
            left,
            oh,
            ow,
            relu6,
        } = *self;
        for (row, out_row) in rows.zip(out.chunks_exact_mut(ow * c)) {
            let (bi, oy) = (row / oh, row % oh);
            let x_b = &x[bi * h * w * c..(bi + 1) * h * w * c];
            for (ox, acc) in out_row.chunks_exact_mut(c).enumerate() {
                acc.copy_from_slice(bias);
                for ky in 0..k {
                    let Some(iy) = (oy * stride + ky).checked_sub(top) else {
                        continue;
                    };
                    if iy >= h {
                        continue;
                    }
                    for kx in 0..k {
                        let Some(ix) = (ox * stride + kx).checked_sub(left) else {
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
                if relu6 {
                    for a in acc.iter_mut() {
                        *a = a.clamp(0.0, 6.0);
                    }
                }
            }
        }
    }
}

/// `x + bias` (bias over the last axis), optionally clamped to 0..6, in one pass: after a 1x1
/// conv as a matrix product this replaces candle's `broadcast_add` + `clamp` (three passes, two
/// of them over a broadcast scalar).
#[derive(Debug, Clone, Copy)]
pub struct BiasAct {
    pub relu6: bool,
}

impl BiasAct {
    /// Applies it; `x`: `[..., C]`, `bias`: `[C]`. Non-CPU devices use candle ops.
    pub fn forward(self, x: &Tensor, bias: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() {
            x.contiguous()?.apply_op2_no_bwd(&bias.contiguous()?, &self)
        } else {
            let y = x.broadcast_add(bias)?;
            if self.relu6 {
                y.clamp(0f32, 6f32)
            } else {
                Ok(y)
            }
        }
    }
}

impl candle_core::CustomOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "bias-relu6"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(bias)) = (s1, s2) else {
            bail!("bias-relu6: f32 only")
        };
        let (Some((x0, x1)), Some((b0, b1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            bail!("bias-relu6: inputs must be contiguous")
        };
        let (x, bias) = (&x[x0..x1], &bias[b0..b1]);
        let c = bias.len();
        if c == 0 || l1.shape().dims().last() != Some(&c) {
            bail!("bias-relu6: bias of {c} does not match {:?}", l1.shape());
        }
        let mut out = Vec::with_capacity(x.len());
        for row in x.chunks_exact(c) {
            if self.relu6 {
                out.extend(row.iter().zip(bias).map(|(v, b)| (v + b).clamp(0.0, 6.0)));
            } else {
                out.extend(row.iter().zip(bias).map(|(v, b)| v + b));
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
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
        // The last two are big enough to be split over threads.
        for (k, stride, h, w, c) in [
            (3, 1, 8, 8, 13),
            (3, 2, 8, 8, 13),
            (5, 2, 9, 7, 13),
            (5, 1, 6, 5, 13),
            (3, 1, 32, 32, 96),
            (5, 2, 33, 31, 40),
        ] {
            let x = Tensor::randn(0f32, 1f32, (2, h, w, c), &dev)?;
            let weight = Tensor::randn(0f32, 1f32, (c, 1, k, k), &dev)?;
            let bias = Tensor::randn(0f32, 1f32, c, &dev)?;
            for relu6 in [false, true] {
                let act = BiasAct { relu6 }.forward(&x, &bias)?;
                let want = x.broadcast_add(&bias)?;
                let want = if relu6 { want.clamp(0f32, 6f32)? } else { want };
                let diff = crate::max_abs_diff(&act, &want)?;
                assert!(diff < 1e-6, "bias-relu6: {diff}");
                let conv = DepthwiseConv::new(&weight, &bias, stride, relu6)?.with_max_threads(3);
                let fast = conv.forward(&x)?;
                let slow = conv.forward_grouped(&x)?;
                assert_eq!(fast.dims(), slow.dims());
                let diff = crate::max_abs_diff(&fast, &slow)?;
                assert!(diff < 1e-5, "k={k} s={stride} {h}x{w}: max diff {diff}");
            }
        }
        Ok(())
    }
}
