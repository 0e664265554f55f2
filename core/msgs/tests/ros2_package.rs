//! The `fiveshot_msgs` ROS 2 package (`core/msgs/ros2/fiveshot_msgs`: `package.xml`,
//! `CMakeLists.txt`, `msg/*.msg`) holds exactly the Rust definitions: the same `.msg` text per
//! type, every type listed for `rosidl_generate_interfaces`, every package a field refers to
//! declared as a dependency. A ROS 2 workspace builds it as it is; Foxglove and rosbags can
//! register the types from its files.
//!
//! After changing a definition: `FIVESHOT_BLESS=1 cargo test -p fiveshot-msgs --test
//! ros2_package` rewrites the `.msg` files and the lists, then this test checks them.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::collections::BTreeSet;
use std::path::PathBuf;

use fiveshot_msgs::MsgDef;

const PACKAGE: &str = "fiveshot_msgs";

fn package_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("ros2")
        .join(PACKAGE)
}

/// Our own types: `fiveshot_msgs/msg/<Name>`, by name.
fn own_types() -> Vec<(&'static str, &'static MsgDef)> {
    fiveshot_msgs::all_definitions()
        .into_iter()
        .filter_map(|d| {
            d.name
                .strip_prefix(&format!("{PACKAGE}/msg/"))
                .map(|name| (name, d))
        })
        .map(|(name, d)| (Box::leak(name.to_owned().into_boxed_str()) as &str, d))
        .collect()
}

/// The other packages our types refer to (`std_msgs`, `geometry_msgs`, ...).
fn dependencies(types: &[(&str, &MsgDef)]) -> BTreeSet<String> {
    types
        .iter()
        .flat_map(|(_, d)| d.deps.iter())
        .filter_map(|dep| dep.name.split('/').next())
        .filter(|p| *p != PACKAGE)
        .map(str::to_owned)
        .collect()
}

fn cmake_lists(types: &[(&str, &MsgDef)], deps: &BTreeSet<String>) -> String {
    let mut lines = vec![
        "# Generated from the Rust definitions (core/msgs) and checked by its ros2_package test."
            .to_owned(),
        "cmake_minimum_required(VERSION 3.8)".to_owned(),
        format!("project({PACKAGE})"),
        String::new(),
        "find_package(ament_cmake REQUIRED)".to_owned(),
        "find_package(rosidl_default_generators REQUIRED)".to_owned(),
    ];
    lines.extend(deps.iter().map(|d| format!("find_package({d} REQUIRED)")));
    lines.push(String::new());
    lines.push("rosidl_generate_interfaces(${PROJECT_NAME}".to_owned());
    lines.extend(
        types
            .iter()
            .map(|(name, _)| format!("  \"msg/{name}.msg\"")),
    );
    lines.push(format!(
        "  DEPENDENCIES {}",
        deps.iter().cloned().collect::<Vec<_>>().join(" ")
    ));
    lines.push(")".to_owned());
    lines.push(String::new());
    lines.push("ament_export_dependencies(rosidl_default_runtime)".to_owned());
    lines.push("ament_package()".to_owned());
    lines.join("\n") + "\n"
}

fn package_xml(deps: &BTreeSet<String>) -> String {
    let mut lines = vec![
        r#"<?xml version="1.0"?>"#.to_owned(),
        r#"<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>"#.to_owned(),
        "<!-- Generated from the Rust definitions (core/msgs) and checked by its ros2_package test. -->".to_owned(),
        r#"<package format="3">"#.to_owned(),
        format!("  <name>{PACKAGE}</name>"),
        format!("  <version>{}</version>", env!("CARGO_PKG_VERSION")),
        "  <description>fiveshot's own message types (targets, gripper state, episode and safety events, action chunks, robot status), as the fiveshot bus and episode files carry them in CDR.</description>".to_owned(),
        r#"  <maintainer email="fiveshot@example.com">fiveshot</maintainer>"#.to_owned(),
        format!("  <license>{}</license>", env!("CARGO_PKG_LICENSE")),
        String::new(),
        "  <buildtool_depend>ament_cmake</buildtool_depend>".to_owned(),
        "  <buildtool_depend>rosidl_default_generators</buildtool_depend>".to_owned(),
    ];
    lines.extend(deps.iter().map(|d| format!("  <depend>{d}</depend>")));
    lines.extend(
        [
            "  <exec_depend>rosidl_default_runtime</exec_depend>",
            "  <member_of_group>rosidl_interface_packages</member_of_group>",
            "",
            "  <export>",
            "    <build_type>ament_cmake</build_type>",
            "  </export>",
            "</package>",
        ]
        .map(str::to_owned),
    );
    lines.join("\n") + "\n"
}

#[test]
fn the_ros2_package_holds_the_rust_definitions() {
    let types = own_types();
    assert!(types.len() >= 6, "{} own types", types.len());
    let deps = dependencies(&types);
    let dir = package_dir();
    let expected: Vec<(PathBuf, String)> = types
        .iter()
        .map(|(name, d)| {
            (
                dir.join("msg").join(format!("{name}.msg")),
                d.text.to_owned(),
            )
        })
        .chain([
            (dir.join("CMakeLists.txt"), cmake_lists(&types, &deps)),
            (dir.join("package.xml"), package_xml(&deps)),
        ])
        .collect();
    if std::env::var_os("FIVESHOT_BLESS").is_some() {
        std::fs::create_dir_all(dir.join("msg")).unwrap();
        for (path, text) in &expected {
            std::fs::write(path, text).unwrap();
        }
    }
    for (path, text) in &expected {
        let on_disk = std::fs::read_to_string(path).unwrap_or_else(|e| {
            panic!(
                "{}: {e}; regenerate with FIVESHOT_BLESS=1 cargo test -p fiveshot-msgs --test ros2_package",
                path.display()
            )
        });
        assert_eq!(
            &on_disk,
            text,
            "{} differs from the Rust definition; regenerate with FIVESHOT_BLESS=1",
            path.display()
        );
    }
    // No stale .msg file of a type that no longer exists.
    let on_disk: BTreeSet<String> = std::fs::read_dir(dir.join("msg"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    let wanted: BTreeSet<String> = types.iter().map(|(n, _)| format!("{n}.msg")).collect();
    assert_eq!(on_disk, wanted);
    // Field types name their package as ROS 2 expects (`pkg/Type`), never our Rust names.
    for (name, d) in &types {
        for dep in d.deps {
            assert!(
                d.text.contains(&dep.short_name()),
                "{name}.msg does not refer to {} as {}",
                dep.name,
                dep.short_name()
            );
        }
    }
}

/// rosbags, registering our types from the package's `.msg` files alone (no fiveshot code),
/// decodes the CDR fiveshot writes for each of them to the same values.
#[test]
fn rosbags_decodes_our_cdr_with_the_package_types() {
    use fiveshot_msgs::fiveshot_msgs::{
        ActionChunk, Attention, EpisodeEvent, GripperState, RobotStatus, SafetyEvent, SkillChoice,
        Target,
    };
    use fiveshot_msgs::std_msgs::Header;
    let py = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.deps/py/bin/python3");
    assert!(
        py.exists(),
        "{} missing: run .ci/setup (it installs rosbags from PyPI)",
        py.display()
    );
    let header = Header::new(12_500_000_001, "base_link");
    let mut target = Target::tcp_pose(
        &nalgebra::Isometry3::translation(0.3, -0.1, 0.2),
        0.04,
        0.0,
        "policy",
    );
    target.header = header.clone();
    target.joint_names = vec!["shoulder_pan_joint".into()];
    target.joint_positions = vec![0.5];
    let samples: Vec<(&str, Vec<u8>, serde_json::Value)> = vec![
        sample(&target),
        sample(&EpisodeEvent {
            header: header.clone(),
            kind: EpisodeEvent::END_SUCCESS,
            episode_index: 3,
            task_id: "bowl_red_block".into(),
            instruction: "put the red block in the bowl".into(),
            seed: 1_000_017,
            tier: "paper".into(),
            operator_name: "ada".into(),
            note: "clean".into(),
        }),
        sample(&ActionChunk {
            header: header.clone(),
            dt_s: 0.1,
            horizon: 2,
            action_dim: 1,
            action_names: vec!["x".into()],
            actions: vec![1.0, -2.5],
            skill_codes: vec![3, 14],
        }),
        sample(&SkillChoice {
            header: header.clone(),
            codes: vec![3, 14],
            probabilities: vec![0.75, 0.5],
        }),
        sample(&Attention {
            header: header.clone(),
            cameras: vec!["front".into(), "wrist".into()],
            queries: 1,
            rows: 1,
            cols: 2,
            weights: vec![0.5, 0.25, 0.125, 0.125],
        }),
        sample(&GripperState {
            header: header.clone(),
            opening_m: 0.02,
            object_detected: true,
            ..Default::default()
        }),
        sample(&SafetyEvent {
            header: header.clone(),
            rule: "floor".into(),
            value: 0.01,
            ..Default::default()
        }),
        sample(&RobotStatus {
            header,
            robot_model: "ur3e".into(),
            speed_scaling: 0.5,
            ..Default::default()
        }),
    ];
    let covered: BTreeSet<&str> = samples.iter().map(|s| s.0).collect();
    let own: BTreeSet<&str> = own_types().iter().map(|(_, d)| d.name).collect();
    assert_eq!(covered, own, "one sample per own type");
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("samples.json");
    let list: Vec<serde_json::Value> = samples
        .iter()
        .map(|(ty, cdr, _)| {
            let hex: String = cdr.iter().map(|b| format!("{b:02x}")).collect();
            serde_json::json!({ "type": ty, "cdr_hex": hex })
        })
        .collect();
    std::fs::write(&json, serde_json::to_string(&list).unwrap()).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python/rosbags_decode.py");
    let out = std::process::Command::new(&py)
        .arg(&script)
        .arg(package_dir())
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let decoded: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    for ((ty, _, ours), theirs) in samples.iter().zip(&decoded) {
        assert_eq!(ours, theirs, "{ty}");
    }
}

fn sample<M: fiveshot_msgs::Message + serde::Serialize>(
    msg: &M,
) -> (&'static str, Vec<u8>, serde_json::Value) {
    (
        M::DEF.name,
        fiveshot_msgs::encode(msg).unwrap(),
        serde_json::to_value(msg).unwrap(),
    )
}
