//! `fiveshot ur3` flags.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use fiveshot_bus::BusArgs;

use crate::bridge::RunReport;
use crate::config::BridgeConfig;

/// Flags of `fiveshot ur3`.
#[derive(Clone, Debug, clap::Args)]
pub struct Ur3Args {
    /// Bridge config (robot model, rates, ROS 2 topics, limits, gripper); samples in
    /// drivers/ur3/config/.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Parse and check the config, print it resolved (defaults filled in) and exit.
    #[arg(long)]
    pub check: bool,
    /// Stop after this many seconds; run until Ctrl-C otherwise.
    #[arg(long)]
    pub duration_s: Option<f64>,
}

/// Runs `fiveshot ur3`; `None` for `--check`.
pub fn run(
    bus_args: &BusArgs,
    args: &Ur3Args,
    stop: &AtomicBool,
) -> anyhow::Result<Option<RunReport>> {
    let cfg = BridgeConfig::load(&args.config)?;
    if args.check {
        let text = toml::to_string_pretty(&cfg)
            .map_err(|e| anyhow::anyhow!("printing {}: {e}", args.config.display()))?;
        println!("# {} (valid)\n{text}", args.config.display());
        return Ok(None);
    }
    Ok(Some(crate::bridge::run(
        bus_args,
        &cfg,
        stop,
        args.duration_s,
    )?))
}

/// `fiveshot ur3` as the app runs it: stops on Ctrl-C / SIGTERM, prints the run report.
pub fn main(bus_args: &BusArgs, args: &Ur3Args) -> anyhow::Result<()> {
    let stop = fiveshot_bus::stop_on_signals()?;
    if let Some(r) = run(bus_args, args, &stop)? {
        println!(
            "ur3: {:.1} s, {} cycles ({} late), {} joint states ({} skipped), {} commands, {} targets accepted, {} refused, frames front {} wrist {}",
            r.wall_time_s,
            r.cycles,
            r.overruns,
            r.joint_states,
            r.joint_states_rejected,
            r.commands,
            r.targets_accepted,
            r.targets_rejected,
            r.frames[0],
            r.frames[1]
        );
    }
    Ok(())
}
