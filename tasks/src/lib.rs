//! The fiveshot task family: what a demonstration and an evaluation are about.
//!
//! A task is data: a TOML file under `tasks/eval/` or `tasks/pretrain/` (format in
//! `tasks/README.md`) with instructions, a scene whose placement a seed randomises, success
//! predicates over the simulator's ground truth, a time limit, and the scripted expert that
//! solves it. The files are embedded in the binary ([`Registry::embedded`]); a user's own
//! folder of task files loads the same way ([`Registry::load_dir`]).

pub mod cli;
mod expert;
pub mod plan;
mod scene;
mod spec;
mod success;

use std::path::Path;

pub use expert::{EXPERT_RATE_HZ, Expert, ExpertCommand, Observation, Step, Style, down_rotation};
pub use scene::{
    BOWL_WALL_M, BUTTON_CAP_M, BUTTON_HOUSING_M, ObjectKind, ObjectSpec, ObjectState, ResetReply,
    ResetRequest, WorldState,
};
pub use spec::{
    BASE_CLEARANCE_M, Color, ExpertSpec, Layout, MAX_REACH_M, MIN_MASS_KG, MIN_REACH_M,
    ObjectTemplate, PALETTE, PAPER_BOX_M, PAPER_YAW_DEG, Placement, Predicate, Split, TABLE_X_M,
    TABLE_Y_M, Task, TaskError, TaskFile, Tier, seed_range,
};
pub use success::{Gripper, HOLD_S, SuccessTracker, Verdict, evaluate};

/// The task files shipped with fiveshot, by file name.
const EMBEDDED: &[(&str, &str)] = &include!(concat!(env!("OUT_DIR"), "/embedded_tasks.rs"));

/// A validated set of tasks with unique ids.
#[derive(Clone, Debug, Default)]
pub struct Registry {
    tasks: Vec<Task>,
}

impl Registry {
    /// The tasks shipped with fiveshot (`tasks/eval`, `tasks/pretrain`).
    pub fn embedded() -> Result<Self, TaskError> {
        let mut registry = Self::default();
        for (name, text) in EMBEDDED {
            registry.add(Task::from_toml(text, &format!("embedded:tasks/{name}"))?)?;
        }
        Ok(registry)
    }

    /// Adds every `*.toml` file in `dir` (not recursive).
    pub fn load_dir(&mut self, dir: &Path) -> Result<(), TaskError> {
        let io = |e: std::io::Error| TaskError::Invalid {
            file: dir.display().to_string(),
            message: e.to_string(),
        };
        let mut paths: Vec<_> = std::fs::read_dir(dir)
            .map_err(io)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        paths.sort();
        for path in paths {
            let text = std::fs::read_to_string(&path).map_err(|e| TaskError::Invalid {
                file: path.display().to_string(),
                message: e.to_string(),
            })?;
            self.add(Task::from_toml(&text, &path.display().to_string())?)?;
        }
        Ok(())
    }

    /// Adds one task; ids must be unique.
    pub fn add(&mut self, task: Task) -> Result<(), TaskError> {
        if let Some(other) = self.get(task.id()) {
            return Err(TaskError::Invalid {
                file: task.source.clone(),
                message: format!("id: {:?} is already defined by {}", task.id(), other.source),
            });
        }
        self.tasks.push(task);
        Ok(())
    }

    pub fn get(&self, id: &str) -> Option<&Task> {
        self.tasks.iter().find(|t| t.id() == id)
    }

    /// The task `id`, or an error listing the known ids.
    pub fn task(&self, id: &str) -> Result<&Task, TaskError> {
        self.get(id).ok_or_else(|| TaskError::Unknown {
            id: id.to_owned(),
            known: self
                .tasks
                .iter()
                .map(|t| t.id())
                .collect::<Vec<_>>()
                .join(", "),
        })
    }

    /// All tasks, evaluation tasks first, then by id.
    pub fn tasks(&self) -> Vec<&Task> {
        let mut tasks: Vec<&Task> = self.tasks.iter().collect();
        tasks.sort_by(|a, b| {
            (a.split() != Split::Eval, a.id()).cmp(&(b.split() != Split::Eval, b.id()))
        });
        tasks
    }

    /// Every task in the layout tier `tier`.
    pub fn in_tier(mut self, tier: Tier) -> Self {
        for task in &mut self.tasks {
            *task = task.in_tier(tier);
        }
        self
    }

    /// The tasks of one split, by id.
    pub fn split(&self, split: Split) -> Vec<&Task> {
        self.tasks()
            .into_iter()
            .filter(|t| t.split() == split)
            .collect()
    }
}
