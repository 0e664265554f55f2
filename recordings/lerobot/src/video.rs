//! One MP4 per camera through the system's `ffmpeg` binary (Debian's package): raw RGB frames
//! go to its stdin, it encodes and muxes. No home-made muxer, no FFmpeg libraries linked.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use anyhow::{Context, bail};

/// The video codec of the exported MP4s.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Codec {
    /// AV1 through SVT-AV1, LeRobot's own default (`libsvtav1`, yuv420p, GOP 2, CRF 30).
    Av1,
    /// H.264 through x264 (yuv420p, GOP 2, CRF 23): decodes everywhere.
    H264,
}

impl Codec {
    /// The codec name LeRobot records in a video feature's `info` (`video.codec`).
    pub fn name(self) -> &'static str {
        match self {
            Codec::Av1 => "av1",
            Codec::H264 => "h264",
        }
    }

    /// ffmpeg's output options for this codec. GOP 2 (a key frame every other frame) as
    /// LeRobot encodes: random access to any frame costs at most one extra decode.
    fn args(self) -> &'static [&'static str] {
        match self {
            Codec::Av1 => &[
                "-c:v",
                "libsvtav1",
                "-pix_fmt",
                "yuv420p",
                "-g",
                "2",
                "-crf",
                "30",
                "-preset",
                "8",
            ],
            Codec::H264 => &[
                "-c:v", "libx264", "-pix_fmt", "yuv420p", "-g", "2", "-crf", "23", "-preset",
                "fast",
            ],
        }
    }
}

/// The ffmpeg binary: `$FIVESHOT_FFMPEG`, else `ffmpeg` on the `PATH`.
fn ffmpeg() -> PathBuf {
    std::env::var_os("FIVESHOT_FFMPEG").map_or_else(|| PathBuf::from("ffmpeg"), PathBuf::from)
}

/// An MP4 being written: frames of one fixed size, at a fixed rate.
#[derive(Debug)]
pub struct VideoWriter {
    path: PathBuf,
    width: u32,
    height: u32,
    frames: u64,
    child: Option<Child>,
    stdin: Option<ChildStdin>,
}

impl VideoWriter {
    /// Starts ffmpeg writing `path` (`width` x `height` RGB frames at `fps`).
    pub fn create(
        path: &Path,
        width: u32,
        height: u32,
        fps: f64,
        codec: Codec,
    ) -> anyhow::Result<Self> {
        if width == 0 || height == 0 || !width.is_multiple_of(2) || !height.is_multiple_of(2) {
            bail!(
                "{}: {width}x{height} frames: yuv420p video needs an even, non-zero width and height",
                path.display()
            );
        }
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let bin = ffmpeg();
        let mut child = Command::new(&bin)
            .args(["-hide_banner", "-loglevel", "error", "-nostdin", "-y"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{width}x{height}")])
            .args(["-framerate", &format!("{fps}")])
            .args(["-i", "pipe:0"])
            .args(codec.args())
            .args(["-movflags", "+faststart"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| {
                format!(
                    "starting {} for {} (install Debian's ffmpeg package, or set FIVESHOT_FFMPEG)",
                    bin.display(),
                    path.display()
                )
            })?;
        let stdin = child.stdin.take();
        Ok(Self {
            path: path.to_owned(),
            width,
            height,
            frames: 0,
            child: Some(child),
            stdin,
        })
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The frame size this video takes.
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Appends one frame (`width * height * 3` bytes, row-major RGB).
    pub fn push(&mut self, rgb: &[u8]) -> anyhow::Result<()> {
        let expected = self.width as usize * self.height as usize * 3;
        if rgb.len() != expected {
            bail!(
                "{}: a frame of {} bytes, the video takes {}x{} RGB ({expected} bytes)",
                self.path.display(),
                rgb.len(),
                self.width,
                self.height
            );
        }
        let Some(stdin) = self.stdin.as_mut() else {
            bail!("{}: the video is already finished", self.path.display());
        };
        if let Err(e) = stdin.write_all(rgb) {
            // ffmpeg exited: its own message says why.
            let why = self.stop_and_explain();
            bail!(
                "{}: writing frame {} to ffmpeg: {e}{why}",
                self.path.display(),
                self.frames
            );
        }
        self.frames += 1;
        Ok(())
    }

    /// Closes the input and waits for ffmpeg to write the file.
    pub fn finish(mut self) -> anyhow::Result<PathBuf> {
        drop(self.stdin.take());
        let Some(child) = self.child.take() else {
            bail!("{}: ffmpeg already stopped", self.path.display());
        };
        let out = child
            .wait_with_output()
            .with_context(|| format!("{}: waiting for ffmpeg", self.path.display()))?;
        if !out.status.success() {
            bail!(
                "{}: ffmpeg failed ({}): {}",
                self.path.display(),
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok(self.path.clone())
    }

    /// Stops ffmpeg after a failed write; its last words, if any.
    fn stop_and_explain(&mut self) -> String {
        drop(self.stdin.take());
        let Some(child) = self.child.take() else {
            return String::new();
        };
        match child.wait_with_output() {
            Ok(out) if !out.stderr.is_empty() => {
                format!(" (ffmpeg: {})", String::from_utf8_lossy(&out.stderr).trim())
            }
            _ => String::new(),
        }
    }
}

impl Drop for VideoWriter {
    /// An unfinished video (an error elsewhere) leaves no ffmpeg running.
    fn drop(&mut self) {
        drop(self.stdin.take());
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}
