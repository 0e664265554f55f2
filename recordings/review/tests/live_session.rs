//! `fiveshot review --live` over a real zenoh session on loopback: a robot whose clock restarts
//! (a `sim/reset` between episodes) still reviews as one session, in order, on the session
//! timeline, with one scene segment per episode.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

mod common;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use fiveshot_bus::{BusArgs, topics};
use fiveshot_msgs::fiveshot_msgs::{ActionChunk, Attention, SkillChoice};
use fiveshot_msgs::sensor_msgs::{Image, JointState};
use fiveshot_msgs::std_msgs::Header;
use fiveshot_review::{ReviewArgs, live, paths};
use fiveshot_robot::JOINT_NAMES;

const MS: i64 = 1_000_000;

/// Every (session time, segment, capture time) row logged on `entity`, sorted by session time.
fn rows(rrd: &std::path::Path, entity: &str) -> Vec<(i64, i64, i64)> {
    let mut out = Vec::new();
    for chunk in common::entity_chunks(rrd, entity) {
        if chunk.is_static() {
            continue;
        }
        let timelines: BTreeMap<String, Vec<i64>> = chunk
            .timelines()
            .iter()
            .map(|(name, col)| (name.as_str().to_owned(), col.times_raw().to_vec()))
            .collect();
        let get = |name: &str| {
            timelines
                .get(name)
                .unwrap_or_else(|| panic!("{entity}: no {name} timeline in {:?}", timelines.keys()))
                .clone()
        };
        let (session, segment, capture) = (
            get(paths::TIMELINE_SESSION),
            get(paths::TIMELINE_SEGMENT),
            get(paths::TIMELINE_CAPTURE),
        );
        for i in 0..session.len() {
            out.push((session[i], segment[i], capture[i]));
        }
    }
    out.sort_unstable();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_with_scene_resets_reviews_in_order_on_the_session_timeline() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap();
    let robot = format!("live_seg{}", std::process::id());
    let bus = BusArgs::loopback(&robot, Some(port), &[])
        .open()
        .await
        .unwrap();
    let joints = bus.publisher(&topics::joint_states()).await.unwrap();
    let front = bus
        .publisher(&topics::image(topics::Camera::Front))
        .await
        .unwrap();
    let chunks = bus.publisher(&topics::action_chunk()).await.unwrap();
    let skills = bus.publisher(&topics::skill_choice()).await.unwrap();
    let attention = bus.publisher(&topics::attention()).await.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("session.rrd");
    let args = ReviewArgs {
        inputs: Vec::new(),
        save: Some(rrd.clone()),
        spawn: false,
        connect: None,
        live: Some(robot.clone()),
        bus_connect: vec![format!("tcp/127.0.0.1:{port}")],
        bus_config: None,
        insecure_network: false,
        robot_model: "ur3".into(),
        memory_limit: "2GB".into(),
        allow_damaged: false,
        duration_s: Some(30.0),
        skills: None,
        compare: None,
        per_code: 8,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let review = {
        let (robot, stop) = (robot.clone(), stop.clone());
        std::thread::spawn(move || live(&robot, &args, &stop))
    };
    assert!(
        joints
            .wait_for_subscribers(Duration::from_secs(10))
            .await
            .unwrap(),
        "the live review did not subscribe"
    );
    // Three episodes of 0.6 s each, the clock restarting at 0 for each (as after sim/reset),
    // with what a running policy publishes every 100 ms: a chunk, its skill and where it
    // looked (the live review shows them as an episode's review does).
    let mut interval = tokio::time::interval(Duration::from_millis(10));
    for _episode in 0..3 {
        for i in 0..60 {
            interval.tick().await;
            let stamp = i * 10 * MS;
            let msg = JointState {
                header: Header::new(stamp, "base_link"),
                name: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
                position: vec![i as f64 * 1e-3; 6],
                velocity: vec![0.0; 6],
                effort: vec![0.0; 6],
            };
            joints.put(&msg).await.unwrap();
            if i % 10 == 5 {
                let header = Header::new(stamp, "tcp");
                front
                    .put(&Image::rgb8(header.clone(), 16, 12, vec![90; 16 * 12 * 3]))
                    .await
                    .unwrap();
                chunks
                    .put(&ActionChunk {
                        header: header.clone(),
                        dt_s: 0.1,
                        horizon: 1,
                        action_dim: 3,
                        action_names: vec!["dx".into(), "dy".into(), "dz".into()],
                        actions: vec![0.01, 0.0, 0.0],
                        skill_codes: vec![3, 1],
                    })
                    .await
                    .unwrap();
                skills
                    .put(&SkillChoice {
                        header: header.clone(),
                        codes: vec![3, 1],
                        probabilities: vec![0.8, 0.6],
                    })
                    .await
                    .unwrap();
                attention
                    .put(&Attention {
                        header,
                        cameras: vec!["front".into(), "wrist".into()],
                        queries: 1,
                        rows: 1,
                        cols: 2,
                        weights: vec![0.7, 0.1, 0.1, 0.1],
                    })
                    .await
                    .unwrap();
            }
        }
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    stop.store(true, Ordering::Relaxed);
    let logged = tokio::task::spawn_blocking(move || review.join().unwrap())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(logged.segments, 2, "two restarts of the clock");
    assert!(logged.joint_states >= 170, "{logged:?}");
    // The policy's side, live: 18 steps published (events may drop under load, most arrive).
    assert!(logged.predicted_paths >= 12, "{logged:?}");
    assert!(logged.skill_choices >= 12, "{logged:?}");
    // Overlays on the front camera, whose size the first frame gave (no wrist frames: none).
    assert!(logged.attention_overlays >= 12, "{logged:?}");
    assert_eq!(logged.camera_sizes.get("front"), Some(&(16, 12)));

    let rows = rows(&rrd, &paths::joint_position(JOINT_NAMES[0]));
    assert!(rows.len() >= 170, "{}", rows.len());
    // On the session timeline the segments come in order, and within a segment so does the
    // capture time: scrubbing the session plays the three episodes one after the other.
    for w in rows.windows(2) {
        let ((_, seg_a, cap_a), (_, seg_b, cap_b)) = (w[0], w[1]);
        assert!(
            seg_b > seg_a || (seg_b == seg_a && cap_b >= cap_a),
            "{:?} then {:?}",
            w[0],
            w[1]
        );
    }
    let segments: std::collections::BTreeSet<i64> = rows.iter().map(|r| r.1).collect();
    assert_eq!(segments.into_iter().collect::<Vec<_>>(), [0, 1, 2]);
    drop(bus);
}
