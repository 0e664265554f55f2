//! Teleop latency: device event -> target on the bus -> joint command issued by the driver.
//!
//! The teleop side is the real `fiveshot teleop` loop (`fiveshot_teleop::run_with`) with a
//! device fed from a channel; the driver side is a driver's control loop at the controller rate
//! (target drain, `decode_target`, the shared `MotionController`, one setpoint per cycle) on its
//! own zenoh session; the two meet over TCP on loopback. Each event sets a distinct gripper
//! width, which identifies it on the driver side. Writes its section of docs/BENCHMARKS.md.
//!
//! `cargo bench --profile dev -p fiveshot-integration --bench teleop_latency`

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench binary: failures should be loud

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use fiveshot_bus::{BusArgs, topics};
use fiveshot_integration::{free_port, report};
use fiveshot_motion::{MotionConfig, MotionController, decode_target};
use fiveshot_robot::{HOME_JOINTS, RobotDescription, RobotModel};
use fiveshot_teleop::{
    DeviceError, DeviceKind, GripperCommand, InputDevice, InputEvent, TeleopArgs,
};

struct ChannelDevice(mpsc::Receiver<InputEvent>);

impl InputDevice for ChannelDevice {
    fn name(&self) -> String {
        "bench".into()
    }
    fn has_deadman(&self) -> bool {
        false
    }
    fn poll(&mut self) -> Result<Vec<InputEvent>, DeviceError> {
        Ok(self.0.try_iter().collect())
    }
    fn help(&self) -> &'static str {
        ""
    }
}

/// Distinct gripper widths identify events: 1..=80 mm.
fn width(i: usize) -> f64 {
    0.001 * (1 + i % 80) as f64
}

struct Timings {
    sent: Vec<Option<Instant>>,
    received: Vec<Option<Instant>>,
    issued: Vec<Option<Instant>>,
}

fn run(rate_hz: f64, events: usize) -> (Vec<f64>, Vec<f64>) {
    let port = free_port();
    let robot = format!("latency{}", rate_hz as u32);
    let timings = Arc::new(Mutex::new(Timings {
        sent: vec![None; events],
        received: vec![None; events],
        issued: vec![None; events],
    }));
    let last_sent = Arc::new(AtomicUsize::new(usize::MAX));
    let stop = Arc::new(AtomicBool::new(false));

    // The driver: one cycle every 1/rate s.
    let driver = {
        let (timings, last_sent, stop, robot) = (
            Arc::clone(&timings),
            Arc::clone(&last_sent),
            Arc::clone(&stop),
            robot.clone(),
        );
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async move {
                let bus = BusArgs::loopback(&robot, Some(port), &[])
                    .open()
                    .await
                    .unwrap();
                let targets = bus.subscriber(&topics::target()).await.unwrap();
                let mut motion = MotionController::new(
                    RobotDescription::new(RobotModel::Ur3e),
                    MotionConfig {
                        controller_rate_hz: Some(rate_hz),
                        ..MotionConfig::default()
                    },
                    HOME_JOINTS,
                    0.085,
                )
                .unwrap();
                let period = Duration::from_secs_f64(1.0 / rate_hz);
                let start = Instant::now();
                let mut cycle = 0u32;
                while !stop.load(Ordering::Relaxed) {
                    let now_s = start.elapsed().as_secs_f64();
                    let mut consumed = Vec::new();
                    for r in targets.drain().unwrap() {
                        let arrived = Instant::now();
                        let decoded = decode_target(&r.msg).unwrap();
                        if let Some(cmd) = decoded.command {
                            let _ = motion.set_target(cmd, decoded.gripper_opening_m, now_s);
                        }
                        let k = (r.msg.gripper_opening_m / 0.001).round() as usize;
                        let last = last_sent.load(Ordering::Acquire);
                        if (1..=80).contains(&k) && last != usize::MAX {
                            // The most recent event with this width.
                            let back = (last % 80 + 80 - (k - 1)) % 80;
                            if let Some(i) = last.checked_sub(back) {
                                consumed.push((i, arrived));
                            }
                        }
                    }
                    let _setpoint = motion.update(now_s);
                    let issued = Instant::now();
                    {
                        let mut t = timings.lock().unwrap();
                        for (i, arrived) in consumed {
                            if t.received[i].is_none() {
                                t.received[i] = Some(arrived);
                                t.issued[i] = Some(issued);
                            }
                        }
                    }
                    cycle += 1;
                    let next = start + period * cycle;
                    tokio::time::sleep_until(next.into()).await;
                }
                drop(targets);
                bus.close().await.unwrap();
            });
        })
    };

    // Teleop with a channel device.
    let (tx, rx) = mpsc::channel();
    let teleop = {
        let stop = Arc::clone(&stop);
        let robot = robot.clone();
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .unwrap();
            let args = TeleopArgs {
                device: DeviceKind::Keyboard,
                task: None,
                seed: 0,
                operator: None,
                rate_hz: 50.0,
                spacemouse: None,
                episodes: 1,
                seeds: Vec::new(),
                plan: false,
                tasks: fiveshot_tasks::cli::TasksArgs::default(),
            };
            rt.block_on(fiveshot_teleop::run_with(
                &BusArgs::loopback(&robot, None, &[port]),
                &args,
                Some(Box::new(ChannelDevice(rx))),
                &stop,
            ))
            .unwrap();
        })
    };
    // Let discovery settle, then one event every 23 ms (not a multiple of either period).
    std::thread::sleep(Duration::from_millis(1500));
    for i in 0..events {
        timings.lock().unwrap().sent[i] = Some(Instant::now());
        last_sent.store(i, Ordering::Release);
        tx.send(InputEvent::Gripper(GripperCommand::Set(width(i))))
            .unwrap();
        std::thread::sleep(Duration::from_millis(23));
    }
    std::thread::sleep(Duration::from_millis(200));
    stop.store(true, Ordering::Relaxed);
    teleop.join().unwrap();
    driver.join().unwrap();
    let t = timings.lock().unwrap();
    let mut transport = Vec::new();
    let mut end_to_end = Vec::new();
    for i in 0..events {
        if let (Some(s), Some(r), Some(c)) = (t.sent[i], t.received[i], t.issued[i]) {
            transport.push(r.duration_since(s).as_secs_f64() * 1e3);
            end_to_end.push(c.duration_since(s).as_secs_f64() * 1e3);
        }
    }
    assert!(
        transport.len() * 10 >= events * 9,
        "only {} of {events} events arrived",
        transport.len()
    );
    transport.sort_by(f64::total_cmp);
    end_to_end.sort_by(f64::total_cmp);
    (transport, end_to_end)
}

fn main() -> anyhow::Result<()> {
    let full = std::env::args().any(|a| a == "--bench");
    let events = if full { 800 } else { 20 };
    let mut rows = String::new();
    let mut p99_500 = f64::NAN;
    for (label, rate) in [("UR3e, 500 Hz", 500.0), ("UR3 CB3, 125 Hz", 125.0)] {
        let (transport, e2e) = run(rate, events);
        let p = |v: &[f64], q| report::percentile(v, q);
        if rate == 500.0 {
            p99_500 = p(&e2e, 99.0);
        }
        rows.push_str(&format!(
            "| {label} | {} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            transport.len(),
            p(&transport, 50.0),
            p(&e2e, 50.0),
            p(&e2e, 99.0),
            p(&e2e, 100.0),
        ));
    }
    print!("\n{rows}");
    if full {
        let body = format!(
            "## Teleop latency (issue 6)\n\n\
             `cargo bench --profile dev -p fiveshot-integration --bench teleop_latency` — {}.\n\
             Device event (a gripper width, one every 23 ms) -> the `fiveshot teleop` loop (devices\n\
             polled every 2 ms, a changed target sent at once) -> zenoh over TCP on loopback -> a\n\
             driver control loop at the controller rate (drain, decode, `MotionController`, one\n\
             setpoint per cycle). ms.\n\n\
             | driver | events | event -> target drained p50 | event -> joint command p50 | p99 | max |\n\
             |---|---|---|---|---|---|\n{rows}\n\
             The driver looks at targets once per cycle, right before computing the setpoint, so the\n\
             two times differ by the controller update only (~10-20 us); the time on the wire is\n\
             ~0.1-0.2 ms (docs: bus latency above), the rest is waiting for the teleop poll (<= 2 ms)\n\
             and for the next driver cycle.\n\n\
             Goal <= 5 ms p99 end to end: {} at 500 Hz ({p99_500:.2} ms). At 125 Hz the driver only\n\
             issues a joint command every 8 ms, so the wait for the next cycle (up to 8 ms, 4 on\n\
             average) dominates; that is the robot's rate, not teleop's.\n",
            report::machine(),
            if p99_500 <= 5.0 { "met" } else { "missed" },
        );
        report::write_section(&report::benchmarks_md(), "teleop", &body)?;
    }
    Ok(())
}
