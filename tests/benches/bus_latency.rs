//! Bus latency and throughput between two processes on loopback, with and without zenoh shared
//! memory, through fiveshot's own publishers, subscribers and CDR codec. Writes its section of
//! docs/BENCHMARKS.md.
//!
//! `cargo bench -p fiveshot-integration --bench bus_latency`
//!
//! The bench re-executes itself as the echo peer (`FIVESHOT_BENCH_ROLE=echo`): the peer decodes
//! every ping and publishes it back; the reported one-way latency is half the round trip.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use fiveshot_bus::{Bus, BusArgs, Publisher, Subscriber, Topic};
use fiveshot_integration::{free_port, report};
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::{Float64, Header};

fn small_ping() -> Topic<JointState> {
    Topic::custom("bench/ping_small", false)
}
fn small_pong() -> Topic<JointState> {
    Topic::custom("bench/pong_small", false)
}
fn image_ping() -> Topic<Image> {
    Topic::custom("bench/ping_image", true)
}
fn image_pong() -> Topic<Image> {
    Topic::custom("bench/pong_image", true)
}
fn flood() -> Topic<Image> {
    Topic::custom("bench/flood", true)
}
fn flood_count() -> Topic<Float64> {
    Topic::custom("bench/flood_count", false)
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Small,
    Image(u32, u32),
}

impl Kind {
    fn label(self) -> String {
        match self {
            Kind::Small => "~100 B JointState".into(),
            Kind::Image(w, h) => format!("{w}x{h} rgb8 Image"),
        }
    }
}

fn joint_state(seq: u64) -> JointState {
    JointState {
        header: Header::new(seq as i64, "b"),
        position: vec![seq as f64; 6],
        velocity: vec![0.0; 3],
        ..JointState::default()
    }
}

fn image(seq: u64, w: u32, h: u32) -> Image {
    Image::rgb8(
        Header::new(seq as i64, "cam"),
        w,
        h,
        (0..w * h * 3)
            .map(|i| ((seq + u64::from(i)) % 251) as u8)
            .collect(),
    )
}

async fn open(port: u16, listen: bool, shm: bool) -> Result<Bus> {
    let args = if listen {
        BusArgs::loopback("bench", Some(port), &[])
    } else {
        BusArgs::loopback("bench", None, &[port])
    };
    let mut config = args.zenoh_config_with(&args.listen, &args.connect)?;
    config
        .insert_json5("transport/shared_memory/enabled", &shm.to_string())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(Bus::from_session(session, "bench")?)
}

/// The echo peer: decodes each ping and publishes it back; counts flood frames.
async fn echo(port: u16, shm: bool) -> Result<()> {
    let bus = open(port, false, shm).await?;
    let small_in = bus.subscriber(&small_ping()).await?;
    let small_out = bus.publisher(&small_pong()).await?;
    let image_in = bus.subscriber(&image_ping()).await?;
    let image_out = bus.publisher(&image_pong()).await?;
    let flood_in = bus.subscriber(&flood()).await?;
    let count_out = bus.publisher(&flood_count()).await?;
    let small = tokio::spawn(async move {
        while let Some(r) = small_in.recv().await {
            small_out.put(&r.msg).await?;
        }
        anyhow::Ok(())
    });
    let images = tokio::spawn(async move {
        while let Some(r) = image_in.recv().await {
            image_out.put(&r.msg).await?;
        }
        anyhow::Ok(())
    });
    let mut n = 0u64;
    while let Some(r) = flood_in.recv().await {
        if r.msg.width == 0 {
            count_out.put(&Float64 { data: n as f64 }).await?;
            break;
        }
        n += 1;
    }
    small.abort();
    images.abort();
    Ok(())
}

struct Row {
    label: String,
    shm: bool,
    p50_us: f64,
    p99_us: f64,
}

async fn ping_pong<M: fiveshot_msgs::Message>(
    out: &Publisher<M>,
    back: &Subscriber<M>,
    make: impl Fn(u64) -> M,
    samples: usize,
) -> Result<Vec<f64>> {
    if !out.wait_for_subscribers(Duration::from_secs(20)).await? {
        bail!("echo peer did not subscribe to {} within 20 s", out.key());
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let warmup = 20;
    let mut one_way_us = Vec::with_capacity(samples);
    for seq in 0..(samples + warmup) as u64 {
        let msg = make(seq);
        let t0 = Instant::now();
        out.put(&msg).await?;
        tokio::time::timeout(Duration::from_secs(5), back.recv())
            .await
            .with_context(|| format!("no echo of {} #{seq} within 5 s", out.key()))?
            .context("session closed")?;
        if seq >= warmup as u64 {
            one_way_us.push(t0.elapsed().as_secs_f64() * 1e6 / 2.0);
        }
        // Control loops publish periodically, not back to back.
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    one_way_us.sort_by(f64::total_cmp);
    Ok(one_way_us)
}

async fn run_config(shm: bool, samples: usize) -> Result<(Vec<Row>, (f64, f64))> {
    let port = free_port();
    let bus = open(port, true, shm).await?;
    let exe = std::env::current_exe()?;
    let mut child = tokio::process::Command::new(exe)
        .env("FIVESHOT_BENCH_ROLE", "echo")
        .env("FIVESHOT_BENCH_PORT", port.to_string())
        .env("FIVESHOT_BENCH_SHM", shm.to_string())
        .kill_on_drop(true)
        .spawn()?;
    let small_out = bus.publisher(&small_ping()).await?;
    let small_back = bus.subscriber(&small_pong()).await?;
    let image_out = bus.publisher(&image_ping()).await?;
    let image_back = bus.subscriber(&image_pong()).await?;
    let mut rows = Vec::new();
    for kind in [Kind::Small, Kind::Image(128, 128), Kind::Image(640, 480)] {
        let lat = match kind {
            Kind::Small => ping_pong(&small_out, &small_back, joint_state, samples).await?,
            Kind::Image(w, h) => {
                ping_pong(&image_out, &image_back, |s| image(s, w, h), samples).await?
            }
        };
        rows.push(Row {
            label: kind.label(),
            shm,
            p50_us: report::percentile(&lat, 50.0),
            p99_us: report::percentile(&lat, 99.0),
        });
    }

    // Throughput: 640x480 frames back to back for 3 s, then an empty frame as the end marker.
    let flood_out = bus.publisher(&flood()).await?;
    let count_back = bus.subscriber(&flood_count()).await?;
    if !flood_out
        .wait_for_subscribers(Duration::from_secs(20))
        .await?
    {
        bail!("echo peer did not subscribe to the flood");
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let frame = image(1, 640, 480);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < 3.0 {
        flood_out.put(&frame).await?;
    }
    flood_out.put(&image(0, 0, 0)).await?;
    let count = tokio::time::timeout(Duration::from_secs(60), count_back.recv())
        .await
        .context("no frame count from the echo peer")?
        .context("session closed")?;
    let fps = count.msg.data / t0.elapsed().as_secs_f64();
    let _ = tokio::time::timeout(Duration::from_secs(5), child.wait()).await;
    bus.close().await?;
    Ok((rows, (fps, fps * frame.data.len() as f64 / 1e6)))
}

fn clean_shm_segments() {
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().ends_with(".zenoh") {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<()> {
    if std::env::var("FIVESHOT_BENCH_ROLE").as_deref() == Ok("echo") {
        let port: u16 = std::env::var("FIVESHOT_BENCH_PORT")?.parse()?;
        let shm = std::env::var("FIVESHOT_BENCH_SHM")? == "true";
        return echo(port, shm).await;
    }
    // `cargo bench` passes `--bench`; `cargo test --benches` runs a short smoke without it.
    let full = std::env::args().any(|a| a == "--bench");
    let samples = if full { 1000 } else { 30 };
    let mut table =
        String::from("| payload | transport | one-way p50 | one-way p99 |\n|---|---|---|---|\n");
    let mut tput = Vec::new();
    let mut p50 = Vec::new();
    // Shared memory first: in zenoh 1.10.2 a process whose first session had shared memory
    // disabled stalled on the second large echo (seen here, not investigated further).
    for shm in [true, false] {
        let (rows, tp) = run_config(shm, samples).await?;
        for r in rows {
            table.push_str(&format!(
                "| {} | {} | {:.0} us | {:.0} us |\n",
                r.label,
                if r.shm { "shared memory" } else { "TCP" },
                r.p50_us,
                r.p99_us
            ));
            p50.push(r.p50_us);
        }
        tput.push((shm, tp));
        clean_shm_segments();
    }
    if !full {
        println!("{table}");
        return Ok(());
    }
    let mut body = format!(
        "## Bus: latency and throughput on loopback (issue 2)\n\n\
         `cargo bench --profile dev -p fiveshot-integration --bench bus_latency` — {}; two processes,\n\
         zenoh 1.10.2, scouting off, fiveshot publishers (reliable, block on congestion) and CDR\n\
         encode/decode on both sides; {samples} pings per payload at 2 ms spacing, one-way = RTT / 2.\n\n{table}\n",
        report::machine()
    );
    body.push_str("| transport | 640x480 rgb8 frames/s back to back | MB/s |\n|---|---|---|\n");
    for (shm, (fps, mbs)) in &tput {
        let t = if *shm { "shared memory" } else { "TCP" };
        body.push_str(&format!("| {t} | {fps:.0} | {mbs:.0} |\n"));
    }
    body.push_str(&format!(
        "\nTCP / shared-memory p50 ratio: ~100 B {:.2}x, 128x128 {:.2}x, 640x480 {:.2}x (> 1: shared\n\
         memory faster). Shared memory stays enabled by default (`transport/shared_memory`, payloads\n\
         >= 3 KiB go through it automatically between processes on one host).\n",
        p50[3] / p50[0],
        p50[4] / p50[1],
        p50[5] / p50[2],
    ));
    report::write_section(&report::benchmarks_md(), "bus", &body)?;
    println!("{body}");
    if tput.iter().any(|(_, (fps, _))| *fps < 30.0) {
        bail!("640x480 image throughput below 30 frames/s");
    }
    Ok(())
}
