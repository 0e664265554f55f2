//! Teleop as a new user meets it: `fiveshot sim` in the background, `fiveshot teleop --device
//! keyboard` in a tmux terminal, keys typed into it; the arm must move the way the keys say and
//! the episode events must reach the bus.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fiveshot_bus::{BusArgs, topics};
use fiveshot_integration::free_port;
use fiveshot_msgs::fiveshot_msgs::EpisodeEvent;

const BIN: &str = env!("CARGO_BIN_EXE_fiveshot");

/// Kills the process when the test ends, however it ends.
struct Reaper(Child);

impl Drop for Reaper {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `fiveshot sim` without cameras for robot `robot`, listening on loopback `port`.
fn simulator(robot: &str, port: u16) -> Reaper {
    Reaper(
        Command::new(BIN)
            .args([
                "sim",
                "--robot",
                robot,
                "--no-cameras",
                "--duration-s",
                "120",
            ])
            .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// A tmux server of our own (its own socket), killed at the end.
struct Tmux {
    socket: String,
}

impl Tmux {
    fn run(&self, args: &[&str]) -> std::process::Output {
        Command::new("tmux")
            .arg("-L")
            .arg(&self.socket)
            .args(args)
            .output()
            .expect("tmux is installed by .ci/setup")
    }

    fn keys(&self, keys: &str) {
        for k in keys.chars() {
            let out = self.run(&["send-keys", "-t", "teleop", "-l", &k.to_string()]);
            assert!(out.status.success(), "{out:?}");
            std::thread::sleep(Duration::from_millis(40));
        }
    }

    fn screen(&self) -> String {
        String::from_utf8_lossy(&self.run(&["capture-pane", "-p", "-t", "teleop"]).stdout).into()
    }

    fn alive(&self) -> bool {
        self.run(&["has-session", "-t", "teleop"]).status.success()
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.run(&["kill-server"]);
    }
}

#[test]
fn keyboard_teleop_in_tmux_drives_the_sim_and_controls_episodes() {
    let port = free_port();
    let robot = format!("tmux{}", std::process::id());
    let _sim = simulator(&robot, port);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let bus = rt
        .block_on(BusArgs::loopback(&robot, None, &[port]).open())
        .unwrap();
    let poses = rt.block_on(bus.subscriber(&topics::tcp_pose())).unwrap();
    let events = rt
        .block_on(bus.subscriber(&topics::episode_events()))
        .unwrap();
    let tcp = |wait: Duration| {
        std::thread::sleep(wait);
        let _ = poses.drain().unwrap();
        let p = poses
            .recv_timeout(Duration::from_secs(5))
            .unwrap()
            .expect("tcp_pose");
        p.msg.pose.position
    };
    let next_event = || {
        events
            .recv_timeout(Duration::from_secs(10))
            .unwrap()
            .expect("an episode event")
            .msg
    };
    tcp(Duration::ZERO);

    let tmux = Tmux {
        socket: format!("fiveshot-test-{}", std::process::id()),
    };
    let teleop = format!(
        "{BIN} teleop --device keyboard --robot {robot} --connect tcp/127.0.0.1:{port} \
         --task bowl_red_block --seed 4 --operator tester 2>/dev/null"
    );
    let out = tmux.run(&[
        "new-session",
        "-d",
        "-s",
        "teleop",
        "-x",
        "220",
        "-y",
        "10",
        &teleop,
    ]);
    assert!(out.status.success(), "{out:?}");
    let deadline = Instant::now() + Duration::from_secs(20);
    while !tmux.screen().contains("robot connected") {
        assert!(
            Instant::now() < deadline,
            "teleop did not come up:\n{}",
            tmux.screen()
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // Start an episode: the simulator is reset to the task and seed first.
    tmux.keys("1");
    let start = next_event();
    assert_eq!(start.kind, EpisodeEvent::START);
    assert_eq!(
        (
            start.task_id.as_str(),
            start.seed,
            start.operator_name.as_str()
        ),
        ("bowl_red_block", 4, "tester")
    );
    assert!(start.instruction.contains("bowl"), "{start:?}");
    let before = tcp(Duration::from_millis(500));

    // Forward (+x) ten steps of 5 mm, then left (+y) six.
    tmux.keys("wwwwwwwwww");
    let forward = tcp(Duration::from_millis(1500));
    assert!(
        forward.x - before.x > 0.03,
        "x {} -> {}",
        before.x,
        forward.x
    );
    assert!(
        (forward.y - before.y).abs() < 0.005,
        "y {} -> {}",
        before.y,
        forward.y
    );
    assert!(
        (forward.z - before.z).abs() < 0.005,
        "z {} -> {}",
        before.z,
        forward.z
    );
    tmux.keys("aaaaaa");
    let left = tcp(Duration::from_millis(1500));
    assert!(left.y - forward.y > 0.02, "y {} -> {}", forward.y, left.y);
    tmux.keys("ff");
    let down = tcp(Duration::from_millis(1000));
    assert!(down.z < left.z - 0.007, "z {} -> {}", left.z, down.z);

    // End it as a success, start another and discard it, then quit.
    tmux.keys("2");
    let end = next_event();
    assert_eq!(
        (end.kind, end.episode_index),
        (EpisodeEvent::END_SUCCESS, 0)
    );
    tmux.keys("1");
    assert_eq!(next_event().kind, EpisodeEvent::START);
    tmux.keys("0");
    let discard = next_event();
    assert_eq!(
        (discard.kind, discard.episode_index),
        (EpisodeEvent::DISCARD, 1)
    );
    let deadline = Instant::now() + Duration::from_secs(3);
    while !tmux.screen().contains("episode 1 idle (1 done)") {
        assert!(Instant::now() < deadline, "status line:\n{}", tmux.screen());
        std::thread::sleep(Duration::from_millis(100));
    }
    tmux.keys("q");
    assert_eq!(next_event().kind, EpisodeEvent::QUIT);
    let deadline = Instant::now() + Duration::from_secs(10);
    while tmux.alive() {
        assert!(Instant::now() < deadline, "teleop did not exit on q");
        std::thread::sleep(Duration::from_millis(100));
    }
    drop(poses);
    drop(events);
    rt.block_on(bus.close()).unwrap();
}

/// `teleop --plan`: the operator reads the planned layout, the simulator resets to it, a saved
/// demonstration moves the plan on (the next layout is printed with its moves), and "next task"
/// skips to the plan's next-best layout.
#[test]
fn teleop_plan_shows_and_resets_to_the_planned_layouts() {
    use fiveshot_tasks::plan::{PLAN_CANDIDATES, plan};
    let registry = fiveshot_tasks::Registry::embedded().unwrap();
    let task = registry.task("bowl_red_block").unwrap();
    let candidates = 4..4 + PLAN_CANDIDATES;
    let first = plan(task, 1, candidates.clone(), &[]).unwrap().remove(0);
    let second = plan(task, 1, candidates.clone(), std::slice::from_ref(&first))
        .unwrap()
        .remove(0);
    let skipped = plan(task, 2, candidates, std::slice::from_ref(&first))
        .unwrap()
        .remove(1);

    let port = free_port();
    let robot = format!("plan{}", std::process::id());
    let _sim = simulator(&robot, port);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let bus = rt
        .block_on(BusArgs::loopback(&robot, None, &[port]).open())
        .unwrap();
    let events = rt
        .block_on(bus.subscriber(&topics::episode_events()))
        .unwrap();
    // Connected to the simulator (so its routing reaches us) before teleop starts.
    let poses = rt.block_on(bus.subscriber(&topics::tcp_pose())).unwrap();
    poses
        .recv_timeout(Duration::from_secs(10))
        .unwrap()
        .expect("the simulator's tcp_pose");
    drop(poses);
    let tmux = Tmux {
        socket: format!("fiveshot-plan-{}", std::process::id()),
    };
    let next_event = || match events.recv_timeout(Duration::from_secs(10)).unwrap() {
        Some(e) => e.msg,
        None => panic!("no episode event; teleop shows:\n{}", tmux.screen()),
    };
    let teleop = format!(
        "{BIN} teleop --device keyboard --robot {robot} --connect tcp/127.0.0.1:{port} \
         --task bowl_red_block --seed 4 --plan 2>/dev/null"
    );
    let out = tmux.run(&[
        "new-session",
        "-d",
        "-s",
        "teleop",
        "-x",
        "220",
        "-y",
        "40",
        &teleop,
    ]);
    assert!(out.status.success(), "{out:?}");
    let wait_for = |text: &str| {
        let deadline = Instant::now() + Duration::from_secs(20);
        while !tmux.screen().contains(text) {
            assert!(
                Instant::now() < deadline,
                "waiting for {text:?}:\n{}",
                tmux.screen()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    wait_for(&format!("demonstration 1, seed {}", first.seed));
    wait_for("red_block");
    wait_for("robot connected");

    tmux.keys("1");
    let start = next_event();
    assert_eq!((start.kind, start.seed), (EpisodeEvent::START, first.seed));
    tmux.keys("2");
    let end = next_event();
    assert_eq!(
        (end.kind, end.seed),
        (EpisodeEvent::END_SUCCESS, first.seed)
    );
    wait_for(&format!("demonstration 2, seed {}", second.seed));
    wait_for("moved");

    tmux.keys("n");
    let next = next_event();
    assert_eq!(
        (next.kind, next.seed),
        (EpisodeEvent::NEXT_TASK, skipped.seed)
    );
    tmux.keys("1");
    let start = next_event();
    assert_eq!(
        (start.kind, start.seed),
        (EpisodeEvent::START, skipped.seed)
    );
    // Save it, then discard the saved take: the same layout is the one to record again.
    tmux.keys("2");
    assert_eq!(next_event().kind, EpisodeEvent::END_SUCCESS);
    tmux.keys("0");
    assert_eq!(next_event().kind, EpisodeEvent::DISCARD);
    tmux.keys("1");
    let retake = next_event();
    assert_eq!(
        (retake.kind, retake.seed),
        (EpisodeEvent::START, skipped.seed)
    );
    tmux.keys("q");
    drop(events);
    rt.block_on(bus.close()).unwrap();
}
