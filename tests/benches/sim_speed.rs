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

fn main() -> Result<()> {
    let full = std::env::args().any(|a| a == "--bench");
    let seconds = if full { 10.0 } else { 0.5 };
    let frames = if full { 120 } else { 6 };

    // Physics only (UR3 CB3 at 125 Hz, 4 steps of 2 ms per cycle).
    let mut physics = sim(64, 48, false, Quality::Fast)?;
    let t0 = Instant::now();
    let sim_s = drive(&mut physics, seconds)?;
    let physics_wall = t0.elapsed().as_secs_f64();
    let steps_per_s = sim_s / TIMESTEP_S / physics_wall;
    let physics_rtf = sim_s / physics_wall;

    let mut render_rows = String::new();
    let mut fps_640 = (0.0, 0.0);
    for (w, h) in [(128, 128), (224, 224), (640, 480)] {
        let fast = render_fps(w, h, Quality::Fast, frames)?;
        let shadows = if (w, h) == (640, 480) {
            render_fps(w, h, Quality::Shadows, frames / 4)?
        } else {
            f64::NAN
        };
        if (w, h) == (640, 480) {
            fps_640 = (fast, shadows);
        }
        render_rows.push_str(&format!(
            "| {w}x{h} | {fast:.1} | {} |\n",
            if shadows.is_nan() {
                "-".into()
            } else {
                format!("{shadows:.1}")
            }
        ));
    }

    let mut rtf_rows = String::new();
    let mut rtf = Vec::new();
    for (w, h) in [(128, 128), (640, 480)] {
        let mut s = sim(w, h, true, Quality::Fast)?;
        let t0 = Instant::now();
        let sim_s = drive(&mut s, seconds)?;
        let factor = sim_s / t0.elapsed().as_secs_f64();
        rtf.push(factor);
        rtf_rows.push_str(&format!("| both cameras {w}x{h} @ 30 Hz | {factor:.2} |\n"));
    }

    let body = format!(
        "## Simulator speed (issue 4)\n\n\
         `cargo bench --profile dev -p fiveshot-integration --bench sim_speed` — {}; MuJoCo 3.17.0,\n\
         offscreen EGL on Mesa llvmpipe (CPU), UR3 at 125 Hz (4 x 2 ms physics steps per cycle),\n\
         arm moving; {seconds} s of simulated time per row.\n\n\
         | physics only | value |\n|---|---|\n\
         | physics steps/s | {steps_per_s:.0} |\n\
         | real-time factor, no cameras | {physics_rtf:.1} |\n\n\
         | render size | frames/s, one camera, no shadows | with shadows |\n|---|---|---|\n{render_rows}\n\
         Shadows cost {:.1}x at 640x480, so they are a quality setting (`--quality shadows`), off by default.\n\n\
         | driver loop (physics + motion + rendering) | real-time factor |\n|---|---|\n{rtf_rows}\n\
         Goals: both cameras at 640x480 @ 30 Hz in real time (factor >= 1): {}; >= 5x real time headless\n\
         at 128x128: {}.\n",
        report::machine(),
        fps_640.0 / fps_640.1,
        if rtf[1] >= 1.0 {
            format!("met ({:.2})", rtf[1])
        } else {
            format!("missed ({:.2})", rtf[1])
        },
        if rtf[0] >= 5.0 {
            format!("met ({:.2})", rtf[0])
        } else {
            format!("missed ({:.2})", rtf[0])
        },
    );
    if full {
        report::write_section(&report::benchmarks_md(), "sim", &body)?;
    }
    println!("{body}");
    Ok(())
}
