//! `fiveshot review --live ROBOT`: a running session (teleop, policy execution) from the bus into
//! the viewer, as it happens.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use fiveshot_bus::{BusArgs, topics};
use fiveshot_robot::RobotModel;

use crate::episode::{LiveLogger, Logged};
use crate::{APPLICATION_ID, Output, ReviewArgs, ReviewError, blueprint};

/// Streams robot `robot`'s topics into the output until `stop` is set or `args.duration_s`
/// passes. The spawned viewer gets `--memory-limit` (it drops the oldest data beyond it).
pub fn live(robot: &str, args: &ReviewArgs, stop: &AtomicBool) -> Result<Logged, ReviewError> {
    let source = PathBuf::from(format!("bus:{robot}"));
    let rerun_err = |e| ReviewError::Rerun {
        path: source.clone(),
        source: e,
    };
    let builder =
        rerun::RecordingStreamBuilder::new(APPLICATION_ID).recording_name(format!("live {robot}"));
    let rec = match args.output() {
        Output::Save(path) => builder.save(path),
        Output::Connect(url) => builder.connect_grpc_opts(url),
        Output::Spawn => builder.spawn_opts(&rerun::SpawnOptions {
            memory_limit: args.memory_limit.clone(),
            ..rerun::SpawnOptions::default()
        }),
    }
    .map_err(rerun_err)?;
    blueprint::layout(
        &["front".to_owned(), "wrist".to_owned()],
        crate::paths::TIMELINE_SESSION,
    )
    .send(
        &rec,
        rerun::blueprint::BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    )
    .map_err(rerun_err)?;
    let model: RobotModel = args.robot_model.parse().map_err(|_| {
        ReviewError::Usage(format!("--robot-model {:?}: ur3 or ur3e", args.robot_model))
    })?;
    let mut logger = LiveLogger::new(&rec, model, &source)?;
    let bus_err = |e: fiveshot_bus::BusError| ReviewError::Usage(format!("bus: {e}"));
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| ReviewError::Usage(format!("tokio runtime: {e}")))?;
    let bus_args = BusArgs {
        robot: robot.to_owned(),
        connect: args.bus_connect.clone(),
        zenoh_config: args.bus_config.clone(),
        insecure_network: args.insecure_network,
        ..BusArgs::default()
    };
    let bus = runtime.block_on(bus_args.open()).map_err(bus_err)?;
    let prefix = format!("{}/{robot}/", topics::ROOT);
    let table = topics::table();
    let subscriber = runtime
        .block_on(async {
            bus.session()
                .declare_subscriber(format!("{prefix}**"))
                .await
        })
        .map_err(|e| ReviewError::Usage(format!("bus: subscribing to {prefix}**: {e}")))?;
    let start = Instant::now();
    let deadline = args.duration_s.map(|s| start + Duration::from_secs_f64(s));
    while !stop.load(Ordering::Relaxed) && deadline.is_none_or(|d| Instant::now() < d) {
        let wait = Instant::now() + Duration::from_millis(100);
        let Ok(Some(sample)) = subscriber.recv_deadline(wait.min(deadline.unwrap_or(wait))) else {
            continue;
        };
        let key = sample.key_expr().as_str();
        let Some(suffix) = key.strip_prefix(&prefix) else {
            continue;
        };
        // Keys we do not know (control queries, other tools) are not logged.
        let Some(row) = table.iter().find(|r| r.suffix == suffix) else {
            continue;
        };
        let data = sample.payload().to_bytes();
        logger
            .log(&rec, &format!("/{suffix}"), row.type_name, &data)
            .map_err(rerun_err)?;
    }
    drop(subscriber);
    let _ = runtime.block_on(bus.close());
    rec.flush_blocking().map_err(|e| ReviewError::Flush {
        path: source.clone(),
        reason: e.to_string(),
    })?;
    Ok(logger.logged().clone())
}
