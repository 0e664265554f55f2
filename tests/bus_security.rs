//! The secure bus sample (docs/security/): TLS, user/password authentication and an access-control
//! list. Targets from an unauthenticated session or a `viewer` never reach the robot; `teleop`'s do.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::Path;
use std::time::Duration;

use fiveshot_bus::{Bus, BusArgs, topics};
use fiveshot_integration::free_port;
use fiveshot_msgs::fiveshot_msgs::{RobotStatus, Target};
use fiveshot_msgs::std_msgs::Header;

const SAMPLE_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/security");

/// A CA and a certificate for 127.0.0.1, written where the samples expect them.
fn write_certificates(tls_dir: &Path) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    std::fs::create_dir_all(tls_dir).unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(DnType::CommonName, "fiveshot test CA");
    let ca_key = KeyPair::generate().unwrap();
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca_params, ca_key);
    let mut robot_params =
        CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()]).unwrap();
    robot_params
        .distinguished_name
        .push(DnType::CommonName, "robot");
    let robot_key = KeyPair::generate().unwrap();
    let robot_cert = robot_params.signed_by(&robot_key, &issuer).unwrap();
    std::fs::write(tls_dir.join("ca.pem"), ca_cert.pem()).unwrap();
    std::fs::write(tls_dir.join("robot.pem"), robot_cert.pem()).unwrap();
    std::fs::write(tls_dir.join("robot.key"), robot_key.serialize_pem()).unwrap();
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_authorised_apps_can_publish_targets() {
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

    let robot = args_with(&robot_cfg).open().await.unwrap();
    let targets = robot.subscriber(&topics::target()).await.unwrap();
    let statuses = robot.subscriber(&topics::status()).await.unwrap();

    // 1. No credentials (plain TLS with the right CA): refused at connection, or ignored.
    let anonymous_cfg = dir.path().join("anonymous.json5");
    std::fs::write(
        &anonymous_cfg,
        format!(
            r#"{{ mode: "peer", connect: {{ endpoints: ["tls/127.0.0.1:{port}"], timeout_ms: 2000, exit_on_failure: false }},
                 scouting: {{ multicast: {{ enabled: false }} }},
                 transport: {{ link: {{ tls: {{ root_ca_certificate: "{}" }} }} }} }}"#,
            dir.path().join("tls/ca.pem").display()
        ),
    )
    .unwrap();
    if let Ok(anonymous) = args_with(&anonymous_cfg).open().await {
        send_targets(&anonymous, "anonymous").await;
        anonymous.close().await.unwrap();
    }

    // 2. A viewer: connected (its status messages arrive) but its targets are dropped.
    let viewer = args_with(&viewer_cfg).open().await.unwrap();
    let status_pub = viewer.publisher(&topics::status()).await.unwrap();
    assert!(
        status_pub
            .wait_for_subscribers(Duration::from_secs(5))
            .await
            .unwrap()
    );
    status_pub
        .put(&RobotStatus {
            driver: "viewer-was-here".into(),
            ..RobotStatus::default()
        })
        .await
        .unwrap();
    let status = tokio::time::timeout(Duration::from_secs(5), statuses.recv())
        .await
        .expect("viewer status")
        .unwrap();
    assert_eq!(status.msg.driver, "viewer-was-here");
    send_targets(&viewer, "viewer").await;

    // 3. teleop: its targets arrive.
    let teleop = args_with(&teleop_cfg).open().await.unwrap();
    send_targets(&teleop, "teleop").await;

    let mut sources = Vec::new();
    while let Ok(Some(t)) = tokio::time::timeout(Duration::from_millis(500), targets.recv()).await {
        sources.push(t.msg.source);
    }
    assert_eq!(
        sources,
        vec!["teleop"; 5],
        "only teleop's targets may reach the robot"
    );
    viewer.close().await.unwrap();
    teleop.close().await.unwrap();
    robot.close().await.unwrap();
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
