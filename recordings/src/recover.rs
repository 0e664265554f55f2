//! Rebuilding a valid episode from an interrupted (or damaged) file.
//!
//! The readable prefix is read in file order: the `fiveshot.episode` record, the attachments,
//! and every message of every chunk whose CRC checks (a chunk cut by the crash is dropped whole,
//! never half-read). They are written to a new episode through [`EpisodeWriter`], labelled
//! [`Label::Interrupted`], with a fresh sync report over what was recovered.

use std::io::BufReader;
use std::path::{Path, PathBuf};

use mcap::records::Record;

use crate::RecordingError;
use crate::format::{self, EpisodeMeta, Label, META_EPISODE};
use crate::read::{EpisodeFile, scan};
use crate::writer::{Attachment, EpisodeWriter, WriterOptions};

/// What [`recover`] rebuilt.
#[derive(Clone, Debug)]
pub struct Recovered {
    pub input: PathBuf,
    pub output: PathBuf,
    pub messages: u64,
    /// Messages of types fiveshot does not know, left out.
    pub skipped: u64,
    /// Log time of the last recovered message (ns since the Unix epoch).
    pub last_log_ns: Option<i64>,
    /// Why reading stopped (the end of the readable prefix).
    pub stopped: String,
    pub input_removed: bool,
    pub report: crate::SyncReport,
}

/// Where `recover` writes by default: `NAME.mcap` for `NAME.mcap.part` unless that exists (a
/// previous take), else `NAME.recovered.mcap`.
pub fn default_output(input: &Path) -> PathBuf {
    if let Some(f) = format::final_path_of_part(input)
        && !f.exists()
    {
        return f;
    }
    let base = format::final_path_of_part(input).unwrap_or_else(|| input.to_owned());
    base.with_extension(format!("recovered.{}", format::EXTENSION))
}

/// Rebuilds `input` into `output` (default: [`default_output`]). The input is deleted afterwards
/// if it was a `.part` file and `keep_input` is false; a damaged `.mcap` is never deleted.
pub fn recover(
    input: &Path,
    output: Option<&Path>,
    keep_input: bool,
) -> Result<Recovered, RecordingError> {
    let info = EpisodeFile::open(input)?;
    if info.complete && info.damage.is_none() && format::final_path_of_part(input).is_none() {
        return Err(RecordingError::Damaged {
            path: input.to_owned(),
            reason: "the file is complete (it has a summary); nothing to recover (use `fiveshot episodes verify` to check its data)".into(),
        });
    }
    let output = output.map_or_else(|| default_output(input), Path::to_owned);
    if output.exists() {
        return Err(RecordingError::io(
            &output,
            std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "the output exists; not overwriting an episode (pass another output)",
            ),
        ));
    }

    // Pass 1: episode metadata and attachments (outside chunks, near the start).
    let mut meta: Option<EpisodeMeta> = None;
    let mut attachments = Vec::new();
    let mut source =
        BufReader::new(std::fs::File::open(input).map_err(|e| RecordingError::io(input, e))?);
    let options = crate::read::reader_options()
        .with_emit_chunks(true)
        .with_skip_end_magic(true);
    let mut meta_err = None;
    let _ = scan(&mut source, options, |r| {
        match r {
            Record::Metadata(m) if m.name == META_EPISODE => {
                match EpisodeMeta::from_map(input, &m.metadata) {
                    Ok(parsed) => meta = Some(parsed),
                    Err(e) => meta_err = Some(e),
                }
            }
            Record::Attachment { header, data, .. } => attachments.push(Attachment {
                name: header.name,
                media_type: header.media_type,
                data: data.into_owned(),
            }),
            _ => {}
        }
        Ok(())
    });
    if let Some(e) = meta_err {
        return Err(e);
    }
    let meta = meta.ok_or_else(|| RecordingError::Foreign {
        path: input.to_owned(),
        reason: format!("no {META_EPISODE} metadata record"),
    })?;

    // Pass 2: messages of every chunk whose CRC checks, in file order.
    let options = WriterOptions {
        // Rebuilding, not recording: one sync at the end is enough.
        sync_to_disk: false,
        flush_interval: std::time::Duration::from_secs(3600),
        ..WriterOptions::default()
    };
    let late: Vec<Attachment> = Vec::new();
    // Written under a temporary name: the output's own `.part` may be the input.
    let staging = output.with_extension(format!("recovering.{}", format::EXTENSION));
    let mut writer = EpisodeWriter::create(&staging, meta, &attachments, options)?;
    let mut source = BufReader::with_capacity(
        1 << 20,
        std::fs::File::open(input).map_err(|e| RecordingError::io(input, e))?,
    );
    let options = crate::read::reader_options()
        .with_skip_end_magic(true)
        .with_prevalidate_chunk_crcs(true);
    let mut channels: std::collections::HashMap<
        u16,
        (String, Option<&'static fiveshot_msgs::MsgDef>),
    > = std::collections::HashMap::new();
    let mut schemas: std::collections::HashMap<u16, String> = std::collections::HashMap::new();
    let mut messages = 0u64;
    let mut skipped = 0u64;
    let mut last_log_ns = None;
    let mut write_err = None;
    let result = scan(&mut source, options, |r| {
        match r {
            Record::Schema { header, .. } => {
                schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                let def = schemas
                    .get(&c.schema_id)
                    .and_then(|name| format::definition(name));
                channels.insert(c.id, (c.topic, def));
            }
            Record::Message { header, data } => match channels.get(&header.channel_id) {
                Some((topic, Some(def))) => {
                    let log_ns = i64::try_from(header.log_time).unwrap_or(i64::MAX);
                    let stamp = format::cdr_stamp_ns(def, &data);
                    if let Err(e) = writer.write_cdr(topic, def, log_ns, stamp, &data) {
                        write_err = Some(e);
                        return Err(mcap::McapError::AttemptedWriteAfterFailure);
                    }
                    messages += 1;
                    last_log_ns = Some(last_log_ns.map_or(log_ns, |l: i64| l.max(log_ns)));
                }
                _ => skipped += 1,
            },
            _ => {}
        }
        Ok(())
    });
    if let Some(e) = write_err {
        let _ = writer.discard();
        return Err(e);
    }
    let stopped = match result {
        Ok(()) => "end of file".to_owned(),
        Err(e) => crate::describe_mcap_error(&e),
    };
    let note = format!(
        "recovered from {}: {messages} messages; reading stopped at: {stopped}",
        input.display()
    );
    let end = last_log_ns.unwrap_or_else(format::unix_now_ns);
    let finished = writer.finish(Label::Interrupted, &note, end, &late)?;
    std::fs::rename(&finished.path, &output).map_err(|e| RecordingError::io(&output, e))?;
    let mut input_removed = false;
    if !keep_input && format::final_path_of_part(input).is_some() {
        std::fs::remove_file(input).map_err(|e| RecordingError::io(input, e))?;
        input_removed = true;
    }
    Ok(Recovered {
        input: input.to_owned(),
        output,
        messages,
        skipped,
        last_log_ns,
        stopped,
        input_removed,
        report: finished.report,
    })
}
