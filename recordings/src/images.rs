//! Camera frames: stored raw (`sensor_msgs/Image`) or compressed (`sensor_msgs/CompressedImage`,
//! JPEG or PNG), and decoded back to RGB for training.
//!
//! The trade-off (docs/RECORDING.md has measured numbers): raw costs no CPU and is exact but is
//! ~55 MB/s for two 640x480 cameras at 30 Hz; JPEG is lossy and ~10x smaller; PNG is exact and
//! ~2x smaller but the slowest to encode.

use std::fmt;
use std::str::FromStr;

use fiveshot_msgs::sensor_msgs::{CompressedImage, Image};
use image::{ImageEncoder, RgbImage};

/// How a camera's frames are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum ImageFormat {
    /// `sensor_msgs/Image` as published: exact, no CPU, largest.
    Raw,
    /// `sensor_msgs/CompressedImage` with format `jpeg`: lossy, small, fast to encode.
    Jpeg,
    /// `sensor_msgs/CompressedImage` with format `png`: exact, slow to encode.
    Png,
}

impl ImageFormat {
    pub fn name(self) -> &'static str {
        match self {
            ImageFormat::Raw => "raw",
            ImageFormat::Jpeg => "jpeg",
            ImageFormat::Png => "png",
        }
    }
}

impl fmt::Display for ImageFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ImageFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "raw" => Ok(ImageFormat::Raw),
            "jpeg" => Ok(ImageFormat::Jpeg),
            "png" => Ok(ImageFormat::Png),
            other => Err(format!("unknown image format {other:?} (raw, jpeg or png)")),
        }
    }
}

/// Converts `img` (rgb8, bgr8, rgba8, bgra8 or mono8) to packed RGB.
pub fn to_rgb(img: &Image) -> Result<RgbImage, String> {
    img.validate().map_err(|e| e.to_string())?;
    let (w, h) = (img.width, img.height);
    let px = w as usize * h as usize;
    let data = &img.data;
    let rgb: Vec<u8> = match img.encoding.as_str() {
        "rgb8" => data.clone(),
        "bgr8" => data
            .chunks_exact(3)
            .flat_map(|p| [p[2], p[1], p[0]])
            .collect(),
        "rgba8" => data
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        "bgra8" => data
            .chunks_exact(4)
            .flat_map(|p| [p[2], p[1], p[0]])
            .collect(),
        "mono8" => data.iter().flat_map(|&v| [v, v, v]).collect(),
        other => return Err(format!("unsupported encoding {other}")),
    };
    debug_assert_eq!(rgb.len(), px * 3);
    RgbImage::from_raw(w, h, rgb).ok_or_else(|| "image buffer size mismatch".to_owned())
}

/// Compresses a raw frame; the header (capture stamp, frame) is kept.
pub fn compress(
    img: &Image,
    format: ImageFormat,
    jpeg_quality: u8,
) -> Result<CompressedImage, String> {
    let mut out = Vec::with_capacity(img.data.len() / 4);
    let mono = img.encoding == "mono8";
    let (bytes, color): (std::borrow::Cow<'_, [u8]>, image::ExtendedColorType) = if mono {
        img.validate().map_err(|e| e.to_string())?;
        (img.data.as_slice().into(), image::ExtendedColorType::L8)
    } else if img.encoding == "rgb8" {
        img.validate().map_err(|e| e.to_string())?;
        (img.data.as_slice().into(), image::ExtendedColorType::Rgb8)
    } else {
        (
            to_rgb(img)?.into_raw().into(),
            image::ExtendedColorType::Rgb8,
        )
    };
    let name = match format {
        ImageFormat::Raw => return Err("raw is not a compressed format".into()),
        ImageFormat::Jpeg => {
            let (w, h) = (
                u16::try_from(img.width).map_err(|_| "JPEG: image wider than 65535")?,
                u16::try_from(img.height).map_err(|_| "JPEG: image taller than 65535")?,
            );
            let kind = if mono {
                jpeg_encoder::ColorType::Luma
            } else {
                jpeg_encoder::ColorType::Rgb
            };
            jpeg_encoder::Encoder::new(&mut out, jpeg_quality.clamp(1, 100))
                .encode(&bytes, w, h, kind)
                .map_err(|e| format!("JPEG encoding failed: {e}"))?;
            "jpeg"
        }
        ImageFormat::Png => {
            image::codecs::png::PngEncoder::new_with_quality(
                &mut out,
                image::codecs::png::CompressionType::Fast,
                image::codecs::png::FilterType::Sub,
            )
            .write_image(&bytes, img.width, img.height, color)
            .map_err(|e| format!("PNG encoding failed: {e}"))?;
            "png"
        }
    };
    Ok(CompressedImage {
        header: img.header.clone(),
        format: name.into(),
        data: out,
    })
}

/// Decodes a compressed frame (JPEG or PNG, by content) to RGB.
pub fn decompress(img: &CompressedImage) -> Result<RgbImage, String> {
    let format = image::guess_format(&img.data)
        .map_err(|e| format!("compressed frame ({:?}): {e}", img.format))?;
    image::load_from_memory_with_format(&img.data, format)
        .map(|d| d.to_rgb8())
        .map_err(|e| format!("decoding {:?} frame: {e}", img.format))
}

/// Resizes to `width` x `height` (triangle filter: cheap and alias-free enough for 128 px inputs).
pub fn resize(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    if img.width() == width && img.height() == height {
        return img.clone();
    }
    image::imageops::resize(img, width, height, image::imageops::FilterType::Triangle)
}

#[cfg(test)]
mod tests {
    use super::*;
    use fiveshot_msgs::std_msgs::Header;

    fn gradient(w: u32, h: u32) -> Image {
        let data = (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [(x * 4) as u8, (y * 4) as u8, ((x + y) * 2) as u8]
            })
            .collect();
        Image::rgb8(Header::new(7, "front_camera"), w, h, data)
    }

    #[test]
    fn png_is_exact_and_jpeg_is_close() {
        let img = gradient(64, 48);
        let png = compress(&img, ImageFormat::Png, 90).unwrap();
        assert_eq!(png.format, "png");
        assert_eq!(png.header, img.header);
        assert_eq!(decompress(&png).unwrap().into_raw(), img.data);

        let jpeg = compress(&img, ImageFormat::Jpeg, 90).unwrap();
        assert_eq!(jpeg.format, "jpeg");
        let back = decompress(&jpeg).unwrap().into_raw();
        let mean_err = back
            .iter()
            .zip(&img.data)
            .map(|(a, b)| f64::from(a.abs_diff(*b)))
            .sum::<f64>()
            / back.len() as f64;
        assert!(mean_err < 4.0, "mean abs error {mean_err}");
    }

    #[test]
    fn bgr_is_swapped_and_bad_sizes_are_refused() {
        let mut img = gradient(4, 2);
        img.encoding = "bgr8".into();
        let rgb = to_rgb(&img).unwrap();
        assert_eq!(
            rgb.get_pixel(1, 0).0,
            [img.data[5], img.data[4], img.data[3]]
        );
        img.data.pop();
        assert!(compress(&img, ImageFormat::Jpeg, 90).is_err());
        let garbage = CompressedImage {
            format: "jpeg".into(),
            data: vec![1, 2, 3],
            ..Default::default()
        };
        assert!(decompress(&garbage).is_err());
    }
}
