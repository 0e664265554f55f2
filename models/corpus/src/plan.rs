//! What a corpus is made of: which tasks, which seeds, which files.

use std::path::{Path, PathBuf};

use fiveshot_recordings::format::episode_file_name;
use fiveshot_tasks::{Registry, Split, Task};

use crate::CorpusError;

/// First scene/style seed of the corpus. Demonstrations (`fiveshot teleop --device expert`,
/// `fiveshot expert`) and evaluations count their seeds up from 0 (the experts bench uses
/// 0..100), so every seed below this is left to them and a corpus never shares a scene with a
/// demonstration or an evaluation episode, even for an evaluation task (`--split eval|all`).
pub const CORPUS_SEED_BASE: u64 = 1_000_000;

/// Which tasks go into a corpus.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SplitChoice {
    /// The Stage I pretraining family (the default).
    Pretrain,
    /// The four evaluation tasks (not for Stage I: adaptation is to novel tasks).
    Eval,
    /// Both.
    All,
}

impl SplitChoice {
    fn admits(self, split: Split) -> bool {
        match self {
            Self::Pretrain => split == Split::Pretrain,
            Self::Eval => split == Split::Eval,
            Self::All => true,
        }
    }
}

/// The tasks of `split`, or the tasks named in `ids` (any split; an unknown id is an error
/// listing the known ones).
pub fn select_tasks(
    registry: &Registry,
    split: SplitChoice,
    ids: &[String],
) -> Result<Vec<Task>, CorpusError> {
    let tasks: Vec<Task> = if ids.is_empty() {
        registry
            .tasks()
            .into_iter()
            .filter(|t| split.admits(t.split()))
            .cloned()
            .collect()
    } else {
        let mut out: Vec<Task> = Vec::new();
        for id in ids {
            let task = registry.task(id.trim())?;
            if !out.iter().any(|t| t.id() == task.id()) {
                out.push(task.clone());
            }
        }
        out
    };
    if tasks.is_empty() {
        return Err(CorpusError::Config(format!(
            "no tasks selected (split {split:?})"
        )));
    }
    Ok(tasks)
}

/// One episode to generate (or find already generated).
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    /// Index into the task list.
    pub task: usize,
    pub task_id: String,
    /// Episode number: `seed_offset + i`; the file is `<task>_<index:04>.mcap`.
    pub episode_index: u32,
    /// `CORPUS_SEED_BASE + episode_index`.
    pub seed: u64,
    pub path: PathBuf,
}

/// Every (task, seed) of a corpus, episode index first so that a partial corpus covers every
/// task evenly.
pub fn plan(
    out: &Path,
    tasks: &[Task],
    episodes_per_task: u32,
    seed_offset: u32,
) -> Result<Vec<Job>, CorpusError> {
    let last = seed_offset.checked_add(episodes_per_task).ok_or_else(|| {
        CorpusError::Config(format!(
            "--seed-offset {seed_offset} + --episodes-per-task {episodes_per_task} exceeds {}",
            u32::MAX
        ))
    })?;
    let mut jobs = Vec::new();
    for episode_index in seed_offset..last {
        for (i, task) in tasks.iter().enumerate() {
            jobs.push(Job {
                task: i,
                task_id: task.id().to_owned(),
                episode_index,
                seed: CORPUS_SEED_BASE + u64::from(episode_index),
                path: out.join(episode_file_name(task.id(), episode_index)),
            });
        }
    }
    Ok(jobs)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn seeds_start_above_the_demo_and_eval_range_and_name_the_file() {
        let registry = Registry::embedded().unwrap();
        let tasks = select_tasks(&registry, SplitChoice::Pretrain, &[]).unwrap();
        assert!(tasks.iter().all(|t| t.split() == Split::Pretrain));
        assert_eq!(tasks.len(), registry.split(Split::Pretrain).len());
        let jobs = plan(Path::new("/c"), &tasks[..2], 3, 5).unwrap();
        assert_eq!(jobs.len(), 6);
        assert_eq!(jobs[0].seed, CORPUS_SEED_BASE + 5);
        assert_eq!(jobs[0].task, 0);
        assert_eq!(jobs[1].task, 1);
        assert_eq!(jobs[1].episode_index, 5);
        assert_eq!(jobs[5].seed, CORPUS_SEED_BASE + 7);
        assert_eq!(
            jobs[0].path,
            Path::new("/c").join(format!("{}_0005.mcap", tasks[0].id()))
        );
        assert!(plan(Path::new("/c"), &tasks, 2, u32::MAX).is_err());
    }

    #[test]
    fn unknown_task_ids_are_refused_with_the_known_ones() {
        let registry = Registry::embedded().unwrap();
        let err = select_tasks(
            &registry,
            SplitChoice::Pretrain,
            &["press_blue_button".into(), "no_such_task".into()],
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("\"no_such_task\""), "{err}");
        assert!(err.contains("press_blue_button"), "{err}");
        let eval = select_tasks(&registry, SplitChoice::Eval, &[]).unwrap();
        assert_eq!(eval.len(), 4);
        let picked = select_tasks(
            &registry,
            SplitChoice::Pretrain,
            &["bowl_red_block".into(), "bowl_red_block".into()],
        )
        .unwrap();
        assert_eq!(picked.len(), 1);
    }
}
