//! Two real zenoh sessions on loopback stream joint states at 500 Hz and two 640x480 rgb8
//! cameras at 30 Hz: nothing lost, nothing reordered, every payload decodes.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::time::Duration;

use fiveshot_bus::{Bus, BusArgs, Camera, Publisher, Subscriber, topics};
use fiveshot_integration::free_port;
use fiveshot_integration::stuck_peer::StuckPeer;
use fiveshot_msgs::Message;
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;

const SECONDS: u64 = 3;
const JOINT_RATE_HZ: u64 = 500;
const TICKS: u64 = SECONDS * JOINT_RATE_HZ;
/// Every 17th 2 ms tick: 29.4 Hz.
const FRAME_EVERY: u64 = 17;

fn frame(seq: u64, camera: Camera) -> Image {
    let offset = if camera == Camera::Front { 0 } else { 101 };
    let data = (0..640 * 480 * 3)
        .map(|i| ((seq + offset + i as u64 / 997) % 251) as u8)
        .collect();
    Image::rgb8(
        Header::new(seq as i64, format!("{camera}_camera")),
        640,
        480,
        data,
    )
}

async fn collect<M: Message>(
    sub: Subscriber<M>,
    expected: u64,
    seq_of: fn(&M) -> u64,
) -> Vec<(u64, M)> {
    let mut out = Vec::new();
    while (out.len() as u64) < expected {
        match tokio::time::timeout(Duration::from_secs(10), sub.recv_checked()).await {
            Ok(Ok(Ok(r))) => out.push((seq_of(&r.msg), r.msg)),
            Ok(Ok(Err(e))) => panic!("payload did not decode: {e}"),
            Ok(Err(e)) => panic!("{e}"),
            Err(_) => break,
        }
    }
    out
}

/// Two sessions on a fresh loopback port (returned): the first listens, the second connects
/// to it.
async fn two_sessions(robot: &str) -> (Bus, Bus, u16) {
    let port = free_port();
    let listening = BusArgs::loopback(robot, Some(port), &[])
        .open()
        .await
        .unwrap();
    let connecting = BusArgs::loopback(robot, None, &[port])
        .open()
        .await
        .unwrap();
    (listening, connecting, port)
}

/// Publishes [`TICKS`] joint states at [`JOINT_RATE_HZ`] (stamp and `position[0] * 1e3` = the
/// tick) and a frame per camera every [`FRAME_EVERY`] ticks (stamp = the frame's sequence
/// number); returns the slowest tick's puts.
async fn publish_streams(
    js_pub: &Publisher<JointState>,
    front_pub: &Publisher<Image>,
    wrist_pub: &Publisher<Image>,
) -> Duration {
    let mut slowest = Duration::ZERO;
    let mut interval = tokio::time::interval(Duration::from_micros(1_000_000 / JOINT_RATE_HZ));
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let names: Vec<String> = (1..=6).map(|i| format!("joint_{i}")).collect();
    for tick in 0..TICKS {
        interval.tick().await;
        let put_start = std::time::Instant::now();
        let js = JointState {
            header: Header::new(tick as i64, "base_link"),
            name: names.clone(),
            position: vec![tick as f64 * 1e-3; 6],
            velocity: vec![1e-3; 6],
            effort: vec![0.0; 6],
        };
        js_pub.put(&js).await.unwrap();
        if tick % FRAME_EVERY == 0 {
            let seq = tick / FRAME_EVERY;
            front_pub.put(&frame(seq, Camera::Front)).await.unwrap();
            wrist_pub.put(&frame(seq, Camera::Wrist)).await.unwrap();
        }
        slowest = slowest.max(put_start.elapsed());
    }
    slowest
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joint_states_and_two_cameras_stream_without_loss() {
    let (driver, reader, _) = two_sessions("stream_test").await;

    let js_sub = reader.subscriber(&topics::joint_states()).await.unwrap();
    let front_sub = reader
        .subscriber(&topics::image(Camera::Front))
        .await
        .unwrap();
    let wrist_sub = reader
        .subscriber(&topics::image(Camera::Wrist))
        .await
        .unwrap();
    let js_pub = driver.publisher(&topics::joint_states()).await.unwrap();
    let front_pub = driver
        .publisher(&topics::image(Camera::Front))
        .await
        .unwrap();
    let wrist_pub = driver
        .publisher(&topics::image(Camera::Wrist))
        .await
        .unwrap();
    for p in [
        js_pub
            .wait_for_subscribers(Duration::from_secs(5))
            .await
            .unwrap(),
        front_pub
            .wait_for_subscribers(Duration::from_secs(5))
            .await
            .unwrap(),
        wrist_pub
            .wait_for_subscribers(Duration::from_secs(5))
            .await
            .unwrap(),
    ] {
        assert!(p, "subscriber not matched within 5 s");
    }

    let frames = TICKS.div_ceil(FRAME_EVERY);
    let seq_of_js = |m: &JointState| m.header.stamp.to_nanos() as u64;
    let seq_of_img = |m: &Image| m.header.stamp.to_nanos() as u64;
    let js_task = tokio::spawn(collect(js_sub, TICKS, seq_of_js));
    let front_task = tokio::spawn(collect(front_sub, frames, seq_of_img));
    let wrist_task = tokio::spawn(collect(wrist_sub, frames, seq_of_img));

    publish_streams(&js_pub, &front_pub, &wrist_pub).await;

    let js = js_task.await.unwrap();
    assert_eq!(js.len() as u64, TICKS, "joint states lost");
    for (i, (seq, msg)) in js.iter().enumerate() {
        assert_eq!(*seq, i as u64, "joint states out of order");
        assert_eq!(msg.position[0], i as f64 * 1e-3);
    }
    for (camera, task) in [(Camera::Front, front_task), (Camera::Wrist, wrist_task)] {
        let got = task.await.unwrap();
        assert_eq!(got.len() as u64, frames, "{camera} frames lost");
        for (i, (seq, img)) in got.iter().enumerate() {
            assert_eq!(*seq, i as u64, "{camera} frames out of order");
            img.validate().unwrap();
            assert_eq!(
                img.data,
                frame(*seq, camera).data,
                "{camera} frame {seq} corrupted"
            );
        }
    }
    driver.close().await.unwrap();
    reader.close().await.unwrap();
}

/// A peer subscribed to everything that never reads (a hung viewer, a Python script paused in
/// a debugger) must not stall the publisher or starve the other readers: driver streams drop
/// at a congested link instead of blocking every put (`Topic` congestion control). The
/// healthy reader still gets every message, on time.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stuck_subscriber_does_not_stall_the_publisher_or_other_readers() {
    let robot = "stuck_test";
    let (driver, reader, port) = two_sessions(robot).await;
    // Holds one sample and then blocks its session's receive path, as a full Python queue does.
    let stuck = StuckPeer::spawn(port, &format!("fiveshot/{robot}/**"));

    let js_sub = reader.subscriber(&topics::joint_states()).await.unwrap();
    let front_sub = reader
        .subscriber(&topics::image(Camera::Front))
        .await
        .unwrap();
    let js_pub = driver.publisher(&topics::joint_states()).await.unwrap();
    let front_pub = driver
        .publisher(&topics::image(Camera::Front))
        .await
        .unwrap();
    let wrist_pub = driver
        .publisher(&topics::image(Camera::Wrist))
        .await
        .unwrap();
    assert!(
        js_pub
            .wait_for_subscribers(Duration::from_secs(5))
            .await
            .unwrap()
            && front_pub
                .wait_for_subscribers(Duration::from_secs(5))
                .await
                .unwrap()
    );
    // Both readers' subscriptions have reached the driver.
    tokio::time::sleep(Duration::from_millis(300)).await;

    let arrivals = |sub: Subscriber<JointState>| async move {
        let mut out = Vec::new();
        while let Ok(Some(r)) = tokio::time::timeout(Duration::from_secs(10), sub.recv()).await {
            out.push((
                std::time::Instant::now(),
                r.msg.header.stamp.to_nanos() as u64,
            ));
            if out.len() as u64 == TICKS {
                break;
            }
        }
        out
    };
    let js_task = tokio::spawn(arrivals(js_sub));
    let frames = TICKS.div_ceil(FRAME_EVERY);
    let front_task = tokio::spawn(collect(front_sub, frames, |m: &Image| {
        m.header.stamp.to_nanos() as u64
    }));

    let started = std::time::Instant::now();
    let slowest_put = publish_streams(&js_pub, &front_pub, &wrist_pub).await;
    let took = started.elapsed();

    let js = js_task.await.unwrap();
    let front = front_task.await.unwrap();
    // The stuck peer was connected and received (then stopped reading).
    assert!(
        stuck.received(),
        "the stuck peer never received anything: the test proves nothing"
    );
    let worst_gap = js
        .windows(2)
        .map(|w| w[1].0 - w[0].0)
        .max()
        .unwrap_or_default();
    println!(
        "with a stuck peer: {TICKS} ticks published in {took:?} (slowest tick {slowest_put:?}); \
         healthy reader: {} joint states (largest gap {worst_gap:?}), {} of {frames} frames",
        js.len(),
        front.len()
    );
    assert_eq!(
        js.len() as u64,
        TICKS,
        "the healthy reader lost joint states"
    );
    assert!(
        js.iter().enumerate().all(|(i, (_, seq))| *seq == i as u64),
        "joint states out of order"
    );
    assert_eq!(front.len() as u64, frames, "the healthy reader lost frames");
    assert!(
        took < Duration::from_secs(SECONDS) + Duration::from_millis(500),
        "the publisher stalled: {took:?} for {SECONDS} s of data (slowest tick {slowest_put:?})"
    );
    assert!(
        worst_gap < Duration::from_millis(250),
        "the healthy reader starved for {worst_gap:?}"
    );
    drop(stuck);
    for bus in [reader, driver] {
        bus.close().await.unwrap();
    }
}

/// The entry point of [`StuckPeer`]'s process (does nothing when run as a test).
#[test]
#[ignore = "run by StuckPeer::spawn"]
fn stuck_peer_process() {
    StuckPeer::main();
}

/// A malformed payload on a typed key is reported with the key and type; the subscriber keeps
/// delivering the next good message.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_payload_names_key_and_type_and_subscription_survives() {
    let (a, b, _) = two_sessions("bad_input").await;
    let sub = b.subscriber(&topics::joint_states()).await.unwrap();
    let publ = a.publisher(&topics::joint_states()).await.unwrap();
    assert!(
        publ.wait_for_subscribers(Duration::from_secs(5))
            .await
            .unwrap()
    );

    publ.put_raw(vec![0x00, 0x01, 0x00, 0x00, 0xff])
        .await
        .unwrap();
    let good = JointState {
        header: Header::new(7, "base_link"),
        ..JointState::default()
    };
    publ.put(&good).await.unwrap();

    let first = tokio::time::timeout(Duration::from_secs(5), sub.recv_checked())
        .await
        .unwrap()
        .unwrap();
    let err = first.unwrap_err().to_string();
    assert!(err.contains("fiveshot/bad_input/joint_states"), "{err}");
    assert!(err.contains("sensor_msgs/msg/JointState"), "{err}");
    let second = tokio::time::timeout(Duration::from_secs(5), sub.recv())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(second.msg, good);
}

/// With no endpoints, the first session becomes the loopback hub on 7447 and the second
/// connects to it. Runs only where 7447 is free (elsewhere skips, saying so; fails under CI).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn default_flags_meet_on_the_loopback_hub() {
    if std::net::TcpListener::bind("127.0.0.1:7447").is_err() {
        prerequisite_missing("127.0.0.1:7447 is in use (the default-hub test needs it)");
        return;
    }
    let args = BusArgs {
        robot: "hub_test".into(),
        ..BusArgs::default()
    };
    let first = args.open().await.unwrap();
    let second = args.open().await.unwrap();
    let sub = first.subscriber(&topics::clock()).await.unwrap();
    let publ = second.publisher(&topics::clock()).await.unwrap();
    assert!(
        publ.wait_for_subscribers(Duration::from_secs(5))
            .await
            .unwrap()
    );
    let clock = fiveshot_msgs::rosgraph_msgs::Clock {
        clock: fiveshot_msgs::builtin_interfaces::Time { sec: 3, nanosec: 0 },
    };
    publ.put(&clock).await.unwrap();
    let got = tokio::time::timeout(Duration::from_secs(5), sub.recv())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(got.msg, clock);
}

/// Control requests over two sessions: an answer, a refusal (naming the server's message), and
/// a request nobody answers in time, which is `NoReply` naming the key and the timeout (zenoh
/// answers it with an error reply of its own, which once read as a refusal "Timeout").
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn control_requests_are_answered_refused_or_time_out() {
    let (server, client, _) = two_sessions("control_test").await;
    let control = server.serve_control("sim/reset").await.unwrap();
    let answering = tokio::spawn(async move {
        let mut answered = 0;
        while answered < 2 {
            for request in control.drain().unwrap() {
                if request.payload() == b"ok" {
                    request.reply(b"done".to_vec()).await.unwrap();
                } else {
                    request.refuse("no such task").await.unwrap();
                }
                answered += 1;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        control
    });
    // Queryables are declared asynchronously: retry until the first answer arrives.
    let mut reply = None;
    for _ in 0..100 {
        match client
            .request("sim/reset", b"ok".to_vec(), Duration::from_millis(500))
            .await
        {
            Ok(r) => {
                reply = Some(r);
                break;
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    }
    assert_eq!(reply.as_deref(), Some(&b"done"[..]));
    let err = client
        .request("sim/reset", b"bad".to_vec(), Duration::from_secs(2))
        .await
        .unwrap_err();
    assert!(
        matches!(&err, fiveshot_bus::BusError::Refused { message, .. } if message == "no such task"),
        "{err}"
    );
    // The server stops answering (it still serves the key): the request times out.
    let _control = answering.await.unwrap();
    let err = client
        .request("sim/reset", b"ok".to_vec(), Duration::from_millis(300))
        .await
        .unwrap_err();
    assert!(
        matches!(&err, fiveshot_bus::BusError::NoReply { key, .. } if key.ends_with("control_test/sim/reset")),
        "{err}"
    );
    assert!(err.to_string().contains("0.3 s"), "{err}");
    client.close().await.unwrap();
    server.close().await.unwrap();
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
