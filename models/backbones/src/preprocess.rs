//! Camera frames (RGB u8, any size) to backbone input tensors `[B, 3, S, S]` in 0..1.
//!
//! Resampling is PIL's / PyTorch's antialiased bilinear filter (`F.interpolate(...,
//! mode="bilinear", antialias=True)`): a triangle filter widened by the scale factor when
//! shrinking, so a 640x480 frame shrunk to 128 px averages every source pixel instead of
//! sampling a few. Normalisation is not done here: each backbone applies the one its weights
//! expect inside `encode` (EfficientNet-Lite: `(255 x - 127) / 128`, CLIP: its mean/std).

use candle_core::{Device, Result, Tensor, bail};
use serde::{Deserialize, Serialize};

/// How a non-square frame becomes a square input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fit {
    /// Scale each axis independently: the whole field of view is kept, objects are squashed.
    #[default]
    Stretch,
    /// Cut the largest centred square, then scale: no distortion, the sides are lost.
    CenterCrop,
}

/// One RGB frame, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, Copy)]
pub struct RgbFrame<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
}

/// Triangle-filter coefficients for resampling `in_len` samples to `out_len`: per output
/// sample, the first input index and the normalised weights (PIL's `precompute_coeffs`).
fn coefficients(in_len: usize, out_len: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = in_len as f64 / out_len as f64;
    let filterscale = scale.max(1.0);
    let support = filterscale; // bilinear support is 1.0
    (0..out_len)
        .map(|o| {
            let center = (o as f64 + 0.5) * scale;
            let lo = ((center - support + 0.5).floor().max(0.0)) as usize;
            let hi = ((center + support + 0.5).floor() as usize).min(in_len);
            let mut w: Vec<f64> = (lo..hi)
                .map(|i| {
                    let t = ((i as f64 - center + 0.5) / filterscale).abs();
                    (1.0 - t).max(0.0)
                })
                .collect();
            let sum: f64 = w.iter().sum();
            if sum > 0.0 {
                w.iter_mut().for_each(|v| *v /= sum);
            }
            (lo, w.into_iter().map(|v| v as f32).collect())
        })
        .collect()
}

/// Resizes one frame to `size x size` and returns CHW f32 in 0..1 (`3 * size * size` values).
pub fn resize_rgb8(frame: RgbFrame<'_>, size: usize, fit: Fit) -> Result<Vec<f32>> {
    let RgbFrame {
        data,
        width,
        height,
    } = frame;
    if width == 0 || height == 0 || size == 0 {
        bail!("cannot resize a {width}x{height} frame to {size} px");
    }
    if data.len() != width * height * 3 {
        bail!(
            "RGB frame of {width}x{height} needs {} bytes, got {}",
            width * height * 3,
            data.len()
        );
    }
    let (x0, y0, cw, ch) = match fit {
        Fit::Stretch => (0, 0, width, height),
        Fit::CenterCrop => {
            let s = width.min(height);
            ((width - s) / 2, (height - s) / 2, s, s)
        }
    };
    let cx = coefficients(cw, size);
    let cy = coefficients(ch, size);
    // Horizontal pass over the rows the crop uses: [ch][size][3].
    let mut tmp = vec![0f32; ch * size * 3];
    for y in 0..ch {
        let row = &data[((y0 + y) * width + x0) * 3..((y0 + y) * width + x0 + cw) * 3];
        for (ox, (lo, w)) in cx.iter().enumerate() {
            let mut acc = [0f32; 3];
            for (i, wv) in w.iter().enumerate() {
                let px = &row[(lo + i) * 3..(lo + i) * 3 + 3];
                for c in 0..3 {
                    acc[c] += f32::from(px[c]) * wv;
                }
            }
            tmp[(y * size + ox) * 3..(y * size + ox) * 3 + 3].copy_from_slice(&acc);
        }
    }
    // Vertical pass into CHW, scaled to 0..1.
    let mut out = vec![0f32; 3 * size * size];
    for (oy, (lo, w)) in cy.iter().enumerate() {
        for ox in 0..size {
            let mut acc = [0f32; 3];
            for (i, wv) in w.iter().enumerate() {
                let px = &tmp[((lo + i) * size + ox) * 3..((lo + i) * size + ox) * 3 + 3];
                for c in 0..3 {
                    acc[c] += px[c] * wv;
                }
            }
            for c in 0..3 {
                // PIL rounds to u8 here; we keep the float, clamped like the u8 would be.
                out[(c * size + oy) * size + ox] = (acc[c] / 255.0).clamp(0.0, 1.0);
            }
        }
    }
    Ok(out)
}

/// Resizes a batch of frames (each of any size) into one `[B, 3, size, size]` f32 tensor in
/// 0..1, ready for [`crate::VisionBackbone::encode`].
pub fn frames_to_tensor(
    frames: &[RgbFrame<'_>],
    size: usize,
    fit: Fit,
    device: &Device,
) -> Result<Tensor> {
    let mut all = Vec::with_capacity(frames.len() * 3 * size * size);
    for f in frames {
        all.extend(resize_rgb8(*f, size, fit)?);
    }
    Tensor::from_vec(all, (frames.len(), 3, size, size), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_size_keeps_pixels() -> Result<()> {
        let data: Vec<u8> = (0..4 * 3 * 3).map(|v| (v * 7 % 256) as u8).collect();
        let out = resize_rgb8(
            RgbFrame {
                data: &data,
                width: 4,
                height: 3,
            },
            3,
            Fit::CenterCrop,
        )?;
        // Center crop of a 4x3 frame starts at x = 0 (width - 3) / 2 = 0.
        for y in 0..3 {
            for x in 0..3 {
                for c in 0..3 {
                    let want = f32::from(data[(y * 4 + x) * 3 + c]) / 255.0;
                    let got = out[(c * 3 + y) * 3 + x];
                    assert!((want - got).abs() < 1e-6, "({x},{y},{c}): {want} vs {got}");
                }
            }
        }
        Ok(())
    }

    #[test]
    fn shrinking_uses_the_widened_triangle_filter() -> Result<()> {
        // 4x4 -> 2x2: the triangle widened to 2 px weights source pixels 0, 1, 2 by 3:3:1 for
        // output pixel 0 (pixel -1 would be the fourth tap; it is outside, and the rest renormalise).
        let mut data = vec![0u8; 4 * 4 * 3];
        for y in 0..4 {
            for x in 0..4 {
                data[(y * 4 + x) * 3] = if x < 2 { 0 } else { 255 };
            }
        }
        let out = resize_rgb8(
            RgbFrame {
                data: &data,
                width: 4,
                height: 4,
            },
            2,
            Fit::Stretch,
        )?;
        assert!((out[0] - 1.0 / 7.0).abs() < 1e-6, "{}", out[0]);
        assert!((out[1] - 6.0 / 7.0).abs() < 1e-6, "{}", out[1]);
        Ok(())
    }

    #[test]
    fn constant_frames_stay_constant_for_any_aspect() -> Result<()> {
        let data = vec![200u8; 640 * 480 * 3];
        let dev = Device::Cpu;
        for fit in [Fit::Stretch, Fit::CenterCrop] {
            let f = RgbFrame {
                data: &data,
                width: 640,
                height: 480,
            };
            let t = frames_to_tensor(&[f, f], 128, fit, &dev)?;
            assert_eq!(t.dims(), &[2, 3, 128, 128]);
            let (lo, hi) = (
                t.min_all()?.to_scalar::<f32>()?,
                t.max_all()?.to_scalar::<f32>()?,
            );
            assert!((lo - 200.0 / 255.0).abs() < 1e-5 && (hi - 200.0 / 255.0).abs() < 1e-5);
        }
        Ok(())
    }

    #[test]
    fn wrong_buffer_length_is_an_error() {
        let data = vec![0u8; 10];
        assert!(
            resize_rgb8(
                RgbFrame {
                    data: &data,
                    width: 4,
                    height: 4
                },
                2,
                Fit::Stretch
            )
            .is_err()
        );
    }
}
