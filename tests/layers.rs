//! The dependency rules of docs/ARCHITECTURE.md ("Dependency rules"), checked on the resolved
//! dependency graph (`cargo metadata`, normal dependencies only, transitively): each layer names
//! the crates it must not link, so a dependency added in the wrong place fails here, naming the
//! path that brought it in.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use std::process::Command;

/// What links the simulator, the models, the viewer, the robot's DDS stack or the bus.
const MUJOCO: &str = "mujoco-rs";
const CANDLE: &str = "candle-core";
const RERUN: &str = "rerun";
const DDS: &str = "ros2-client";
const ZENOH: &str = "zenoh";
const TOKIO: &str = "tokio";

/// Crate -> what it must not depend on, even through another crate.
fn rules() -> Vec<(&'static str, Vec<&'static str>)> {
    let heavy = [MUJOCO, CANDLE, RERUN, DDS];
    let with = |extra: &[&'static str]| {
        let mut v = heavy.to_vec();
        v.extend_from_slice(extra);
        v
    };
    vec![
        // core: message types, robot model and motion layer stand on nothing of ours.
        ("fiveshot-msgs", with(&[ZENOH, TOKIO])),
        ("fiveshot-robot", with(&[ZENOH, TOKIO])),
        ("fiveshot-motion", with(&[ZENOH, TOKIO])),
        ("fiveshot-bus", heavy.to_vec()),
        // tasks: data and pure state machines, no bus, no simulator.
        ("fiveshot-tasks", with(&[ZENOH, TOKIO, "fiveshot-sim"])),
        // the episode format: read and written without the bus or an async runtime.
        ("fiveshot-recordings", with(&[ZENOH, TOKIO, "fiveshot-bus"])),
        ("fiveshot-lerobot", with(&[ZENOH, TOKIO, "fiveshot-bus"])),
        ("fiveshot-recorder", heavy.to_vec()),
        ("fiveshot-review", vec![MUJOCO, CANDLE, DDS]),
        // models: tensors only; adaptation reads episodes, not the bus or the simulator.
        ("fiveshot-models", vec![MUJOCO, RERUN, DDS, ZENOH, TOKIO]),
        ("fiveshot-backbones", vec![MUJOCO, RERUN, DDS, ZENOH, TOKIO]),
        (
            "fiveshot-adapt",
            vec![
                MUJOCO,
                RERUN,
                DDS,
                ZENOH,
                TOKIO,
                "fiveshot-sim",
                "fiveshot-bus",
            ],
        ),
        // drivers: the robot edge links no models and no viewer; the real arm no simulator.
        ("fiveshot-ur3", vec![MUJOCO, CANDLE, RERUN, "fiveshot-sim"]),
        ("fiveshot-sim", vec![CANDLE, RERUN, DDS]),
        ("fiveshot-teleop", heavy.to_vec()),
        ("fiveshot-expert", heavy.to_vec()),
    ]
}

struct Graph {
    names: HashMap<String, String>,
    /// Package id -> normal dependencies' ids.
    deps: HashMap<String, Vec<String>>,
    members: BTreeMap<String, String>,
}

fn graph() -> Graph {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--offline",
            "--manifest-path",
        ])
        .arg(root.join("Cargo.toml"))
        .output()
        .expect("running cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: HashMap<String, String> = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["id"].as_str().unwrap().to_owned(),
                p["name"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    let deps = meta["resolve"]["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|node| {
            let normal = node["deps"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| {
                    d["dep_kinds"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .any(|k| k["kind"].is_null())
                })
                .map(|d| d["pkg"].as_str().unwrap().to_owned())
                .collect();
            (node["id"].as_str().unwrap().to_owned(), normal)
        })
        .collect();
    let members = meta["workspace_members"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| {
            let id = id.as_str().unwrap().to_owned();
            (names[&id].clone(), id)
        })
        .collect();
    Graph {
        names,
        deps,
        members,
    }
}

impl Graph {
    /// Every crate `from` links, with the chain of crates that brought each in.
    fn reach(&self, from: &str) -> HashMap<String, Vec<String>> {
        let mut chains: HashMap<String, Vec<String>> = HashMap::new();
        let mut queue = vec![(from.to_owned(), vec![self.names[from].clone()])];
        while let Some((id, chain)) = queue.pop() {
            for dep in self.deps.get(&id).into_iter().flatten() {
                let name = self.names[dep].clone();
                if chains.contains_key(&name) {
                    continue;
                }
                let mut next = chain.clone();
                next.push(name.clone());
                chains.insert(name, next.clone());
                queue.push((dep.clone(), next));
            }
        }
        chains
    }
}

#[test]
fn every_layer_keeps_its_dependency_rule() {
    let graph = graph();
    let mut broken = Vec::new();
    for (krate, forbidden) in rules() {
        let id = graph
            .members
            .get(krate)
            .unwrap_or_else(|| panic!("{krate}: not a workspace member (rename the rule)"));
        let reach = graph.reach(id);
        for bad in forbidden {
            if let Some(chain) = reach.get(bad) {
                broken.push(format!(
                    "{krate} must not link {bad}: {}",
                    chain.join(" -> ")
                ));
            }
        }
    }
    assert!(broken.is_empty(), "{}", broken.join("\n"));
}

/// The rules cover every crate of ours that a process or a pipeline step stands on: a new crate
/// gets a rule (or a reason here not to).
#[test]
fn every_library_crate_has_a_rule() {
    let graph = graph();
    let ruled: BTreeSet<&str> = rules().into_iter().map(|(k, _)| k).collect();
    // The binary, the pipeline crates that join everything (execute: policy + simulator + bus;
    // corpus: tasks + simulator + format), and this test crate.
    let joins = [
        "fiveshot",
        "fiveshot-execute",
        "fiveshot-corpus",
        "fiveshot-integration",
    ];
    let missing: Vec<&String> = graph
        .members
        .keys()
        .filter(|m| !ruled.contains(m.as_str()) && !joins.contains(&m.as_str()))
        .collect();
    assert!(
        missing.is_empty(),
        "crates without a dependency rule: {missing:?}"
    );
}
