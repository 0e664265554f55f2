//! Recorder benchmark: write throughput and size of raw vs JPEG vs PNG camera frames, the time to
//! save an episode, and a sustained run of a real `fiveshot record` process fed 2 x 640x480 rgb8
//! @ 30 Hz + joint states @ 500 Hz over zenoh: dropped messages, recorder CPU share, MB/min.
//! Frames are rendered by the simulator (front and wrist cameras, arm moving), so compression
//! sees realistic content. Writes its section of docs/BENCHMARKS.md.
//!
//! `cargo bench --profile dev --workspace --bench recorder` (60 s sustained runs; without
//! `--bench`, as `cargo test --all-targets` runs it, a short smoke that writes nothing)

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench binary: failures should be loud

use std::collections::BTreeMap;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use fiveshot_bus::{BusArgs, Camera, topics};
use fiveshot_integration::{free_port, report};
use fiveshot_motion::Command as MotionCommand;
use fiveshot_msgs::fiveshot_msgs::EpisodeEvent;
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{EpisodeFile, EpisodeMeta, EpisodeWriter, Label, WriterOptions};
use fiveshot_robot::HOME_JOINTS;
use fiveshot_sim::{Sim, SimConfig};

const W: u32 = 640;
const H: u32 = 480;

/// `n` frames per camera from the simulator with the arm sweeping.
fn sim_frames(n: usize) -> Result<[Vec<Image>; 2]> {
    let mut sim = Sim::new(SimConfig {
        image_width: W,
        image_height: H,
        ..SimConfig::default()
    })?;
    let mut out = [Vec::new(), Vec::new()];
    for i in 0..n {
        let mut q = HOME_JOINTS;
        q[0] += 0.6 * (i as f64 * 0.3).sin();
        q[1] += 0.2 * (i as f64 * 0.2).cos();
        let _ = sim.set_target(MotionCommand::Joints(q), None);
        for _ in 0..4 {
            sim.step_cycle()?;
        }
        for (k, camera) in Camera::ALL.into_iter().enumerate() {
            let f = sim.render(camera, sim.time_s())?;
            out[k].push(Image::rgb8(
                Header::at_secs(f.stamp_s, format!("{camera}_camera")),
                f.width,
                f.height,
                f.rgb,
            ));
        }
    }
    Ok(out)
}

/// The same frames with +-4 levels of per-pixel noise, as a real sensor adds: rendered frames
/// have flat shading that no camera produces, and compress far better than camera images.
fn with_sensor_noise(frames: &[Vec<Image>; 2]) -> [Vec<Image>; 2] {
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    frames.clone().map(|cam| {
        cam.into_iter()
            .map(|mut img| {
                for v in &mut img.data {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    *v = v.saturating_add_signed((x % 9) as i8 - 4);
                }
                img
            })
            .collect()
    })
}

fn joint_state(stamp_ns: i64) -> JointState {
    JointState {
        header: Header::new(stamp_ns, "base_link"),
        name: fiveshot_robot::JOINT_NAMES
            .iter()
            .map(|s| (*s).to_owned())
            .collect(),
        position: vec![stamp_ns as f64 * 1e-9; 6],
        velocity: vec![0.1; 6],
        effort: vec![0.0; 6],
    }
}

struct WriteRow {
    content: &'static str,
    format: ImageFormat,
    frames_per_s: f64,
    mb_per_min: f64,
    save_ms: f64,
}

/// One thread compresses and writes `pairs` frame pairs (+ 500 Hz joint states).
fn write_throughput(
    content: &'static str,
    frames: &[Vec<Image>; 2],
    format: ImageFormat,
    pairs: usize,
) -> Result<WriteRow> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("bench_0000.mcap");
    let meta = EpisodeMeta {
        task_id: "bench".into(),
        image_formats: BTreeMap::from([
            ("front".into(), format.name().into()),
            ("wrist".into(), format.name().into()),
        ]),
        ..EpisodeMeta::default()
    };
    let mut w = EpisodeWriter::create(&path, meta, &[], WriterOptions::default())?;
    let compressed = format != ImageFormat::Raw;
    let t0 = Instant::now();
    for i in 0..pairs {
        let stamp = i as i64 * 33_333_333;
        for (k, camera) in Camera::ALL.into_iter().enumerate() {
            let img = &frames[k][i % frames[k].len()];
            let topic = fiveshot_recordings::camera_topic(camera.name(), compressed);
            if compressed {
                let c = images::compress(img, format, 90).map_err(anyhow::Error::msg)?;
                w.write(&topic, stamp, Some(stamp), &c)?;
            } else {
                w.write(&topic, stamp, Some(stamp), img)?;
            }
        }
        for j in 0..17 {
            let s = stamp + j * 2_000_000;
            w.write("/joint_states", s, Some(s), &joint_state(s))?;
        }
    }
    let write_s = t0.elapsed().as_secs_f64();
    let done = w.finish(Label::Success, "", pairs as i64 * 33_333_333, &[])?;
    let seconds = pairs as f64 / 30.0;
    Ok(WriteRow {
        content,
        format,
        frames_per_s: (2 * pairs) as f64 / write_s,
        mb_per_min: done.bytes as f64 / 1e6 / seconds * 60.0,
        save_ms: done.save_time.as_secs_f64() * 1e3,
    })
}

struct SustainedRow {
    format: ImageFormat,
    seconds: f64,
    published: (u64, u64),
    recorded: (u64, u64),
    cpu_share: f64,
    mb_per_min: f64,
    save_ms: f64,
}

/// utime + stime of `pid`, seconds.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit_once(')').map_or("", |(_, a)| a);
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = fields.get(11..13).map_or(0.0, |f| {
        f.iter().filter_map(|v| v.parse::<f64>().ok()).sum()
    });
    ticks / 100.0 // USER_HZ is 100 on Linux
}

async fn sustained(
    frames: &[Vec<Image>; 2],
    format: ImageFormat,
    seconds: f64,
) -> Result<SustainedRow> {
    let dir = tempfile::tempdir()?;
    let port = free_port();
    let bus = BusArgs::loopback("bench_rec", Some(port), &[])
        .open()
        .await?;
    let mut child = Command::new(env!("CARGO_BIN_EXE_fiveshot"))
        .args([
            "record",
            "--robot",
            "bench_rec",
            "--no-keys",
            "--task",
            "bench",
        ])
        .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
        .args(["--out", dir.path().to_str().context("temp path")?])
        .args([
            "--front-format",
            format.name(),
            "--wrist-format",
            format.name(),
        ])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()?;
    let pid = child.id();
    let js_pub = bus.publisher(&topics::joint_states()).await?;
    let cams = [
        bus.publisher(&topics::image(Camera::Front)).await?,
        bus.publisher(&topics::image(Camera::Wrist)).await?,
    ];
    let events = bus.publisher(&topics::episode_events()).await?;
    for ok in [
        js_pub.wait_for_subscribers(Duration::from_secs(20)).await?,
        cams[0]
            .wait_for_subscribers(Duration::from_secs(20))
            .await?,
        cams[1]
            .wait_for_subscribers(Duration::from_secs(20))
            .await?,
        events.wait_for_subscribers(Duration::from_secs(20)).await?,
    ] {
        anyhow::ensure!(ok, "fiveshot record did not subscribe");
    }
    let event = |kind| EpisodeEvent {
        kind,
        task_id: "bench".into(),
        ..EpisodeEvent::default()
    };
    events.put(&event(EpisodeEvent::START)).await?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let cpu0 = cpu_s(pid);
    let t0 = Instant::now();
    let mut interval = tokio::time::interval(Duration::from_millis(2));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let ticks = (seconds * 500.0) as i64;
    let (mut js, mut fr) = (0u64, 0u64);
    for tick in 0..ticks {
        interval.tick().await;
        let stamp = tick * 2_000_000;
        js_pub.put(&joint_state(stamp)).await?;
        js += 1;
        // 30 Hz: a frame pair whenever the 33.3 ms grid is crossed.
        if (tick * 2 * 30) / 1000 != ((tick - 1) * 2 * 30) / 1000 || tick == 0 {
            for (k, p) in cams.iter().enumerate() {
                let mut img = frames[k][fr as usize % frames[k].len()].clone();
                img.header = Header::new(stamp, img.header.frame_id.clone());
                p.put(&img).await?;
            }
            fr += 1;
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let cpu = cpu_s(pid) - cpu0;
    let cpu_wall = t0.elapsed().as_secs_f64();
    events.put(&event(EpisodeEvent::END_SUCCESS)).await?;
    let path = dir.path().join("bench_0000.mcap");
    let t_save = Instant::now();
    while !path.exists() && t_save.elapsed() < Duration::from_secs(30) {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // From sending END to the renamed file: what the operator waits between episodes.
    let save_ms = t_save.elapsed().as_secs_f64() * 1e3;
    events.put(&event(EpisodeEvent::QUIT)).await?;
    let _ = child.wait();
    let ep = EpisodeFile::open(&path)?;
    let count = |topic: &str| {
        ep.channels
            .iter()
            .find(|c| c.topic == topic)
            .and_then(|c| c.messages)
            .unwrap_or(0)
    };
    let compressed = format != ImageFormat::Raw;
    let front = count(&fiveshot_recordings::camera_topic("front", compressed));
    let wrist = count(&fiveshot_recordings::camera_topic("wrist", compressed));
    let bytes = std::fs::metadata(&path)?.len();
    bus.close().await?;
    Ok(SustainedRow {
        format,
        seconds: wall,
        published: (js, 2 * fr),
        recorded: (count("/joint_states"), front + wrist),
        cpu_share: cpu / cpu_wall,
        mb_per_min: bytes as f64 / 1e6 / wall * 60.0,
        save_ms,
    })
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    let full = std::env::args().any(|a| a == "--bench");
    let (n_frames, pairs, seconds) = if full { (30, 300, 60.0) } else { (2, 4, 1.0) };
    let frames = sim_frames(n_frames)?;

    let noisy = with_sensor_noise(&frames);
    let mut write_rows = Vec::new();
    for (content, f) in [("rendered", &frames), ("rendered + sensor noise", &noisy)] {
        for format in [ImageFormat::Raw, ImageFormat::Jpeg, ImageFormat::Png] {
            write_rows.push(write_throughput(content, f, format, pairs)?);
        }
    }
    let formats: &[ImageFormat] = if full {
        &[ImageFormat::Raw, ImageFormat::Jpeg]
    } else {
        &[ImageFormat::Jpeg]
    };
    let mut sustained_rows = Vec::new();
    for &format in formats {
        sustained_rows.push(sustained(&frames, format, seconds).await?);
    }

    let mut body = format!(
        "## Recorder: image formats, save time, sustained recording (issue 7)\n\n\
`cargo bench --profile dev --workspace --bench recorder` — {}; frames rendered by the simulator \
(640x480 rgb8, front and wrist cameras, arm moving), zstd level 1 chunks, fdatasync every 500 ms.\n\n\
Writer alone, one thread compressing and writing {pairs} frame pairs + 500 Hz joint states:\n\n\
| frames | format | camera frames/s written | MB per minute (2 x 30 Hz) | size vs raw | speed vs raw | save time |\n\
|---|---|---|---|---|---|---|\n",
        report::machine()
    );
    for r in &write_rows {
        let raw = write_rows
            .iter()
            .find(|x| x.content == r.content && x.format == ImageFormat::Raw)
            .context("raw row")?;
        body.push_str(&format!(
            "| {} | {} | {:.0} | {:.0} | {:.2}x | {:.2}x | {:.0} ms |\n",
            r.content,
            r.format,
            r.frames_per_s,
            r.mb_per_min,
            r.mb_per_min / raw.mb_per_min,
            r.frames_per_s / raw.frames_per_s,
            r.save_ms
        ));
    }
    body.push_str(&format!(
        "\nSustained: a `fiveshot record` process fed 2 x 640x480 rgb8 @ 30 Hz + joint states @ \
500 Hz over zenoh on loopback (publisher in the bench process) for {seconds:.0} s:\n\n\
| format | joint states sent / recorded | frames sent / recorded | dropped | recorder CPU (of one core) | MB per minute | save time |\n\
|---|---|---|---|---|---|---|\n"
    ));
    for r in &sustained_rows {
        let dropped = (r.published.0 + r.published.1).saturating_sub(r.recorded.0 + r.recorded.1);
        body.push_str(&format!(
            "| {} | {} / {} | {} / {} | {} | {:.0}% | {:.0} | {:.0} ms |\n",
            r.format,
            r.published.0,
            r.recorded.0,
            r.published.1,
            r.recorded.1,
            dropped,
            r.cpu_share * 100.0,
            r.mb_per_min,
            r.save_ms
        ));
        let _ = r.seconds;
    }
    println!("{body}");
    if full {
        // This crate's checkout (not fiveshot-integration's, which a shared target dir may have
        // built from another worktree).
        let doc = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/BENCHMARKS.md");
        report::write_section(&doc, "recorder", &body)?;
    }
    Ok(())
}
