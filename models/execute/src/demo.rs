//! `fiveshot demo`: the five-shot pipeline end to end on the simulated UR3, in one command.
//!
//! 1. Starts the simulator (`fiveshot sim`), a live Rerun recording of the whole session
//!    (`fiveshot review --live ... --save`) and the recorder (`fiveshot record`) as their own
//!    processes on the loopback bus.
//! 2. Records five demonstrations of an evaluation task by the scripted expert through the bus
//!    (`fiveshot teleop --device expert`, a fourth process), exactly as a person would with a
//!    gamepad.
//! 3. Adapts BooST Stage II to them with the shipped Stage I skills (`fiveshot adapt`).
//! 4. Executes the policy on the running simulator over the bus (`fiveshot execute`, recorded,
//!    with its skill codes), then stops the processes.
//! 5. Evaluates it in lockstep on seeds the demonstrations never used (`fiveshot eval`).
//!
//! Everything lands in `--out`: `demos/`, `policy/`, `rollouts/`, `eval.json`, `session.rrd`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use fiveshot_bus::BusArgs;
use fiveshot_tasks::Tier;

use crate::eval::{EVAL_SEED_BASE, EvalArgs};
use crate::execute::ExecuteArgs;

/// `fiveshot demo` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Output folder (emptied of a previous demo's files first).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// An evaluation task (`fiveshot tasks list`).
    #[arg(long, default_value = "bowl_red_block")]
    pub task: String,
    #[arg(long, default_value_t = 5)]
    pub demos: u64,
    /// Where the demonstrations' layouts come from: consecutive seeds from 0 (`random`), or
    /// `fiveshot tasks plan`'s layouts covering the task's layout space (`planned`).
    #[arg(long, value_enum, default_value_t = DemoLayouts::Random)]
    pub demo_layouts: DemoLayouts,
    /// Layout tier of every scene (demonstrations, rollouts, evaluation): `paper` (each object
    /// within a 5 x 5 cm square, yaw within 10 degrees: the regime of the paper's benchmarks) or
    /// `wide` (the task file's ranges; docs/TASKS.md).
    #[arg(long, value_enum, default_value_t = Tier::Paper)]
    pub tier: Tier,
    /// Stage I checkpoint (default: the shipped one).
    #[arg(long)]
    pub skills: Option<PathBuf>,
    /// Adaptation budget, minutes (training stops at 2,000 steps if that comes first).
    #[arg(long, default_value_t = 6.0)]
    pub minutes: f64,
    /// Rollouts executed on the bus (real time, recorded).
    #[arg(long, default_value_t = 2)]
    pub execute_rollouts: u64,
    /// Rollouts evaluated in lockstep.
    #[arg(long, default_value_t = 10)]
    pub eval_rollouts: u64,
    /// Robot name on the bus: by default the simulated robot's own (its URDF's), so the bus
    /// keys (`fiveshot/ur3/...`) and the session's Rerun entities (`world/ur3`) name it alike.
    #[arg(long, default_value = "ur3")]
    pub robot: String,
    /// Camera frame size (square) of the simulator, as in the Stage I corpus.
    #[arg(long, default_value_t = 128)]
    pub image_size: u32,
}

/// [`DemoArgs::demo_layouts`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DemoLayouts {
    Random,
    Planned,
}

/// The demonstrations' scene seeds: `0..n`, or `n` planned among the candidates `0..512`.
fn demo_seeds(task: &str, n: u64, layouts: DemoLayouts, tier: Tier) -> anyhow::Result<Vec<u64>> {
    match layouts {
        DemoLayouts::Random => Ok((0..n).collect()),
        DemoLayouts::Planned => {
            let registry = fiveshot_tasks::Registry::embedded()?.in_tier(tier);
            let task = registry.task(task)?;
            let count = usize::try_from(n)?;
            Ok(fiveshot_tasks::plan::plan(
                task,
                count,
                0..fiveshot_tasks::plan::PLAN_CANDIDATES,
                &[],
            )?
            .iter()
            .map(|l| l.seed)
            .collect())
        }
    }
}

/// A child process that is interrupted (SIGINT, so it finishes its files) when dropped.
struct Proc {
    name: &'static str,
    child: Child,
}

impl Proc {
    fn spawn(name: &'static str, args: &[String], log: &Path) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("finding the fiveshot executable")?;
        let file =
            std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
        let child = Command::new(exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(file.try_clone()?)
            .stderr(file)
            .spawn()
            .with_context(|| format!("starting fiveshot {name}"))?;
        Ok(Self { name, child })
    }

    /// SIGINT, then waits up to `grace` before killing.
    fn interrupt(&mut self, grace: Duration) {
        let _ = Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status();
        let start = Instant::now();
        while start.elapsed() < grace {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        tracing::warn!("fiveshot {} did not stop in {grace:?}: killed", self.name);
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    fn wait(&mut self) -> anyhow::Result<std::process::ExitStatus> {
        Ok(self.child.wait()?)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.interrupt(Duration::from_secs(5));
        }
    }
}

fn strings(xs: &[&str]) -> Vec<String> {
    xs.iter().map(|s| (*s).to_owned()).collect()
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let out = &args.out;
    for sub in ["demos", "policy", "rollouts", "logs"] {
        let dir = out.join(sub);
        if dir.exists() {
            std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
        }
    }
    std::fs::create_dir_all(out.join("logs"))
        .with_context(|| format!("creating {}", out.display()))?;
    let logs = out.join("logs");
    let robot = args.robot.as_str();
    let tier = args.tier.name();
    let tasks = fiveshot_tasks::cli::TasksArgs {
        tasks_dir: None,
        tier: args.tier,
    };
    let size = args.image_size.to_string();
    let skills = args
        .skills
        .clone()
        .unwrap_or_else(fiveshot_adapt::adapt::shipped_skills);
    if !skills.join("config.json").is_file() {
        bail!(
            "no Stage I checkpoint at {} (pass --skills, or see docs/RESULTS.md for the command that makes it)",
            skills.display()
        );
    }
    let step = |n: u32, what: &str| {
        println!("[{:>5.0} s] {n}/5 {what}", start.elapsed().as_secs_f64());
    };

    step(
        1,
        "simulator, live session recording and recorder on the bus",
    );
    let mut sim = Proc::spawn(
        "sim",
        &strings(&[
            "sim", "--robot", robot, "--width", &size, "--height", &size, "--fps", "10", "--tier",
            tier,
        ]),
        &logs.join("sim.log"),
    )?;
    let session_rrd = out.join("session.rrd");
    let mut review = Proc::spawn(
        "review",
        &strings(&[
            "review",
            "--live",
            robot,
            "--save",
            session_rrd.to_str().unwrap_or("session.rrd"),
        ]),
        &logs.join("review.log"),
    )?;
    let demos = out.join("demos");
    let mut recorder = Proc::spawn(
        "record",
        &strings(&[
            "record",
            "--robot",
            robot,
            "--out",
            demos.to_str().unwrap_or("demos"),
            "--no-keys",
        ]),
        &logs.join("record.log"),
    )?;
    std::thread::sleep(Duration::from_secs(2));

    step(
        2,
        &format!("{} expert demonstrations of {}", args.demos, args.task),
    );
    let seeds = demo_seeds(&args.task, args.demos, args.demo_layouts, args.tier)?
        .iter()
        .map(u64::to_string)
        .collect::<Vec<_>>()
        .join(",");
    let kind = match args.demo_layouts {
        DemoLayouts::Random => "consecutive seeds",
        DemoLayouts::Planned => "planned (fiveshot tasks plan)",
    };
    println!(
        "         layouts: {} tier, {kind}: seeds {seeds}",
        args.tier
    );
    let mut teleop = Proc::spawn(
        "teleop",
        &strings(&[
            "teleop", "--robot", robot, "--device", "expert", "--task", &args.task, "--tier", tier,
            "--seeds", &seeds,
        ]),
        &logs.join("teleop.log"),
    )?;
    let status = teleop.wait()?;
    if !status.success() {
        bail!(
            "the expert demonstrations failed ({status}); see {}",
            logs.join("teleop.log").display()
        );
    }
    std::thread::sleep(Duration::from_secs(1));
    recorder.interrupt(Duration::from_secs(10));
    let recorded = fiveshot_recordings::episode_paths(&demos)?;
    println!(
        "         {} demonstrations in {}",
        recorded.len(),
        demos.display()
    );

    step(3, "adapting BooST Stage II to the demonstrations");
    let policy = out.join("policy");
    let adapt = fiveshot_adapt::adapt::AdaptArgs {
        skills: Some(skills),
        minutes: args.minutes,
        // Two augmented views, not four: encoding them costs about 30 s per view here, and the
        // demo has a 15-minute budget.
        views: 2,
        ..fiveshot_adapt::adapt::AdaptArgs::new(vec![demos.clone()], policy.clone())
    };
    let summary = fiveshot_adapt::adapt::run(&adapt)?;
    println!(
        "         {} samples, {} steps in {:.0} s -> {}",
        summary.samples,
        summary.steps,
        summary.wall_s,
        policy.display()
    );

    step(
        4,
        "executing the policy on the simulator over the bus (recorded)",
    );
    let bus = BusArgs {
        robot: robot.to_owned(),
        ..BusArgs::default()
    };
    let execute = ExecuteArgs {
        policy: policy.clone(),
        task: Some(args.task.clone()),
        seed: EVAL_SEED_BASE + 1_000,
        rollouts: args.execute_rollouts,
        timeout_s: None,
        aggregation: 0.01,
        record: Some(out.join("rollouts")),
        no_keys: true,
        motion_config: None,
        tasks: tasks.clone(),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let executed = crate::execute::run(&bus, &execute, &stop)?;
    std::thread::sleep(Duration::from_secs(1));
    review.interrupt(Duration::from_secs(20));
    sim.interrupt(Duration::from_secs(5));

    step(
        5,
        &format!(
            "evaluating on {} unseen seeds (lockstep)",
            args.eval_rollouts
        ),
    );
    let eval = EvalArgs {
        policy: policy.clone(),
        task: Some(args.task.clone()),
        rollouts: args.eval_rollouts,
        seed: EVAL_SEED_BASE,
        aggregation: 0.01,
        on_demo_seeds: false,
        json: false,
        out: Some(out.join("eval.json")),
        tasks,
    };
    let report = crate::eval::run(&eval)?;
    let ok = executed.iter().filter(|r| r.success == Some(true)).count();
    println!(
        "demo done in {:.1} min: executed {ok}/{} on the bus, eval {}/{} on the {} tier ({:.0}%, 95% CI {:.0}-{:.0}%), policy {}, session {}",
        start.elapsed().as_secs_f64() / 60.0,
        executed.len(),
        report.successes,
        report.rollouts.len(),
        report.tier,
        100.0 * report.success_rate,
        100.0 * report.ci95[0],
        100.0 * report.ci95[1],
        policy.display(),
        session_rrd.display()
    );
    Ok(())
}
