//! The real pipeline: `fiveshot sim` (small cameras) and `fiveshot record` as two processes on
//! loopback, an episode started and ended by events from this test. The file holds every driver
//! topic, passes `verify` (clean sync report on real simulator data), and the dataset reader
//! makes samples from it.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fiveshot_bus::{BusArgs, topics};
use fiveshot_integration::free_port;
use fiveshot_msgs::fiveshot_msgs::EpisodeEvent;
use fiveshot_recordings::dataset::{Dataset, DatasetConfig};
use fiveshot_recordings::{EpisodeFile, Label, verify};

/// Kills the child on drop (a failing test must not leave a simulator running).
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str], log: &std::path::Path) -> Proc {
    let log = std::fs::File::create(log).unwrap();
    Proc(
        Command::new(env!("CARGO_BIN_EXE_fiveshot"))
            .args(args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sim_and_recorder_processes_make_a_clean_episode() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("episodes");
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let _sim = spawn(
        &[
            "sim", "--robot", "simrec", "--listen", &listen, "--width", "64", "--height", "48",
        ],
        &dir.path().join("sim.log"),
    );
    let _rec = spawn(
        &[
            "record",
            "--robot",
            "simrec",
            "--connect",
            &listen,
            "--no-keys",
            "--out",
            out.to_str().unwrap(),
            "--front-format",
            "jpeg",
            "--wrist-format",
            "png",
            "--task",
            "sim_smoke",
        ],
        &dir.path().join("record.log"),
    );
    let bus = BusArgs::loopback("simrec", None, &[port])
        .open()
        .await
        .unwrap();
    let joints = bus.subscriber(&topics::joint_states()).await.unwrap();
    let t0 = Instant::now();
    while tokio::time::timeout(Duration::from_secs(1), joints.recv())
        .await
        .ok()
        .flatten()
        .is_none()
    {
        let log = std::fs::read_to_string(dir.path().join("sim.log")).unwrap_or_default();
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the simulator did not start: {log}"
        );
    }
    drop(joints);
    let events = bus.publisher(&topics::episode_events()).await.unwrap();
    assert!(
        events
            .wait_for_subscribers(Duration::from_secs(30))
            .await
            .unwrap()
    );
    // Camera info and status are published at a few Hz at most: let the recorder latch them.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let event = |kind| EpisodeEvent {
        kind,
        task_id: "sim_smoke".into(),
        instruction: "hold still".into(),
        ..EpisodeEvent::default()
    };
    events.put(&event(EpisodeEvent::START)).await.unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    events.put(&event(EpisodeEvent::END_SUCCESS)).await.unwrap();
    let path = out.join("sim_smoke_0000.mcap");
    let t0 = Instant::now();
    while !path.exists() && t0.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let log = std::fs::read_to_string(dir.path().join("record.log")).unwrap_or_default();
    assert!(path.exists(), "no episode file; recorder log:\n{log}");
    events.put(&event(EpisodeEvent::QUIT)).await.unwrap();

    let ep = EpisodeFile::open(&path).unwrap();
    assert_eq!(ep.result.as_ref().unwrap().label, Label::Success);
    assert_eq!(ep.meta.driver, "sim");
    assert_eq!(ep.meta.robot_serial, "sim");
    assert_eq!(ep.meta.robot_model, "ur3");
    for topic in [
        "/joint_states",
        "/gripper/state",
        "/tcp_pose",
        "/tf",
        "/clock",
        "/status",
        "/camera/front/camera_info",
        "/camera/wrist/camera_info",
        "/camera/front/image/compressed",
        "/camera/wrist/image/compressed",
        "/episode/events",
    ] {
        let n = ep
            .channels
            .iter()
            .find(|c| c.topic == topic)
            .and_then(|c| c.messages)
            .unwrap_or(0);
        assert!(n > 0, "{topic}: no messages; channels {:?}", ep.channels);
    }
    let names: Vec<_> = ep.attachments.iter().map(|a| a.name.as_str()).collect();
    assert!(
        names.contains(&"camera/wrist/calibration.yaml"),
        "{names:?}"
    );
    let sync = ep.sync.clone().unwrap();
    print!("{sync}");
    let js = sync.topic("/joint_states").unwrap();
    assert!(
        (js.rate_hz - 125.0).abs() < 2.0,
        "joint states at {} Hz of sim time",
        js.rate_hz
    );
    let v = verify(&path);
    assert!(v.ok(), "{:?}\nrecorder log:\n{log}", v.problems);

    let ds = Dataset::load(std::slice::from_ref(&path), &DatasetConfig::default()).unwrap();
    let stats = &ds.episodes[0].stats;
    assert!(ds.len() >= 15, "{stats:?}");
    let s = ds.samples().next().unwrap();
    assert_eq!(s.front.dimensions(), (128, 128));
    assert_eq!(s.joint_positions.len(), 6);
    assert_eq!(s.actions.len(), 10);
}
