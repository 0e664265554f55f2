//! `kill -9` of a real `fiveshot record` process mid-episode: the completed episode stays intact,
//! the interrupted one is a `.part` that `fiveshot episodes recover` rebuilds up to the last
//! flushed chunk (a gap-free prefix of what was published), labelled interrupted. Also the
//! `episodes` subcommands' exit codes and messages on good, interrupted and corrupt files.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fiveshot_bus::{BusArgs, Camera, Publisher, topics};
use fiveshot_integration::free_port;
use fiveshot_msgs::fiveshot_msgs::EpisodeEvent;
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::{EpisodeFile, Label, read_messages};

const MS: i64 = 1_000_000;
const FLUSH_MS: u64 = 100;

fn fiveshot(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_fiveshot"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

async fn stream(
    joints: &Publisher<JointState>,
    front: &Publisher<Image>,
    wrist: &Publisher<Image>,
    tick: &mut i64,
    ms: i64,
) -> Vec<i64> {
    let mut sent = Vec::new();
    let mut interval = tokio::time::interval(Duration::from_millis(10));
    for _ in 0..ms / 10 {
        interval.tick().await;
        let js = JointState {
            header: Header::new(*tick * 10 * MS, "base_link"),
            name: vec!["j".into()],
            position: vec![*tick as f64],
            velocity: vec![0.0],
            effort: vec![0.0],
        };
        joints.put(&js).await.unwrap();
        sent.push(*tick);
        if *tick % 3 == 0 {
            let img = Image::rgb8(
                Header::new(*tick * 10 * MS, "front"),
                32,
                24,
                vec![7; 32 * 24 * 3],
            );
            front.put(&img).await.unwrap();
            wrist.put(&img).await.unwrap();
        }
        *tick += 1;
    }
    sent
}

async fn wait_for(path: &Path, timeout: Duration) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if path.exists() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    false
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_mid_episode_keeps_completed_episodes_and_recovers_the_interrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap().to_owned();
    let port = free_port();
    let bus = BusArgs::loopback("crash", Some(port), &[])
        .open()
        .await
        .unwrap();
    let connect = format!("tcp/127.0.0.1:{port}");
    let log = std::fs::File::create(dir.path().join("recorder.log")).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_fiveshot"))
        .args([
            "record",
            "--robot",
            "crash",
            "--connect",
            &connect,
            "--out",
            &out,
        ])
        .args(["--no-keys", "--flush-interval-ms", &FLUSH_MS.to_string()])
        .args(["--front-format", "raw", "--task", "crash"])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .unwrap();

    let joints = bus.publisher(&topics::joint_states()).await.unwrap();
    let front = bus.publisher(&topics::image(Camera::Front)).await.unwrap();
    let wrist = bus.publisher(&topics::image(Camera::Wrist)).await.unwrap();
    let events = bus.publisher(&topics::episode_events()).await.unwrap();
    for p in [
        joints
            .wait_for_subscribers(Duration::from_secs(20))
            .await
            .unwrap(),
        front
            .wait_for_subscribers(Duration::from_secs(20))
            .await
            .unwrap(),
        wrist
            .wait_for_subscribers(Duration::from_secs(20))
            .await
            .unwrap(),
        events
            .wait_for_subscribers(Duration::from_secs(20))
            .await
            .unwrap(),
    ] {
        assert!(p, "fiveshot record did not subscribe within 20 s");
    }
    let event = |kind: u8, index: u32| EpisodeEvent {
        kind,
        episode_index: index,
        task_id: "crash".into(),
        ..EpisodeEvent::default()
    };
    let mut tick = 0;

    // A completed episode.
    events.put(&event(EpisodeEvent::START, 0)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    stream(&joints, &front, &wrist, &mut tick, 600).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    events
        .put(&event(EpisodeEvent::END_SUCCESS, 0))
        .await
        .unwrap();
    let done = dir.path().join("crash_0000.mcap");
    assert!(
        wait_for(&done, Duration::from_secs(5)).await,
        "episode 0 not saved"
    );
    let done_bytes = std::fs::read(&done).unwrap();

    // The interrupted one: killed while data is still flowing.
    events.put(&event(EpisodeEvent::START, 1)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let sent = stream(&joints, &front, &wrist, &mut tick, 1500).await;
    child.kill().unwrap(); // SIGKILL: no destructor, no signal handler runs
    let status = child.wait().unwrap();
    assert!(!status.success());
    let killed_at = Instant::now();

    // The completed episode is untouched, byte for byte, and verifies.
    assert_eq!(std::fs::read(&done).unwrap(), done_bytes);
    let part = dir.path().join("crash_0001.mcap.part");
    assert!(part.exists(), "no part file for the interrupted episode");
    assert!(!dir.path().join("crash_0001.mcap").exists());

    // What the part holds: a gap-free prefix of what was sent, missing at most the unflushed
    // tail (the flush interval plus delivery slack).
    let mut recorded = Vec::new();
    for m in read_messages(&part, true).unwrap() {
        let Ok(m) = m else { break };
        if m.channel.topic == "/joint_states" {
            let js: JointState = fiveshot_msgs::decode(&m.data).unwrap();
            recorded.push(js.position[0] as i64);
        }
    }
    assert!(!recorded.is_empty(), "nothing flushed in 1.5 s");
    assert_eq!(
        recorded,
        sent[..recorded.len()],
        "recorded joint states are a prefix of those sent"
    );
    let lost_ms = (sent.len() - recorded.len()) as u64 * 10;
    assert!(
        lost_ms <= FLUSH_MS + 400,
        "lost {lost_ms} ms of joint states"
    );
    eprintln!(
        "kill -9: {} of {} joint states sent in the interrupted episode were flushed ({lost_ms} ms lost, {} ms after the kill)",
        recorded.len(),
        sent.len(),
        killed_at.elapsed().as_millis()
    );

    // verify flags the part and exits non-zero.
    let verify = fiveshot(&["episodes", "verify", &out]);
    assert!(!verify.status.success());
    let text = String::from_utf8_lossy(&verify.stdout);
    assert!(
        text.contains("crash_0001.mcap.part") && text.contains("interrupted"),
        "{text}"
    );
    assert!(
        text.contains("ok       ") && text.contains("crash_0000.mcap"),
        "{text}"
    );

    // recover rebuilds it and removes the part.
    let part_str = part.to_str().unwrap();
    let recover = fiveshot(&["episodes", "recover", part_str]);
    assert!(
        recover.status.success(),
        "{}",
        String::from_utf8_lossy(&recover.stderr)
    );
    let recovered = dir.path().join("crash_0001.mcap");
    assert!(recovered.exists() && !part.exists());
    let ep = EpisodeFile::open(&recovered).unwrap();
    let result = ep.result.unwrap();
    assert_eq!(result.label, Label::Interrupted);
    let js = ep
        .channels
        .iter()
        .find(|c| c.topic == "/joint_states")
        .unwrap();
    assert_eq!(js.messages, Some(recorded.len() as u64));
    assert!(ep.attachments.iter().any(|a| a.name == "robot.urdf"));

    let verify = fiveshot(&["episodes", "verify", &out]);
    let text = String::from_utf8_lossy(&verify.stdout);
    assert!(verify.status.success(), "{text}");
    let list = fiveshot(&["episodes", "list", &out]);
    let table = String::from_utf8_lossy(&list.stdout);
    assert!(
        table.contains("interrupted") && table.contains("success"),
        "{table}"
    );

    // A corrupt file: non-zero exit, the file and the problem named, no panic.
    let bad = dir.path().join("bad.mcap");
    std::fs::write(&bad, &done_bytes[..done_bytes.len() / 2]).unwrap();
    let info = fiveshot(&["episodes", "info", bad.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&info.stderr);
    let stdout = String::from_utf8_lossy(&info.stdout);
    assert!(
        stdout.contains("INCOMPLETE") || (!info.status.success() && stderr.contains("bad.mcap")),
        "{stdout}\n{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    let garbage = dir.path().join("garbage.mcap");
    std::fs::write(&garbage, b"not an mcap").unwrap();
    let info = fiveshot(&["episodes", "info", garbage.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&info.stderr);
    assert!(!info.status.success());
    assert!(
        stderr.contains("garbage.mcap") && stderr.contains("not an MCAP file"),
        "{stderr}"
    );
    drop(bus);
}
