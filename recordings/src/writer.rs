//! The episode writer: one crash-safe MCAP file per episode.
//!
//! Crash-safety scheme (docs/RECORDING.md):
//! 1. The episode is written to `NAME.mcap.part`, created fresh (never over an older part).
//! 2. The header, the `fiveshot.episode` metadata and the URDF go first and are flushed at once,
//!    so even an episode killed in its first second says what it was.
//! 3. Messages go into zstd chunks; a chunk is closed and flushed to the disk (`fdatasync`) at
//!    least every `flush_interval`, so a `kill -9` or power cut loses at most that interval.
//! 4. At the end, the result and sync report records, the calibration attachments and the
//!    summary are written, the file is synced, and renamed to `NAME.mcap` (atomic; it replaces
//!    an older take of the same episode). A `.mcap` file is therefore always complete.
//! 5. A write error (disk full, permissions) stops the episode: nothing more is written to it,
//!    the part stays as it was, recoverable up to its last flushed chunk.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use fiveshot_msgs::{Message, MsgDef};

use crate::RecordingError;
use crate::format::{
    self, EpisodeMeta, EpisodeResult, Label, MESSAGE_ENCODING, META_EPISODE, META_RESULT,
    META_SYNC, OFFERED_QOS_RELIABLE, PROFILE, SCHEMA_ENCODING,
};
use crate::sync::{SyncConfig, SyncReport, SyncTracker};

/// How the writer chunks, compresses and flushes.
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// Uncompressed bytes after which a chunk is closed even before the flush interval.
    pub chunk_size_bytes: u64,
    /// Longest time a message stays in an open chunk: what a crash can lose.
    pub flush_interval: Duration,
    /// zstd level for chunks (1 fast .. 19 small; 0 = zstd's default, 3).
    pub zstd_level: u32,
    /// `fdatasync` at every flush, so a power cut loses no more than a `kill -9`.
    pub sync_to_disk: bool,
    /// Thresholds of the sync report.
    pub sync: SyncConfig,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            chunk_size_bytes: 8 * 1024 * 1024,
            flush_interval: Duration::from_millis(500),
            zstd_level: 1,
            sync_to_disk: true,
            sync: SyncConfig::default(),
        }
    }
}

/// A file attached to the episode (URDF, camera calibration).
#[derive(Clone, Debug)]
pub struct Attachment {
    pub name: String,
    pub media_type: String,
    pub data: Vec<u8>,
}

impl Attachment {
    /// `robot.urdf`: the robot's URDF, attached at the start of every episode.
    pub fn urdf(model: fiveshot_robot::RobotModel) -> Self {
        Self {
            name: format::ATTACHMENT_URDF.into(),
            media_type: "application/xml".into(),
            data: fiveshot_robot::RobotDescription::new(model)
                .urdf()
                .into_bytes(),
        }
    }

    /// `camera/<name>/calibration.yaml` from the camera's latest `CameraInfo`, attached at the end.
    pub fn calibration(camera: &str, info: &fiveshot_msgs::sensor_msgs::CameraInfo) -> Self {
        Self {
            name: format::calibration_attachment(camera),
            media_type: "application/yaml".into(),
            data: format::calibration_yaml(camera, info).into_bytes(),
        }
    }
}

/// What a finished episode came to.
#[derive(Clone, Debug)]
pub struct FinishedEpisode {
    pub path: PathBuf,
    pub label: Label,
    pub messages: u64,
    pub bytes: u64,
    pub report: SyncReport,
    /// Time from the end request to the renamed file (summary, sync, rename).
    pub save_time: Duration,
}

/// The file under the MCAP writer: buffered, and `flush` reaches the disk.
struct SyncedFile {
    inner: BufWriter<File>,
    sync_to_disk: bool,
}

impl Write for SyncedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.inner.write(buf)
    }
    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        self.inner.write_all(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()?;
        if self.sync_to_disk {
            self.inner.get_ref().sync_data()?;
        }
        Ok(())
    }
}

impl Seek for SyncedFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// Writes one episode. Create with [`EpisodeWriter::create`], add messages, then
/// [`finish`](EpisodeWriter::finish) or [`discard`](EpisodeWriter::discard).
pub struct EpisodeWriter {
    final_path: PathBuf,
    part_path: PathBuf,
    mcap: Option<mcap::Writer<SyncedFile>>,
    channels: HashMap<String, u16>,
    sequence: u32,
    last_flush: Instant,
    tracker: SyncTracker,
    meta: EpisodeMeta,
    first_log_ns: Option<i64>,
    last_log_ns: i64,
    messages: u64,
    options: WriterOptions,
}

impl std::fmt::Debug for EpisodeWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeWriter")
            .field("part_path", &self.part_path)
            .field("messages", &self.messages)
            .finish_non_exhaustive()
    }
}

impl EpisodeWriter {
    /// Starts `final_path` (written as `final_path.part` until finished) with its episode
    /// metadata and the attachments known at the start (the URDF).
    pub fn create(
        final_path: &Path,
        meta: EpisodeMeta,
        attachments: &[Attachment],
        options: WriterOptions,
    ) -> Result<Self, RecordingError> {
        let part_path = format::part_path(final_path);
        if part_path.exists() {
            // An interrupted take of the same episode: keep it recoverable under another name.
            let aside = format::part_path(&final_path.with_extension(format!(
                "interrupted-{}.{}",
                format::unix_now_ns(),
                format::EXTENSION
            )));
            std::fs::rename(&part_path, &aside).map_err(|e| RecordingError::io(&part_path, e))?;
            tracing::warn!(
                "{} was left by an interrupted recording; moved to {} (fiveshot episodes recover)",
                part_path.display(),
                aside.display()
            );
        }
        let file = File::create_new(&part_path).map_err(|e| RecordingError::io(&part_path, e))?;
        let sink = SyncedFile {
            inner: BufWriter::with_capacity(1 << 20, file),
            sync_to_disk: options.sync_to_disk,
        };
        let write_err = |e: mcap::McapError| RecordingError::write(&part_path, &e);
        let mcap_options = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(format!(
                "fiveshot-recordings/{}; {}",
                env!("CARGO_PKG_VERSION"),
                mcap::LIBRARY_IDENTIFIER
            ))
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(options.zstd_level)
            // Compress on the writer thread: the camera threads already use the other cores.
            .compression_threads(0)
            .chunk_size(Some(options.chunk_size_bytes));
        let mut mcap = mcap_options.create(sink).map_err(write_err)?;
        mcap.write_metadata(&mcap::records::Metadata {
            name: META_EPISODE.into(),
            metadata: meta.to_map(),
        })
        .map_err(write_err)?;
        let now = format::unix_now_ns().max(0) as u64;
        for a in attachments {
            mcap.attach(&mcap::Attachment {
                log_time: now,
                create_time: now,
                name: a.name.clone(),
                media_type: a.media_type.clone(),
                data: a.data.as_slice().into(),
            })
            .map_err(write_err)?;
        }
        mcap.flush().map_err(write_err)?;
        let mut tracker = SyncTracker::default();
        for (camera, fmt) in &meta.image_formats {
            tracker.expect(&crate::camera_topic(camera, fmt != "raw"));
        }
        Ok(Self {
            final_path: final_path.to_owned(),
            part_path,
            mcap: Some(mcap),
            channels: HashMap::new(),
            sequence: 0,
            last_flush: Instant::now(),
            tracker,
            meta,
            first_log_ns: None,
            last_log_ns: 0,
            messages: 0,
            options,
        })
    }

    /// The file being written (`NAME.mcap.part`).
    pub fn part_path(&self) -> &Path {
        &self.part_path
    }

    /// The file it becomes when finished.
    pub fn final_path(&self) -> &Path {
        &self.final_path
    }

    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    fn mcap(&mut self) -> Result<&mut mcap::Writer<SyncedFile>, RecordingError> {
        let path = self.part_path.clone();
        self.mcap.as_mut().ok_or_else(|| RecordingError::Write {
            path,
            reason: "an earlier write failed".into(),
        })
    }

    /// Fails the episode: nothing more is written; the part stays as it is on disk.
    fn fail(&mut self, err: &mcap::McapError) -> RecordingError {
        if let Some(w) = self.mcap.take() {
            // into_inner (not drop) so no summary is attempted on a failing device.
            drop(w.into_inner());
        }
        RecordingError::write(&self.part_path, err)
    }

    fn channel_id(&mut self, topic: &str, def: &'static MsgDef) -> Result<u16, RecordingError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let w = self.mcap()?;
        let result = w
            .add_schema(def.name, SCHEMA_ENCODING, def.schema_text().as_bytes())
            .and_then(|schema| {
                let metadata = std::collections::BTreeMap::from([(
                    "offered_qos_profiles".to_owned(),
                    OFFERED_QOS_RELIABLE.to_owned(),
                )]);
                w.add_channel(schema, topic, MESSAGE_ENCODING, &metadata)
            });
        match result {
            Ok(id) => {
                self.channels.insert(topic.to_owned(), id);
                Ok(id)
            }
            Err(e) => Err(self.fail(&e)),
        }
    }

    /// Writes one CDR payload of type `def` on MCAP `topic`, received at `log_ns` (Unix ns) and
    /// captured at `stamp_ns` (its header stamp, if it has one).
    pub fn write_cdr(
        &mut self,
        topic: &str,
        def: &'static MsgDef,
        log_ns: i64,
        stamp_ns: Option<i64>,
        cdr: &[u8],
    ) -> Result<(), RecordingError> {
        let channel_id = self.channel_id(topic, def)?;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_ns.max(0) as u64,
            publish_time: log_ns.max(0) as u64,
        };
        let result = self.mcap()?.write_to_known_channel(&header, cdr);
        if let Err(e) = result {
            return Err(self.fail(&e));
        }
        self.sequence = self.sequence.wrapping_add(1);
        self.messages += 1;
        self.first_log_ns.get_or_insert(log_ns);
        self.last_log_ns = self.last_log_ns.max(log_ns);
        self.tracker.note(topic, log_ns, stamp_ns);
        self.flush_if_due()
    }

    /// Counts a message of `topic` that reached the recorder but lies outside the episode (not
    /// written); the sync report lists the counts.
    pub fn note_left_out(&mut self, topic: &str, reason: crate::sync::LeftOutReason) {
        self.tracker.note_left_out(topic, reason);
    }

    /// Encodes and writes a typed message.
    pub fn write<M: Message>(
        &mut self,
        topic: &str,
        log_ns: i64,
        stamp_ns: Option<i64>,
        msg: &M,
    ) -> Result<(), RecordingError> {
        let cdr = fiveshot_msgs::encode(msg).map_err(|e| RecordingError::Write {
            path: self.part_path.clone(),
            reason: e.to_string(),
        })?;
        self.write_cdr(topic, M::DEF, log_ns, stamp_ns, &cdr)
    }

    /// Closes the open chunk and syncs it to disk if the flush interval has passed. Call it also
    /// when idle, so a quiet episode's last messages are not held back.
    pub fn flush_if_due(&mut self) -> Result<(), RecordingError> {
        if self.last_flush.elapsed() >= self.options.flush_interval {
            self.flush()?;
        }
        Ok(())
    }

    /// Closes the open chunk and syncs it to disk now.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.last_flush = Instant::now();
        let result = self.mcap()?.flush();
        result.map_err(|e| self.fail(&e))
    }

    /// The sync report so far, as if the episode ended at `end_log_ns`.
    pub fn report(&self, end_log_ns: i64) -> SyncReport {
        self.tracker.report(end_log_ns, &self.options.sync)
    }

    /// Ends the episode: result and sync records, late attachments (calibration), summary, sync
    /// to disk, rename to the final name (replacing an older take).
    pub fn finish(
        mut self,
        label: Label,
        note: &str,
        end_log_ns: i64,
        attachments: &[Attachment],
    ) -> Result<FinishedEpisode, RecordingError> {
        let started = Instant::now();
        let report = self.report(end_log_ns);
        let result = EpisodeResult {
            label,
            // The episode's end as the caller knows it (the END's arrival; for a recovered file
            // its last message), not the moment the file is closed.
            end_time_ns: end_log_ns,
            duration_s: (self.last_log_ns - self.first_log_ns.unwrap_or(self.last_log_ns)) as f64
                * 1e-9,
            messages: self.messages,
            note: note.to_owned(),
        };
        let now = format::unix_now_ns().max(0) as u64;
        let outcome = (|| -> Result<(), mcap::McapError> {
            let Some(w) = self.mcap.as_mut() else {
                return Err(mcap::McapError::AttemptedWriteAfterFailure);
            };
            for a in attachments {
                w.attach(&mcap::Attachment {
                    log_time: now,
                    create_time: now,
                    name: a.name.clone(),
                    media_type: a.media_type.clone(),
                    data: a.data.as_slice().into(),
                })?;
            }
            w.write_metadata(&mcap::records::Metadata {
                name: META_RESULT.into(),
                metadata: result.to_map(),
            })?;
            w.write_metadata(&mcap::records::Metadata {
                name: META_SYNC.into(),
                metadata: report.to_map(),
            })?;
            w.finish()?;
            Ok(())
        })();
        if let Err(e) = outcome {
            return Err(self.fail(&e));
        }
        let Some(w) = self.mcap.take() else {
            return Err(RecordingError::Write {
                path: self.part_path.clone(),
                reason: "writer already closed".into(),
            });
        };
        let mut sink = w.into_inner();
        sink.sync_to_disk = true;
        let bytes = sink
            .flush()
            .and_then(|()| sink.inner.get_ref().sync_all())
            .and_then(|()| sink.inner.get_ref().metadata())
            .map_err(|e| RecordingError::Write {
                path: self.part_path.clone(),
                reason: e.to_string(),
            })?
            .len();
        drop(sink);
        std::fs::rename(&self.part_path, &self.final_path)
            .map_err(|e| RecordingError::io(&self.final_path, e))?;
        sync_dir(&self.final_path);
        Ok(FinishedEpisode {
            path: self.final_path.clone(),
            label,
            messages: self.messages,
            bytes,
            report,
            save_time: started.elapsed(),
        })
    }

    /// Drops the episode and deletes its part file.
    pub fn discard(mut self) -> Result<PathBuf, RecordingError> {
        if let Some(w) = self.mcap.take() {
            drop(w.into_inner());
        }
        std::fs::remove_file(&self.part_path)
            .map_err(|e| RecordingError::io(&self.part_path, e))?;
        Ok(self.part_path.clone())
    }

    /// Stops writing without finishing (after a write error, or to simulate a crash in tests):
    /// the part file stays as it is on disk.
    pub fn abandon(mut self) -> PathBuf {
        if let Some(w) = self.mcap.take() {
            drop(w.into_inner());
        }
        self.part_path.clone()
    }
}

impl Drop for EpisodeWriter {
    fn drop(&mut self) {
        // Never let mcap's own Drop write a summary into a part file: leave it recoverable.
        if let Some(w) = self.mcap.take() {
            drop(w.into_inner());
        }
    }
}

/// Makes a rename durable (best effort: not every filesystem supports syncing a directory).
fn sync_dir(path: &Path) {
    if let Some(dir) = path.parent()
        && let Ok(d) = File::open(if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        })
    {
        let _ = d.sync_all();
    }
}
