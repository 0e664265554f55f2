//! `fiveshot episodes list|info|verify|recover`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::bail;

use crate::format::rfc3339_utc;
use crate::read::{EpisodeFile, episode_paths, verify};

/// `fiveshot episodes`: look after recorded episodes.
#[derive(Clone, Debug, clap::Args)]
pub struct EpisodesArgs {
    #[command(subcommand)]
    pub command: EpisodesCommand,
}

#[derive(Clone, Debug, clap::Subcommand)]
pub enum EpisodesCommand {
    /// Table of the episodes in a folder: task, duration, frames per camera, label.
    List { dir: PathBuf },
    /// Everything an episode file says about itself: metadata, channels, attachments, sync report.
    Info { file: PathBuf },
    /// Check every episode in a folder (integrity, schemas, decoding, sync report); exits
    /// non-zero if any has a problem.
    Verify { dir: PathBuf },
    /// Rebuild a valid episode from an interrupted `NAME.mcap.part`, labelled interrupted.
    Recover {
        file: PathBuf,
        /// Output file (default: NAME.mcap, or NAME.recovered.mcap if that exists).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Keep the `.part` file after recovering it.
        #[arg(long)]
        keep: bool,
    },
}

/// Runs an `episodes` subcommand, printing to stdout.
pub fn episodes(args: &EpisodesArgs) -> anyhow::Result<()> {
    match &args.command {
        EpisodesCommand::List { dir } => {
            print!("{}", list(dir)?);
            Ok(())
        }
        EpisodesCommand::Info { file } => {
            print!("{}", info(file)?);
            Ok(())
        }
        EpisodesCommand::Verify { dir } => {
            let (text, bad) = verify_dir(dir)?;
            print!("{text}");
            if bad > 0 {
                bail!("{bad} episode file(s) in {} have problems", dir.display());
            }
            Ok(())
        }
        EpisodesCommand::Recover { file, out, keep } => {
            let r = crate::recover(file, out.as_deref(), *keep)?;
            println!(
                "recovered {} messages from {} into {} (label interrupted); reading stopped at: {}",
                r.messages,
                r.input.display(),
                r.output.display(),
                r.stopped
            );
            if r.skipped > 0 {
                println!("left out {} messages of unknown types", r.skipped);
            }
            if r.input_removed {
                println!("removed {}", r.input.display());
            }
            print!("{}", r.report);
            Ok(())
        }
    }
}

/// The `list` table.
pub fn list(dir: &Path) -> anyhow::Result<String> {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<28} {:<16} {:>9} {:>7} {:>7}  {:<11} started",
        "episode", "task", "duration", "front", "wrist", "label"
    );
    let paths = episode_paths(dir)?;
    if paths.is_empty() {
        let _ = writeln!(out, "(no episodes in {})", dir.display());
    }
    for path in paths {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        match EpisodeFile::open(&path) {
            Ok(ep) => {
                let frames = ep.frames_per_camera();
                let count = |c: &str| {
                    if ep.complete {
                        frames.get(c).copied().unwrap_or(0).to_string()
                    } else {
                        "?".into()
                    }
                };
                let label = match (&ep.result, ep.complete) {
                    (Some(r), _) => r.label.to_string(),
                    (None, false) => "INTERRUPTED (recover it)".into(),
                    (None, true) => "?".into(),
                };
                let _ = writeln!(
                    out,
                    "{:<28} {:<16} {:>8.1}s {:>7} {:>7}  {:<11} {}",
                    name,
                    ep.meta.task_id,
                    ep.duration_s().unwrap_or(0.0),
                    count("front"),
                    count("wrist"),
                    label,
                    rfc3339_utc(ep.meta.start_time_ns)
                );
            }
            Err(e) => {
                let _ = writeln!(out, "{name:<28} ERROR: {e}");
            }
        }
    }
    Ok(out)
}

/// The `info` text.
pub fn info(path: &Path) -> anyhow::Result<String> {
    let ep = EpisodeFile::open(path)?;
    let mut out = String::new();
    let _ = writeln!(out, "file: {}", path.display());
    let _ = writeln!(
        out,
        "mcap: profile {}, library {:?}, {}",
        ep.profile,
        ep.library,
        if ep.complete {
            "complete"
        } else {
            "INCOMPLETE"
        }
    );
    if let Some(d) = &ep.damage {
        let _ = writeln!(out, "damage: {d}");
    }
    for (name, record) in &ep.metadata {
        let _ = writeln!(out, "metadata {name}:");
        for (k, v) in record {
            if k == "json" {
                continue;
            }
            let _ = writeln!(out, "  {k}: {v}");
        }
    }
    let _ = writeln!(
        out,
        "messages: {}, chunks: {}, duration: {:.2} s",
        ep.message_count
            .map_or_else(|| "? (no summary)".to_owned(), |n| n.to_string()),
        ep.chunk_count,
        ep.duration_s().unwrap_or(0.0)
    );
    if !ep.channels.is_empty() {
        let _ = writeln!(out, "channels:");
        for c in &ep.channels {
            let _ = writeln!(
                out,
                "  {:<34} {:<34} {:>7}  ({}/{})",
                c.topic,
                c.type_name,
                c.messages.map_or_else(|| "?".into(), |n| n.to_string()),
                c.message_encoding,
                c.schema_encoding
            );
        }
    }
    let _ = writeln!(out, "attachments:");
    for a in &ep.attachments {
        let _ = writeln!(out, "  {} ({}, {} bytes)", a.name, a.media_type, a.size);
    }
    if let Some(s) = &ep.sync {
        let _ = write!(out, "{s}");
    }
    if !ep.complete {
        let _ = writeln!(
            out,
            "this episode was interrupted: `fiveshot episodes recover {}` rebuilds it",
            path.display()
        );
    }
    Ok(out)
}

/// The `verify` text and the number of files with problems.
pub fn verify_dir(dir: &Path) -> anyhow::Result<(String, usize)> {
    let mut out = String::new();
    let mut bad = 0;
    let paths = episode_paths(dir)?;
    if paths.is_empty() {
        let _ = writeln!(out, "no episodes in {}", dir.display());
    }
    for path in &paths {
        let v = verify(path);
        if v.ok() {
            let _ = writeln!(out, "ok       {} ({} messages)", path.display(), v.messages);
        } else {
            bad += 1;
            let _ = writeln!(out, "PROBLEM  {}", path.display());
            for p in &v.problems {
                let _ = writeln!(out, "         {p}");
            }
        }
    }
    let _ = writeln!(
        out,
        "{} of {} episode files ok",
        paths.len() - bad,
        paths.len()
    );
    Ok((out, bad))
}
