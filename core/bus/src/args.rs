//! Shared command-line flags and the zenoh configuration they produce.

use std::path::PathBuf;

use crate::{Bus, BusError, validate_robot_name};

/// With no endpoints configured, the first fiveshot process on a machine listens here and the
/// others connect to it (and to each other through zenoh gossip over those links).
pub const DEFAULT_HUB: &str = "tcp/127.0.0.1:7447";

/// Where a session listens when nothing else is configured: an ephemeral loopback port.
const LOOPBACK_EPHEMERAL: &str = "tcp/127.0.0.1:0";

/// The zenoh node role.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ZenohMode {
    /// Direct peer-to-peer links; no router needed on one machine.
    Peer,
    /// Connect to a `zenohd` router only (lab networks).
    Client,
    /// Act as a router (rarely needed: prefer running `zenohd`).
    Router,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
            ZenohMode::Router => "router",
        }
    }
}

/// Bus flags shared by every fiveshot app (flatten into the app's clap struct).
#[derive(Clone, Debug, clap::Args)]
pub struct BusArgs {
    /// Robot name; every key is `fiveshot/<robot>/...`.
    #[arg(long, env = "FIVESHOT_ROBOT", default_value = "ur3")]
    pub robot: String,
    /// zenoh mode.
    #[arg(long, value_enum, default_value_t = ZenohMode::Peer)]
    pub mode: ZenohMode,
    /// Endpoint to connect to, e.g. `tcp/127.0.0.1:7447` or `tls/robot-pc:7447` (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on, e.g. `tcp/127.0.0.1:7448` (repeatable).
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// A zenoh JSON5 config file (TLS, authentication, access control, ...). Flags given on the
    /// command line override its mode and endpoints.
    #[arg(
        long = "zenoh-config",
        env = "FIVESHOT_ZENOH_CONFIG",
        value_name = "FILE"
    )]
    pub zenoh_config: Option<PathBuf>,
    /// Turn on zenoh multicast scouting (off by default so nothing leaves loopback).
    #[arg(long)]
    pub scouting: bool,
    /// Allow endpoints reachable from other machines without TLS and authentication (a
    /// trusted, isolated lab network only: anyone on it could move the arm). Without it such an
    /// endpoint is refused; docs/BUS.md has the secure configuration.
    #[arg(long)]
    pub insecure_network: bool,
}

impl Default for BusArgs {
    fn default() -> Self {
        Self {
            robot: "ur3".into(),
            mode: ZenohMode::Peer,
            connect: Vec::new(),
            listen: Vec::new(),
            zenoh_config: None,
            scouting: false,
            insecure_network: false,
        }
    }
}

impl BusArgs {
    /// Loopback-only flags: listen on `listen` and connect to `connect` (tests, benchmarks).
    pub fn loopback(robot: &str, listen: Option<u16>, connect: &[u16]) -> Self {
        Self {
            robot: robot.into(),
            listen: listen
                .map(|p| vec![format!("tcp/127.0.0.1:{p}")])
                .unwrap_or_default(),
            connect: connect
                .iter()
                .map(|p| format!("tcp/127.0.0.1:{p}"))
                .collect(),
            ..Self::default()
        }
    }

    /// Whether the user said where to meet (flags or a config file); otherwise the default
    /// loopback hub is used.
    fn has_explicit_endpoints(&self) -> bool {
        !self.connect.is_empty() || !self.listen.is_empty() || self.zenoh_config.is_some()
    }

    /// The zenoh configuration these flags describe, with `listen` / `connect` overriding.
    pub fn zenoh_config_with(
        &self,
        listen: &[String],
        connect: &[String],
    ) -> Result<zenoh::Config, BusError> {
        let path = self.zenoh_config.clone();
        let err = |reason: String| BusError::Config {
            path: path.clone(),
            reason,
        };
        let mut config = match &self.zenoh_config {
            Some(file) => zenoh::Config::from_file(file).map_err(|e| err(e.to_string()))?,
            None => {
                let mut config = zenoh::Config::default();
                // Without a file, nothing leaves loopback unless asked: no multicast scouting,
                // SHM initialised at open so the first large frames are not slow.
                config
                    .insert_json5("scouting/multicast/enabled", "false")
                    .map_err(|e| err(e.to_string()))?;
                config
                    .insert_json5("transport/shared_memory/mode", "\"init\"")
                    .map_err(|e| err(e.to_string()))?;
                config
            }
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| err(format!("{key} = {value}: {e}")))
        };
        if self.zenoh_config.is_none() || self.mode != ZenohMode::Peer {
            set(&mut config, "mode", json_string(self.mode.as_str()))?;
        }
        if self.scouting {
            set(&mut config, "scouting/multicast/enabled", "true".into())?;
        }
        if !listen.is_empty() {
            set(&mut config, "listen/endpoints", json_list(listen))?;
        } else if self.zenoh_config.is_none() {
            // zenoh's own default for peers is `tcp/[::]:0`: every interface, advertised to the
            // other peers by gossip. Stay on loopback unless the user says otherwise.
            set(
                &mut config,
                "listen/endpoints",
                json_list(&[LOOPBACK_EPHEMERAL.to_owned()]),
            )?;
        }
        if !connect.is_empty() {
            set(&mut config, "connect/endpoints", json_list(connect))?;
        }
        let defaults = zenoh::Config::default();
        if self.zenoh_config.is_some() {
            // A file brings zenoh's own defaults back for whatever it leaves out: multicast
            // scouting on, and for a peer a plain TCP listener on every interface.
            // `null` is zenoh's "mode-dependent default": on for peers and routers.
            if !self.scouting && get_json(&config, "scouting/multicast/enabled") != "false" {
                tracing::warn!(
                    "bus: {}: multicast scouting is on (zenoh's default when a file leaves it out); \
                     turned off, pass --scouting to keep it",
                    self.config_name()
                );
                set(&mut config, "scouting/multicast/enabled", "false".into())?;
            }
            let zenoh_default = get_json(&defaults, "listen/endpoints");
            // Clients do not listen.
            let client = get_json(&config, "mode").contains("client");
            if !client
                && listen.is_empty()
                && get_json(&config, "listen/endpoints") == zenoh_default
            {
                tracing::info!(
                    "bus: {} names no listen endpoints: listening on loopback, not on zenoh's \
                     default of every interface (name them, or `[]` for none)",
                    self.config_name()
                );
                set(
                    &mut config,
                    "listen/endpoints",
                    json_list(&[LOOPBACK_EPHEMERAL.to_owned()]),
                )?;
            }
        }
        for (key, value) in CONGESTION_TUNING {
            // Ours where the file leaves zenoh's default.
            if get_json(&config, key) == get_json(&defaults, key) {
                set(&mut config, key, (*value).to_owned())?;
            }
        }
        if !self.insecure_network {
            check_exposure(&config).map_err(err)?;
        }
        Ok(config)
    }

    fn config_name(&self) -> String {
        self.zenoh_config
            .as_ref()
            .map_or_else(|| "flags".to_owned(), |p| p.display().to_string())
    }

    /// Opens the session. With no endpoints configured, becomes the loopback hub on
    /// [`DEFAULT_HUB`] if it is free, or else listens on an ephemeral loopback port and connects
    /// to the hub.
    pub async fn open(&self) -> Result<Bus, BusError> {
        validate_robot_name(&self.robot)?;
        if self.has_explicit_endpoints() {
            let config = self.zenoh_config_with(&self.listen, &self.connect)?;
            let session = zenoh::open(config)
                .await
                .map_err(|e| BusError::Open(e.to_string()))?;
            return Bus::from_session(session, &self.robot);
        }
        let hub = vec![DEFAULT_HUB.to_owned()];
        // Probe the port first: zenoh logs a warning for every listener it cannot open.
        let hub_free = std::net::TcpListener::bind(DEFAULT_HUB.trim_start_matches("tcp/")).is_ok();
        let as_hub = self.zenoh_config_with(&hub, &[])?;
        let opened = if hub_free {
            zenoh::open(as_hub).await
        } else {
            Err("the port is in use".into())
        };
        match opened {
            Ok(session) => {
                tracing::debug!("bus: listening as the loopback hub on {DEFAULT_HUB}");
                Bus::from_session(session, &self.robot)
            }
            Err(hub_err) => {
                tracing::debug!("bus: {DEFAULT_HUB} taken ({hub_err}); connecting to it");
                let config = self.zenoh_config_with(&[], &hub)?;
                let session = zenoh::open(config)
                    .await
                    .map_err(|e| BusError::Open(e.to_string()))?;
                Bus::from_session(session, &self.robot)
            }
        }
    }
}

/// Send-queue settings for streams that drop at a congested link (`Topic::congestion`): a
/// droppable sample waits up to 10 ms for a free batch (zenoh's default, 1 ms, dropped
/// joint states on a healthy loopback reader while two 640 x 480 frames went out on a busy
/// 2-core machine: 2 of 1,500), and the small-message queues hold 16 batches instead of 2. A
/// link that stays full is marked congested after the first drop and later samples to it drop
/// at once, so a stuck reader costs a publisher one wait per priority, not one per sample.
const CONGESTION_TUNING: &[(&str, &str)] = &[
    (
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        "10000",
    ),
    ("transport/link/tx/queue/size/real_time", "16"),
    ("transport/link/tx/queue/size/interactive_high", "16"),
    ("transport/link/tx/queue/size/interactive_low", "16"),
    ("transport/link/tx/queue/size/data_high", "8"),
];

fn get_json(config: &zenoh::Config, key: &str) -> String {
    config.get_json(key).unwrap_or_default()
}

/// The endpoints of `key` (listen or connect) that the session's mode uses (zenoh keeps a
/// per-mode default: `{ router: [...], peer: [...], client: [...] }`).
fn endpoints(config: &zenoh::Config, key: &str) -> Vec<String> {
    let value: serde_json::Value = serde_json::from_str(&get_json(config, key)).unwrap_or_default();
    let mode = get_json(config, "mode");
    let mode = match mode.trim_matches('"') {
        "" | "null" => "peer",
        m => m,
    };
    let value = match value {
        serde_json::Value::Object(mut per_mode) => per_mode
            .remove(mode)
            .unwrap_or(serde_json::Value::Array(Vec::new())),
        other => other,
    };
    value
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|e| e.as_str().map(str::to_owned))
        .collect()
}

/// Whether an endpoint's address is this machine only (`127.0.0.0/8`, `::1`, `localhost`).
pub fn is_loopback_endpoint(endpoint: &str) -> bool {
    let address = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    let address = address.split(['?', '#']).next().unwrap_or(address);
    let host = match address.rsplit_once(':') {
        Some((host, _port)) => host,
        None => address,
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// Refuses a configuration that exposes the bus beyond this machine without TLS and
/// authentication: any other machine on the network could then publish targets.
fn check_exposure(config: &zenoh::Config) -> Result<(), String> {
    let user = get_json(config, "transport/auth/usrpwd/user");
    let authenticated = !matches!(user.trim_matches('"'), "" | "null");
    for key in ["listen/endpoints", "connect/endpoints"] {
        for endpoint in endpoints(config, key) {
            if is_loopback_endpoint(&endpoint) || endpoint.starts_with("unixsock-stream/") {
                continue;
            }
            let encrypted = endpoint.starts_with("tls/") || endpoint.starts_with("quic/");
            if !encrypted || !authenticated {
                return Err(format!(
                    "{key}: {endpoint} is reachable from other machines {}: use tls/ endpoints \
                     with user/password authentication and an access-control list (docs/BUS.md, \
                     \"the secure configuration\"), or pass --insecure-network on a trusted, \
                     isolated lab network",
                    if encrypted {
                        "without authentication"
                    } else {
                        "without TLS and authentication"
                    }
                ));
            }
        }
    }
    Ok(())
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_owned()).to_string()
}

fn json_list(items: &[String]) -> String {
    serde_json::Value::Array(
        items
            .iter()
            .map(|s| serde_json::Value::String(s.clone()))
            .collect(),
    )
    .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_keeps_multicast_scouting_off() {
        let config = BusArgs::default().zenoh_config_with(&[], &[]).unwrap();
        let json = serde_json::to_value(&config).unwrap();
        assert_eq!(json["scouting"]["multicast"]["enabled"], false);
        assert_eq!(json["mode"], "peer");
        assert_eq!(json["listen"]["endpoints"][0], "tcp/127.0.0.1:0");
    }

    #[test]
    fn flags_override_endpoints_and_mode() {
        let args = BusArgs {
            mode: ZenohMode::Client,
            scouting: true,
            ..BusArgs::default()
        };
        let config = args
            .zenoh_config_with(&[], &["tcp/127.0.0.1:9000".into()])
            .unwrap();
        let json = serde_json::to_value(&config).unwrap();
        assert_eq!(json["mode"], "client");
        assert_eq!(json["scouting"]["multicast"]["enabled"], true);
        assert_eq!(json["connect"]["endpoints"][0], "tcp/127.0.0.1:9000");
    }

    #[test]
    fn plain_endpoints_off_loopback_are_refused() {
        for endpoint in [
            "tcp/0.0.0.0:7447",
            "tcp/[::]:7447",
            "tcp/10.0.0.5:7447",
            "tls/robot-pc.lab:7447",
        ] {
            let args = BusArgs {
                connect: vec![endpoint.into()],
                ..BusArgs::default()
            };
            let err = args
                .zenoh_config_with(&[], &args.connect)
                .unwrap_err()
                .to_string();
            assert!(
                err.contains(endpoint) && err.contains("--insecure-network"),
                "{err}"
            );
            let allowed = BusArgs {
                insecure_network: true,
                ..args
            };
            allowed
                .zenoh_config_with(&[], &allowed.connect)
                .expect("allowed with --insecure-network");
        }
        for endpoint in ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447"] {
            BusArgs::default()
                .zenoh_config_with(&[endpoint.into()], &[])
                .unwrap_or_else(|e| panic!("{endpoint}: {e}"));
        }
    }

    #[test]
    fn a_config_file_does_not_bring_zenoh_defaults_back() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("minimal.json5");
        std::fs::write(&file, "{ mode: \"peer\" }").unwrap();
        let args = BusArgs {
            zenoh_config: Some(file.clone()),
            ..BusArgs::default()
        };
        let config = args.zenoh_config_with(&[], &[]).unwrap();
        let json = serde_json::to_value(&config).unwrap();
        // Not zenoh's multicast scouting and `tcp/[::]:0`: off, and loopback.
        assert_eq!(json["scouting"]["multicast"]["enabled"], false);
        assert!(
            endpoints(&config, "listen/endpoints")
                .iter()
                .all(|e| is_loopback_endpoint(e)),
            "{:?}",
            endpoints(&config, "listen/endpoints")
        );
        // A file that listens on every interface in plain TCP is refused.
        std::fs::write(
            &file,
            "{ mode: \"peer\", listen: { endpoints: [\"tcp/0.0.0.0:7447\"] } }",
        )
        .unwrap();
        let err = args.zenoh_config_with(&[], &[]).unwrap_err().to_string();
        assert!(
            err.contains("tcp/0.0.0.0:7447") && err.contains("minimal.json5"),
            "{err}"
        );
    }

    #[test]
    fn missing_config_file_is_named() {
        let args = BusArgs {
            zenoh_config: Some("/nonexistent/zenoh.json5".into()),
            ..BusArgs::default()
        };
        let err = args.zenoh_config_with(&[], &[]).unwrap_err().to_string();
        assert!(err.contains("/nonexistent/zenoh.json5"), "{err}");
    }
}
