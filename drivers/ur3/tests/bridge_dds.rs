//! The bridge against a fake UR driver, over real DDS (ros2-client) and a real zenoh bus, all
//! confined to a network namespace.
//!
//! Each test re-executes this test binary under `unshare --net` (a fresh network namespace with
//! only `lo`, brought up with a multicast route), so DDS discovery multicast never reaches a
//! real interface; the child checks `/proc/self/net/dev` lists `lo` alone before any DDS
//! participant exists. zenoh meets on 127.0.0.1 with scouting off (BusArgs defaults).
//!
//! The fake UR driver is a ros2-client node: it publishes `/joint_states` (sorted by name, as
//! joint_state_broadcaster does), speed scaling, latched robot mode / safety mode / program
//! running, two cameras' images and camera info, and integrates the position commands it
//! receives on `/forward_position_controller/commands` into its joints; it serves the UR
//! driver's `set_io` service (the tool output a Robotiq is wired to) with ROS 2's default
//! service mapping.
//!
//! A second fake UR driver runs on Eclipse Cyclone DDS (`fake_ur_cyclonedds.py`, PyPI
//! `cyclonedds`, installed by `.ci/setup`): the same topics and the `set_io` service the way
//! rmw_cyclonedds_cpp lays it out, so the bridge is also tested against a DDS that is not its
//! own.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::print_stdout)]

use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use fiveshot_bus::{Bus, BusArgs, Camera, Publisher, Subscriber, topics};
use fiveshot_integration::stuck_peer::StuckPeer;
use fiveshot_msgs::fiveshot_msgs::{GripperState, RobotStatus, SafetyEvent, Target};
use fiveshot_msgs::sensor_msgs::{CameraInfo, Image, JointState};
use fiveshot_msgs::std_msgs::{Bool, Float64, Float64MultiArray, Header};
use fiveshot_robot::{HOME_JOINTS, JOINT_NAMES, Joints, RobotDescription, RobotModel};
use fiveshot_ur3::config::Rmw;
use fiveshot_ur3::control::joint_target;
use fiveshot_ur3::ros::{
    RosNode, command_qos, latched_qos, robot_mode_type, safety_mode_type, stream_qos,
};
use fiveshot_ur3::ur_msgs::{RobotMode, SafetyMode, SetIoRequest, SetIoResponse};
use fiveshot_ur3::{BridgeConfig, GripperConfig, RunReport};
use ros2_client::dds::ServiceMapping;
use ros2_client::qos::History;
use ros2_client::{Name, ServiceTypeName};

const IN_NETNS: &str = "FIVESHOT_UR3_TEST_IN_NETNS";

/// Runs `body` inside a fresh network namespace (re-executing this test alone there).
fn in_netns(test: &str, body: fn()) {
    if std::env::var_os(IN_NETNS).is_some() {
        assert_only_loopback();
        body();
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let script = "ip link set lo up && ip link set lo multicast on \
                  && ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\"";
    let output = Command::new("unshare")
        .args(["--net", "--", "sh", "-c", script])
        .arg(&exe)
        .args(["--exact", test, "--nocapture", "--test-threads=1"])
        .env(IN_NETNS, "1")
        .output()
        .expect("run unshare (util-linux) to make a network namespace");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    println!("--- {test} in its network namespace ---\n{stdout}");
    assert!(
        output.status.success() && stdout.contains("test result: ok. 1 passed"),
        "{test} failed in its network namespace (creating one needs root / CAP_SYS_ADMIN):\n{stdout}\n{stderr}"
    );
}

/// Only `lo` exists here: DDS cannot reach a real network.
fn assert_only_loopback() {
    let dev = std::fs::read_to_string("/proc/self/net/dev").unwrap();
    let names: Vec<&str> = dev
        .lines()
        .skip(2)
        .filter_map(|l| l.split(':').next())
        .map(str::trim)
        .collect();
    assert_eq!(
        names,
        ["lo"],
        "not inside a loopback-only network namespace"
    );
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap()
}

/// What the test changes in the fake driver while it runs.
#[derive(Debug, Clone)]
struct FakeControls {
    robot_mode: i8,
    safety_mode: u8,
    program_running: bool,
    publish_joint_states: bool,
    speed_scaling: f64,
    /// Camera frames' width and height.
    image_size: (u32, u32),
}

/// What the fake driver saw.
#[derive(Debug, Clone, Default)]
struct FakeLog {
    q: Joints,
    commands: u64,
    last_command: Option<Joints>,
    previous_command: Option<Joints>,
    /// Largest |command - limit| excess seen (rad); 0 when every command was inside.
    worst_limit_excess_rad: f64,
    bad_commands: u64,
    /// `set_io` calls: (fun, pin, state).
    set_io: Vec<(i8, i8, f32)>,
}

struct FakeUr {
    controls: Arc<Mutex<FakeControls>>,
    log: Arc<Mutex<FakeLog>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl FakeUr {
    const RATE_HZ: f64 = 500.0;
    /// Joint speed of the fake servo (rad/s): the commands are smooth, this is only a bound.
    const MAX_SPEED_RAD_S: f64 = 3.0;

    fn start(q0: Joints) -> Self {
        let controls = Arc::new(Mutex::new(FakeControls {
            robot_mode: RobotMode::RUNNING,
            safety_mode: SafetyMode::NORMAL,
            program_running: true,
            publish_joint_states: true,
            speed_scaling: 1.0,
            image_size: (64, 48),
        }));
        let log = Arc::new(Mutex::new(FakeLog {
            q: q0,
            ..FakeLog::default()
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let handle = {
            let (controls, log, stop) = (controls.clone(), log.clone(), stop.clone());
            std::thread::spawn(move || fake_driver(&controls, &log, &stop))
        };
        Self {
            controls,
            log,
            stop,
            handle: Some(handle),
        }
    }

    fn set(&self, f: impl FnOnce(&mut FakeControls)) {
        f(&mut self.controls.lock().unwrap());
    }

    fn log(&self) -> FakeLog {
        self.log.lock().unwrap().clone()
    }
}

impl Drop for FakeUr {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn fake_driver(controls: &Mutex<FakeControls>, log: &Mutex<FakeLog>, stop: &AtomicBool) {
    let desc = RobotDescription::new(RobotModel::Ur3e);
    let mut ros = RosNode::new(0, "fake_ur_driver").unwrap();
    let joint_states = ros
        .publish::<JointState>("/joint_states", command_qos())
        .unwrap();
    let speed = ros
        .publish::<Float64>(
            "/speed_scaling_state_broadcaster/speed_scaling",
            command_qos(),
        )
        .unwrap();
    let robot_mode = ros
        .publish_as::<RobotMode>(
            "/io_and_status_controller/robot_mode",
            &robot_mode_type(),
            latched_qos(),
        )
        .unwrap();
    let safety_mode = ros
        .publish_as::<SafetyMode>(
            "/io_and_status_controller/safety_mode",
            &safety_mode_type(),
            latched_qos(),
        )
        .unwrap();
    let program = ros
        .publish::<Bool>(
            "/io_and_status_controller/robot_program_running",
            latched_qos(),
        )
        .unwrap();
    let commands = ros
        // Reliable, as forward_command_controller subscribes.
        .subscribe::<Float64MultiArray>(
            "/forward_position_controller/commands",
            command_qos().history(History::KeepLast { depth: 8 }),
        )
        .unwrap();
    let set_io_qos = command_qos().history(History::KeepLast { depth: 4 });
    let set_io = ros
        .node_mut()
        .create_server::<SetIoRequest, SetIoResponse>(
            ServiceMapping::Enhanced,
            &Name::parse("/io_and_status_controller/set_io").unwrap(),
            &ServiceTypeName::new("ur_msgs", "SetIO"),
            set_io_qos.clone(),
            set_io_qos,
        )
        .unwrap();
    let cameras: Vec<_> = Camera::ALL
        .iter()
        .map(|c| {
            (
                ros.publish::<Image>(&format!("/camera/{c}/color/image_raw"), stream_qos(2))
                    .unwrap(),
                ros.publish::<CameraInfo>(&format!("/camera/{c}/color/camera_info"), stream_qos(2))
                    .unwrap(),
            )
        })
        .collect();
    // Sorted by name, as joint_state_broadcaster publishes them.
    let mut sorted: Vec<(usize, &str)> = JOINT_NAMES.iter().copied().enumerate().collect();
    sorted.sort_by_key(|(_, n)| *n);
    let dt_s = 1.0 / FakeUr::RATE_HZ;
    let mut published: Option<(i8, u8, bool)> = None;
    let start = Instant::now();
    let mut tick: u64 = 0;
    let mut cmd: Option<Joints> = None;
    while !stop.load(Ordering::Relaxed) {
        let c = controls.lock().unwrap().clone();
        let state = (c.robot_mode, c.safety_mode, c.program_running);
        if published != Some(state) {
            robot_mode
                .publish(RobotMode { mode: c.robot_mode })
                .unwrap();
            safety_mode
                .publish(SafetyMode {
                    mode: c.safety_mode,
                })
                .unwrap();
            program
                .publish(Bool {
                    data: c.program_running,
                })
                .unwrap();
            published = Some(state);
        }
        while let Ok(Some((msg, _))) = commands.take() {
            let mut l = log.lock().unwrap();
            if msg.data.len() != 6 || msg.data.iter().any(|v| !v.is_finite()) {
                l.bad_commands += 1;
                continue;
            }
            let mut q = [0.0; 6];
            q.copy_from_slice(&msg.data);
            for (j, limit) in q.iter().zip(&desc.joints) {
                let excess = (j - limit.upper_rad).max(limit.lower_rad - j).max(0.0);
                l.worst_limit_excess_rad = l.worst_limit_excess_rad.max(excess);
            }
            l.commands += 1;
            l.previous_command = l.last_command;
            l.last_command = Some(q);
            cmd = Some(q);
        }
        while let Ok(Some((id, request))) = set_io.receive_request() {
            log.lock()
                .unwrap()
                .set_io
                .push((request.fun, request.pin, request.state));
            set_io
                .send_response(id, SetIoResponse { success: true })
                .unwrap();
        }
        let q = {
            let mut l = log.lock().unwrap();
            // Integrate the command: a servo with a speed bound.
            if let Some(target) = cmd {
                let max_step = FakeUr::MAX_SPEED_RAD_S * dt_s;
                for (q, t) in l.q.iter_mut().zip(target) {
                    *q += (t - *q).clamp(-max_step, max_step);
                }
            }
            l.q
        };
        let stamp_ns = start.elapsed().as_nanos() as i64;
        if c.publish_joint_states {
            joint_states
                .publish(JointState {
                    header: Header::new(stamp_ns, ""),
                    name: sorted.iter().map(|(_, n)| (*n).to_owned()).collect(),
                    position: sorted.iter().map(|(i, _)| q[*i]).collect(),
                    velocity: vec![0.0; 6],
                    effort: vec![0.0; 6],
                })
                .unwrap();
        }
        if tick.is_multiple_of(10) {
            speed
                .publish(Float64 {
                    data: c.speed_scaling,
                })
                .unwrap();
        }
        if tick.is_multiple_of(16) {
            for (image, info) in &cameras {
                let header = Header::new(stamp_ns, "camera_color_optical_frame");
                let (w, h) = c.image_size;
                image
                    .publish(Image {
                        header: header.clone(),
                        width: w,
                        height: h,
                        encoding: "bgr8".into(),
                        is_bigendian: 0,
                        step: w * 3,
                        data: [1u8, 2, 3].repeat((w * h) as usize),
                    })
                    .unwrap();
                info.publish(CameraInfo::pinhole(header, w, h, 1.0))
                    .unwrap();
            }
        }
        tick += 1;
        let next = Duration::from_secs_f64(tick as f64 * dt_s);
        if let Some(wait) = next.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
    }
}

/// The bridge in a thread, on its own zenoh session listening on `port`.
struct BridgeProcess {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<RunReport>>,
}

impl BridgeProcess {
    fn start(cfg: BridgeConfig, port: u16) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let handle = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let bus = BusArgs::loopback("ur3", Some(port), &[]);
                fiveshot_ur3::run(&bus, &cfg, &stop, None).unwrap()
            })
        };
        Self {
            stop,
            handle: Some(handle),
        }
    }

    fn finish(mut self) -> RunReport {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.take().unwrap().join().unwrap()
    }
}

impl Drop for BridgeProcess {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// What the bus client received, drained continuously by its pump thread (an undrained
/// subscription would back-pressure the whole zenoh link, bridge included).
#[derive(Default)]
struct Seen {
    /// Joint states with their arrival time, since the last `take_joints`.
    joints: Vec<(Instant, JointState)>,
    latest_joints: Option<JointState>,
    /// Stamp of the newest joint state (s): targets are stamped with it, as senders do.
    robot_clock_s: f64,
    images: [Option<Image>; 2],
    infos: [u64; 2],
    status: Option<RobotStatus>,
    gripper: Option<GripperState>,
    events: Vec<SafetyEvent>,
}

/// A bus client (teleop / recorder stand-in).
struct Client {
    _runtime: tokio::runtime::Runtime,
    _bus: Bus,
    target: Publisher<Target>,
    seen: Arc<Mutex<Seen>>,
    stop: Arc<AtomicBool>,
    pump: Option<JoinHandle<()>>,
}

struct Subscriptions {
    joint_states: Subscriber<JointState>,
    status: Subscriber<RobotStatus>,
    safety: Subscriber<SafetyEvent>,
    gripper: Subscriber<GripperState>,
    images: Vec<Subscriber<Image>>,
    infos: Vec<Subscriber<CameraInfo>>,
}

impl Subscriptions {
    fn pump(&self, seen: &Mutex<Seen>) {
        let now = Instant::now();
        let mut seen = seen.lock().unwrap();
        for r in self.joint_states.drain().unwrap() {
            seen.latest_joints = Some(r.msg.clone());
            seen.robot_clock_s = r.msg.header.stamp.to_secs_f64();
            if seen.joints.len() < 100_000 {
                seen.joints.push((now, r.msg));
            }
        }
        if let Some(r) = self.status.drain().unwrap().pop() {
            seen.status = Some(r.msg);
        }
        if let Some(r) = self.gripper.drain().unwrap().pop() {
            seen.gripper = Some(r.msg);
        }
        seen.events
            .extend(self.safety.drain().unwrap().into_iter().map(|r| r.msg));
        for (i, (images, infos)) in self.images.iter().zip(&self.infos).enumerate() {
            if let Some(r) = images.drain().unwrap().pop() {
                seen.images[i] = Some(r.msg);
            }
            seen.infos[i] += infos.drain().unwrap().len() as u64;
        }
    }
}

impl Client {
    fn connect(port: u16) -> Self {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let bus = runtime
            .block_on(BusArgs::loopback("ur3", None, &[port]).open())
            .unwrap();
        let (target, subs) = runtime.block_on(async {
            let mut images = Vec::new();
            let mut infos = Vec::new();
            for c in Camera::ALL {
                images.push(bus.subscriber(&topics::image(c)).await.unwrap());
                infos.push(bus.subscriber(&topics::camera_info(c)).await.unwrap());
            }
            (
                bus.publisher(&topics::target()).await.unwrap(),
                Subscriptions {
                    joint_states: bus.subscriber(&topics::joint_states()).await.unwrap(),
                    status: bus.subscriber(&topics::status()).await.unwrap(),
                    safety: bus.subscriber(&topics::safety_events()).await.unwrap(),
                    gripper: bus.subscriber(&topics::gripper_state()).await.unwrap(),
                    images,
                    infos,
                },
            )
        });
        let seen = Arc::new(Mutex::new(Seen::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let pump = {
            let (seen, stop) = (seen.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    subs.pump(&seen);
                    std::thread::sleep(Duration::from_micros(200));
                }
            })
        };
        Self {
            _runtime: runtime,
            _bus: bus,
            target,
            seen,
            stop,
            pump: Some(pump),
        }
    }

    fn seen(&self) -> std::sync::MutexGuard<'_, Seen> {
        self.seen.lock().unwrap()
    }

    /// The newest joint state on the bus, waiting up to 1 s for one.
    fn latest_joints(&self) -> Option<JointState> {
        let deadline = Instant::now() + Duration::from_secs(1);
        self.seen().latest_joints = None;
        loop {
            if let Some(js) = self.seen().latest_joints.clone() {
                return Some(js);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn take_joints(&self) -> Vec<(Instant, JointState)> {
        std::mem::take(&mut self.seen().joints)
    }

    fn wait_ready(&self, timeout: Duration) -> RobotStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.seen().status.clone()
                && s.motion_enabled
            {
                return s;
            }
            assert!(Instant::now() < deadline, "the bridge never became ready");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn send(&self, q: Joints) {
        let stamp_s = self.seen().robot_clock_s;
        self.target
            .put_blocking(&joint_target(q, "test", stamp_s))
            .unwrap();
    }

    /// Streams `q` with a gripper command at 100 Hz for `duration`.
    fn stream_gripper(&self, q: Joints, opening_m: f64, duration: Duration) {
        let end = Instant::now() + duration;
        while Instant::now() < end {
            let mut target = joint_target(q, "test", self.seen().robot_clock_s);
            target.has_gripper = true;
            target.gripper_opening_m = opening_m;
            self.target.put_blocking(&target).unwrap();
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The bus gripper state's measured opening, once it equals `opening_m` (up to 2 s).
    fn wait_gripper(&self, opening_m: f64) -> Result<(), Option<GripperState>> {
        let deadline = Instant::now() + Duration::from_secs(2);
        loop {
            let seen = self.seen().gripper.clone();
            if seen
                .as_ref()
                .is_some_and(|g| (g.opening_m - opening_m).abs() < 1e-9)
            {
                return Ok(());
            }
            if Instant::now() > deadline {
                return Err(seen);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Streams `q` at 100 Hz for `duration`.
    fn stream(&self, q: Joints, duration: Duration) {
        let end = Instant::now() + duration;
        while Instant::now() < end {
            self.send(q);
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn events(&self) -> Vec<SafetyEvent> {
        std::mem::take(&mut self.seen().events)
    }
}

impl Drop for Client {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(p) = self.pump.take() {
            let _ = p.join();
        }
    }
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn test_config() -> BridgeConfig {
    BridgeConfig::for_model(RobotModel::Ur3e)
}

/// The Robotiq on the tool output, as the shipped `ur3.toml` has it.
fn tool_io_gripper() -> GripperConfig {
    GripperConfig::ToolIo {
        service: "/io_and_status_controller/set_io".into(),
        pin: 16,
        high_closes: true,
    }
}

/// Bus target -> DDS command -> fake driver -> joint states -> bus, with cameras relayed.
#[test]
fn round_trip_through_a_fake_ur_driver() {
    in_netns("round_trip_through_a_fake_ur_driver", || {
        let fake = FakeUr::start(HOME_JOINTS);
        let port = free_port();
        let cfg = BridgeConfig {
            gripper: tool_io_gripper(),
            ..test_config()
        };
        let bridge = BridgeProcess::start(cfg, port);
        let client = Client::connect(port);
        let status = client.wait_ready(Duration::from_secs(10));
        assert_eq!(
            (status.driver.as_str(), status.safety_mode.as_str()),
            ("ur3-ros2", "NORMAL")
        );
        let js = client.latest_joints().expect("joint states on the bus");
        assert_eq!(js.name, JOINT_NAMES.map(String::from).to_vec());
        assert!(max_diff(&js.position, &HOME_JOINTS) < 1e-9, "{js:?}");

        // Latency: a target at rest until the first joint state on the bus that moved.
        let mut latencies_ms = Vec::new();
        let mut q_goal = HOME_JOINTS;
        for rep in 0..5 {
            let start_q = client.latest_joints().map(|j| j.position).unwrap();
            q_goal[5] += if rep % 2 == 0 { 0.05 } else { -0.05 };
            client.take_joints();
            let t0 = Instant::now();
            client.send(q_goal);
            let mut moved = None;
            while moved.is_none() && t0.elapsed() < Duration::from_secs(2) {
                for (at, js) in client.take_joints() {
                    if moved.is_none() && max_diff(&js.position, &start_q) > 0.0 {
                        moved = Some(at - t0);
                    }
                }
                if t0.elapsed() > Duration::from_millis(10) {
                    client.send(q_goal);
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            latencies_ms.push(moved.expect("the arm never moved").as_secs_f64() * 1e3);
            client.stream(q_goal, Duration::from_millis(500));
        }
        latencies_ms.sort_by(f64::total_cmp);
        println!(
            "round trip target -> DDS command -> fake joint state -> bus: min {:.2} ms, median {:.2} ms, max {:.2} ms (5 runs)",
            latencies_ms[0], latencies_ms[2], latencies_ms[4]
        );
        assert!(latencies_ms[2] < 50.0, "{latencies_ms:?}");

        // A bigger move is reached and the bus reports it.
        q_goal[0] += 0.2;
        q_goal[1] -= 0.1;
        client.stream(q_goal, Duration::from_millis(1500));
        std::thread::sleep(Duration::from_millis(20));
        let js = client.latest_joints().unwrap();
        assert!(max_diff(&js.position, &q_goal) < 1e-3, "{js:?}");
        assert!(max_diff(&fake.log().q, &q_goal) < 1e-3);

        for (i, camera) in Camera::ALL.iter().enumerate() {
            let seen = client.seen();
            let img = seen.images[i].as_ref().expect("image");
            assert_eq!(img.encoding, "rgb8");
            assert_eq!(img.data[..3], [3, 2, 1], "bgr8 swapped to rgb8");
            assert_eq!(
                img.header.frame_id,
                format!("{camera}_camera_color_optical_frame")
            );
            assert!(
                seen.infos[i] > 10,
                "{camera}: {} camera_info",
                seen.infos[i]
            );
        }
        // The gripper closes and opens through set_io on tool output 16 (high closes): the
        // fake driver's log of decoded calls is the proof (the bus state falls back to the
        // commanded opening until the robot confirms one).
        client.stream_gripper(q_goal, 0.0, Duration::from_millis(300));
        client.wait_gripper(0.0).expect("gripper closed on the bus");
        client.stream_gripper(q_goal, 0.085, Duration::from_millis(300));
        client.wait_gripper(0.085).expect("gripper open on the bus");
        let calls = fake.log().set_io;
        // At start the bridge sends the open state it assumes, then each change.
        assert_eq!(
            calls,
            [(1, 16, 0.0), (1, 16, 1.0), (1, 16, 0.0)],
            "set_io calls (fun, pin, state)"
        );
        // Shut down mid-move: the bridge brakes before it exits, the last commands are at rest.
        let mut q_far = q_goal;
        q_far[0] += 1.0;
        client.stream(q_far, Duration::from_millis(300));
        let report = bridge.finish();
        println!("{report:?}");
        let log = fake.log();
        let (last, previous) = (log.last_command.unwrap(), log.previous_command.unwrap());
        assert!(
            max_diff(&last, &previous) < 1e-5,
            "ended moving: {previous:?} -> {last:?}"
        );
        assert!(
            max_diff(&last, &q_goal) > 0.05,
            "did not move before the shutdown"
        );
        assert_eq!(report.bus_dropped, 0);
        assert_eq!(fake.log().bad_commands, 0);
        assert!(report.frames.iter().all(|&n| n > 10), "{report:?}");
    });
}

/// Program stop, protective stop, stale joint states and a dead target stream each stop the
/// command stream; recovery restarts from where the arm is, without a jump.
#[test]
fn holds_when_the_robot_stops_executing_or_inputs_die() {
    in_netns("holds_when_the_robot_stops_executing_or_inputs_die", || {
        let fake = FakeUr::start(HOME_JOINTS);
        let port = free_port();
        let _bridge = BridgeProcess::start(test_config(), port);
        let client = Client::connect(port);
        client.wait_ready(Duration::from_secs(10));
        let mut far = HOME_JOINTS;
        far[0] += 1.0;

        type Spoil = fn(&mut FakeControls);
        let cases: [(&str, Spoil, Spoil); 3] = [
            (
                "program stopped",
                |c| c.program_running = false,
                |c| c.program_running = true,
            ),
            (
                "protective stop",
                |c| c.safety_mode = SafetyMode::PROTECTIVE_STOP,
                |c| c.safety_mode = SafetyMode::NORMAL,
            ),
            (
                "joint states stale",
                |c| c.publish_joint_states = false,
                |c| c.publish_joint_states = true,
            ),
        ];
        for (name, spoil, repair) in cases {
            client.stream(far, Duration::from_millis(300));
            let moving = fake.log().commands;
            fake.set(spoil);
            // The stream goes on, the commands stop (50 ms joint-state timeout at most).
            client.stream(far, Duration::from_millis(150));
            let after = fake.log().commands;
            client.stream(far, Duration::from_millis(300));
            assert_eq!(fake.log().commands, after, "{name}: still streaming");
            assert!(after > moving, "{name}: never moved");
            let events = client.events();
            assert!(
                events
                    .iter()
                    .any(|e| e.rule == "robot_not_ready" && e.action == SafetyEvent::STOPPED),
                "{name}: {events:?}"
            );
            let q_held = fake.log().q;
            fake.set(repair);
            client.stream(far, Duration::from_millis(100));
            // The first command after recovery is where the arm stood.
            let log = fake.log();
            assert!(log.commands > after, "{name}: did not resume");
            let _ = client.events();
            assert!(
                max_diff(&log.q, &q_held) < 0.05,
                "{name}: jumped from {q_held:?} to {:?}",
                log.q
            );
            far[0] = if far[0] > HOME_JOINTS[0] {
                HOME_JOINTS[0] - 1.0
            } else {
                HOME_JOINTS[0] + 1.0
            };
        }

        // The target stream dies: the watchdog brakes, then the commands stop.
        client.stream(far, Duration::from_millis(300));
        let t_last = Instant::now();
        std::thread::sleep(Duration::from_millis(600));
        let n = fake.log().commands;
        std::thread::sleep(Duration::from_millis(300));
        assert_eq!(
            fake.log().commands,
            n,
            "still streaming after the targets died"
        );
        assert!(t_last.elapsed() < Duration::from_secs(2));
        let events = client.events();
        assert!(events.iter().any(|e| e.rule == "watchdog"), "{events:?}");
        assert!(
            max_diff(&fake.log().q, &far) > 0.1,
            "reached the target anyway"
        );
    });
}

/// Out-of-limit and NaN targets are refused with a safety event; no command ever leaves the
/// joint limits; the speed scaling slows the arm.
#[test]
fn limits_hold_and_speed_scaling_is_honoured() {
    in_netns("limits_hold_and_speed_scaling_is_honoured", || {
        let fake = FakeUr::start(HOME_JOINTS);
        let port = free_port();
        let _bridge = BridgeProcess::start(test_config(), port);
        let client = Client::connect(port);
        client.wait_ready(Duration::from_secs(10));
        let mut beyond = HOME_JOINTS;
        beyond[2] = 3.5; // elbow: +-pi
        client.stream(beyond, Duration::from_millis(200));
        let mut nan = HOME_JOINTS;
        nan[4] = f64::NAN;
        client.stream(nan, Duration::from_millis(100));
        std::thread::sleep(Duration::from_millis(50));
        let events = client.events();
        assert!(
            events
                .iter()
                .any(|e| e.rule == "out_of_limit" && e.joint == "elbow_joint"),
            "{events:?}"
        );
        assert!(events.iter().any(|e| e.rule == "non_finite"), "{events:?}");
        let log = fake.log();
        assert_eq!(log.worst_limit_excess_rad, 0.0);
        assert!(
            max_diff(&log.q, &HOME_JOINTS) < 1e-9,
            "moved on refused targets"
        );

        // Half speed: the same move takes longer.
        let travel = |scaling: f64, sign: f64| {
            fake.set(|c| c.speed_scaling = scaling);
            std::thread::sleep(Duration::from_millis(100));
            let q0 = fake.log().q;
            let mut goal = q0;
            goal[0] += sign * 1.0;
            client.stream(goal, Duration::from_millis(400));
            let moved = (fake.log().q[0] - q0[0]).abs();
            client.stream(goal, Duration::from_millis(2000));
            moved
        };
        let full = travel(1.0, 1.0);
        let half = travel(0.5, -1.0);
        println!("travel in 0.4 s: {full:.3} rad at scaling 1, {half:.3} rad at 0.5");
        assert!(half < 0.7 * full, "full {full}, half {half}");
    });
}

/// What the bridge announces on the DDS graph: the standard ROS 2 type names.
#[test]
fn dds_type_names_are_the_standard_ones() {
    in_netns("dds_type_names_are_the_standard_ones", || {
        let port = free_port();
        let bridge = BridgeProcess::start(test_config(), port);
        let observer = RosNode::new(0, "observer").unwrap();
        let expected = [
            ("rt/joint_states", "sensor_msgs::msg::dds_::JointState_"),
            (
                "rt/forward_position_controller/commands",
                "std_msgs::msg::dds_::Float64MultiArray_",
            ),
            (
                "rt/speed_scaling_state_broadcaster/speed_scaling",
                "std_msgs::msg::dds_::Float64_",
            ),
            (
                "rt/io_and_status_controller/robot_mode",
                "ur_dashboard_msgs::msg::dds_::RobotMode_",
            ),
            (
                "rt/io_and_status_controller/safety_mode",
                "ur_dashboard_msgs::msg::dds_::SafetyMode_",
            ),
            (
                "rt/io_and_status_controller/robot_program_running",
                "std_msgs::msg::dds_::Bool_",
            ),
            (
                "rt/tcp_pose_broadcaster/pose",
                "geometry_msgs::msg::dds_::PoseStamped_",
            ),
            (
                "rt/camera/front/color/image_raw",
                "sensor_msgs::msg::dds_::Image_",
            ),
            (
                "rt/camera/wrist/color/camera_info",
                "sensor_msgs::msg::dds_::CameraInfo_",
            ),
        ];
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let found = observer.context().discovered_topics();
            let missing: Vec<_> = expected
                .iter()
                .filter(|(name, ty)| !found.iter().any(|t| t.name == *name && t.type_name == *ty))
                .collect();
            if missing.is_empty() {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "not announced: {missing:?}; found {:?}",
                found
                    .iter()
                    .map(|t| (&t.name, &t.type_name))
                    .collect::<Vec<_>>()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        // Nothing to follow: no joint states, so nothing was streamed.
        let report = bridge.finish();
        assert_eq!(report.commands, 0);
    });
}

/// A fake UR driver on Eclipse Cyclone DDS (Python), the UR driver's middleware being
/// rmw_cyclonedds_cpp: the bridge discovers it, relays its joint states and cameras, streams
/// position commands to it, honours its gates, and drives the gripper through its `set_io`
/// service with the Cyclone request header (which `rmw = "rmw_fastrtps_cpp"` cannot decode).
#[test]
fn round_trip_through_a_cyclone_dds_ur_driver() {
    in_netns("round_trip_through_a_cyclone_dds_ur_driver", || {
        let Some(mut fake) = CycloneFake::start() else {
            return;
        };
        let port = free_port();
        let cfg = BridgeConfig {
            rmw: Rmw::RmwCycloneddsCpp,
            gripper: tool_io_gripper(),
            ..test_config()
        };
        let _bridge = BridgeProcess::start(cfg, port);
        let client = Client::connect(port);
        let status = client.wait_ready(Duration::from_secs(20));
        assert_eq!(status.safety_mode, "NORMAL");
        let js = client.latest_joints().expect("joint states on the bus");
        assert_eq!(js.name, JOINT_NAMES.map(String::from).to_vec());
        assert!(max_diff(&js.position, &HOME_JOINTS) < 1e-9, "{js:?}");
        // Joint states at the fake's 500 Hz on the bus.
        client.take_joints();
        std::thread::sleep(Duration::from_secs(1));
        let rate = client.take_joints().len();
        assert!(rate > 400, "{rate} joint states on the bus in 1 s");

        // Position commands out: the fake integrates them.
        let mut goal = HOME_JOINTS;
        goal[0] += 0.3;
        client.stream(goal, Duration::from_millis(1000));
        let (commands, bad, q) = fake.report();
        assert!(commands > 50, "{commands} commands");
        assert_eq!(bad, 0);
        assert!(max_diff(&q, &goal) < 1e-3, "{q:?}");
        let js = client.latest_joints().unwrap();
        assert!(max_diff(&js.position, &goal) < 1e-3, "{js:?}");

        // The gates: the program stops, streaming stops; it runs again, streaming resumes.
        fake.send("program 0");
        client.stream(goal, Duration::from_millis(300));
        let (stopped_at, _, _) = fake.report();
        client.stream(goal, Duration::from_millis(300));
        assert_eq!(
            fake.report().0,
            stopped_at,
            "still streaming with the program stopped"
        );
        assert!(
            client
                .events()
                .iter()
                .any(|e| e.rule == "robot_not_ready" && e.action == SafetyEvent::STOPPED)
        );
        fake.send("program 1");
        client.stream(goal, Duration::from_millis(300));
        assert!(fake.report().0 > stopped_at, "did not resume");

        // The gripper through set_io with rmw_cyclonedds_cpp's request header.
        client.stream_gripper(goal, 0.0, Duration::from_millis(300));
        client.wait_gripper(0.0).expect("gripper closed on the bus");
        client.stream_gripper(goal, 0.085, Duration::from_millis(300));
        client.wait_gripper(0.085).expect("gripper open on the bus");
        // At start the bridge sends the open state it assumes, then each change.
        assert_eq!(fake.set_io_calls(), ["1 16 0.0", "1 16 1.0", "1 16 0.0"]);
        for (i, seen) in client.seen().infos.iter().enumerate() {
            assert!(*seen > 10, "camera {i}: {seen} camera_info");
        }
    });
}

/// `fake_ur_cyclonedds.py` in the Python environment `.ci/setup` makes, driven over its stdin.
struct CycloneFake {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    lines: std::sync::mpsc::Receiver<String>,
    set_io: Vec<String>,
}

impl CycloneFake {
    /// `None` (a skip, a failure under CI) when the Python environment lacks `cyclonedds`.
    fn start() -> Option<Self> {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let python = root.join(".deps/py/bin/python3");
        let has_cyclone = Command::new(&python)
            .args(["-c", "import cyclonedds"])
            .status()
            .is_ok_and(|s| s.success());
        if !has_cyclone {
            assert!(
                std::env::var_os("CI").is_none(),
                "{} cannot import cyclonedds (run .ci/setup): CI must run this test",
                python.display()
            );
            eprintln!("no cyclonedds in {}; skipped", python.display());
            return None;
        }
        let script =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fake_ur_cyclonedds.py");
        let mut child = Command::new(&python)
            .arg(script)
            .args(HOME_JOINTS.map(|q| q.to_string()))
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let stdin = child.stdin.take().unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut fake = Self {
            child,
            stdin,
            lines,
            set_io: Vec::new(),
        };
        let first = fake.next_line(Duration::from_secs(20));
        assert_eq!(first, "ready", "the Cyclone fake did not start");
        Some(fake)
    }

    fn send(&mut self, command: &str) {
        use std::io::Write;
        writeln!(self.stdin, "{command}").unwrap();
        self.stdin.flush().unwrap();
    }

    /// The next line that is not a `set_io` call (those are kept for `set_io_calls`).
    fn next_line(&mut self, timeout: Duration) -> String {
        loop {
            let line = self
                .lines
                .recv_timeout(timeout)
                .expect("the Cyclone fake stopped answering");
            match line.strip_prefix("set_io ") {
                Some(call) => self.set_io.push(call.to_owned()),
                None => return line,
            }
        }
    }

    /// Commands received, malformed commands, and the fake's joints.
    fn report(&mut self) -> (u64, u64, Joints) {
        self.send("report");
        let line = self.next_line(Duration::from_secs(5));
        let words: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(words.first(), Some(&"report"), "{line}");
        let mut q = [0.0; 6];
        for (q, w) in q.iter_mut().zip(&words[3..]) {
            *q = w.parse().unwrap();
        }
        (words[1].parse().unwrap(), words[2].parse().unwrap(), q)
    }

    /// The `set_io` calls so far, as `FUN PIN STATE`.
    fn set_io_calls(&mut self) -> Vec<String> {
        let _ = self.report();
        self.set_io.clone()
    }
}

impl Drop for CycloneFake {
    fn drop(&mut self) {
        use std::io::Write;
        // Not `send`: a fake that died must not turn a failed test into an abort.
        let _ = writeln!(self.stdin, "quit").and_then(|()| self.stdin.flush());
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
    }
}

/// A bus peer subscribed to everything that never reads (a hung viewer) must not stall the
/// bridge's bus thread: with 320 x 240 frames its link fills within a second, the driver's
/// streams drop there, and a healthy client keeps getting 500 Hz joint states while the fake
/// driver keeps getting commands. Nothing is dropped between the control thread and the bus.
#[test]
fn a_stuck_viewer_does_not_stall_the_bridge() {
    in_netns("a_stuck_viewer_does_not_stall_the_bridge", || {
        let fake = FakeUr::start(HOME_JOINTS);
        fake.set(|c| c.image_size = (320, 240));
        let port = free_port();
        let bridge = BridgeProcess::start(test_config(), port);
        let stuck = StuckPeer::spawn(port, "fiveshot/ur3/**");
        let client = Client::connect(port);
        client.wait_ready(Duration::from_secs(10));
        let mut goal = HOME_JOINTS;
        goal[0] += 0.5;
        client.take_joints();
        let commands_before = fake.log().commands;
        let started = Instant::now();
        client.stream(goal, Duration::from_secs(4));
        let ended = Instant::now();
        let joints = client.take_joints();
        let commands = fake.log().commands - commands_before;
        let report = bridge.finish();
        assert!(
            stuck.received(),
            "the stuck peer never received anything: the test proves nothing"
        );
        // Including the stretches before the first and after the last joint state.
        let mut times = vec![started];
        times.extend(joints.iter().map(|(at, _)| *at));
        times.push(ended);
        let worst_gap = times.windows(2).map(|w| w[1] - w[0]).max().unwrap();
        println!(
            "with a stuck peer: {} joint states in 4 s on a healthy client (largest gap {worst_gap:?}), {commands} commands, {} state messages dropped before the bus",
            joints.len(),
            report.bus_dropped
        );
        assert_eq!(report.bus_dropped, 0, "{report:?}");
        assert!(
            worst_gap < Duration::from_millis(250),
            "the healthy client starved for {worst_gap:?}"
        );
        assert!(joints.len() > 1600, "{} joint states in 4 s", joints.len());
        assert!(commands > 100, "{commands} commands in 4 s");
        assert!(max_diff(&fake.log().q, &goal) < 1e-3);
    });
}

/// The entry point of [`StuckPeer`]'s process (does nothing when run as a test).
#[test]
#[ignore = "run by StuckPeer::spawn"]
fn stuck_peer_process() {
    StuckPeer::main();
}
