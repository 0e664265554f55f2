//! Bus latency and throughput between two processes on loopback, with and without zenoh shared
//! memory, through fiveshot's own encode/decode. Writes its section of docs/BENCHMARKS.md.
//!
//! `cargo bench -p fiveshot-integration --bench bus_latency`
//!
//! The bench re-executes itself as the echo peer (`FIVESHOT_BENCH_ROLE=echo`): the peer decodes
//! every ping and publishes it back; the reported one-way latency is half the round trip.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use fiveshot_bus::{Bus, BusArgs};
use fiveshot_integration::{free_port, report};
use fiveshot_msgs::sensor_msgs::Image;
use fiveshot_msgs::std_msgs::{Float64MultiArray, Header};
use fiveshot_msgs::{decode, encode};

const PING: &str = "fiveshot/bench/ping";
const PONG: &str = "fiveshot/bench/pong";
const FLOOD: &str = "fiveshot/bench/flood";
const COUNT: &str = "fiveshot/bench/count";

#[derive(Clone, Copy)]
enum Kind {
    Small,
    Image(u32, u32),
}

impl Kind {
    fn label(self) -> String {
        match self {
            Kind::Small => "100 B (Float64MultiArray)".into(),
            Kind::Image(w, h) => format!("{w}x{h} rgb8 Image"),
        }
    }

    fn payload(self, seq: u64) -> Result<Vec<u8>> {
        let header = Header::new(seq as i64, "bench");
        Ok(match self {
            Kind::Small => encode(&Float64MultiArray {
                data: vec![seq as f64; 9],
                ..Float64MultiArray::default()
            })?,
            Kind::Image(w, h) => {
                let data = vec![(seq % 251) as u8; (w * h * 3) as usize];
                encode(&Image::rgb8(header, w, h, data))?
            }
        })
    }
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

/// The echo peer: decodes each ping as its type and sends the same bytes back; counts floods.
async fn echo(port: u16, shm: bool) -> Result<()> {
    let bus = open(port, false, shm).await?;
    let s = bus.session();
    let pong = s
        .declare_publisher(PONG)
        .express(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let count = s
        .declare_publisher(COUNT)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let pings = s
        .declare_subscriber(PING)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let floods = s
        .declare_subscriber(FLOOD)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut flood_count = 0u64;
    loop {
        tokio::select! {
            ping = pings.recv_async() => {
                let Ok(ping) = ping else { return Ok(()) };
                let bytes = ping.payload().to_bytes().into_owned();
                if bytes.len() > 200 {
                    decode::<Image>(&bytes)?;
                } else if bytes.len() > 4 {
                    decode::<Float64MultiArray>(&bytes)?;
                } else {
                    return Ok(()); // stop marker
                }
                pong.put(bytes).await.map_err(|e| anyhow::anyhow!("{e}"))?;
            }
            flood = floods.recv_async() => {
                let Ok(flood) = flood else { return Ok(()) };
                let bytes = flood.payload().to_bytes();
                if bytes.len() <= 4 {
                    count.put(flood_count.to_le_bytes().to_vec()).await.map_err(|e| anyhow::anyhow!("{e}"))?;
                    flood_count = 0;
                } else {
                    decode::<Image>(&bytes)?;
                    flood_count += 1;
                }
            }
        }
    }
}

struct Row {
    label: String,
    shm: bool,
    p50_us: f64,
    p99_us: f64,
}

async fn measure(bus: &Bus, kind: Kind, shm: bool, samples: usize) -> Result<Row> {
    let s = bus.session();
    let ping = s
        .declare_publisher(PING)
        .express(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let pongs = s
        .declare_subscriber(PONG)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut one_way_us = Vec::with_capacity(samples);
    let warmup = 20;
    for seq in 0..(samples + warmup) as u64 {
        let payload = kind.payload(seq)?;
        let t0 = Instant::now();
        ping.put(payload)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let reply = tokio::time::timeout(Duration::from_secs(5), pongs.recv_async())
            .await
            .context("echo peer did not answer within 5 s")?
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let rtt = t0.elapsed();
        match kind {
            Kind::Small => drop(decode::<Float64MultiArray>(&reply.payload().to_bytes())?),
            Kind::Image(..) => drop(decode::<Image>(&reply.payload().to_bytes())?),
        }
        if seq >= warmup as u64 {
            one_way_us.push(rtt.as_secs_f64() * 1e6 / 2.0);
        }
        // Control loops publish periodically, not back to back.
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    one_way_us.sort_by(f64::total_cmp);
    Ok(Row {
        label: kind.label(),
        shm,
        p50_us: report::percentile(&one_way_us, 50.0),
        p99_us: report::percentile(&one_way_us, 99.0),
    })
}

/// Images published back to back for `secs`: frames/s and MB/s the peer decoded.
async fn throughput(bus: &Bus, secs: f64) -> Result<(f64, f64)> {
    let s = bus.session();
    let flood = s
        .declare_publisher(FLOOD)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let counts = s
        .declare_subscriber(COUNT)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let kind = Kind::Image(640, 480);
    let payload = kind.payload(1)?;
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < secs {
        flood
            .put(payload.clone())
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    flood
        .put(vec![0u8])
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let reply = tokio::time::timeout(Duration::from_secs(30), counts.recv_async())
        .await
        .context("no count from the echo peer")?
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let elapsed = t0.elapsed().as_secs_f64();
    let bytes = reply.payload().to_bytes();
    let n = u64::from_le_bytes(bytes.as_ref().try_into().context("count payload")?);
    let fps = n as f64 / elapsed;
    Ok((fps, fps * payload.len() as f64 / 1e6))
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
    tokio::time::sleep(Duration::from_secs(1)).await;
    let mut rows = Vec::new();
    for kind in [Kind::Small, Kind::Image(128, 128), Kind::Image(640, 480)] {
        rows.push(measure(&bus, kind, shm, samples).await?);
    }
    let tp = throughput(&bus, 3.0).await?;
    bus.session()
        .put(PING, vec![0u8])
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let _ = tokio::time::timeout(Duration::from_secs(3), child.wait()).await;
    bus.close().await?;
    Ok((rows, tp))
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
    // `cargo bench` passes `--bench`; anything else (e.g. `cargo test --benches`) runs a short smoke.
    let full = std::env::args().any(|a| a == "--bench");
    let samples = if full { 1000 } else { 30 };
    let mut table =
        String::from("| payload | transport | one-way p50 | one-way p99 |\n|---|---|---|---|\n");
    let mut tput = Vec::new();
    let mut p50 = std::collections::HashMap::new();
    for shm in [false, true] {
        let (rows, tp) = run_config(shm, samples).await?;
        for r in rows {
            table.push_str(&format!(
                "| {} | {} | {:.0} us | {:.0} us |\n",
                r.label,
                if r.shm { "shared memory" } else { "TCP" },
                r.p50_us,
                r.p99_us
            ));
            p50.insert((r.label, r.shm), r.p50_us);
        }
        tput.push((shm, tp));
        clean_shm_segments();
    }
    if !full {
        println!("{table}");
        return Ok(());
    }
    let ratio = |label: &str| {
        let key = label.to_owned();
        p50[&(key.clone(), false)] / p50[&(key, true)]
    };
    let mut body = format!(
        "## Bus: latency and throughput on loopback (issue 2)\n\n\
         `cargo bench -p fiveshot-integration --bench bus_latency` — {}; two processes, zenoh 1.10.2,\n\
         scouting off, reliable + express publishers, payloads encoded and decoded as CDR by\n\
         fiveshot-msgs on both sides; {samples} pings each at 2 ms spacing, one-way = RTT / 2.\n\n{table}\n",
        report::machine()
    );
    body.push_str("| transport | 640x480 rgb8 frames/s back to back | MB/s |\n|---|---|---|\n");
    for (shm, (fps, mbs)) in &tput {
        body.push_str(&format!(
            "| {} | {fps:.0} | {mbs:.0} |\n",
            if *shm { "shared memory" } else { "TCP" }
        ));
    }
    body.push_str(&format!(
        "\nTCP / shared-memory p50 ratio: 100 B {:.2}x, 128x128 {:.2}x, 640x480 {:.2}x \
         (> 1 means shared memory is faster). Shared memory stays on by default\n\
         (`transport/shared_memory`, payloads >= 3 KiB) where it pays.\n",
        ratio(&Kind::Small.label()),
        ratio(&Kind::Image(128, 128).label()),
        ratio(&Kind::Image(640, 480).label()),
    ));
    if tput.iter().any(|(_, (fps, _))| *fps < 30.0) {
        bail!("image throughput below 30 frames/s");
    }
    report::write_section(&report::benchmarks_md(), "bus", &body)?;
    println!("{body}");
    Ok(())
}
