//! `fiveshot`: parses the command line and dispatches to the library crates.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use fiveshot_bus::BusArgs;
use fiveshot_robot::{RobotDescription, RobotModel};

/// candle allocates a fresh buffer per tensor op; mimalloc keeps freed ones for reuse where
/// glibc returned them to the kernel (docs/MODELS.md, training details).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Parser)]
#[command(
    name = "fiveshot",
    version,
    about = "Teach a UR3 a task from five demonstrations"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// List what one robot publishes on the bus: keys, types, rates, and whether payloads decode.
    Topics {
        #[command(flatten)]
        bus: BusArgs,
        /// How long to listen.
        #[arg(long, default_value_t = 2.0)]
        duration_s: f64,
    },
    /// The simulated UR3 in MuJoCo on the bus: joint states, gripper, TCP pose, two cameras, clock;
    /// takes targets through the same motion layer as the real robot.
    Sim {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        sim: fiveshot_sim::SimArgs,
    },
    /// The real UR3 over ROS 2 (Universal_Robots_ROS2_Driver, realsense-ros) on the bus, with
    /// the same keys and motion layer as `fiveshot sim`.
    Ur3 {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        ur3: fiveshot_ur3::cli::Ur3Args,
    },
    /// The task family: list the tasks, show one with its scene for a seed.
    Tasks {
        #[command(flatten)]
        tasks: fiveshot_tasks::cli::TasksArgs,
        #[command(subcommand)]
        command: fiveshot_tasks::cli::TasksCommand,
    },
    /// A task's scripted expert as a device: resets the simulator to the task and seed and
    /// drives it through the bus (exit status 1 if an episode fails).
    Expert {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        expert: fiveshot_expert::ExpertArgs,
    },
    /// Drive the arm from a keyboard, gamepad, SpaceMouse or the task's expert, with recording
    /// controls (episode events for `fiveshot record`) and a status line.
    Teleop {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        teleop: fiveshot_teleop::TeleopArgs,
    },
    /// Record episodes: one MCAP file per demonstration, started and stopped by episode events.
    Record(fiveshot_recorder::RecordArgs),
    /// Generate a Stage I pretraining corpus: the task family's experts on the simulated UR3,
    /// headless and faster than real time, recorded as ordinary episodes.
    Corpus(fiveshot_corpus::CorpusArgs),
    /// Stage I: train the BooST skill encoder on a corpus (frozen backbones, cached features).
    Pretrain(fiveshot_adapt::pretrain::PretrainArgs),
    /// Offline evidence on held-out expert episodes: Stage I decoder R^2 per action axis,
    /// codebook use and skill consistency, or an adapted policy's R^2 and prior accuracy.
    Probe(fiveshot_adapt::probe::ProbeArgs),
    /// Stage II: adapt a BooST policy (skill prior + policy) from a few demonstrations.
    Adapt(fiveshot_adapt::adapt::AdaptArgs),
    /// Run an adapted policy on a robot on the bus (the simulator or the real UR3), through the
    /// driver's motion layer; stops on success (sim), time limit, safety stop or Ctrl-C.
    Execute {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        execute: fiveshot_execute::execute::ExecuteArgs,
    },
    /// Success rate of an adapted policy on the simulated UR3 over unseen seeds, with a 95%
    /// interval (in-process, lockstep).
    Eval(fiveshot_execute::eval::EvalArgs),
    /// The whole five-shot pipeline on the simulated UR3: five expert demonstrations recorded
    /// over the bus, adapt, execute, evaluate, one Rerun recording of the session.
    Demo(fiveshot_execute::demo::DemoArgs),
    /// Recorded episodes: list, info, verify, recover, coverage.
    Episodes {
        #[command(subcommand)]
        command: EpisodesCli,
    },
    /// Review episodes in the Rerun viewer (or save them as .rrd).
    Review(fiveshot_review::ReviewArgs),
    /// Episodes in another tool's format.
    Export {
        #[command(subcommand)]
        command: ExportCli,
    },
    /// The robot description: URDF / MJCF export, forward and inverse kinematics.
    Robot {
        #[command(subcommand)]
        command: RobotCommand,
    },
}

#[derive(Debug, Subcommand)]
enum RobotCommand {
    /// Write the URDF (for Rerun, ROS tools) to stdout or a file.
    Urdf {
        #[arg(long, default_value = "ur3")]
        model: RobotModel,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Write the standalone MuJoCo MJCF to stdout or a file.
    Mjcf {
        #[arg(long, default_value = "ur3")]
        model: RobotModel,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// TCP pose in base_link for six joint angles (rad).
    Fk {
        #[arg(long, default_value = "ur3")]
        model: RobotModel,
        #[arg(num_args = 6, allow_negative_numbers = true, required = true)]
        joints_rad: Vec<f64>,
    },
    /// Joint angles reaching a TCP pose: x y z (m) roll pitch yaw (rad) in base_link.
    Ik {
        #[arg(long, default_value = "ur3")]
        model: RobotModel,
        /// Seed joints (rad), comma-separated; the nearest branch is chosen.
        #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
        seed: Option<Vec<f64>>,
        #[arg(num_args = 6, allow_negative_numbers = true, required = true)]
        pose: Vec<f64>,
    },
}

/// Largest camera frame (pixels) for which `fiveshot` rasterises in the calling thread.
const INLINE_RASTER_MAX_PIXELS: u32 = 128 * 128;

/// Mesa's llvmpipe hands every frame to worker threads in tiles. For small frames (the 128 px
/// of the corpus, evaluation and policies) the hand-offs cost more than they save, and
/// rasterising in the calling thread (`LP_NUM_THREADS=0`) is faster; at 640x480 the threads
/// win, and since the scene got lighter (docs/SIM.md) they win at 224x224 too (docs/BENCHMARKS.md,
/// simulator speed). So every command but a `sim` with frames above 128x128
/// rasterises inline. A value the user set wins; child processes (`fiveshot demo` starts the
/// simulator as one) inherit it.
fn prefer_inline_rasterizer(command: &Command) {
    let large = match command {
        Command::Sim { sim, .. } => sim.width * sim.height > INLINE_RASTER_MAX_PIXELS,
        _ => false,
    };
    if !large && std::env::var_os("LP_NUM_THREADS").is_none() {
        // SAFETY: called before any thread exists (no runtime, no logger, no renderer yet),
        // so nothing reads or writes the environment concurrently.
        #[allow(unsafe_code)]
        unsafe {
            std::env::set_var("LP_NUM_THREADS", "0");
        }
    }
}

/// Commands that use the cores with threads of their own: a policy step encodes the two cameras
/// on two threads (`fiveshot_adapt::runtime::encode_cameras`), `adapt` trains batch shards on
/// one thread per core (`--threads`), and `pretrain`, `probe` and `adapt` encode frame batches
/// on one thread per core. Measured on 2 cores (docs/CORPUS.md, "Encoding"): encoding 12
/// episodes 19.6-19.9 s with one thread per op against 27.8-35.0 s with candle's split, and
/// 300 Stage I steps (with loading) 41.5-42.6 s against 49.7 s.
fn threads_its_own_work(command: &Command) -> bool {
    matches!(
        command,
        Command::Execute { .. }
            | Command::Eval(_)
            | Command::Demo(_)
            | Command::Adapt(_)
            | Command::Pretrain(_)
            | Command::Probe(_)
    )
}

/// candle splits every CPU op (matrix products, element-wise maps, the stem conv) over
/// `RAYON_NUM_THREADS` threads, all cores by default. For our small ops the split costs about
/// what it gains, and threads of our own then contend for both cores inside every op; one
/// thread per op lets each of them have a core (docs/BENCHMARKS.md: the policy step 1.5x, a
/// Stage II training step 1.5-1.75x with two shards). So those commands default to
/// `RAYON_NUM_THREADS=1`; a value the user set wins. Encoding the demonstrations for `adapt`
/// also puts its batches on one thread per core then (`features::encode_batches`).
fn prefer_one_thread_per_op(command: &Command) {
    if threads_its_own_work(command) && std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called before any thread exists, as for `prefer_inline_rasterizer`.
        #[allow(unsafe_code)]
        unsafe {
            std::env::set_var("RAYON_NUM_THREADS", "1");
        }
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    prefer_inline_rasterizer(&cli.command);
    prefer_one_thread_per_op(&cli.command);
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn,rustdds=warn,ros2_client=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match cli.command {
        Command::Topics { bus, duration_s } => {
            let runtime = tokio::runtime::Runtime::new()?;
            runtime.block_on(async {
                let bus = bus.open().await?;
                let stats = fiveshot_bus::survey(&bus, Duration::from_secs_f64(duration_s)).await?;
                print!("{}", fiveshot_bus::format_survey(&stats));
                anyhow::Ok(())
            })
        }
        Command::Sim { bus, sim } => {
            let stop = fiveshot_bus::stop_on_signals()?;
            let report = fiveshot_sim::run(&bus, &sim, &stop)?;
            println!(
                "simulated {:.2} s in {:.2} s wall (real-time factor {:.2}), {} cycles, {} frames per camera, {} targets accepted, {} rejected, {} stale, {} superseded",
                report.sim_time_s,
                report.wall_time_s,
                report.real_time_factor(),
                report.cycles,
                report.frames_per_camera,
                report.targets_accepted,
                report.targets_rejected,
                report.targets_stale,
                report.targets_superseded
            );
            Ok(())
        }
        Command::Ur3 { bus, ur3 } => fiveshot_ur3::cli::main(&bus, &ur3),
        Command::Tasks { tasks, command } => Ok(fiveshot_tasks::cli::run_tasks(&tasks, &command)?),
        Command::Expert { bus, expert } => {
            let stop = fiveshot_bus::stop_on_signals()?;
            let runtime = tokio::runtime::Runtime::new()?;
            let episodes = runtime.block_on(fiveshot_expert::run_expert(&bus, &expert, &stop))?;
            if episodes.iter().any(|e| !e.success) {
                std::process::exit(1);
            }
            Ok(())
        }
        Command::Teleop { bus, teleop } => {
            let stop = fiveshot_bus::stop_on_signals()?;
            let runtime = tokio::runtime::Runtime::new()?;
            let report = runtime.block_on(fiveshot_teleop::run(&bus, &teleop, &stop))?;
            tracing::info!(
                "teleop: {} targets sent, {} episode events",
                report.targets_sent,
                report.episode_events.len()
            );
            Ok(())
        }
        Command::Record(args) => fiveshot_recorder::record(&args).map(drop),
        Command::Corpus(args) => Ok(fiveshot_corpus::run(&args).map(drop)?),
        Command::Adapt(args) => {
            let summary = fiveshot_adapt::adapt::run(&args)?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
            Ok(())
        }
        Command::Pretrain(args) => {
            let summary = fiveshot_adapt::pretrain::run(&args)?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
            Ok(())
        }
        Command::Probe(args) => fiveshot_adapt::probe::run(&args),
        Command::Execute { bus, execute } => {
            let stop = fiveshot_bus::stop_on_signals()?;
            let rollouts = fiveshot_execute::execute::run(&bus, &execute, &stop)?;
            if rollouts.iter().any(|r| r.success == Some(false)) {
                std::process::exit(1);
            }
            Ok(())
        }
        Command::Eval(args) => fiveshot_execute::eval::run(&args).map(drop),
        Command::Demo(args) => fiveshot_execute::demo::run(&args),
        Command::Episodes {
            command: EpisodesCli::Format(command),
        } => fiveshot_recordings::episodes(&fiveshot_recordings::EpisodesArgs { command }),
        Command::Episodes {
            command:
                EpisodesCli::Coverage {
                    dir,
                    task,
                    png,
                    tasks,
                },
        } => episodes_coverage(&dir, task.as_deref(), png.as_deref(), &tasks),
        Command::Review(args) => review(&args),
        Command::Export {
            command: ExportCli::Lerobot(args),
        } => {
            let done = fiveshot_lerobot::export(&args)?;
            println!(
                "{}: LeRobot {} dataset, {} episodes, {} frames at {} Hz, {} task(s), videos {}",
                done.out.display(),
                fiveshot_lerobot::CODEBASE_VERSION,
                done.episodes,
                done.frames,
                args.fps,
                done.tasks.len(),
                done.image_sizes
                    .iter()
                    .map(|(camera, (w, h))| format!("{camera} {w}x{h}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            Ok(())
        }
        Command::Robot { command } => robot(command),
    }
}

/// `fiveshot export`.
#[derive(Debug, Subcommand)]
enum ExportCli {
    /// A LeRobot dataset (format v3.0: Parquet tables, one MP4 per camera), loadable with
    /// `LeRobotDataset(repo_id, root=OUT)` (docs/LEROBOT.md).
    Lerobot(fiveshot_lerobot::ExportArgs),
}

/// `fiveshot episodes`: the episode-format commands, and coverage, which joins the episodes'
/// metadata with their task's layouts.
#[derive(Debug, Subcommand)]
enum EpisodesCli {
    #[command(flatten)]
    Format(fiveshot_recordings::EpisodesCommand),
    /// What the demonstrations in a folder cover of their task's layout space: the share within
    /// 20, 40 and 60 mm of one, from each episode's task and seed (docs/TASKS.md, "Planned
    /// demonstrations"); a warning naming the uncovered region under half within 40 mm.
    Coverage {
        dir: PathBuf,
        /// Only this task's episodes (default: every task in the folder).
        #[arg(long)]
        task: Option<String>,
        /// Also draw each task's coverage into this folder: `coverage-<task>-<tier>.png`, one
        /// panel per named object, the share of layouts within 40 mm of a demonstration with
        /// that object at each place of its range (docs/TASKS.md, "Planned demonstrations").
        #[arg(long)]
        png: Option<PathBuf>,
        #[command(flatten)]
        tasks: fiveshot_tasks::cli::TasksArgs,
    },
}

/// `fiveshot review`; with `--skills`, every sample of every episode labelled by that Stage I
/// encoder first (the models layer labels, the review layer logs: glue, as `episodes coverage`).
fn review(args: &fiveshot_review::ReviewArgs) -> Result<()> {
    let mut tracks = std::collections::BTreeMap::new();
    if let Some(skills) = &args.skills {
        for path in fiveshot_review::episode_inputs(&args.inputs)? {
            let labelled = fiveshot_adapt::probe::episode_skills(skills, &path, args.allow_damaged)
                .with_context(|| {
                    format!("labelling {} with {}", path.display(), skills.display())
                })?;
            let track = fiveshot_review::SkillTrack {
                source: skills.display().to_string(),
                samples: labelled
                    .labels
                    .into_iter()
                    .map(|(t, c)| (t, c.to_vec()))
                    .collect(),
                attention: labelled.attention,
            };
            tracks.insert(path, track);
        }
    }
    fiveshot_review::run_labelled(args, &tracks)
}

/// Seeds per task of the episodes in `dir` (from each file's metadata), then one summary each.
fn episodes_coverage(
    dir: &std::path::Path,
    only: Option<&str>,
    png: Option<&std::path::Path>,
    tasks: &fiveshot_tasks::cli::TasksArgs,
) -> Result<()> {
    let registry = tasks.registry()?;
    // Per task and tier: the tier each file's metadata names (its scene's), `--tier` for files
    // from before tiers.
    let mut seeds: std::collections::BTreeMap<(String, fiveshot_tasks::Tier), Vec<u64>> =
        Default::default();
    for path in fiveshot_recordings::episode_paths(dir)? {
        let episode = fiveshot_recordings::EpisodeFile::open(&path)?;
        let task = episode.meta.task_id.clone();
        let tier = match episode.meta.tier.as_str() {
            "" => tasks.tier,
            name => name
                .parse()
                .map_err(|e| anyhow::anyhow!("{}: metadata tier: {e}", path.display()))?,
        };
        if only.is_none_or(|t| t == task) {
            seeds
                .entry((task, tier))
                .or_default()
                .push(episode.meta.seed);
        }
    }
    if seeds.is_empty() {
        anyhow::bail!(
            "no episodes{} in {}",
            only.map(|t| format!(" of {t}")).unwrap_or_default(),
            dir.display()
        );
    }
    for ((task_id, tier), seeds) in seeds {
        let task = registry
            .task(&task_id)
            .with_context(|| format!("episodes of task {task_id:?} in {}", dir.display()))?
            .in_tier(tier);
        let (text, warning) = fiveshot_tasks::plan::coverage_summary(&task, &seeds)?;
        println!("({tier} tier) {text}");
        if let Some(w) = warning {
            println!("WARNING: {w}");
        }
        if let Some(out) = png {
            let demos = seeds
                .iter()
                .map(|&s| task.layout(s))
                .collect::<Result<Vec<_>, _>>()?;
            let cell_m = fiveshot_tasks::plan::coverage_cell_m(&task);
            let map = fiveshot_tasks::plan::coverage_map(&task, &demos, 0.04, cell_m)?;
            std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
            let path = out.join(format!("coverage-{task_id}-{tier}.png"));
            std::fs::write(&path, map.to_png()?)
                .with_context(|| format!("writing {}", path.display()))?;
            println!("{}\n  picture: {}", map.legend(), path.display());
        }
    }
    Ok(())
}

fn write_out(text: &str, out: Option<PathBuf>) -> Result<()> {
    match out {
        Some(path) => {
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
        }
        None => {
            print!("{text}");
            Ok(())
        }
    }
}

fn robot(command: RobotCommand) -> Result<()> {
    match command {
        RobotCommand::Urdf { model, out } => write_out(&RobotDescription::new(model).urdf(), out),
        RobotCommand::Mjcf { model, out } => write_out(&RobotDescription::new(model).mjcf(), out),
        RobotCommand::Fk { model, joints_rad } => {
            let q = fiveshot_robot::joints_from_slice(&joints_rad)?;
            println!(
                "{}",
                fiveshot_robot::format_pose(&RobotDescription::new(model).fk_tcp(&q))
            );
            Ok(())
        }
        RobotCommand::Ik { model, seed, pose } => {
            let desc = RobotDescription::new(model);
            let seed = match seed {
                Some(s) => fiveshot_robot::joints_from_slice(&s)?,
                None => fiveshot_robot::HOME_JOINTS,
            };
            let target = fiveshot_robot::pose_from_xyz_rpy(&pose)?;
            let q = desc.ik_tcp(&target, &seed)?;
            println!("{}", q.map(|v| format!("{v:.6}")).join(" "));
            Ok(())
        }
    }
}
