//! `fiveshot tasks list|show|plan`.

use std::fmt::Write as _;
use std::path::PathBuf;

use crate::Registry;
use crate::scene::ObjectKind;
use crate::spec::{ExpertSpec, Predicate, Split, Task, TaskError, Tier};

/// Where tasks come from: the shipped ones plus a user folder.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct TasksArgs {
    /// Also load the task files in this folder.
    #[arg(long, global = true)]
    pub tasks_dir: Option<PathBuf>,
    /// Layout tier: `wide` (the task files' ranges) or `paper` (each object within a 5 x 5 cm
    /// square at the middle of its range, yaw within 10 degrees; docs/TASKS.md).
    #[arg(long, global = true, default_value_t = Tier::Wide)]
    pub tier: Tier,
}

impl TasksArgs {
    /// The shipped tasks plus `--tasks-dir`, in `--tier`.
    pub fn registry(&self) -> Result<Registry, TaskError> {
        let mut registry = Registry::embedded()?;
        if let Some(dir) = &self.tasks_dir {
            registry.load_dir(dir)?;
        }
        Ok(registry.in_tier(self.tier))
    }
}

/// `fiveshot tasks ...`.
#[derive(Clone, Debug, clap::Subcommand)]
pub enum TasksCommand {
    /// One line per task: id, split, skill, objects, first instruction.
    List {
        /// Only this split.
        #[arg(long)]
        split: Option<Split>,
    },
    /// A task in full, and its scene laid out for a seed.
    Show {
        id: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The layout as JSON (what `sim/reset` builds).
        #[arg(long)]
        json: bool,
    },
    /// Demonstration layouts that cover the task's layout space (docs/TASKS.md, "Planned
    /// demonstrations"): each one's seed and object placements, and the coverage of the plan
    /// against as many consecutive seeds.
    Plan {
        id: String,
        /// How many layouts.
        #[arg(long, default_value_t = 5)]
        count: usize,
        /// The first candidate seed (candidates: this and the next 511); the default is where
        /// the results bench's demonstrations start.
        #[arg(long, default_value_t = 1_000_000)]
        seed: u64,
        /// Seeds already recorded (comma-separated): plan the next layouts around them.
        #[arg(long, value_delimiter = ',')]
        recorded: Vec<u64>,
        /// The plan as JSON (the layouts, then the coverage).
        #[arg(long)]
        json: bool,
    },
}

impl clap::ValueEnum for Split {
    fn value_variants<'a>() -> &'a [Self] {
        &[Self::Eval, Self::Pretrain]
    }

    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(match self {
            Self::Eval => "eval",
            Self::Pretrain => "pretrain",
        }))
    }
}

fn skill(task: &Task) -> &'static str {
    match task.file.expert {
        ExpertSpec::PickPlace { .. } => "pick_place",
        ExpertSpec::Push { .. } => "push",
        ExpertSpec::Press { .. } => "press",
        ExpertSpec::PickLift { .. } => "pick_lift",
    }
}

fn describe_kind(kind: &ObjectKind) -> String {
    let mm = |v: f64| format!("{:.0}", v * 1e3);
    match *kind {
        ObjectKind::Block { size_m } => {
            format!(
                "block {}x{}x{} mm",
                mm(size_m[0]),
                mm(size_m[1]),
                mm(size_m[2])
            )
        }
        ObjectKind::Cylinder {
            diameter_m,
            height_m,
        } => format!("cylinder d{} h{} mm", mm(diameter_m), mm(height_m)),
        ObjectKind::Ball { diameter_m } => format!("ball d{} mm", mm(diameter_m)),
        ObjectKind::Bowl {
            diameter_m,
            height_m,
        } => format!("bowl d{} h{} mm", mm(diameter_m), mm(height_m)),
        ObjectKind::Zone { size_m } => format!("zone {}x{} mm", mm(size_m[0]), mm(size_m[1])),
        ObjectKind::Button {
            diameter_m,
            travel_m,
        } => format!("button d{} travel {} mm", mm(diameter_m), mm(travel_m)),
    }
}

/// The `tasks list` table.
pub fn list(registry: &Registry, split: Option<Split>) -> String {
    let tasks: Vec<&Task> = match split {
        Some(s) => registry.split(s),
        None => registry.tasks(),
    };
    let width = tasks.iter().map(|t| t.id().len()).max().unwrap_or(2).max(2);
    let mut out = format!(
        "{:<width$}  {:<8}  {:<10}  {:>7}  instruction\n",
        "id", "split", "skill", "objects"
    );
    for t in tasks {
        let _ = writeln!(
            out,
            "{:<width$}  {:<8}  {:<10}  {:>7}  {}",
            t.id(),
            t.split().to_string(),
            skill(t),
            t.file.objects.len(),
            t.file.instructions[0]
        );
    }
    out
}

/// The `tasks show` text.
pub fn show(task: &Task, seed: u64) -> Result<String, TaskError> {
    let layout = task.layout(seed)?;
    let f = &task.file;
    let mut out = format!(
        "{} ({}, {}; from {})\ninstructions:\n",
        f.id,
        f.split,
        skill(task),
        task.source
    );
    for i in &f.instructions {
        let _ = writeln!(out, "  - {i}");
    }
    let _ = writeln!(out, "time limit: {} s", f.time_limit_s);
    let _ = writeln!(out, "success (all, held {} s):", crate::HOLD_S);
    for p in &f.success {
        let line = match p {
            Predicate::Inside { object, container } => format!("{object} inside {container}"),
            Predicate::OnTop { object, base } => format!("{object} on top of {base}"),
            Predicate::InZone { object, zone } => format!("{object} in {zone}"),
            Predicate::Pressed { button } => format!("{button} pressed"),
            Predicate::Lifted { object, height_m } => {
                format!("{object} lifted {:.0} mm", height_m * 1e3)
            }
        };
        let _ = writeln!(out, "  - {line}");
    }
    let _ = writeln!(
        out,
        "scene for seed {seed} ({} tier; instruction: {:?}):",
        task.tier, layout.instruction
    );
    for ((o, t), place) in layout.objects.iter().zip(&f.objects).zip(task.placements()) {
        let _ = writeln!(
            out,
            "  {:<18} {:<28} at x {:.3} y {:.3} m, yaw {:>4.0} deg{} (range x {:.3}..{:.3}, y {:.3}..{:.3} m, yaw {:.0}..{:.0} deg)",
            o.name,
            describe_kind(&o.kind),
            o.position_m[0],
            o.position_m[1],
            o.yaw_rad.to_degrees(),
            if t.distractor { " (distractor)" } else { "" },
            place.x_m[0],
            place.x_m[1],
            place.y_m[0],
            place.y_m[1],
            place.yaw_deg[0],
            place.yaw_deg[1],
        );
    }
    Ok(out)
}

/// Where `layout` puts each object, a line each: x and y in the robot's base frame (mm), yaw
/// (degrees), and how far it moved from where `previous` had it (the operator's view of the
/// next placement: `tasks plan`, `teleop --plan`).
pub fn placement_lines(
    task: &Task,
    layout: &crate::Layout,
    previous: Option<&crate::Layout>,
) -> Vec<String> {
    layout
        .objects
        .iter()
        .zip(&task.file.objects)
        .map(|(o, t)| {
            let offset = previous
                .and_then(|p| p.objects.iter().find(|q| q.name == o.name))
                .map(|q| {
                    format!(
                        ", moved {:+.0} / {:+.0} mm, {:+.0} deg",
                        (o.position_m[0] - q.position_m[0]) * 1e3,
                        (o.position_m[1] - q.position_m[1]) * 1e3,
                        (o.yaw_rad - q.yaw_rad).to_degrees()
                    )
                })
                .unwrap_or_default();
            format!(
                "{:<16} x {:>4.0} mm  y {:>5.0} mm  yaw {:>4.0} deg{}{offset}",
                o.name,
                o.position_m[0] * 1e3,
                o.position_m[1] * 1e3,
                o.yaw_rad.to_degrees(),
                if t.distractor { " (distractor)" } else { "" }
            )
        })
        .collect()
}

/// The `tasks plan` text: each planned layout's seed and named placements (mm, degrees, and the
/// offset of each object from the previous layout), then the coverage of the plan beside that of
/// the first `planned.len()` candidate seeds taken in order.
pub fn plan_text(
    task: &Task,
    planned: &[crate::Layout],
    recorded: &[crate::Layout],
    first_seed: u64,
) -> Result<String, TaskError> {
    use crate::plan::{COVERAGE_SEEDS, coverage, nearest_m};
    let mut out = format!(
        "{} planned demonstration layouts for {} (x, y in the robot's base frame):\n",
        planned.len(),
        task.id()
    );
    let mut previous: Option<&crate::Layout> = recorded.last();
    for (i, layout) in planned.iter().enumerate() {
        let mut all: Vec<crate::Layout> = recorded.to_vec();
        all.extend(planned[..i].iter().cloned());
        let gap = nearest_m(task, layout, &all);
        let _ = writeln!(
            out,
            "{}. seed {} ({}){}",
            i + 1,
            layout.seed,
            layout.instruction,
            if gap.is_finite() {
                format!(", {:.0} mm from the nearest earlier layout", gap * 1e3)
            } else {
                String::new()
            }
        );
        for line in placement_lines(task, layout, previous) {
            let _ = writeln!(out, "   {line}");
        }
        previous = Some(layout);
    }
    let mut with_plan = recorded.to_vec();
    with_plan.extend(planned.iter().cloned());
    let n = planned.len() as u64;
    let consecutive: Vec<crate::Layout> = (first_seed..first_seed + n)
        .map(|s| task.layout(s))
        .collect::<Result<_, _>>()?;
    let mut with_consecutive = recorded.to_vec();
    with_consecutive.extend(consecutive);
    let (p, c) = (
        coverage(task, &with_plan)?,
        coverage(task, &with_consecutive)?,
    );
    let _ = writeln!(
        out,
        "coverage of the task's layout space ({} layouts, seeds {}..{}; distance: the largest displacement of the named objects):",
        p.layouts, COVERAGE_SEEDS.start, COVERAGE_SEEDS.end
    );
    let _ = writeln!(
        out,
        "  {:<28} {:>8} {:>8} {:>8} {:>13}",
        "", "<= 20 mm", "<= 40 mm", "<= 60 mm", "mean nearest"
    );
    for (name, cov) in [
        ("planned".to_owned(), &p),
        (format!("seeds {first_seed}..{}", first_seed + n), &c),
    ] {
        let share = |r: f64| format!("{:.0}%", 100.0 * cov.share_within(r).unwrap_or(0.0));
        let _ = writeln!(
            out,
            "  {:<28} {:>8} {:>8} {:>8} {:>10.0} mm",
            name,
            share(0.02),
            share(0.04),
            share(0.06),
            cov.mean_nearest_m * 1e3
        );
    }
    Ok(out)
}

/// Runs the `tasks` subcommand, printing to stdout.
pub fn run_tasks(args: &TasksArgs, command: &TasksCommand) -> Result<(), TaskError> {
    let registry = args.registry()?;
    match command {
        TasksCommand::List { split } => print!("{}", list(&registry, *split)),
        TasksCommand::Show { id, seed, json } => {
            let task = registry.task(id)?;
            if *json {
                let layout = task.layout(*seed)?;
                println!(
                    "{}",
                    serde_json::to_string_pretty(&layout).unwrap_or_default()
                );
            } else {
                print!("{}", show(task, *seed)?);
            }
        }
        TasksCommand::Plan {
            id,
            count,
            seed,
            recorded,
            json,
        } => {
            let task = registry.task(id)?;
            let recorded: Vec<crate::Layout> = recorded
                .iter()
                .map(|&s| task.layout(s))
                .collect::<Result<_, _>>()?;
            let end = seed.saturating_add(crate::plan::PLAN_CANDIDATES);
            let planned = crate::plan::plan(task, *count, *seed..end, &recorded)?;
            if *json {
                let mut all = recorded.clone();
                all.extend(planned.iter().cloned());
                let report = serde_json::json!({
                    "task": task.id(),
                    "layouts": planned,
                    "coverage": crate::plan::coverage(task, &all)?,
                });
                println!(
                    "{}",
                    serde_json::to_string_pretty(&report).unwrap_or_default()
                );
            } else {
                print!("{}", plan_text(task, &planned, &recorded, *seed)?);
            }
        }
    }
    Ok(())
}
