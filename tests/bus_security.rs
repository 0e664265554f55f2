//! The secure bus sample (docs/security/): mutual TLS, user/password authentication and an
//! access-control list of exact keys per role, on the running simulator. Targets from a
//! `viewer`, on any key that reaches the arm, never move it; `teleop`'s do, on the exact key
//! only; a viewer cannot answer a query in the robot's name; a session without credentials or
//! with a certificate from another CA gets nothing in and nothing out.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::Path;
use std::time::Duration;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use fiveshot_bus::{Bus, BusArgs, Subscriber, control, topics};
use fiveshot_integration::free_port;
use fiveshot_msgs::fiveshot_msgs::{EpisodeEvent, Target};
use fiveshot_msgs::sensor_msgs::JointState;
use fiveshot_msgs::std_msgs::Header;
use fiveshot_robot::RobotModel;
use fiveshot_sim::SimArgs;
use fiveshot_sim::scene::Quality;
use zenoh::Wait;

const SAMPLE_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/security");

/// A CA (`ca.pem`), a certificate for the robot at 127.0.0.1 and a workstation's client
/// certificate signed by it, written where the samples expect them (`gen-certs.sh` makes the
/// same with openssl).
fn write_certificates(tls_dir: &Path) {
    write_ca_and_certificates(tls_dir, "fiveshot test CA");
}

/// As [`write_certificates`], from a CA called `ca_name`.
fn write_ca_and_certificates(tls_dir: &Path, ca_name: &str) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    std::fs::create_dir_all(tls_dir).unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(DnType::CommonName, ca_name);
    let ca_key = KeyPair::generate().unwrap();
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca_params, ca_key);
    std::fs::write(tls_dir.join("ca.pem"), ca_cert.pem()).unwrap();
    for (name, names) in [
        (
            "robot",
            vec!["localhost".to_owned(), "127.0.0.1".to_owned()],
        ),
        ("client", vec!["workstation".to_owned()]),
    ] {
        let mut params = CertificateParams::new(names).unwrap();
        params.distinguished_name.push(DnType::CommonName, name);
        let key = KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &issuer).unwrap();
        std::fs::write(tls_dir.join(format!("{name}.pem")), cert.pem()).unwrap();
        std::fs::write(tls_dir.join(format!("{name}.key")), key.serialize_pem()).unwrap();
    }
}

/// The committed sample `name`, with its /etc/fiveshot paths and port moved into `dir`.
fn sample_config(dir: &Path, name: &str, port: u16) -> std::path::PathBuf {
    let text = std::fs::read_to_string(Path::new(SAMPLE_DIR).join(name)).unwrap();
    let text = text
        .replace("/etc/fiveshot/", &format!("{}/", dir.display()))
        .replace("127.0.0.1:7447", &format!("127.0.0.1:{port}"));
    let out = dir.join(name);
    std::fs::write(&out, text).unwrap();
    out
}

fn args_with(config: &Path) -> BusArgs {
    BusArgs {
        robot: "secure_ur3".into(),
        zenoh_config: Some(config.to_owned()),
        ..BusArgs::default()
    }
}

fn target(source: &str) -> Target {
    Target {
        header: Header::new(1, "base_link"),
        mode: Target::MODE_STOP,
        source: source.into(),
        ..Target::default()
    }
}

async fn send_targets(bus: &Bus, source: &str) {
    let publ = bus.publisher(&topics::target()).await.unwrap();
    publ.wait_for_subscribers(Duration::from_secs(3))
        .await
        .unwrap();
    for _ in 0..5 {
        publ.put(&target(source)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The secure samples on the running simulator (`fiveshot sim` with `robot.json5`): every way
/// a `viewer` could address the arm (the exact key, each wildcard that intersects it, queries to
/// `sim/reset`) is refused, its spoofed `sim/objects` reply never reaches `teleop`, and any
/// wildcard from `teleop` is refused; a session without a user and one whose client certificate
/// comes from another CA neither move the arm, reset the scene nor receive anything; `teleop`'s
/// exact targets move the arm, which proves the test would see a movement. Each role's session
/// is shown to be connected (it receives the simulator's joint states) before a refusal is
/// asserted.
#[test]
fn the_secure_simulator_moves_only_for_control_apps_on_exact_keys() {
    let dir = tempfile::tempdir().unwrap();
    write_certificates(&dir.path().join("tls"));
    std::fs::copy(
        Path::new(SAMPLE_DIR).join("users.txt"),
        dir.path().join("users.txt"),
    )
    .unwrap();
    let port = free_port();
    let robot_cfg = sample_config(dir.path(), "robot.json5", port);
    let teleop_cfg = sample_config(dir.path(), "teleop.json5", port);
    let viewer_cfg = sample_config(dir.path(), "viewer.json5", port);

    let sim_args = SimArgs {
        model: RobotModel::Ur3,
        fast: false,
        speed: 1.0,
        width: 64,
        height: 48,
        fps: 10.0,
        quality: Quality::Fast,
        no_cameras: true,
        duration_s: None,
        mjcf: None,
        task: None,
        seed: 0,
        viewer: false,
        tasks_dir: None,
        tier: fiveshot_tasks::Tier::Wide,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let driver_stop = Arc::clone(&stop);
    let driver_bus = args_with(&robot_cfg);
    let driver =
        std::thread::spawn(move || fiveshot_sim::run(&driver_bus, &sim_args, &driver_stop));

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        // A viewer: connected (the simulator's joint states reach it) ...
        let viewer = open_when_up(&viewer_cfg).await;
        let viewer_joints = viewer.subscriber(&topics::joint_states()).await.unwrap();
        let start = newest_joints(&viewer_joints).await;
        let raw = viewer.session();
        // ... may read the ground truth (its queries do reach the simulator) ...
        viewer
            .request(control::SIM_OBJECTS, Vec::new(), Duration::from_secs(5))
            .await
            .expect("a viewer may query sim/objects");
        // ... and cannot move the arm through any key that reaches the target.
        let mut away = start.position.clone();
        away[0] += 0.3;
        for key in [
            "fiveshot/secure_ur3/target",
            "fiveshot/secure_ur3/*",
            "fiveshot/secure_ur3/**",
            "fiveshot/secure_ur3/targ$*",
            "fiveshot/*/target",
            "fiveshot/*/*",
            "fiveshot/**",
            "**",
        ] {
            stream_raw(raw, key, &away, &viewer_joints).await;
        }
        // Nor reset the scene: exact, wildcard and catch-all queries get no reply.
        let reset = serde_json::json!({ "objects": [] }).to_string();
        let refused = viewer
            .request(control::SIM_RESET, reset.clone().into_bytes(), Duration::from_secs(1))
            .await;
        assert!(refused.is_err(), "a viewer reset the scene: {refused:?}");
        for key in [
            "fiveshot/secure_ur3/sim/reset",
            "fiveshot/secure_ur3/sim/*",
            "fiveshot/secure_ur3/**",
            "fiveshot/**",
        ] {
            let replies = raw
                .get(key)
                .payload(reset.clone())
                .timeout(Duration::from_millis(800))
                .await
                .unwrap();
            let mut answered = Vec::new();
            while let Ok(reply) = replies.recv_async().await {
                answered.push(format!("{:?}", reply.result().map(|s| s.key_expr().to_string())));
            }
            assert!(answered.is_empty(), "viewer query {key} answered: {answered:?}");
        }
        // Nor answer a query in the robot's name: its queryable on `sim/objects` is refused
        // at the robot, so a control app's query gets the simulator's reply only.
        let spoof = raw
            .declare_queryable("fiveshot/secure_ur3/sim/objects")
            .callback(|query| {
                let key = query.key_expr().clone();
                let _ = query
                    .reply(key, r#"{"time_s": -1.0, "objects": [], "spoofed": true}"#)
                    .wait();
            })
            .await
            .unwrap();
        let teleop = open_when_up(&teleop_cfg).await;
        let teleop_joints = teleop.subscriber(&topics::joint_states()).await.unwrap();
        newest_joints(&teleop_joints).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let replies = teleop
            .session()
            .get("fiveshot/secure_ur3/sim/objects")
            .timeout(Duration::from_secs(2))
            .await
            .unwrap();
        let mut answers = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            let sample = reply.result().expect("a reply, not an error");
            answers.push(sample.payload().try_to_string().unwrap().into_owned());
        }
        assert_eq!(answers.len(), 1, "{answers:?}");
        assert!(!answers[0].contains("spoofed"), "a viewer answered: {answers:?}");
        drop(spoof);

        // No credentials (TLS with the right CA and a client certificate, no user), and a
        // user with a client certificate from another CA: refused at connection, or ignored.
        let rogue_tls = dir.path().join("rogue-tls");
        write_ca_and_certificates(&rogue_tls, "someone else's CA");
        let tls = dir.path().join("tls");
        let intruders = [
            (
                "anonymous",
                format!(
                    r#"transport: {{ link: {{ tls: {{ root_ca_certificate: "{ca}", connect_certificate: "{cert}", connect_private_key: "{key}", enable_mtls: true }} }} }}"#,
                    ca = tls.join("ca.pem").display(),
                    cert = tls.join("client.pem").display(),
                    key = tls.join("client.key").display()
                ),
            ),
            (
                "another CA",
                format!(
                    r#"transport: {{ link: {{ tls: {{ root_ca_certificate: "{ca}", connect_certificate: "{cert}", connect_private_key: "{key}", enable_mtls: true }} }},
                       auth: {{ usrpwd: {{ user: "teleop", password: "change-me-teleop" }} }} }}"#,
                    ca = tls.join("ca.pem").display(),
                    cert = rogue_tls.join("client.pem").display(),
                    key = rogue_tls.join("client.key").display()
                ),
            ),
        ];
        for (who, transport) in intruders {
            let cfg = dir.path().join(format!("{}.json5", who.replace(' ', "-")));
            std::fs::write(
                &cfg,
                format!(
                    r#"{{ mode: "client", connect: {{ endpoints: ["tls/127.0.0.1:{port}"], timeout_ms: 2000, exit_on_failure: false }},
                         scouting: {{ multicast: {{ enabled: false }} }}, {transport} }}"#
                ),
            )
            .unwrap();
            let Ok(intruder) = args_with(&cfg).open().await else {
                continue;
            };
            let seen = intruder.subscriber(&topics::joint_states()).await.unwrap();
            for key in ["fiveshot/secure_ur3/target", "fiveshot/**"] {
                stream_raw(intruder.session(), key, &away, &viewer_joints).await;
            }
            let replies = intruder
                .session()
                .get("fiveshot/secure_ur3/sim/reset")
                .payload(serde_json::json!({ "objects": [] }).to_string())
                .timeout(Duration::from_millis(800))
                .await
                .unwrap();
            assert!(
                replies.recv_async().await.is_err(),
                "{who}: sim/reset answered"
            );
            assert!(
                tokio::time::timeout(Duration::from_millis(500), seen.recv())
                    .await
                    .is_err(),
                "{who}: received the robot's joint states"
            );
            intruder.close().await.unwrap();
        }
        let after = newest_joints(&viewer_joints).await;
        assert_unmoved(&start, &after, "viewer or anonymous");
        assert!(
            after.header.stamp.to_nanos() > start.header.stamp.to_nanos(),
            "simulated time went back: the scene was reset"
        );

        // teleop: wildcards are refused too, the exact key moves the arm.
        let before = newest_joints(&teleop_joints).await;
        for key in ["fiveshot/secure_ur3/*", "fiveshot/**", "fiveshot/secure_ur3/targ$*"] {
            stream_raw(teleop.session(), key, &away, &teleop_joints).await;
        }
        assert_unmoved(&before, &newest_joints(&teleop_joints).await, "teleop wildcard");
        stream_raw(
            teleop.session(),
            "fiveshot/secure_ur3/target",
            &away,
            &teleop_joints,
        )
        .await;
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let moved = newest_joints(&teleop_joints).await;
        assert!(
            (moved.position[0] - before.position[0]).abs() > 0.1,
            "teleop's targets did not move the arm: {:?} -> {:?}",
            before.position,
            moved.position
        );
        teleop
            .request(control::SIM_RESET, reset.into_bytes(), Duration::from_secs(5))
            .await
            .expect("teleop may reset the scene");
        // Episode controls: teleop's reach a viewer (a recorder) through the robot's node; a
        // viewer's reach nobody.
        let viewer_events = viewer.subscriber(&topics::episode_events()).await.unwrap();
        let teleop_events = teleop.subscriber(&topics::episode_events()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let event = |operator: &str| EpisodeEvent {
            kind: EpisodeEvent::START,
            operator_name: operator.into(),
            ..EpisodeEvent::default()
        };
        let from_viewer = viewer.publisher(&topics::episode_events()).await.unwrap();
        from_viewer.put(&event("viewer")).await.unwrap();
        let from_teleop = teleop.publisher(&topics::episode_events()).await.unwrap();
        from_teleop.put(&event("teleop")).await.unwrap();
        // (A session also hears its own publications: the viewer's own event is skipped.)
        tokio::time::timeout(Duration::from_secs(5), async {
            while viewer_events.recv().await.unwrap().msg.operator_name != "teleop" {}
        })
        .await
        .expect("teleop's episode event reaches the viewer");
        tokio::time::sleep(Duration::from_millis(500)).await;
        let heard: Vec<String> = teleop_events
            .drain()
            .unwrap()
            .into_iter()
            .map(|r| r.msg.operator_name)
            .collect();
        assert!(
            !heard.iter().any(|o| o == "viewer"),
            "a viewer's episode event got through: {heard:?}"
        );
        viewer.close().await.unwrap();
        teleop.close().await.unwrap();
    });
    stop.store(true, Ordering::Relaxed);
    let report = driver.join().unwrap().unwrap();
    assert!(report.targets_accepted > 0, "{report:?}");
}

/// Opens a session from the sample `config`, retrying while the robot's listener comes up.
async fn open_when_up(config: &Path) -> Bus {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    loop {
        match args_with(config).open().await {
            Ok(bus) => return bus,
            Err(e) if tokio::time::Instant::now() < deadline => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("{}: {e}", config.display()),
        }
    }
}

/// The newest joint state on `sub`, waiting for one (proof that the session is connected).
async fn newest_joints(sub: &Subscriber<JointState>) -> JointState {
    let first = tokio::time::timeout(Duration::from_secs(10), sub.recv())
        .await
        .expect("joint states from the simulator")
        .unwrap()
        .msg;
    sub.drain()
        .unwrap()
        .into_iter()
        .last()
        .map_or(first, |r| r.msg)
}

/// Streams joint targets for `q` on `key` through a raw zenoh session for 0.4 s at 50 Hz, each
/// stamped with the newest joint state's stamp (as a real sender would, so only the access
/// control can refuse them).
async fn stream_raw(
    session: &zenoh::Session,
    key: &str,
    q: &[f64],
    joints: &Subscriber<JointState>,
) {
    let mut stamp = newest_joints(joints).await.header.stamp.to_nanos();
    for _ in 0..20 {
        if let Some(r) = joints.drain().unwrap().into_iter().last() {
            stamp = r.msg.header.stamp.to_nanos();
        }
        let target = Target {
            header: Header::new(stamp, "base_link"),
            mode: Target::MODE_JOINTS,
            joint_positions: q.to_vec(),
            source: format!("acl-test {key}"),
            ..Target::default()
        };
        // A refused put is dropped by the robot, not an error here.
        session
            .put(key, fiveshot_msgs::encode(&target).unwrap())
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn assert_unmoved(before: &JointState, after: &JointState, who: &str) {
    for (a, b) in after.position.iter().zip(&before.position) {
        assert!(
            (a - b).abs() < 1e-3,
            "{who} moved the arm: {:?} -> {:?}",
            before.position,
            after.position
        );
    }
}

/// Without security, the same topology lets anyone publish targets: the test above is not
/// passing merely because nothing arrives.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_security_any_peer_can_publish_targets() {
    let port = free_port();
    let robot = BusArgs {
        robot: "secure_ur3".into(),
        ..BusArgs::loopback("secure_ur3", Some(port), &[])
    }
    .open()
    .await
    .unwrap();
    let targets = robot.subscriber(&topics::target()).await.unwrap();
    let other = BusArgs::loopback("secure_ur3", None, &[port])
        .open()
        .await
        .unwrap();
    send_targets(&other, "anyone").await;
    let got = tokio::time::timeout(Duration::from_secs(5), targets.recv())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(got.msg.source, "anyone");
}
