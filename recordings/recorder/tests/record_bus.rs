//! The recorder end to end over real zenoh sessions on loopback: a test driver publishes joint
//! states, two cameras, camera info and status; episode events start, end, discard and
//! re-record episodes; the files that come out are checked message by message.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::net::TcpListener;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use fiveshot_bus::{Bus, BusArgs, Camera, Publisher, topics};
use fiveshot_msgs::fiveshot_msgs::{EpisodeEvent, RobotStatus};
use fiveshot_msgs::sensor_msgs::{CameraInfo, Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recorder::{RecordArgs, RecordSummary, record_with_stop};
use fiveshot_recordings::{EpisodeFile, ImageFormat, Label, list_table, verify_dir};

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap()
}

struct Driver {
    joints: Publisher<JointState>,
    front: Publisher<Image>,
    wrist: Publisher<Image>,
    events: Publisher<EpisodeEvent>,
    tick: i64,
    /// Incompressible frames (to fill a disk).
    noise: bool,
}

const MS: i64 = 1_000_000;

impl Driver {
    async fn new(bus: &Bus) -> Self {
        let d = Self {
            joints: bus.publisher(&topics::joint_states()).await.unwrap(),
            front: bus.publisher(&topics::image(Camera::Front)).await.unwrap(),
            wrist: bus.publisher(&topics::image(Camera::Wrist)).await.unwrap(),
            events: bus.publisher(&topics::episode_events()).await.unwrap(),
            tick: 0,
            noise: false,
        };
        for ok in [
            d.joints
                .wait_for_subscribers(Duration::from_secs(10))
                .await
                .unwrap(),
            d.front
                .wait_for_subscribers(Duration::from_secs(10))
                .await
                .unwrap(),
            d.wrist
                .wait_for_subscribers(Duration::from_secs(10))
                .await
                .unwrap(),
            d.events
                .wait_for_subscribers(Duration::from_secs(10))
                .await
                .unwrap(),
        ] {
            assert!(ok, "the recorder did not subscribe within 10 s");
        }
        d
    }

    /// Streams `ms` of joint states at 100 Hz and both cameras at ~33 Hz (every 3rd tick);
    /// returns (joint states, frames per camera) published.
    async fn stream(&mut self, ms: i64) -> (u64, u64) {
        let (mut js, mut frames) = (0, 0);
        let mut interval = tokio::time::interval(Duration::from_millis(10));
        for _ in 0..ms / 10 {
            interval.tick().await;
            let stamp = self.tick * 10 * MS;
            let msg = JointState {
                header: Header::new(stamp, "base_link"),
                name: vec!["shoulder_pan_joint".into()],
                position: vec![self.tick as f64],
                velocity: vec![0.0],
                effort: vec![0.0],
            };
            self.joints.put(&msg).await.unwrap();
            js += 1;
            if self.tick % 3 == 0 {
                let mut x = (self.tick as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
                let data: Vec<u8> = (0..64 * 48 * 3)
                    .map(|i| {
                        if self.noise {
                            x ^= x << 13;
                            x ^= x >> 7;
                            x ^= x << 17;
                            (x >> 24) as u8
                        } else {
                            ((i + self.tick) % 256) as u8
                        }
                    })
                    .collect();
                let f = Image::rgb8(Header::new(stamp, "front_camera"), 64, 48, data.clone());
                self.front.put(&f).await.unwrap();
                let w = Image::rgb8(Header::new(stamp, "wrist_camera"), 64, 48, data);
                self.wrist.put(&w).await.unwrap();
                frames += 1;
            }
            self.tick += 1;
        }
        (js, frames)
    }

    /// Sends an event and gives the recorder time to act on it before data follows (events and
    /// data travel on different subscriptions, so their relative order is not guaranteed).
    async fn event(&self, kind: u8, index: u32, note: &str) {
        self.send_event(kind, index, note).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
    }

    /// One frame on each camera, stamped `stamp_ns`.
    async fn frame_pair(&self, stamp_ns: i64) {
        let data = vec![7u8; 64 * 48 * 3];
        let f = Image::rgb8(Header::new(stamp_ns, "front_camera"), 64, 48, data.clone());
        self.front.put(&f).await.unwrap();
        let w = Image::rgb8(Header::new(stamp_ns, "wrist_camera"), 64, 48, data);
        self.wrist.put(&w).await.unwrap();
    }

    /// Sends an event stamped at the current tick, without waiting.
    async fn send_event(&self, kind: u8, index: u32, note: &str) {
        let e = EpisodeEvent {
            header: Header::new(self.tick * 10 * MS, ""),
            kind,
            episode_index: index,
            task_id: "stack".into(),
            instruction: "stack the blocks".into(),
            seed: 11,
            tier: "paper".into(),
            operator_name: "grace".into(),
            note: note.into(),
        };
        self.events.put(&e).await.unwrap();
    }
}

/// A bus for `robot` listening on a free loopback port, and the recorder (`args`, its bus
/// connecting there) on its own thread until a QUIT event.
async fn bus_and_recorder(
    robot: &str,
    args: RecordArgs,
) -> (Bus, std::thread::JoinHandle<anyhow::Result<RecordSummary>>) {
    let port = free_port();
    let bus = BusArgs::loopback(robot, Some(port), &[])
        .open()
        .await
        .unwrap();
    let args = RecordArgs {
        bus: BusArgs::loopback(robot, None, &[port]),
        ..args
    };
    let recorder =
        std::thread::spawn(move || record_with_stop(&args, &Arc::new(AtomicBool::new(false))));
    (bus, recorder)
}

fn count(ep: &EpisodeFile, topic: &str) -> u64 {
    ep.channels
        .iter()
        .find(|c| c.topic == topic)
        .and_then(|c| c.messages)
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn episode_events_make_discard_and_never_overwrite_files() {
    let out = tempfile::tempdir().unwrap();
    let (bus, recorder) = bus_and_recorder(
        "rec_e2e",
        RecordArgs {
            out: out.path().to_owned(),
            front_format: ImageFormat::Raw,
            wrist_format: ImageFormat::Jpeg,
            flush_interval_ms: 100,
            ..RecordArgs::default()
        },
    )
    .await;
    let status = bus.publisher(&topics::status()).await.unwrap();
    let front_info = bus
        .publisher(&topics::camera_info(Camera::Front))
        .await
        .unwrap();
    let wrist_info = bus
        .publisher(&topics::camera_info(Camera::Wrist))
        .await
        .unwrap();
    let mut d = Driver::new(&bus).await;
    status
        .put(&RobotStatus {
            robot_model: "ur3e".into(),
            driver: "sim".into(),
            ..Default::default()
        })
        .await
        .unwrap();
    let info = CameraInfo::pinhole(Header::new(0, "front_camera"), 64, 48, 1.0);
    front_info.put(&info).await.unwrap();
    wrist_info.put(&info).await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;

    d.event(EpisodeEvent::START, 0, "").await;
    let first = d.stream(1000).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    d.event(EpisodeEvent::END_SUCCESS, 0, "first take").await;

    d.event(EpisodeEvent::START, 1, "").await;
    d.stream(300).await;
    d.event(EpisodeEvent::DISCARD, 1, "").await;
    assert!(!out.path().join("stack_0001.mcap").exists());
    assert!(!out.path().join("stack_0001.mcap.part").exists());

    d.event(EpisodeEvent::START, 1, "").await;
    let second = d.stream(600).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    d.event(EpisodeEvent::END_FAILURE, 1, "dropped it").await;

    // Episode 0 again (a restarted session counting from 0): the saved take is kept and the
    // new one becomes the next free index.
    d.event(EpisodeEvent::START, 0, "").await;
    let retake = d.stream(600).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    d.event(EpisodeEvent::END_SUCCESS, 0, "retake").await;
    d.event(EpisodeEvent::QUIT, 0, "").await;

    let summary = tokio::task::spawn_blocking(move || recorder.join().unwrap())
        .await
        .unwrap()
        .unwrap();
    assert!(summary.errors.is_empty(), "{:?}", summary.errors);
    assert_eq!(summary.saved.len(), 3, "first take, episode 1, retake");
    assert_eq!(summary.discarded.len(), 1);
    for s in &summary.saved {
        assert!(
            s.save_time < Duration::from_secs(1),
            "save took {:?}",
            s.save_time
        );
    }
    assert!(first.0 > 90);

    let names: Vec<_> = fiveshot_recordings::episode_paths(out.path())
        .unwrap()
        .into_iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        ["stack_0000.mcap", "stack_0001.mcap", "stack_0002.mcap"]
    );

    let check = |name: &str, label: Label, note: &str, (js, frames): (u64, u64)| {
        let ep = EpisodeFile::open(&out.path().join(name)).unwrap();
        let result = ep.result.clone().unwrap();
        assert_eq!(
            (result.label, result.note.as_str()),
            (label, note),
            "{name}"
        );
        // Nothing dropped: every message published during the episode is in the file.
        assert_eq!(count(&ep, "/joint_states"), js, "{name}");
        assert_eq!(count(&ep, "/camera/front/image"), frames, "{name}");
        assert_eq!(
            count(&ep, "/camera/wrist/image/compressed"),
            frames,
            "{name}"
        );
        assert_eq!(
            count(&ep, "/camera/front/camera_info"),
            1,
            "{name}: latched info"
        );
        assert_eq!(count(&ep, "/status"), 1, "{name}: latched status");
        assert!(
            count(&ep, "/episode/events") >= 2,
            "{name}: start and end events"
        );
        assert_eq!(ep.meta.task_id, "stack");
        assert_eq!(ep.meta.instruction, "stack the blocks");
        assert_eq!(ep.meta.operator, "grace");
        assert_eq!(ep.meta.seed, 11);
        assert_eq!(ep.meta.robot, "rec_e2e");
        assert_eq!(ep.meta.robot_model, "ur3e");
        assert_eq!(ep.meta.robot_serial, "sim");
        assert_eq!(ep.meta.image_formats["wrist"], "jpeg");
        let attachments: Vec<_> = ep.attachments.iter().map(|a| a.name.as_str()).collect();
        assert_eq!(
            attachments,
            [
                "robot.urdf",
                "camera/front/calibration.yaml",
                "camera/wrist/calibration.yaml"
            ]
        );
        let sync = ep.sync.unwrap();
        let rate = sync.topic("/joint_states").unwrap().rate_hz;
        assert!((rate - 100.0).abs() < 1.0, "{name}: {rate} Hz");
        let skew = sync
            .skews
            .iter()
            .find(|s| s.a == "front" && s.b == "wrist")
            .unwrap();
        assert_eq!(skew.max_ms, 0.0, "same stamps on both cameras");
    };
    check("stack_0000.mcap", Label::Success, "first take", first);
    check("stack_0001.mcap", Label::Failure, "dropped it", second);
    check("stack_0002.mcap", Label::Success, "retake", retake);
    assert_eq!(
        EpisodeFile::open(&out.path().join("stack_0002.mcap"))
            .unwrap()
            .meta
            .episode_index,
        2
    );

    let (text, bad) = verify_dir(out.path()).unwrap();
    assert_eq!(bad, 0, "{text}");
    let table = list_table(out.path()).unwrap();
    assert!(
        table.contains("stack_0001.mcap") && table.contains("failure"),
        "{table}"
    );
    drop(bus);
}

/// Frames stamped before the END but still on their way when it arrives (the END comes from
/// another process than the cameras) belong to the episode: the recorder waits for every
/// camera to pass the END's stamp, up to a grace period.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_in_flight_at_the_end_are_kept() {
    let out = tempfile::tempdir().unwrap();
    let (bus, recorder) = bus_and_recorder(
        "rec_late",
        RecordArgs {
            out: out.path().to_owned(),
            front_format: ImageFormat::Raw,
            wrist_format: ImageFormat::Raw,
            ..RecordArgs::default()
        },
    )
    .await;
    let mut d = Driver::new(&bus).await;
    d.event(EpisodeEvent::START, 0, "").await;
    let (_, frames) = d.stream(300).await;
    let end_ns = d.tick * 10 * MS;
    d.send_event(EpisodeEvent::END_SUCCESS, 0, "").await;
    // The last frame before the END arrives 100 ms after it, then one past the END.
    tokio::time::sleep(Duration::from_millis(100)).await;
    d.frame_pair(end_ns - 5 * MS).await;
    d.frame_pair(end_ns + 20 * MS).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    d.event(EpisodeEvent::QUIT, 0, "").await;
    let summary = tokio::task::spawn_blocking(move || recorder.join().unwrap())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(summary.saved.len(), 1, "{:?}", summary.errors);
    let ep = EpisodeFile::open(&out.path().join("stack_0000.mcap")).unwrap();
    for topic in ["/camera/front/image", "/camera/wrist/image"] {
        // The late frame is in; the one past the END ends the wait and is left out.
        let n = count(&ep, topic);
        assert_eq!(n, frames + 1, "{topic}: {frames} streamed + 1 late");
    }
    drop(bus);
}

/// Stamps of every message of `path` per topic, in file order, with their log times.
fn stamps_by_topic(path: &std::path::Path) -> std::collections::BTreeMap<String, Vec<(i64, u64)>> {
    let defs: std::collections::HashMap<_, _> = fiveshot_msgs::all_definitions()
        .into_iter()
        .map(|d| (d.name, d))
        .collect();
    let mut out: std::collections::BTreeMap<String, Vec<(i64, u64)>> = Default::default();
    let ep = EpisodeFile::open(path).unwrap();
    for m in ep.messages().unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap();
        let def = defs[schema.name.as_str()];
        if let Some(stamp) = fiveshot_recordings::format::cdr_stamp_ns(def, &m.data) {
            out.entry(m.channel.topic.clone())
                .or_default()
                .push((stamp, m.log_time));
        }
    }
    out
}

/// The two cases a rollout recorded by `fiveshot demo` showed: the latched status and camera
/// info from before a `sim/reset` (stamped 18.2 s, in an episode starting at 0), and, after the
/// END, the next scene's first messages (stamped 8-16 ms, after the reset restarted the clock)
/// arriving while the recorder waits for the cameras. Neither is written; the sync report
/// counts them; every topic's stamps and log times run forward; verify agrees.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn messages_from_outside_the_episode_are_left_out() {
    let out = tempfile::tempdir().unwrap();
    let (bus, recorder) = bus_and_recorder(
        "rec_span",
        RecordArgs {
            out: out.path().to_owned(),
            front_format: ImageFormat::Raw,
            wrist_format: ImageFormat::Raw,
            ..RecordArgs::default()
        },
    )
    .await;
    let status = bus.publisher(&topics::status()).await.unwrap();
    let front_info = bus
        .publisher(&topics::camera_info(Camera::Front))
        .await
        .unwrap();
    let mut d = Driver::new(&bus).await;
    let old_scene = 18_200 * MS;
    let status_at = |ns: i64| RobotStatus {
        header: Header::new(ns, "base_link"),
        driver: "sim".into(),
        ..Default::default()
    };
    status.put(&status_at(old_scene)).await.unwrap();
    front_info
        .put(&CameraInfo::pinhole(
            Header::new(old_scene, "front_camera"),
            64,
            48,
            1.0,
        ))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    // The scene was reset: the clock starts again at 0.
    d.event(EpisodeEvent::START, 0, "").await;
    d.stream(250).await;
    status.put(&status_at(d.tick * 10 * MS)).await.unwrap();
    d.stream(250).await;
    let end_ns = d.tick * 10 * MS;
    d.send_event(EpisodeEvent::END_SUCCESS, 0, "").await;
    // The same scene goes on past the END, then the next one starts at 0.
    let js = |ns: i64| JointState {
        header: Header::new(ns, "base_link"),
        name: vec!["shoulder_pan_joint".into()],
        position: vec![0.0],
        velocity: vec![0.0],
        effort: vec![0.0],
    };
    d.joints.put(&js(end_ns + 10 * MS)).await.unwrap();
    for ns in [8 * MS, 16 * MS] {
        d.joints.put(&js(ns)).await.unwrap();
    }
    d.frame_pair(12 * MS).await;
    status.put(&status_at(16 * MS)).await.unwrap();
    tokio::time::sleep(Duration::from_millis(600)).await;
    d.event(EpisodeEvent::QUIT, 0, "").await;
    let summary = tokio::task::spawn_blocking(move || recorder.join().unwrap())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(summary.saved.len(), 1, "{:?}", summary.errors);
    let path = out.path().join("stack_0000.mcap");
    for (topic, stamps) in stamps_by_topic(&path) {
        for (i, &(stamp, _)) in stamps.iter().enumerate() {
            assert!(
                (0..=end_ns).contains(&stamp),
                "{topic}: message {i} stamped {stamp} ns, outside 0..={end_ns}"
            );
        }
        for w in stamps.windows(2) {
            assert!(w[1].0 >= w[0].0, "{topic}: stamps run backwards: {w:?}");
            assert!(w[1].1 >= w[0].1, "{topic}: log times run backwards: {w:?}");
        }
        if topic == "/status" || topic == "/camera/front/camera_info" {
            assert_eq!(
                stamps[0].0, 0,
                "{topic}: the latched copy holds at the START"
            );
        }
    }
    let ep = EpisodeFile::open(&path).unwrap();
    assert_eq!(
        count(&ep, "/status"),
        2,
        "the latched copy and the one in the episode"
    );
    let sync = ep.sync.unwrap();
    let left = |topic: &str| {
        sync.left_out
            .iter()
            .find(|l| l.topic == topic)
            .unwrap_or_else(|| panic!("{topic} not in {:?}", sync.left_out))
            .clone()
    };
    let joints = left("/joint_states");
    assert_eq!((joints.after_end, joints.backwards), (1, 2), "{joints:?}");
    assert_eq!(left("/camera/front/image").backwards, 1);
    assert_eq!(left("/camera/wrist/image").backwards, 1);
    assert_eq!(left("/status").backwards, 1);
    let (text, bad) = verify_dir(out.path()).unwrap();
    assert_eq!(bad, 0, "{text}");
    drop(bus);
}

/// A tmpfs mounted at a fresh temp dir (needs root), unmounted on drop.
struct Tmpfs(tempfile::TempDir);

impl Tmpfs {
    fn mount(options: &str) -> Option<Self> {
        let dir = tempfile::tempdir().ok()?;
        std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", options, "tmpfs"])
            .arg(dir.path())
            .status()
            .is_ok_and(|s| s.success())
            .then_some(Self(dir))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg(self.0.path())
            .status();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_stops_the_episode_and_the_recorder_goes_on() {
    let Some(fs) = Tmpfs::mount("size=512k") else {
        prerequisite_missing("mounting a tmpfs failed (needs root)");
        return;
    };
    let (bus, recorder) = bus_and_recorder(
        "rec_full",
        RecordArgs {
            out: fs.0.path().to_owned(),
            front_format: ImageFormat::Raw,
            wrist_format: ImageFormat::Raw,
            flush_interval_ms: 50,
            ..RecordArgs::default()
        },
    )
    .await;
    let mut d = Driver::new(&bus).await;
    d.noise = true;
    d.event(EpisodeEvent::START, 0, "").await;
    // 9 KiB incompressible frames (the same on both cameras) every 30 ms: 512 KiB fills in ~2 s.
    d.stream(3000).await;
    d.event(EpisodeEvent::END_SUCCESS, 0, "").await;
    // The recorder is still there: it takes the next episode (as far as the space left allows),
    // and QUIT.
    d.event(EpisodeEvent::START, 1, "").await;
    d.event(EpisodeEvent::QUIT, 0, "").await;
    let summary = tokio::task::spawn_blocking(move || recorder.join().unwrap())
        .await
        .unwrap()
        .unwrap();
    // Episode 0 was stopped; episode 1 may fit in what is left (it holds no frames) or not.
    assert!(
        summary
            .saved
            .iter()
            .all(|s| s.path.ends_with("stack_0001.mcap")),
        "{:?}",
        summary.saved
    );
    let first = summary.errors.first().expect("the full disk was reported");
    assert!(first.contains("stack_0000.mcap.part"), "{first}");
    assert!(first.contains("No space left on device"), "{first}");
    let part = fs.0.path().join("stack_0000.mcap.part");
    let ep = EpisodeFile::open(&part).unwrap();
    assert!(!ep.complete);
    assert_eq!(ep.meta.task_id, "stack");
    assert!(ep.chunk_count > 0, "flushed chunks before the disk filled");
    drop(bus);
}

/// A prerequisite of a test is missing: under CI (`CI` set, as `.ci/run` does) that is a
/// failure, so a test cannot pass untested; elsewhere the test is skipped, saying so.
fn prerequisite_missing(what: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "{what}: CI must run this test"
    );
    eprintln!("{what}; skipped");
}
