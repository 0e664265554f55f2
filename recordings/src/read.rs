//! Reading episode files: metadata and summary without touching the data (`list`, `info`),
//! every message in file order, and a full integrity check (`verify`).
//!
//! Nothing here panics on a bad file: corrupt, truncated or foreign files give a
//! [`RecordingError`] that names the file and the problem.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::RecordingError;
use crate::format::{
    self, EpisodeMeta, EpisodeResult, MESSAGE_ENCODING, META_EPISODE, META_RESULT, META_SYNC,
    PROFILE, SCHEMA_ENCODING,
};
use crate::sync::{SyncReport, camera_of_topic};

/// An attachment's name, type and size.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AttachmentInfo {
    pub name: String,
    pub media_type: String,
    pub size: u64,
}

/// One channel: topic, type and message count (when the file has a summary).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChannelInfo {
    pub topic: String,
    pub type_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub messages: Option<u64>,
}

/// What an episode file says about itself.
#[derive(Clone, Debug)]
pub struct EpisodeFile {
    pub path: PathBuf,
    pub profile: String,
    pub library: String,
    /// Has a summary and footer: the writer finished it.
    pub complete: bool,
    pub meta: EpisodeMeta,
    pub result: Option<EpisodeResult>,
    pub sync: Option<SyncReport>,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub attachments: Vec<AttachmentInfo>,
    pub channels: Vec<ChannelInfo>,
    pub message_count: Option<u64>,
    pub chunk_count: u64,
    /// (first, last) message log time, ns since the Unix epoch.
    pub log_time_range: Option<(u64, u64)>,
    /// For an incomplete file: where reading stopped and why.
    pub damage: Option<String>,
}

/// Largest non-chunk record the readers accept: 64 MiB, well above the largest record an
/// episode holds (a raw 4K RGB frame is 25 MB). A crash or a crafted file can leave a record
/// whose length field is garbage; the reader buffers up to this much before it can tell, so
/// the limit bounds what a few bytes make it allocate (1 GiB before the episode fuzzer found a
/// 10 KB file that took seconds to read; docs/RECORDING.md).
const RECORD_LENGTH_LIMIT: usize = 1 << 26;

/// Linear reader options with the record length limit set.
pub(crate) fn reader_options() -> LinearReaderOptions {
    LinearReaderOptions::default().with_record_length_limit(RECORD_LENGTH_LIMIT)
}

fn open_file(path: &Path) -> Result<File, RecordingError> {
    File::open(path).map_err(|e| RecordingError::io(path, e))
}

fn check_magic(path: &Path, file: &mut File) -> Result<u64, RecordingError> {
    let len = file
        .metadata()
        .map_err(|e| RecordingError::io(path, e))?
        .len();
    let mut magic = [0u8; 8];
    let n = file
        .read(&mut magic)
        .map_err(|e| RecordingError::io(path, e))?;
    if n < 8 || magic != mcap::MAGIC {
        return Err(RecordingError::NotMcap {
            path: path.to_owned(),
            reason: if len == 0 {
                "the file is empty".into()
            } else {
                "it does not start with the MCAP magic bytes".into()
            },
        });
    }
    file.seek(SeekFrom::Start(0))
        .map_err(|e| RecordingError::io(path, e))?;
    Ok(len)
}

/// Reads the summary section by seeking to the footer; `None` if the file has no valid footer.
fn read_summary(file: &mut File) -> mcap::McapResult<Option<mcap::Summary>> {
    let mut reader = mcap::sans_io::SummaryReader::new();
    while let Some(event) = reader.next_event() {
        match event? {
            mcap::sans_io::SummaryReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need))?;
                reader.notify_read(n);
            }
            mcap::sans_io::SummaryReadEvent::SeekRequest(to) => {
                reader.notify_seeked(file.seek(to)?);
            }
        }
    }
    Ok(reader.finish())
}

/// Reads one record at `offset` (opcode, length, body) and parses it.
fn read_record_at(file: &mut File, offset: u64) -> mcap::McapResult<Record<'static>> {
    file.seek(SeekFrom::Start(offset))?;
    let mut head = [0u8; 9];
    file.read_exact(&mut head)?;
    let mut len_bytes = [0u8; 8];
    len_bytes.copy_from_slice(&head[1..9]);
    let body_len = u64::from_le_bytes(len_bytes);
    if body_len > 64 << 20 {
        return Err(mcap::McapError::RecordTooLarge {
            opcode: head[0],
            len: body_len,
        });
    }
    let mut body = vec![0u8; body_len as usize];
    file.read_exact(&mut body)?;
    Ok(mcap::read::parse_record(head[0], &body)?.into_owned())
}

/// Drives a linear reader over `source`, calling `on_record` for each record; stops at the first
/// error, which is returned.
pub(crate) fn scan<R: Read>(
    source: &mut R,
    options: LinearReaderOptions,
    mut on_record: impl FnMut(Record<'_>) -> mcap::McapResult<()>,
) -> mcap::McapResult<()> {
    let mut reader = LinearReader::new_with_options(options);
    while let Some(event) = reader.next_event() {
        match event? {
            LinearReadEvent::ReadRequest(need) => {
                let n = loop {
                    match source.read(reader.insert(need)) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => return Err(e.into()),
                    }
                };
                reader.notify_read(n);
            }
            LinearReadEvent::Record { data, opcode } => {
                on_record(mcap::read::parse_record(opcode, data)?)?;
            }
        }
    }
    Ok(())
}

impl EpisodeFile {
    /// Opens an episode: the summary and metadata of a complete file (no data read), or a scan of
    /// the readable prefix of an interrupted one (chunks not decompressed).
    pub fn open(path: &Path) -> Result<Self, RecordingError> {
        let mut file = open_file(path)?;
        check_magic(path, &mut file)?;
        let mut out = EpisodeFile {
            path: path.to_owned(),
            profile: String::new(),
            library: String::new(),
            complete: false,
            meta: EpisodeMeta::default(),
            result: None,
            sync: None,
            metadata: BTreeMap::new(),
            attachments: Vec::new(),
            channels: Vec::new(),
            message_count: None,
            chunk_count: 0,
            log_time_range: None,
            damage: None,
        };
        // The header record comes right after the magic.
        match read_record_at(&mut file, mcap::MAGIC.len() as u64) {
            Ok(Record::Header(h)) => {
                out.profile = h.profile;
                out.library = h.library;
            }
            Ok(_) | Err(_) => {
                return Err(RecordingError::Damaged {
                    path: path.to_owned(),
                    reason: "no header record after the magic bytes".into(),
                });
            }
        }
        let summary = match read_summary(&mut file) {
            Ok(s) => s,
            // No end magic or footer: the writer never finished (an interrupted recording).
            Err(mcap::McapError::BadMagic | mcap::McapError::BadFooter) => None,
            Err(e) => {
                out.damage = Some(format!(
                    "summary unreadable: {}",
                    crate::describe_mcap_error(&e)
                ));
                None
            }
        };
        match summary {
            Some(summary) => {
                out.complete = true;
                out.fill_from_summary(&mut file, &summary)?;
            }
            None => out.fill_from_scan()?,
        }
        if out.profile != PROFILE {
            return Err(RecordingError::Foreign {
                path: path.to_owned(),
                reason: format!("MCAP profile {:?}, expected {PROFILE:?}", out.profile),
            });
        }
        let Some(episode) = out.metadata.get(META_EPISODE) else {
            return Err(RecordingError::Foreign {
                path: path.to_owned(),
                reason: format!("no {META_EPISODE} metadata record"),
            });
        };
        out.meta = EpisodeMeta::from_map(path, episode)?;
        if let Some(m) = out.metadata.get(META_RESULT) {
            out.result = Some(EpisodeResult::from_map(path, m)?);
        }
        if let Some(m) = out.metadata.get(META_SYNC) {
            out.sync =
                Some(
                    SyncReport::from_map(m).map_err(|reason| RecordingError::Metadata {
                        path: path.to_owned(),
                        record: META_SYNC.into(),
                        reason,
                    })?,
                );
        }
        Ok(out)
    }

    fn fill_from_summary(
        &mut self,
        file: &mut File,
        summary: &mcap::Summary,
    ) -> Result<(), RecordingError> {
        let path = self.path.clone();
        let damaged = |e: &mcap::McapError| RecordingError::from_mcap(&path, e);
        for index in &summary.metadata_indexes {
            match read_record_at(file, index.offset).map_err(|e| damaged(&e))? {
                Record::Metadata(m) => {
                    self.metadata.insert(m.name, m.metadata);
                }
                _ => return Err(damaged(&mcap::McapError::BadIndex)),
            }
        }
        self.attachments = summary
            .attachment_indexes
            .iter()
            .map(|a| AttachmentInfo {
                name: a.name.clone(),
                media_type: a.media_type.clone(),
                size: a.data_size,
            })
            .collect();
        let counts = summary.stats.as_ref().map(|s| &s.channel_message_counts);
        let mut channels: Vec<_> = summary.channels.values().collect();
        channels.sort_by_key(|c| c.id);
        self.channels = channels
            .into_iter()
            .map(|c| ChannelInfo {
                topic: c.topic.clone(),
                type_name: c
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                schema_encoding: c
                    .schema
                    .as_ref()
                    .map(|s| s.encoding.clone())
                    .unwrap_or_default(),
                message_encoding: c.message_encoding.clone(),
                messages: counts.map(|m| m.get(&c.id).copied().unwrap_or(0)),
            })
            .collect();
        if let Some(stats) = &summary.stats {
            self.message_count = Some(stats.message_count);
            self.chunk_count = u64::from(stats.chunk_count);
            if stats.message_count > 0 {
                self.log_time_range = Some((stats.message_start_time, stats.message_end_time));
            }
        }
        Ok(())
    }

    /// Scans an incomplete file's readable prefix for metadata and attachments.
    fn fill_from_scan(&mut self) -> Result<(), RecordingError> {
        let mut source = BufReader::new(open_file(&self.path)?);
        let options = reader_options()
            .with_emit_chunks(true)
            .with_skip_end_magic(true);
        let result = scan(&mut source, options, |r| {
            match r {
                Record::Metadata(m) => {
                    self.metadata.insert(m.name, m.metadata);
                }
                Record::Attachment { header, data, .. } => self.attachments.push(AttachmentInfo {
                    name: header.name,
                    media_type: header.media_type,
                    size: data.len() as u64,
                }),
                Record::Chunk { header, .. } => {
                    self.chunk_count += 1;
                    let range = self
                        .log_time_range
                        .get_or_insert((header.message_start_time, header.message_end_time));
                    range.0 = range.0.min(header.message_start_time);
                    range.1 = range.1.max(header.message_end_time);
                }
                _ => {}
            }
            Ok(())
        });
        let reason = match result {
            Ok(()) => "no summary or footer (the writer did not finish)".to_owned(),
            Err(e) => format!(
                "no summary or footer; reading stopped after {} chunks: {}",
                self.chunk_count,
                crate::describe_mcap_error(&e)
            ),
        };
        self.damage = Some(match self.damage.take() {
            Some(first) => format!("{first}; {reason}"),
            None => reason,
        });
        Ok(())
    }

    /// Log-time span of the messages, in seconds.
    pub fn duration_s(&self) -> Option<f64> {
        self.result.as_ref().map(|r| r.duration_s).or_else(|| {
            self.log_time_range
                .map(|(a, b)| b.saturating_sub(a) as f64 * 1e-9)
        })
    }

    /// Frames per camera, from the summary counts.
    pub fn frames_per_camera(&self) -> BTreeMap<String, u64> {
        let mut out = BTreeMap::new();
        for c in &self.channels {
            if let (Some(camera), Some(n)) = (camera_of_topic(&c.topic), c.messages) {
                *out.entry(camera.to_owned()).or_insert(0) += n;
            }
        }
        out
    }

    /// The bytes of the attachment `name` (the URDF, a camera calibration), or `None` if the
    /// file has none of that name. A complete file is read through its attachment index; an
    /// interrupted one is scanned (chunks are skipped, not decompressed).
    pub fn attachment(&self, name: &str) -> Result<Option<Vec<u8>>, RecordingError> {
        let path = &self.path;
        let mut file = open_file(path)?;
        if self.complete {
            let summary =
                read_summary(&mut file).map_err(|e| RecordingError::from_mcap(path, &e))?;
            let Some(index) = summary
                .as_ref()
                .and_then(|s| s.attachment_indexes.iter().find(|a| a.name == name))
            else {
                return Ok(None);
            };
            return match read_record_at(&mut file, index.offset)
                .map_err(|e| RecordingError::from_mcap(path, &e))?
            {
                Record::Attachment { data, .. } => Ok(Some(data.into_owned())),
                _ => Err(RecordingError::from_mcap(path, &mcap::McapError::BadIndex)),
            };
        }
        let mut found = None;
        let mut source = BufReader::new(file);
        let options = reader_options()
            .with_emit_chunks(true)
            .with_skip_end_magic(true);
        // An interrupted file ends in an unreadable record; what was found before it counts.
        let _ = scan(&mut source, options, |r| {
            if let Record::Attachment { header, data, .. } = r
                && found.is_none()
                && header.name == name
            {
                found = Some(data.into_owned());
            }
            Ok(())
        });
        Ok(found)
    }

    /// Every message in file order (for an incomplete file, up to the first unreadable record,
    /// which ends the iteration with its error).
    pub fn messages(
        &self,
    ) -> Result<
        impl Iterator<Item = Result<mcap::Message<'static>, RecordingError>> + use<>,
        RecordingError,
    > {
        read_messages(&self.path, !self.complete)
    }

    /// The first message of `topic` decoded as `M` (camera info, for example).
    pub fn first<M: fiveshot_msgs::Message>(
        &self,
        topic: &str,
    ) -> Result<Option<M>, RecordingError> {
        for m in self.messages()? {
            let m = m?;
            if m.channel.topic == topic {
                return fiveshot_msgs::decode::<M>(&m.data)
                    .map(Some)
                    .map_err(|source| RecordingError::Decode {
                        path: self.path.clone(),
                        source,
                    });
            }
        }
        Ok(None)
    }
}

/// Every message of `path` in file order; `partial` for files without a summary.
pub fn read_messages(
    path: &Path,
    partial: bool,
) -> Result<
    impl Iterator<Item = Result<mcap::Message<'static>, RecordingError>> + use<>,
    RecordingError,
> {
    let mut file = open_file(path)?;
    check_magic(path, &mut file)?;
    let options = reader_options()
        .with_skip_end_magic(partial)
        .with_validate_chunk_crcs(true);
    let owned = path.to_owned();
    Ok(
        mcap::io::MessageReader::new_with_options(BufReader::with_capacity(1 << 20, file), options)
            .map(move |m| m.map_err(|e| RecordingError::from_mcap(&owned, &e))),
    )
}

/// The outcome of [`verify`]: the file's self-description and every problem found.
#[derive(Clone, Debug)]
pub struct Verification {
    pub path: PathBuf,
    pub episode: Option<EpisodeFile>,
    /// Messages read (up to the first unreadable record of a damaged file).
    pub messages: u64,
    /// Everything found: the damage, then the sync report's warnings.
    pub problems: Vec<String>,
    /// The problems that make the data unfit to train on or review as it is: everything but
    /// the sync report's warnings (a stalled camera is recorded faithfully; a cut file, a CRC
    /// mismatch, a foreign schema or another scene's messages are not).
    pub damage: Vec<String>,
}

impl Verification {
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }

    /// Messages the file's summary counts (complete files only).
    pub fn summary_messages(&self) -> Option<u64> {
        let e = self.episode.as_ref().filter(|e| e.complete)?;
        e.channels.iter().map(|c| c.messages).sum()
    }

    /// The intact part a caller using this damaged file gets, in words: messages read, against
    /// the summary's count where there is one.
    pub fn intact_part(&self) -> String {
        match self.summary_messages() {
            Some(total) if total >= self.messages => format!(
                "{} of {total} messages readable ({} dropped)",
                self.messages,
                total - self.messages
            ),
            _ => format!(
                "{} messages readable; how many followed is unknown (no summary)",
                self.messages
            ),
        }
    }

    /// `Err(RecordingError::Refused)` if the file is damaged, unless `allow_damaged` (then a
    /// note of what is used, for the caller to show).
    pub fn admit(&self, allow_damaged: bool) -> Result<Option<String>, RecordingError> {
        if self.damage.is_empty() {
            return Ok(None);
        }
        if !allow_damaged {
            return Err(RecordingError::Refused {
                path: self.path.clone(),
                problems: self.damage.clone(),
            });
        }
        Ok(Some(format!(
            "{}: damaged ({}), used as far as it reads (--allow-damaged): {}",
            self.path.display(),
            self.damage.join("; "),
            self.intact_part()
        )))
    }
}

/// Checks one file: it opens as an episode, every record and CRC reads, every channel is
/// `cdr` / `ros2msg` with the schema fiveshot defines for its type, every message decodes as its
/// type, the counts agree with the summary, the metadata is complete, the sync report has no
/// warnings, every message lies in the episode's span (its START and END events' stamps) and
/// each topic's capture stamps and log times never run backwards.
pub fn verify(path: &Path) -> Verification {
    let pass = verify_all(path);
    let mut problems = pass.problems.clone();
    problems.extend(pass.warnings);
    Verification {
        path: pass.path,
        episode: pass.episode,
        messages: pass.messages,
        problems,
        damage: pass.problems,
    }
}

/// [`verify`]'s pass: the damage and the sync report's warnings apart.
struct Pass {
    path: PathBuf,
    episode: Option<EpisodeFile>,
    messages: u64,
    problems: Vec<String>,
    warnings: Vec<String>,
}

fn verify_all(path: &Path) -> Pass {
    let mut v = Pass {
        path: path.to_owned(),
        episode: None,
        messages: 0,
        problems: Vec::new(),
        warnings: Vec::new(),
    };
    let episode = match EpisodeFile::open(path) {
        Ok(e) => e,
        Err(e) => {
            v.problems.push(e.to_string());
            return v;
        }
    };
    if !episode.complete {
        v.problems.push(format!(
            "{}: interrupted recording ({}); run `fiveshot episodes recover {}`",
            path.display(),
            episode.damage.as_deref().unwrap_or("no summary"),
            path.display()
        ));
    }
    if episode.result.is_none() {
        v.problems.push(format!(
            "{}: no {META_RESULT} metadata record",
            path.display()
        ));
    }
    match &episode.sync {
        None => v.problems.push(format!(
            "{}: no {META_SYNC} metadata record",
            path.display()
        )),
        Some(report) => {
            for w in &report.warnings {
                v.warnings.push(format!("{}: sync: {w}", path.display()));
            }
        }
    }
    let mut schema_checked: HashMap<u16, bool> = HashMap::new();
    let mut counts: HashMap<String, u64> = HashMap::new();
    let mut decode_errors: BTreeMap<String, (u64, String)> = BTreeMap::new();
    let mut file = match open_file(path) {
        Ok(f) => BufReader::with_capacity(1 << 20, f),
        Err(e) => {
            v.problems.push(e.to_string());
            return v;
        }
    };
    let options = reader_options()
        .with_skip_end_magic(!episode.complete)
        .with_validate_chunk_crcs(true)
        .with_validate_data_section_crc(episode.complete)
        .with_validate_summary_section_crc(episode.complete);
    let mut channels: HashMap<u16, mcap::records::Channel> = HashMap::new();
    let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
    let defs: HashMap<&'static str, &'static fiveshot_msgs::MsgDef> =
        fiveshot_msgs::all_definitions()
            .into_iter()
            .map(|d| (d.name, d))
            .collect();
    let events_topic = format::EPISODE_EVENTS_TOPIC;
    let mut times = TopicTimes::default();
    let result = scan(&mut file, options, |r| {
        match r {
            Record::Schema { header, data } => {
                schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Record::Channel(c) => {
                channels.insert(c.id, c);
            }
            Record::Message { header, data } => {
                v.messages += 1;
                let Some(channel) = channels.get(&header.channel_id) else {
                    return Err(mcap::McapError::UnknownChannel(
                        header.sequence,
                        header.channel_id,
                    ));
                };
                *counts.entry(channel.topic.clone()).or_insert(0) += 1;
                let type_name = schemas
                    .get(&channel.schema_id)
                    .map(|s| s.0.clone())
                    .unwrap_or_default();
                let stamp = defs
                    .get(type_name.as_str())
                    .and_then(|def| format::cdr_stamp_ns(def, &data));
                if channel.topic == events_topic {
                    times.event(&data);
                }
                times.note(&channel.topic, stamp, header.log_time);
                if let std::collections::hash_map::Entry::Vacant(entry) =
                    schema_checked.entry(channel.id)
                {
                    let problem = check_channel(channel, schemas.get(&channel.schema_id));
                    if let Some(p) = &problem {
                        v.problems.push(format!("{}: {p}", path.display()));
                    }
                    entry.insert(problem.is_none());
                }
                match defs.get(type_name.as_str()) {
                    Some(def) => {
                        if let Err(e) = (def.check)(&data) {
                            let entry = decode_errors
                                .entry(channel.topic.clone())
                                .or_insert((0, e.to_string()));
                            entry.0 += 1;
                        }
                    }
                    None => {
                        decode_errors
                            .entry(channel.topic.clone())
                            .or_insert((0, format!("unknown type {type_name:?}")))
                            .0 += 1;
                    }
                }
            }
            _ => {}
        }
        Ok(())
    });
    // An interrupted file ends in an unreadable record by nature; that was reported above.
    if let Err(e) = result
        && episode.complete
    {
        v.problems
            .push(RecordingError::from_mcap(path, &e).to_string());
    }
    for p in times.problems(events_topic) {
        v.problems.push(format!("{}: {p}", path.display()));
    }
    for (topic, (n, first)) in decode_errors {
        v.problems.push(format!(
            "{}: {topic}: {n} messages do not decode: {first}",
            path.display()
        ));
    }
    if episode.complete {
        for c in &episode.channels {
            let read = counts.get(&c.topic).copied().unwrap_or(0);
            if let Some(expected) = c.messages
                && expected != read
            {
                v.problems.push(format!(
                    "{}: {}: summary counts {expected} messages, {read} read",
                    path.display(),
                    c.topic
                ));
            }
        }
    }
    v.episode = Some(episode);
    v
}

/// Capture stamps and log times per topic, and the episode's span from its events, for
/// [`verify`].
#[derive(Default)]
struct TopicTimes {
    topics: BTreeMap<String, Vec<(Option<i64>, u64)>>,
    start_ns: Option<i64>,
    end_ns: Option<i64>,
}

impl TopicTimes {
    fn note(&mut self, topic: &str, stamp_ns: Option<i64>, log_time: u64) {
        match self.topics.get_mut(topic) {
            Some(v) => v.push((stamp_ns, log_time)),
            None => {
                self.topics
                    .insert(topic.to_owned(), vec![(stamp_ns, log_time)]);
            }
        }
    }

    fn event(&mut self, cdr: &[u8]) {
        use fiveshot_msgs::fiveshot_msgs::EpisodeEvent;
        let Ok(e) = fiveshot_msgs::decode::<EpisodeEvent>(cdr) else {
            return;
        };
        let stamp = e.header.stamp.to_nanos();
        match e.kind {
            EpisodeEvent::START if self.start_ns.is_none() => self.start_ns = Some(stamp),
            EpisodeEvent::END_SUCCESS | EpisodeEvent::END_FAILURE
                if self.end_ns.is_none() && stamp > 0 =>
            {
                self.end_ns = Some(stamp);
            }
            _ => {}
        }
    }

    /// Messages outside the span, and stamps or log times that run backwards, per topic.
    fn problems(&self, events_topic: &str) -> Vec<String> {
        let s = |ns: i64| ns as f64 * 1e-9;
        let mut out = Vec::new();
        for (topic, times) in &self.topics {
            if topic != events_topic {
                let outside: Vec<i64> = times
                    .iter()
                    .filter_map(|&(stamp, _)| stamp)
                    .filter(|&st| {
                        self.start_ns.is_some_and(|a| st < a) || self.end_ns.is_some_and(|b| st > b)
                    })
                    .collect();
                if let Some(first) = outside.first() {
                    let span =
                        |ns: Option<i64>| ns.map_or("-".to_owned(), |n| format!("{:.3}", s(n)));
                    out.push(format!(
                        "{topic}: {} messages stamped outside the episode (START {} s, END {} s), the first at {:.3} s",
                        outside.len(),
                        span(self.start_ns),
                        span(self.end_ns),
                        s(*first)
                    ));
                }
            }
            let stamps: Vec<i64> = times.iter().filter_map(|&(stamp, _)| stamp).collect();
            let back: Vec<(i64, i64)> = stamps
                .windows(2)
                .filter(|w| w[1] < w[0])
                .map(|w| (w[0], w[1]))
                .collect();
            if let Some(&(a, b)) = back.first() {
                out.push(format!(
                    "{topic}: capture stamps run backwards {} times, the first from {:.3} s to {:.3} s",
                    back.len(),
                    s(a),
                    s(b)
                ));
            }
            let logs_back = times.windows(2).filter(|w| w[1].1 < w[0].1).count();
            if logs_back > 0 {
                out.push(format!(
                    "{topic}: log times run backwards {logs_back} times"
                ));
            }
        }
        out
    }
}

fn check_channel(
    channel: &mcap::records::Channel,
    schema: Option<&(String, String, Vec<u8>)>,
) -> Option<String> {
    if channel.message_encoding != MESSAGE_ENCODING {
        return Some(format!(
            "{}: message encoding {:?}, expected {MESSAGE_ENCODING:?}",
            channel.topic, channel.message_encoding
        ));
    }
    let Some((name, encoding, data)) = schema else {
        return Some(format!("{}: no schema", channel.topic));
    };
    if encoding != SCHEMA_ENCODING {
        return Some(format!(
            "{}: schema encoding {encoding:?}, expected {SCHEMA_ENCODING:?}",
            channel.topic
        ));
    }
    let Some(def) = fiveshot_msgs::all_definitions()
        .into_iter()
        .find(|d| d.name == name)
    else {
        return Some(format!("{}: unknown schema {name:?}", channel.topic));
    };
    if data.as_slice() != def.schema_text().as_bytes() {
        return Some(format!(
            "{}: schema text of {name} differs from fiveshot's definition",
            channel.topic
        ));
    }
    None
}

/// The episode files (`*.mcap` and interrupted `*.mcap.part`) in `dir`, sorted by name.
pub fn episode_paths(dir: &Path) -> Result<Vec<PathBuf>, RecordingError> {
    let entries = std::fs::read_dir(dir).map_err(|e| RecordingError::io(dir, e))?;
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| RecordingError::io(dir, e))?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        let is_episode = name.ends_with(&format!(".{}", format::EXTENSION))
            || format::final_path_of_part(&path).is_some();
        if is_episode && path.is_file() {
            out.push(path);
        }
    }
    out.sort();
    Ok(out)
}
