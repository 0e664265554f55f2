//! Demonstrations by the scripted expert flow through the same path as a person's: `fiveshot
//! sim`, `fiveshot record` and `fiveshot teleop --device expert` as three processes on loopback
//! make labelled episodes of the task, one per seed, with the expert's targets in them.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fiveshot_bus::{BusArgs, topics};
use fiveshot_integration::free_port;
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
async fn expert_demonstrations_are_recorded_as_labelled_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("episodes");
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let robot = format!("exrec{}", std::process::id());
    let _sim = spawn(
        &[
            "sim", "--robot", &robot, "--listen", &listen, "--width", "64", "--height", "48",
            "--speed", "2",
        ],
        &dir.path().join("sim.log"),
    );
    let _rec = spawn(
        &[
            "record",
            "--robot",
            &robot,
            "--connect",
            &listen,
            "--no-keys",
            "--out",
            out.to_str().unwrap(),
        ],
        &dir.path().join("record.log"),
    );
    // Wait for the recorder to subscribe to episode events before the expert starts.
    let bus = BusArgs::loopback(&robot, None, &[port])
        .open()
        .await
        .unwrap();
    let probe = bus.publisher(&topics::episode_events()).await.unwrap();
    assert!(
        probe
            .wait_for_subscribers(Duration::from_secs(60))
            .await
            .unwrap()
    );
    drop(probe);
    let t0 = Instant::now();
    let status = tokio::task::spawn_blocking({
        let (listen, robot, log) = (listen.clone(), robot.clone(), dir.path().join("teleop.log"));
        move || {
            let log = std::fs::File::create(log).unwrap();
            Command::new(env!("CARGO_BIN_EXE_fiveshot"))
                .args([
                    "teleop",
                    "--device",
                    "expert",
                    "--robot",
                    &robot,
                    "--connect",
                    &listen,
                ])
                .args([
                    "--task",
                    "press_red_button",
                    "--seed",
                    "3",
                    "--episodes",
                    "2",
                ])
                .env("RUST_LOG", "warn")
                .stdin(Stdio::null())
                .stdout(log.try_clone().unwrap())
                .stderr(log)
                .status()
                .unwrap()
        }
    })
    .await
    .unwrap();
    let teleop_log = std::fs::read_to_string(dir.path().join("teleop.log")).unwrap_or_default();
    assert!(status.success(), "teleop: {teleop_log}");
    assert_eq!(
        teleop_log.matches(": success in").count(),
        2,
        "{teleop_log}"
    );
    for (index, seed) in [(0, 3), (1, 4)] {
        let path = out.join(format!("press_red_button_{index:04}.mcap"));
        while !path.exists() && t0.elapsed() < Duration::from_secs(60) {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let log = std::fs::read_to_string(dir.path().join("record.log")).unwrap_or_default();
        let ep = EpisodeFile::open(&path)
            .unwrap_or_else(|e| panic!("{}: {e}\nrecorder log:\n{log}", path.display()));
        assert_eq!(ep.result.as_ref().unwrap().label, Label::Success);
        assert_eq!(ep.meta.task_id, "press_red_button");
        assert_eq!(ep.meta.seed, seed);
        assert!(ep.meta.instruction.contains("red button"), "{:?}", ep.meta);
        let targets = ep
            .channels
            .iter()
            .find(|c| c.topic == "/target")
            .and_then(|c| c.messages)
            .unwrap_or(0);
        assert!(targets > 100, "{targets} targets recorded");
        // Integrity, schemas, decoding and metadata must be clean. The sync report's stall
        // warnings are about the machine as much as the recorder: on 2 loaded CI cores one
        // scheduler stall of the real-time simulator has been seen (0.75 s). One is tolerated
        // per topic; more gaps, or a rate off its nominal, fail.
        let v = verify(&path);
        let (stalls, problems): (Vec<&String>, Vec<&String>) = v.problems.iter().partition(|p| {
            p.contains(": sync: ")
                && (p.contains("stalled, no new frame") || p.contains("no message for"))
        });
        assert!(problems.is_empty(), "{problems:?}\nrecorder log:\n{log}");
        if !stalls.is_empty() {
            eprintln!("{}: tolerated: {stalls:?}", path.display());
        }
        let sync = ep.sync.as_ref().unwrap();
        for (topic, nominal_hz) in [
            ("/camera/front/image/compressed", 30.0),
            ("/camera/wrist/image/compressed", 30.0),
            ("/joint_states", 125.0),
        ] {
            let line = sync.topics.iter().find(|t| t.topic == topic).unwrap();
            assert!(line.gaps <= 1, "{line:?}\nrecorder log:\n{log}");
            assert!(
                (0.9..=1.1).contains(&(line.rate_hz / nominal_hz)),
                "{line:?}\nrecorder log:\n{log}"
            );
        }
    }
    bus.close().await.unwrap();
}
