//! Where the policy looked: the task-aware encoder's attention (`fiveshot_msgs/Attention`, a
//! rollout's `/policy/attention` or `--skills` labels of a demonstration) as a heat overlay on
//! each camera image, and each query's grid as a tensor.

use std::collections::BTreeMap;

use fiveshot_msgs::fiveshot_msgs::Attention;
use image::ImageEncoder;
use rerun::RecordingStream;

use crate::paths;

/// The overlays are drawn above the camera image (Rerun draws images at -10).
const OVERLAY_DRAW_ORDER: f32 = 0.0;

/// Camera `camera`'s overlay at `width x height`, RGBA: the mean of the queries' weights over
/// its tokens, scaled so its largest weight is the most opaque, interpolated bilinearly between
/// token centres (token `(r, c)` covers that cell of the image). `None` for an inconsistent
/// message or an empty camera.
pub fn overlay(a: &Attention, camera: usize, width: u32, height: u32) -> Option<Vec<u8>> {
    if !a.is_consistent() || a.queries == 0 || camera >= a.cameras.len() {
        return None;
    }
    let (rows, cols) = (a.rows as usize, a.cols as usize);
    let mut mean = vec![0.0f32; rows * cols];
    for q in 0..a.queries as usize {
        for (m, w) in mean.iter_mut().zip(a.grid(camera, q)?) {
            *m += w / a.queries as f32;
        }
    }
    let peak = mean.iter().copied().fold(0.0f32, f32::max);
    if !(peak > 0.0 && peak.is_finite()) || width == 0 || height == 0 {
        return None;
    }
    let at = |r: usize, c: usize| mean[r * cols + c] / peak;
    let mut out = Vec::with_capacity(width as usize * height as usize * 4);
    for y in 0..height {
        // The pixel's position in token units, 0 at the first token's centre.
        let fy = ((f64::from(y) + 0.5) / f64::from(height) * rows as f64 - 0.5)
            .clamp(0.0, (rows - 1) as f64);
        let (r0, ty) = (fy.floor() as usize, fy.fract() as f32);
        let r1 = (r0 + 1).min(rows - 1);
        for x in 0..width {
            let fx = ((f64::from(x) + 0.5) / f64::from(width) * cols as f64 - 0.5)
                .clamp(0.0, (cols - 1) as f64);
            let (c0, tx) = (fx.floor() as usize, fx.fract() as f32);
            let c1 = (c0 + 1).min(cols - 1);
            let top = at(r0, c0) + (at(r0, c1) - at(r0, c0)) * tx;
            let bottom = at(r1, c0) + (at(r1, c1) - at(r1, c0)) * tx;
            let v = (top + (bottom - top) * ty).clamp(0.0, 1.0);
            // Yellow where it looked most, red and fading where it looked less.
            out.extend_from_slice(&[255, (60.0 + 195.0 * v) as u8, 0, (200.0 * v) as u8]);
        }
    }
    Some(out)
}

/// Logs `a`: per camera with a known image size (`sizes`), the overlay at
/// [`paths::attention_overlay`] (PNG, above the image) and the queries' grids as a tensor
/// `[queries, rows, cols]` at [`paths::attention_grid`]. Returns the overlays logged.
pub fn log_attention(
    rec: &RecordingStream,
    a: &Attention,
    sizes: &BTreeMap<String, (u32, u32)>,
) -> rerun::RecordingStreamResult<u64> {
    if !a.is_consistent() {
        tracing::warn!(
            "attention: {} weights for {} cameras x {} queries x {}x{} tokens; not shown",
            a.weights.len(),
            a.cameras.len(),
            a.queries,
            a.rows,
            a.cols
        );
        return Ok(0);
    }
    let mut logged = 0;
    let cells = a.rows as usize * a.cols as usize;
    for (c, camera) in a.cameras.iter().enumerate() {
        let start = c * a.queries as usize * cells;
        let grid = a.weights[start..start + a.queries as usize * cells].to_vec();
        let data = rerun::datatypes::TensorData::new(
            vec![u64::from(a.queries), u64::from(a.rows), u64::from(a.cols)],
            rerun::datatypes::TensorBuffer::F32(grid.into()),
        );
        rec.log(paths::attention_grid(camera), &rerun::Tensor::new(data))?;
        let Some(&(width, height)) = sizes.get(camera) else {
            continue;
        };
        let Some(rgba) = overlay(a, c, width, height) else {
            continue;
        };
        let mut png = Vec::new();
        let encoder = image::codecs::png::PngEncoder::new_with_quality(
            &mut png,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Sub,
        );
        if let Err(e) = encoder.write_image(&rgba, width, height, image::ExtendedColorType::Rgba8) {
            tracing::warn!("attention overlay of {camera}: {e}");
            continue;
        }
        rec.log(
            paths::attention_overlay(camera),
            &rerun::EncodedImage::from_file_contents(png)
                .with_media_type(rerun::MediaType::PNG)
                .with_draw_order(OVERLAY_DRAW_ORDER),
        )?;
        logged += 1;
    }
    Ok(logged)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn attention(weights: Vec<f32>) -> Attention {
        Attention {
            cameras: vec!["front".into(), "wrist".into()],
            queries: 1,
            rows: 2,
            cols: 2,
            weights,
            ..Default::default()
        }
    }

    #[test]
    fn the_overlay_is_the_cameras_size_and_brightest_where_it_looked() {
        // Front: all weight on the bottom-right token; wrist: spread evenly.
        let a = attention(vec![0.0, 0.0, 0.0, 0.6, 0.1, 0.1, 0.1, 0.1]);
        let (w, h) = (40, 30);
        let px = overlay(&a, 0, w, h).unwrap();
        assert_eq!(px.len(), (w * h * 4) as usize);
        let alpha = |x: u32, y: u32| px[((y * w + x) * 4 + 3) as usize];
        assert_eq!(alpha(w - 1, h - 1), 200, "the bottom-right cell, fully");
        assert_eq!(alpha(0, 0), 0, "the top-left cell, not at all");
        assert!(alpha(w / 2, h / 2) > 0 && alpha(w / 2, h / 2) < 200);
        // An even map is even everywhere (scaled to its own peak).
        let even = overlay(&a, 1, w, h).unwrap();
        assert!(even.chunks_exact(4).all(|p| p[3] == 200));
        // Inconsistent sizes show nothing.
        assert!(overlay(&attention(vec![0.5; 3]), 0, w, h).is_none());
        assert!(overlay(&a, 2, w, h).is_none());
    }
}
