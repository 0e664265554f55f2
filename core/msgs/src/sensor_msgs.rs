//! `sensor_msgs`: joint states and camera data.

use serde::{Deserialize, Serialize};

use crate::std_msgs::{HEADER, Header};

/// `sensor_msgs/msg/JointState`: radians, rad/s and N m (or motor current on the UR driver).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}
crate::ros_message!(
    JointState,
    JOINT_STATE,
    "sensor_msgs/msg/JointState",
    [HEADER],
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
);

/// `sensor_msgs/msg/Image`: an uncompressed image, row-major, `step` bytes per row.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
crate::ros_message!(
    Image,
    IMAGE,
    "sensor_msgs/msg/Image",
    [HEADER],
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n"
);

/// Why an [`Image`]'s fields disagree with each other.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ImageError {
    #[error("image encoding {0:?} is not supported (expected rgb8, bgr8, rgba8, bgra8, mono8)")]
    UnsupportedEncoding(String),
    #[error("image {width}x{height} {encoding}: its size overflows (a corrupt or crafted message)")]
    TooLarge {
        width: u32,
        height: u32,
        encoding: String,
    },
    #[error(
        "image {width}x{height} {encoding} needs step {expected_step} and {expected_len} bytes, got step {step} and {len} bytes"
    )]
    SizeMismatch {
        width: u32,
        height: u32,
        encoding: String,
        step: u32,
        len: usize,
        expected_step: u32,
        expected_len: usize,
    },
}

impl Image {
    /// An 8-bit RGB image; `data` must hold `width * height * 3` bytes.
    pub fn rgb8(header: Header, width: u32, height: u32, data: Vec<u8>) -> Self {
        Self {
            header,
            height,
            width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: width.saturating_mul(3),
            data,
        }
    }

    /// Bytes per pixel of a supported 8-bit encoding.
    pub fn bytes_per_pixel(encoding: &str) -> Option<u32> {
        match encoding {
            "rgb8" | "bgr8" => Some(3),
            "rgba8" | "bgra8" => Some(4),
            "mono8" => Some(1),
            _ => None,
        }
    }

    /// Checks that encoding, step and data length agree. Every size is external input (any
    /// bus peer, DDS participant or file can send one), so the arithmetic is checked: a size
    /// that overflows is an error, never a panic or a wrapped value.
    pub fn validate(&self) -> Result<(), ImageError> {
        let bpp = Self::bytes_per_pixel(&self.encoding)
            .ok_or_else(|| ImageError::UnsupportedEncoding(self.encoding.clone()))?;
        let too_large = || ImageError::TooLarge {
            width: self.width,
            height: self.height,
            encoding: self.encoding.clone(),
        };
        let expected_step = self.width.checked_mul(bpp).ok_or_else(too_large)?;
        let expected_len = usize::try_from(expected_step)
            .ok()
            .zip(usize::try_from(self.height).ok())
            .and_then(|(step, rows)| step.checked_mul(rows))
            .ok_or_else(too_large)?;
        if self.step != expected_step || self.data.len() != expected_len {
            return Err(ImageError::SizeMismatch {
                width: self.width,
                height: self.height,
                encoding: self.encoding.clone(),
                step: self.step,
                len: self.data.len(),
                expected_step,
                expected_len,
            });
        }
        Ok(())
    }
}

/// `sensor_msgs/msg/CompressedImage`: `format` is `jpeg` or `png`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
crate::ros_message!(
    CompressedImage,
    COMPRESSED_IMAGE,
    "sensor_msgs/msg/CompressedImage",
    [HEADER],
    "std_msgs/Header header\nstring format\nuint8[] data\n"
);

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}
crate::ros_message!(
    RegionOfInterest,
    REGION_OF_INTEREST,
    "sensor_msgs/msg/RegionOfInterest",
    [],
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
);

/// `sensor_msgs/msg/CameraInfo`: intrinsics `k` (row-major 3x3), rectification `r`, projection `p`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}
crate::ros_message!(
    CameraInfo,
    CAMERA_INFO,
    "sensor_msgs/msg/CameraInfo",
    [HEADER, REGION_OF_INTEREST],
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n"
);

impl CameraInfo {
    /// A distortion-free pinhole camera with vertical field of view `fovy_rad`, as MuJoCo renders.
    pub fn pinhole(header: Header, width: u32, height: u32, fovy_rad: f64) -> Self {
        let fy = f64::from(height) / 2.0 / (fovy_rad / 2.0).tan();
        let fx = fy;
        let cx = f64::from(width) / 2.0;
        let cy = f64::from(height) / 2.0;
        Self {
            header,
            height,
            width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }
}
