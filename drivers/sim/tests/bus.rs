//! `fiveshot sim` on a real zenoh bus (loopback): the same keys and types as the real driver,
//! targets move the arm, bad targets come back as safety events, the sim keeps running.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use fiveshot_bus::{BusArgs, Camera, Subscriber, control, topics};
use fiveshot_integration::stuck_peer::StuckPeer;
use fiveshot_msgs::fiveshot_msgs::Target;
use fiveshot_msgs::sensor_msgs::JointState;
use fiveshot_msgs::std_msgs::Header;
use fiveshot_robot::{HOME_JOINTS, JOINT_NAMES, RobotModel};
use fiveshot_sim::scene::Quality;
use fiveshot_sim::{SimArgs, run};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `fiveshot sim` on the UR3 in real time for `duration_s`, 64 x 48 cameras at 30 Hz.
fn real_time_sim(duration_s: f64) -> SimArgs {
    SimArgs {
        model: RobotModel::Ur3,
        fast: false,
        speed: 1.0,
        width: 64,
        height: 48,
        fps: 30.0,
        quality: Quality::Fast,
        no_cameras: false,
        duration_s: Some(duration_s),
        mjcf: None,
        task: None,
        seed: 0,
        viewer: false,
        tasks_dir: None,
        tier: fiveshot_tasks::Tier::Wide,
    }
}

/// A joint target stamped `stamp` (ns on the robot's clock, as senders stamp with the latest
/// joint state's stamp).
fn joint_target(names: Vec<String>, q: &[f64], stamp: i64) -> Target {
    Target {
        header: Header::new(stamp, "base_link"),
        mode: Target::MODE_JOINTS,
        joint_names: names,
        joint_positions: q.to_vec(),
        source: "test".into(),
        ..Target::default()
    }
}

/// The newest joint state queued on `sub` (or `last` if none came).
fn newest(sub: &Subscriber<JointState>, last: JointState) -> JointState {
    sub.drain()
        .unwrap()
        .into_iter()
        .last()
        .map_or(last, |r| r.msg)
}

#[test]
fn sim_serves_the_bus_like_the_real_robot() {
    let port = free_port();
    let driver_bus = BusArgs::loopback("sim_test", Some(port), &[]);
    let args = real_time_sim(6.0);
    let stop = Arc::new(AtomicBool::new(false));
    let driver = std::thread::spawn(move || run(&driver_bus, &args, &stop));

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let bus = BusArgs::loopback("sim_test", None, &[port])
            .open()
            .await
            .unwrap();
        let joints = bus.subscriber(&topics::joint_states()).await.unwrap();
        let front = bus.subscriber(&topics::image(Camera::Front)).await.unwrap();
        let info = bus
            .subscriber(&topics::camera_info(Camera::Wrist))
            .await
            .unwrap();
        let clock = bus.subscriber(&topics::clock()).await.unwrap();
        let safety = bus.subscriber(&topics::safety_events()).await.unwrap();
        let targets = bus.publisher(&topics::target()).await.unwrap();
        let within = |s| Duration::from_secs(s);

        let js = tokio::time::timeout(within(10), joints.recv())
            .await
            .expect("joint states")
            .unwrap()
            .msg;
        assert_eq!(js.name, JOINT_NAMES.map(String::from).to_vec());
        assert_eq!(js.position.len(), 6);
        let img = tokio::time::timeout(within(10), front.recv())
            .await
            .expect("front image")
            .unwrap()
            .msg;
        img.validate().unwrap();
        assert_eq!(
            (img.width, img.height, img.encoding.as_str()),
            (64, 48, "rgb8")
        );
        let ci = tokio::time::timeout(within(10), info.recv())
            .await
            .expect("camera info")
            .unwrap()
            .msg;
        assert_eq!((ci.width, ci.height), (64, 48));
        let c = tokio::time::timeout(within(10), clock.recv())
            .await
            .expect("clock")
            .unwrap()
            .msg;
        assert!(c.clock.to_secs_f64() >= 0.0);
        // Readers that stop reading must unsubscribe: a full queue back-pressures the session.
        drop((front, info, clock));

        assert!(targets.wait_for_subscribers(within(5)).await.unwrap());
        // A target naming a joint the robot does not have: refused with a clear message.
        let mut names: Vec<String> = JOINT_NAMES.map(String::from).to_vec();
        names[5] = "wrist_4_joint".into();
        let latest = newest(&joints, js);
        targets
            .put(&joint_target(
                names,
                &HOME_JOINTS,
                latest.header.stamp.to_nanos(),
            ))
            .await
            .unwrap();
        let event = tokio::time::timeout(within(5), safety.recv())
            .await
            .expect("safety event")
            .unwrap()
            .msg;
        assert_eq!(event.rule, "malformed_target");
        assert!(event.message.contains("wrist_4_joint"), "{}", event.message);

        // A burst of 1,000 targets stamped a second before the robot's clock (a backlog after
        // a network stall): none moves the arm, and the refusal says why.
        let latest = newest(&joints, latest);
        let start = latest.position.clone();
        let mut away = HOME_JOINTS;
        away[0] -= 0.3;
        let old_stamp = latest.header.stamp.to_nanos() - 1_000_000_000;
        for _ in 0..1000 {
            targets
                .put(&joint_target(Vec::new(), &away, old_stamp))
                .await
                .unwrap();
        }
        let event = tokio::time::timeout(within(5), safety.recv())
            .await
            .expect("stale-target event")
            .unwrap()
            .msg;
        assert_eq!(event.rule, "stale_target", "{event:?}");
        assert!(event.message.contains("refused"), "{}", event.message);
        tokio::time::sleep(Duration::from_millis(300)).await;
        let after_burst = newest(&joints, latest);
        for (a, b) in after_burst.position.iter().zip(&start) {
            assert!(
                (a - b).abs() < 1e-3,
                "the arm moved: {start:?} -> {:?}",
                after_burst.position
            );
        }

        // Then a good target, streamed at 50 Hz and stamped as a sender does: the arm goes there.
        let mut goal = HOME_JOINTS;
        goal[0] += 0.3;
        let mut latest = after_burst;
        for _ in 0..75 {
            latest = newest(&joints, latest);
            targets
                .put(&joint_target(
                    Vec::new(),
                    &goal,
                    latest.header.stamp.to_nanos(),
                ))
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        let last = newest(&joints, latest);
        assert!(
            (last.position[0] - goal[0]).abs() < 0.01,
            "shoulder at {} not {}",
            last.position[0],
            goal[0]
        );

        // Episode control: lay out one cube, then read its ground truth back.
        let cube = serde_json::json!({
            "seed": 7,
            "objects": [{
                "name": "red_cube", "kind": "block", "size_m": [0.04, 0.04, 0.04],
                "rgba": [0.9, 0.1, 0.1, 1.0], "mass_kg": 0.05,
                "position_m": [0.35, 0.1, 0.02], "yaw_rad": 0.3
            }]
        });
        let reply = bus
            .request(
                control::SIM_RESET,
                cube.to_string().into_bytes(),
                within(10),
            )
            .await
            .unwrap();
        let reply: serde_json::Value = serde_json::from_slice(&reply).unwrap();
        assert_eq!(
            (reply["objects"].as_u64(), reply["seed"].as_u64()),
            (Some(1), Some(7))
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
        let objects = bus
            .request(control::SIM_OBJECTS, Vec::new(), within(5))
            .await
            .unwrap();
        let objects: serde_json::Value = serde_json::from_slice(&objects).unwrap();
        let p = &objects["objects"][0]["position_m"];
        assert_eq!(objects["objects"][0]["name"], "red_cube");
        let (x, y, z) = (
            p[0].as_f64().unwrap(),
            p[1].as_f64().unwrap(),
            p[2].as_f64().unwrap(),
        );
        assert!(
            (x - 0.35).abs() < 0.005 && (y - 0.1).abs() < 0.005 && (z - 0.02).abs() < 0.003,
            "cube at {p}"
        );

        // Reset to a task and seed: the scene is that task's layout for the seed.
        let request = serde_json::json!({ "task": "bowl_red_block", "seed": 3 });
        let reply = bus
            .request(
                control::SIM_RESET,
                request.to_string().into_bytes(),
                within(10),
            )
            .await
            .unwrap();
        let reply: serde_json::Value = serde_json::from_slice(&reply).unwrap();
        let task = fiveshot_tasks::Registry::embedded().unwrap();
        let layout = task.task("bowl_red_block").unwrap().layout(3).unwrap();
        assert_eq!(reply["instruction"], layout.instruction.as_str());
        assert_eq!(reply["objects"].as_u64(), Some(layout.objects.len() as u64));
        let world: fiveshot_tasks::WorldState = serde_json::from_slice(
            &bus.request(control::SIM_OBJECTS, Vec::new(), within(5))
                .await
                .unwrap(),
        )
        .unwrap();
        let block = world.object("red_block").unwrap();
        let laid = &layout.objects[0];
        assert_eq!(laid.name, "red_block");
        assert!(
            (block.position_m[0] - laid.position_m[0]).abs() < 0.003
                && (block.position_m[1] - laid.position_m[1]).abs() < 0.003,
            "{block:?} vs {laid:?}"
        );

        // An unknown task id is refused with the known ones listed.
        let err = bus
            .request(
                control::SIM_RESET,
                serde_json::json!({ "task": "no_such_task" })
                    .to_string()
                    .into_bytes(),
                within(5),
            )
            .await
            .unwrap_err();
        assert!(
            err.to_string().contains("no_such_task") && err.to_string().contains("bowl_red_block"),
            "{err}"
        );

        // A reset with a misspelt field is refused with the field's name; the sim keeps running.
        let bad = serde_json::json!({ "objecs": [] });
        let err = bus
            .request(control::SIM_RESET, bad.to_string().into_bytes(), within(5))
            .await
            .unwrap_err();
        assert!(err.to_string().contains("objecs"), "{err}");
        let _ = joints.drain().unwrap();
        let after = tokio::time::timeout(within(5), joints.recv())
            .await
            .expect("still publishing")
            .unwrap();
        assert_eq!(after.msg.position.len(), 6);
    });
    let report = driver.join().unwrap().unwrap();
    assert!(
        report.targets_rejected >= 1 && report.targets_accepted >= 50 && report.targets_stale >= 1,
        "{report:?}"
    );
    let rtf = report.real_time_factor();
    assert!(
        (0.5..1.2).contains(&rtf),
        "real-time pacing gave a real-time factor of {rtf}"
    );
}

/// The scripted expert drives `fiveshot sim` through the bus (real zenoh on loopback) exactly as
/// a teleop device would: reset to the task and seed, TCP pose targets at 50 Hz, ground truth
/// from `sim/objects`.
#[test]
fn the_expert_solves_tasks_through_the_bus() {
    let port = free_port();
    let driver_bus = BusArgs::loopback("expert_test", Some(port), &[]);
    let args = SimArgs {
        speed: 3.0,
        no_cameras: true,
        ..real_time_sim(60.0)
    };
    let stop = Arc::new(AtomicBool::new(false));
    let driver_stop = Arc::clone(&stop);
    let driver = std::thread::spawn(move || run(&driver_bus, &args, &driver_stop));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let registry = fiveshot_tasks::Registry::embedded().unwrap();
    let episodes = rt.block_on(async {
        let bus = BusArgs::loopback("expert_test", None, &[port])
            .open()
            .await
            .unwrap();
        let mut episodes = Vec::new();
        for (id, seed) in [("press_red_button", 5), ("bowl_red_block", 2)] {
            let episode = fiveshot_expert::run_expert_on_bus(
                &bus,
                registry.task(id).unwrap(),
                seed,
                fiveshot_expert::DeviceOptions {
                    reset: true,
                    stop_at_success: true,
                },
                &AtomicBool::new(false),
            )
            .await
            .unwrap();
            episodes.push(episode);
        }
        bus.close().await.unwrap();
        episodes
    });
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let report = driver.join().unwrap().unwrap();
    for e in &episodes {
        assert!(e.success, "{e:?}");
        assert!(e.instruction.is_some(), "{e:?}");
        assert!(e.targets_sent > 50, "{e:?}");
    }
    assert_eq!(report.targets_rejected, 0, "{report:?}");
}

/// A peer subscribed to everything that never reads (a hung viewer) must not stall the
/// simulator or starve a healthy reader: the driver's streams drop at the stuck link
/// (docs/BUS.md, "congestion"). Cameras at 160 x 120 fill the stuck link's buffers within a
/// second or two.
#[test]
fn a_stuck_subscriber_does_not_stall_the_simulator() {
    let robot = "sim_stuck";
    let port = free_port();
    let driver_bus = BusArgs::loopback(robot, Some(port), &[]);
    let args = SimArgs {
        width: 160,
        height: 120,
        ..real_time_sim(7.0)
    };
    let stop = Arc::new(AtomicBool::new(false));
    let driver = std::thread::spawn(move || run(&driver_bus, &args, &stop));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let stuck = StuckPeer::spawn(port, &format!("fiveshot/{robot}/**"));
    let arrivals = rt.block_on(async {
        let bus = BusArgs::loopback(robot, None, &[port])
            .open()
            .await
            .unwrap();
        let joints = bus.subscriber(&topics::joint_states()).await.unwrap();
        let mut arrivals = Vec::new();
        while let Ok(Some(_)) = tokio::time::timeout(Duration::from_secs(3), joints.recv()).await {
            arrivals.push(std::time::Instant::now());
        }
        bus.close().await.unwrap();
        arrivals
    });
    let stuck_received = stuck.received();
    drop(stuck);
    let report = driver.join().unwrap().unwrap();
    assert!(
        stuck_received,
        "the stuck peer never received anything: the test proves nothing"
    );
    let worst_gap = arrivals
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .unwrap_or_default();
    let rtf = report.real_time_factor();
    println!(
        "with a stuck peer: real-time factor {rtf:.2}, {} joint states on a healthy reader, largest gap {worst_gap:?}",
        arrivals.len()
    );
    assert!(
        worst_gap < Duration::from_secs(1),
        "the healthy reader starved for {worst_gap:?}"
    );
    assert!(rtf > 0.6, "the simulator slowed to {rtf:.2}x real time");
    // 125 Hz for ~6 s after the reader joined.
    assert!(arrivals.len() > 500, "{} joint states", arrivals.len());
}

/// The entry point of [`StuckPeer`]'s process (does nothing when run as a test).
#[test]
#[ignore = "run by StuckPeer::spawn"]
fn stuck_peer_process() {
    StuckPeer::main();
}
