//! Simulator speed: physics steps/s, render frames/s per camera at three sizes, shadows vs none,
//! and the real-time factor with both cameras at 30 Hz. Writes its section of docs/BENCHMARKS.md.
//!
//! `cargo bench --profile dev -p fiveshot-integration --bench sim_speed`

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench binary: failures should be loud

use std::time::Instant;

use anyhow::Result;
use fiveshot_bus::Camera;
use fiveshot_integration::report;
use fiveshot_motion::Command;
use fiveshot_robot::HOME_JOINTS;
use fiveshot_sim::scene::{Quality, TIMESTEP_S};
use fiveshot_sim::{Sim, SimConfig};

fn sim(width: u32, height: u32, cameras: bool, quality: Quality) -> Result<Sim> {
    Ok(Sim::new(SimConfig {
        image_width: width,
        image_height: height,
        cameras,
        quality,
        ..SimConfig::default()
    })?)
}

/// Moves the arm back and forth so physics and rendering see motion; returns simulated seconds.
fn drive(sim: &mut Sim, seconds: f64) -> Result<f64> {
    let cycles = (seconds / sim.dt_s()).round() as usize;
    let every = (0.05 / sim.dt_s()).round().max(1.0) as usize;
    for c in 0..cycles {
        if c % every == 0 {
            let mut q = HOME_JOINTS;
            q[0] += 0.4 * (sim.time_s() * 1.5).sin();
            q[3] += 0.3 * (sim.time_s() * 2.0).cos();
            let _ = sim.set_target(Command::Joints(q), None);
        }
        sim.step_cycle()?;
    }
    Ok(sim.time_s())
}

fn render_fps(width: u32, height: u32, quality: Quality, frames: usize) -> Result<f64> {
    let mut s = sim(width, height, true, quality)?;
    s.render(Camera::Front, 0.0)?; // warm up the GL context
    let t0 = Instant::now();
    for i in 0..frames {
        let camera = if i % 2 == 0 {
            Camera::Front
        } else {
            Camera::Wrist
        };
        s.render(camera, 0.0)?;
    }
    Ok(frames as f64 / t0.elapsed().as_secs_f64())
}

/// Render rates and driver-loop real-time factors of one process; Mesa reads `LP_NUM_THREADS`
/// once per process, so each setting runs in its own child.
#[derive(Debug, Clone, Copy)]
struct Rates {
    fps: [f64; 3],
    rtf: [f64; 2],
}

const RENDER_SIZES: [(u32, u32); 3] = [(128, 128), (224, 224), (640, 480)];
const LOOP_SIZES: [(u32, u32); 2] = [(128, 128), (640, 480)];

fn measure_rates(seconds: f64, frames: usize) -> Result<Rates> {
    let mut fps = [0.0; 3];
    for (slot, (w, h)) in fps.iter_mut().zip(RENDER_SIZES) {
        *slot = render_fps(w, h, Quality::Fast, frames)?;
    }
    let mut rtf = [0.0; 2];
    for (slot, (w, h)) in rtf.iter_mut().zip(LOOP_SIZES) {
        let mut s = sim(w, h, true, Quality::Fast)?;
        let t0 = Instant::now();
        let sim_s = drive(&mut s, seconds)?;
        *slot = sim_s / t0.elapsed().as_secs_f64();
    }
    Ok(Rates { fps, rtf })
}

/// Runs this bench again as a child with `LP_NUM_THREADS` set (`Some`) or removed (`None`).
fn rates_in_child(lp_num_threads: Option<&str>, full: bool) -> Result<Rates> {
    let mut cmd = std::process::Command::new(std::env::current_exe()?);
    cmd.arg("--child-rates");
    if full {
        cmd.arg("--bench");
    }
    match lp_num_threads {
        Some(v) => cmd.env("LP_NUM_THREADS", v),
        None => cmd.env_remove("LP_NUM_THREADS"),
    };
    let out = cmd.output()?;
    anyhow::ensure!(
        out.status.success(),
        "sim_speed child ({lp_num_threads:?}) failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix("RATES "))
        .ok_or_else(|| anyhow::anyhow!("sim_speed child printed no rates: {text}"))?;
    let v: Vec<f64> = line
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    anyhow::ensure!(v.len() == 5, "sim_speed child printed {line}");
    Ok(Rates {
        fps: [v[0], v[1], v[2]],
        rtf: [v[3], v[4]],
    })
}

fn main() -> Result<()> {
    let full = std::env::args().any(|a| a == "--bench");
    let seconds = if full { 10.0 } else { 0.5 };
    let frames = if full { 120 } else { 6 };
    if std::env::args().any(|a| a == "--child-rates") {
        let r = measure_rates(seconds, frames)?;
        println!(
            "RATES {} {} {} {} {}",
            r.fps[0], r.fps[1], r.fps[2], r.rtf[0], r.rtf[1]
        );
        return Ok(());
    }

    // Physics only (UR3 CB3 at 125 Hz, 4 steps of 2 ms per cycle).
    let mut physics = sim(64, 48, false, Quality::Fast)?;
    let t0 = Instant::now();
    let sim_s = drive(&mut physics, seconds)?;
    let physics_wall = t0.elapsed().as_secs_f64();
    let steps_per_s = sim_s / TIMESTEP_S / physics_wall;
    let physics_rtf = sim_s / physics_wall;

    // llvmpipe's worker threads (Mesa's default: one per core) against rasterising in the
    // calling thread (`LP_NUM_THREADS=0`, what `fiveshot` sets for frames up to 128x128),
    // side by side.
    let threaded = rates_in_child(None, full)?;
    let inline = rates_in_child(Some("0"), full)?;
    let shadows = render_fps(640, 480, Quality::Shadows, frames / 4)?;

    let mut render_rows = String::new();
    for (i, (w, h)) in RENDER_SIZES.into_iter().enumerate() {
        render_rows.push_str(&format!(
            "| {w}x{h} | {:.1} | {:.1} | {:.2}x | {} |\n",
            threaded.fps[i],
            inline.fps[i],
            inline.fps[i] / threaded.fps[i],
            if (w, h) == (640, 480) {
                format!("{shadows:.1}")
            } else {
                "-".into()
            }
        ));
    }
    let mut rtf_rows = String::new();
    for (i, (w, h)) in LOOP_SIZES.into_iter().enumerate() {
        rtf_rows.push_str(&format!(
            "| both cameras {w}x{h} @ 30 Hz | {:.2} | {:.2} | {:.2}x |\n",
            threaded.rtf[i],
            inline.rtf[i],
            inline.rtf[i] / threaded.rtf[i]
        ));
    }
    let verdict = |factor: f64, goal: f64| {
        if factor >= goal {
            format!("met ({factor:.2})")
        } else {
            format!("missed ({factor:.2})")
        }
    };

    let body = format!(
        "## Simulator speed (issue 4)\n\n\
         `cargo bench --profile dev -p fiveshot-integration --bench sim_speed` — {}; MuJoCo 3.17.0,\n\
         offscreen EGL on Mesa llvmpipe (CPU), UR3 at 125 Hz (4 x 2 ms physics steps per cycle),\n\
         arm moving; {seconds} s of simulated time per row. Each llvmpipe setting runs in its own\n\
         child process (Mesa reads `LP_NUM_THREADS` once per process).\n\n\
         | physics only | value |\n|---|---|\n\
         | physics steps/s | {steps_per_s:.0} |\n\
         | real-time factor, no cameras | {physics_rtf:.1} |\n\n\
         | render size | frames/s, one camera, llvmpipe threads | `LP_NUM_THREADS=0` | ratio | with shadows (threads) |\n|---|---|---|---|---|\n{render_rows}\n\
         Shadows cost {:.1}x at 640x480, so they are a quality setting (`--quality shadows`), off by default.\n\n\
         | driver loop (physics + motion + rendering) | real-time factor, llvmpipe threads | `LP_NUM_THREADS=0` | ratio |\n|---|---|---|---|\n{rtf_rows}\n\
         `fiveshot` rasterises in the calling thread for frames up to 128x128 and leaves llvmpipe\n\
         its threads above (unless `LP_NUM_THREADS` is set). Goals, in those settings: both\n\
         cameras at 640x480 @ 30 Hz in real time (factor >= 1): {}; >= 5x real time headless at\n\
         128x128: {}.\n",
        report::machine(),
        threaded.fps[2] / shadows,
        verdict(threaded.rtf[1], 1.0),
        verdict(inline.rtf[0], 5.0),
    );
    if full {
        report::write_section(&report::benchmarks_md(), "sim", &body)?;
    }
    println!("{body}");
    Ok(())
}
