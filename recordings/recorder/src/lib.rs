//! `fiveshot record`: subscribes to one robot's topics and writes one episode file per
//! demonstration, started and stopped by `episode/events` (teleop, expert) or terminal keys.
//!
//! Threads: one per topic receives from its zenoh subscriber, stamps the receive time (the MCAP
//! log time) and, for cameras stored compressed, encodes the frame, so the two cameras compress
//! in parallel; all of them feed one bounded channel read by the writer loop, which owns the
//! episode file. The channel and the subscribers' FIFOs are bounded; when they stay full (a disk
//! too slow for the streams) the driver's streams drop at this recorder's link instead of
//! stalling the driver (`Topic::congestion`), and the loss shows as gaps in the episode's sync
//! report. Episode events are never dropped.

use std::collections::{HashMap, VecDeque};
use std::io::{BufRead, IsTerminal};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, sync_channel};
use std::time::{Duration, Instant};

use anyhow::Context;
use fiveshot_bus::{Bus, BusArgs, Camera, Subscriber, Topic, topics};
use fiveshot_msgs::fiveshot_msgs::{EpisodeEvent, RobotStatus};
use fiveshot_msgs::sensor_msgs::{CameraInfo, CompressedImage, Image};
use fiveshot_msgs::{Message, MsgDef};
use fiveshot_robot::RobotModel;

use fiveshot_recordings::format::{self, EpisodeMeta, Label};
use fiveshot_recordings::images::{self, ImageFormat};
use fiveshot_recordings::{
    Attachment, EpisodeWriter, FinishedEpisode, LeftOutReason, WriterOptions, camera_topic,
    episode_paths,
};

/// Flags of `fiveshot record`.
#[derive(Clone, Debug, clap::Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// Folder for the episode files (created if missing).
    #[arg(long, default_value = "episodes")]
    pub out: PathBuf,
    /// How front camera frames are stored.
    #[arg(long, value_enum, default_value_t = ImageFormat::Jpeg)]
    pub front_format: ImageFormat,
    /// How wrist camera frames are stored.
    #[arg(long, value_enum, default_value_t = ImageFormat::Jpeg)]
    pub wrist_format: ImageFormat,
    /// JPEG quality (1-100).
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    /// Task id for episodes started from the keyboard or by events without one.
    #[arg(long, default_value = "task")]
    pub task: String,
    /// Instruction for episodes started from the keyboard or by events without one.
    #[arg(long, default_value = "")]
    pub instruction: String,
    /// Operator name for events without one.
    #[arg(long, env = "USER", default_value = "")]
    pub operator: String,
    /// Robot model for the metadata and URDF (default: from the driver's status, else ur3).
    #[arg(long)]
    pub robot_model: Option<RobotModel>,
    /// Controller serial number for the metadata (default: `sim` with the simulator).
    #[arg(long, default_value = "")]
    pub robot_serial: String,
    /// Longest time a message waits in an open chunk: what a crash can lose.
    #[arg(long, default_value_t = 500)]
    pub flush_interval_ms: u64,
    /// zstd level of the chunks.
    #[arg(long, default_value_t = 1)]
    pub zstd_level: u32,
    /// Do not read episode keys from the terminal.
    #[arg(long)]
    pub no_keys: bool,
}

impl Default for RecordArgs {
    fn default() -> Self {
        Self {
            bus: BusArgs::default(),
            out: "episodes".into(),
            front_format: ImageFormat::Jpeg,
            wrist_format: ImageFormat::Jpeg,
            jpeg_quality: 90,
            task: "task".into(),
            instruction: String::new(),
            operator: String::new(),
            robot_model: None,
            robot_serial: String::new(),
            flush_interval_ms: 500,
            zstd_level: 1,
            no_keys: true,
        }
    }
}

impl RecordArgs {
    fn format_of(&self, camera: Camera) -> ImageFormat {
        match camera {
            Camera::Front => self.front_format,
            Camera::Wrist => self.wrist_format,
        }
    }
}

/// What a recording session produced.
#[derive(Debug, Default)]
pub struct RecordSummary {
    pub saved: Vec<FinishedEpisode>,
    pub discarded: Vec<PathBuf>,
    /// Episodes stopped by an error (disk full, permissions), with the message shown.
    pub errors: Vec<String>,
}

/// One received message, ready to write.
struct Data {
    topic: String,
    def: &'static MsgDef,
    log_ns: i64,
    stamp_ns: Option<i64>,
    cdr: Vec<u8>,
}

enum Item {
    Data(Data),
    Event(EpisodeEvent, Data),
    Key(char),
    Warn(String),
}

/// Runs `fiveshot record` until QUIT, Ctrl-C or SIGTERM. Fails (after stopping cleanly) if an
/// episode was stopped by a write error, so scripts notice a full disk.
pub fn record(args: &RecordArgs) -> anyhow::Result<RecordSummary> {
    let stop = fiveshot_bus::stop_on_signals().context("installing signal handlers")?;
    let summary = record_with_stop(args, &stop)?;
    println!(
        "recorder stopped: {} episodes saved, {} discarded, {} stopped by errors",
        summary.saved.len(),
        summary.discarded.len(),
        summary.errors.len()
    );
    if let Some(first) = summary.errors.first() {
        anyhow::bail!(
            "{} episode(s) stopped by errors; the first: {first}",
            summary.errors.len()
        );
    }
    Ok(summary)
}

/// Runs the recorder until a QUIT event or until `stop` is set.
pub fn record_with_stop(
    args: &RecordArgs,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<RecordSummary> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating the episode folder {}", args.out.display()))?;
    for path in episode_paths(&args.out)? {
        if format::final_path_of_part(&path).is_some() {
            tracing::warn!(
                "{} is an interrupted episode: `fiveshot episodes recover {}` rebuilds it",
                path.display(),
                path.display()
            );
        }
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let bus = runtime.block_on(args.bus.open())?;
    let recording = Arc::new(AtomicBool::new(false));
    let threads_stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = sync_channel::<Item>(512);
    let drain = Arc::new(Drain::default());
    let ctx = Forward {
        tx: tx.clone(),
        recording: recording.clone(),
        stop: threads_stop.clone(),
        drain: drain.clone(),
    };
    let mut handles = Vec::new();
    {
        let mut spawn = |h: anyhow::Result<std::thread::JoinHandle<()>>| -> anyhow::Result<()> {
            handles.push(h?);
            Ok(())
        };
        spawn(ctx.state(&runtime, &bus, &topics::joint_states(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::gripper_state(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::tcp_pose(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::tf(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::clock(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::safety_events(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::target(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::action_chunk(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::skill_choice(), false))?;
        spawn(ctx.state(&runtime, &bus, &topics::attention(), false))?;
        // Latched by the writer loop between episodes.
        spawn(ctx.state(&runtime, &bus, &topics::status(), true))?;
        for camera in Camera::ALL {
            spawn(ctx.state(&runtime, &bus, &topics::camera_info(camera), true))?;
            spawn(ctx.state(&runtime, &bus, &topics::compressed_image(camera), false))?;
            spawn(ctx.camera(
                &runtime,
                &bus,
                camera,
                args.format_of(camera),
                args.jpeg_quality,
            ))?;
        }
        spawn(ctx.events(&runtime, &bus))?;
    }
    drop(ctx);
    if !args.no_keys && std::io::stdin().is_terminal() {
        spawn_keys(tx.clone());
        println!(
            "keys (then Enter): s start, g end as success, f end as failure, d discard, q quit"
        );
    }
    drop(tx);
    println!(
        "recording robot {:?} into {} (front {}, wrist {}); waiting for episode events",
        bus.robot(),
        args.out.display(),
        args.front_format,
        args.wrist_format
    );
    let mut session = Session::new(args, bus.robot().to_owned(), recording.clone(), drain);
    session.run(&rx, stop);
    // An END received just before the stop keeps its label.
    let _ = session.complete_close(&rx);
    session.end_current(Label::Unlabeled, "recorder stopped");
    threads_stop.store(true, Ordering::Relaxed);
    recording.store(false, Ordering::Relaxed);
    // Unblock forwarders waiting on a full channel, then wait for them.
    drop(rx);
    for h in handles {
        let _ = h.join();
    }
    let _ = runtime.block_on(bus.close());
    Ok(session.summary)
}

/// What the forwarding threads share.
struct Forward {
    tx: SyncSender<Item>,
    recording: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    drain: Arc<Drain>,
}

/// Ending an episode waits until every forwarder has emptied its subscriber queue, so the
/// messages received before END (a backlog while cameras compress) end up in the episode.
#[derive(Debug, Default)]
struct Drain {
    /// Incremented by the writer loop at each END.
    request: AtomicU64,
    /// One per forwarder: the last request it saw with an empty queue.
    acks: std::sync::Mutex<Vec<Arc<AtomicU64>>>,
}

impl Drain {
    fn register(&self) -> Arc<AtomicU64> {
        let ack = Arc::new(AtomicU64::new(0));
        if let Ok(mut acks) = self.acks.lock() {
            acks.push(ack.clone());
        }
        ack
    }

    /// Called by a forwarder after each message or idle poll.
    fn ack_if_empty(&self, ack: &AtomicU64, queued: usize) {
        let request = self.request.load(Ordering::Acquire);
        if queued == 0 && ack.load(Ordering::Relaxed) != request {
            ack.store(request, Ordering::Release);
        }
    }

    fn all_acked(&self, request: u64) -> bool {
        self.acks
            .lock()
            .is_ok_and(|acks| acks.iter().all(|a| a.load(Ordering::Acquire) >= request))
    }
}

const POLL: Duration = Duration::from_millis(50);
/// Longest wait for the forwarders' queues to empty at the end of an episode.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(3);
/// Longest wait at the end of an episode for the cameras' frames stamped before the END that
/// are still on their way (compression, transport under load: up to ~100 ms measured).
const CAMERA_GRACE: Duration = Duration::from_millis(300);
/// How long received data waits before it is written: an END (from another process than the
/// driver) that arrives up to this much after the driver's messages stamped past it still
/// leaves them out of the episode.
const HOLD: Duration = Duration::from_millis(100);

impl Forward {
    fn subscribe<M: Message>(
        runtime: &tokio::runtime::Runtime,
        bus: &Bus,
        topic: &Topic<M>,
    ) -> anyhow::Result<Subscriber<M>> {
        Ok(runtime.block_on(bus.subscriber(topic))?)
    }

    fn spawn_thread(
        name: &str,
        body: impl FnOnce() + Send + 'static,
    ) -> anyhow::Result<std::thread::JoinHandle<()>> {
        std::thread::Builder::new()
            .name(name.to_owned())
            .spawn(body)
            .with_context(|| format!("starting thread {name}"))
    }

    /// Forwards a topic's raw CDR (always, or only while an episode is being recorded).
    fn state<M: Message>(
        &self,
        runtime: &tokio::runtime::Runtime,
        bus: &Bus,
        topic: &Topic<M>,
        always: bool,
    ) -> anyhow::Result<std::thread::JoinHandle<()>> {
        let sub = Self::subscribe(runtime, bus, topic)?;
        let mcap_topic = format::mcap_topic(topic.suffix());
        let (tx, recording, stop) = (self.tx.clone(), self.recording.clone(), self.stop.clone());
        let (drain, ack) = (self.drain.clone(), self.drain.register());
        Self::spawn_thread(&format!("rec {}", topic.suffix()), move || {
            while !stop.load(Ordering::Relaxed) {
                let received = match sub.recv_timeout(POLL) {
                    Ok(Some(r)) => r,
                    Ok(None) => {
                        drain.ack_if_empty(&ack, sub.queued());
                        continue;
                    }
                    Err(_) => return,
                };
                if !always && !recording.load(Ordering::Relaxed) {
                    drain.ack_if_empty(&ack, sub.queued());
                    continue;
                }
                let data = Data {
                    topic: mcap_topic.clone(),
                    def: M::DEF,
                    log_ns: format::unix_now_ns(),
                    stamp_ns: format::cdr_stamp_ns(M::DEF, &received.cdr),
                    cdr: received.cdr,
                };
                if tx.send(Item::Data(data)).is_err() {
                    return;
                }
                drain.ack_if_empty(&ack, sub.queued());
            }
        })
    }

    /// Forwards a camera's raw frames, compressing them first unless stored raw.
    fn camera(
        &self,
        runtime: &tokio::runtime::Runtime,
        bus: &Bus,
        camera: Camera,
        format: ImageFormat,
        jpeg_quality: u8,
    ) -> anyhow::Result<std::thread::JoinHandle<()>> {
        let topic = topics::image(camera);
        let sub = Self::subscribe(runtime, bus, &topic)?;
        let (tx, recording, stop) = (self.tx.clone(), self.recording.clone(), self.stop.clone());
        let mcap_topic = camera_topic(camera.name(), format != ImageFormat::Raw);
        let (drain, ack) = (self.drain.clone(), self.drain.register());
        Self::spawn_thread(&format!("rec camera {camera}"), move || {
            while !stop.load(Ordering::Relaxed) {
                let received = match sub.recv_timeout(POLL) {
                    Ok(Some(r)) => r,
                    Ok(None) => {
                        drain.ack_if_empty(&ack, sub.queued());
                        continue;
                    }
                    Err(_) => return,
                };
                if !recording.load(Ordering::Relaxed) {
                    drain.ack_if_empty(&ack, sub.queued());
                    continue;
                }
                let log_ns = format::unix_now_ns();
                let stamp_ns = Some(received.msg.header.stamp.to_nanos());
                let item = if format == ImageFormat::Raw {
                    Item::Data(Data {
                        topic: mcap_topic.clone(),
                        def: Image::DEF,
                        log_ns,
                        stamp_ns,
                        cdr: received.cdr,
                    })
                } else {
                    match images::compress(&received.msg, format, jpeg_quality)
                        .and_then(|c| fiveshot_msgs::encode(&c).map_err(|e| e.to_string()))
                    {
                        Ok(cdr) => Item::Data(Data {
                            topic: mcap_topic.clone(),
                            def: CompressedImage::DEF,
                            log_ns,
                            stamp_ns,
                            cdr,
                        }),
                        Err(e) => Item::Warn(format!("camera {camera}: frame not recorded: {e}")),
                    }
                };
                if tx.send(item).is_err() {
                    return;
                }
                // Only after the frame is in the channel: the writer may then close the episode.
                drain.ack_if_empty(&ack, sub.queued());
            }
        })
    }

    fn events(
        &self,
        runtime: &tokio::runtime::Runtime,
        bus: &Bus,
    ) -> anyhow::Result<std::thread::JoinHandle<()>> {
        let topic = topics::episode_events();
        let sub = Self::subscribe(runtime, bus, &topic)?;
        let mcap_topic = format::mcap_topic(topic.suffix());
        let (tx, stop) = (self.tx.clone(), self.stop.clone());
        Self::spawn_thread("rec episode events", move || {
            while !stop.load(Ordering::Relaxed) {
                let received = match sub.recv_timeout(POLL) {
                    Ok(Some(r)) => r,
                    Ok(None) => continue,
                    Err(_) => return,
                };
                let data = Data {
                    topic: mcap_topic.clone(),
                    def: EpisodeEvent::DEF,
                    log_ns: format::unix_now_ns(),
                    stamp_ns: Some(received.msg.header.stamp.to_nanos()),
                    cdr: received.cdr,
                };
                if tx.send(Item::Event(received.msg, data)).is_err() {
                    return;
                }
            }
        })
    }
}

/// Reads terminal lines and forwards their first letter (kept small: line mode, no raw tty).
fn spawn_keys(tx: SyncSender<Item>) {
    let _ = std::thread::Builder::new()
        .name("rec keys".into())
        .spawn(move || {
            for line in std::io::stdin().lock().lines() {
                let Ok(line) = line else { return };
                if let Some(c) = line.trim().chars().next()
                    && tx.send(Item::Key(c.to_ascii_lowercase())).is_err()
                {
                    return;
                }
            }
        });
}

/// An END received: the episode is saved once the forwarders have emptied their queues.
struct Closing {
    label: Label,
    note: String,
    request: u64,
    deadline: Instant,
    /// The END event's stamp (robot clock; None when it has none, as from a key).
    end_stamp_ns: Option<i64>,
    /// Until then, wait for every camera to deliver a frame stamped at or after the END.
    camera_grace: Instant,
    /// When the END arrived (unix ns): the episode's end time, however long the close waits.
    end_log_ns: i64,
}

/// The writer loop's state.
struct Session<'a> {
    args: &'a RecordArgs,
    robot: String,
    recording: Arc<AtomicBool>,
    drain: Arc<Drain>,
    current: Option<EpisodeWriter>,
    closing: Option<Closing>,
    /// Latest camera info per camera topic, and the driver status: written at each episode
    /// start, since they are published rarely.
    latched: HashMap<String, Data>,
    camera_info: HashMap<String, CameraInfo>,
    status: Option<RobotStatus>,
    last_saved: Option<PathBuf>,
    summary: RecordSummary,
    /// The latest stamp received per camera topic in the current episode (written or not).
    camera_stamps: HashMap<String, i64>,
    /// The episode's span on the robot's clock: its START event's stamp ...
    span_start_ns: Option<i64>,
    /// ... and the receive time of its START event (messages received earlier are not its own).
    start_log_ns: i64,
    /// The latest stamp written per topic in the current episode: a message stamped earlier
    /// (the next scene after a `sim/reset` restarted the clock) is left out.
    topic_stamps: HashMap<String, i64>,
    /// The latest stamp seen on the latched topics (status, camera info), recording or not:
    /// the robot's time for an episode started from the keyboard.
    latest_stamp_ns: Option<i64>,
    /// A START's drain request: recording begins once every forwarder has acknowledged it (or
    /// at the deadline).
    opening: Option<(u64, Instant)>,
    /// Data received, not yet written ([`Session::hold`]).
    held: VecDeque<(Instant, Data)>,
}

impl<'a> Session<'a> {
    fn new(
        args: &'a RecordArgs,
        robot: String,
        recording: Arc<AtomicBool>,
        drain: Arc<Drain>,
    ) -> Self {
        Self {
            args,
            robot,
            recording,
            drain,
            current: None,
            closing: None,
            latched: HashMap::new(),
            camera_info: HashMap::new(),
            status: None,
            last_saved: None,
            summary: RecordSummary::default(),
            camera_stamps: HashMap::new(),
            span_start_ns: None,
            start_log_ns: i64::MIN,
            topic_stamps: HashMap::new(),
            latest_stamp_ns: None,
            opening: None,
            held: VecDeque::new(),
        }
    }

    fn run(&mut self, rx: &Receiver<Item>, stop: &AtomicBool) {
        let mut pending: VecDeque<Item> = VecDeque::new();
        while !stop.load(Ordering::Relaxed) {
            let item = match pending.pop_front() {
                Some(item) => Some(item),
                None => match rx.recv_timeout(Duration::from_millis(20)) {
                    Ok(item) => Some(item),
                    Err(RecvTimeoutError::Timeout) => None,
                    Err(RecvTimeoutError::Disconnected) => return,
                },
            };
            if let Some(item) = item {
                if self.closing.is_some() && !matches!(item, Item::Data(_)) {
                    // A control arrived while closing: close first, then act on it in order.
                    let mut later = self.complete_close(rx);
                    later.push_front(item);
                    later.extend(pending.drain(..));
                    pending = later;
                    continue;
                }
                if self.handle(item) {
                    return;
                }
            }
            if let Some((request, deadline)) = self.opening
                && (self.drain.all_acked(request) || Instant::now() >= deadline)
            {
                self.opening = None;
                if self.current.is_some() {
                    self.recording.store(true, Ordering::Relaxed);
                }
            }
            if self.closing.as_ref().is_some_and(|c| self.ready_to_save(c)) {
                let later = self.complete_close(rx);
                pending.extend(later);
            }
            self.release(false);
            if let Some(w) = self.current.as_mut()
                && let Err(e) = w.flush_if_due()
            {
                self.fail(&e.to_string());
            }
        }
    }

    /// Starts closing the episode: it is saved once every forwarder has emptied its queue and
    /// every camera has delivered a frame stamped at or after `end_stamp_ns` (frames stamped
    /// before the END can still be on the wire when it arrives: the event comes from another
    /// process), or [`CAMERA_GRACE`] has passed.
    fn begin_close(&mut self, label: Label, note: &str, end_stamp_ns: Option<i64>) {
        if self.current.is_none() {
            tracing::warn!("episode end ({label}) while not recording: ignored");
            return;
        }
        let request = self.drain.request.fetch_add(1, Ordering::AcqRel) + 1;
        let now = Instant::now();
        self.closing = Some(Closing {
            label,
            note: note.to_owned(),
            request,
            deadline: now + DRAIN_TIMEOUT,
            end_stamp_ns,
            camera_grace: now + CAMERA_GRACE,
            end_log_ns: format::unix_now_ns(),
        });
    }

    fn ready_to_save(&self, c: &Closing) -> bool {
        let now = Instant::now();
        if now >= c.deadline {
            return true;
        }
        let cameras_done = now >= c.camera_grace
            || c.end_stamp_ns
                .is_none_or(|end| self.camera_stamps.values().all(|&s| s >= end));
        cameras_done && self.drain.all_acked(c.request)
    }

    /// Writes what the forwarders sent before they acknowledged, saves the episode, and returns
    /// the controls that arrived meanwhile.
    fn complete_close(&mut self, rx: &Receiver<Item>) -> VecDeque<Item> {
        let mut later = VecDeque::new();
        while let Ok(item) = rx.try_recv() {
            match item {
                Item::Data(data) => {
                    self.latch(&data);
                    self.hold(data);
                }
                other => later.push_back(other),
            }
        }
        self.release(true);
        if let Some(c) = self.closing.take() {
            if Instant::now() >= c.deadline && !self.drain.all_acked(c.request) {
                tracing::warn!(
                    "saving after {} s without every subscriber queue emptied (recorder overloaded?)",
                    DRAIN_TIMEOUT.as_secs()
                );
            }
            self.end_current_at(c.label, &c.note, c.end_log_ns);
        }
        later
    }

    /// Handles one item; `true` to quit.
    fn handle(&mut self, item: Item) -> bool {
        match item {
            Item::Data(data) => {
                self.latch(&data);
                self.hold(data);
                false
            }
            Item::Event(event, data) => {
                if event.kind != EpisodeEvent::START {
                    self.write_unchecked(&data);
                }
                self.on_event(&event, Some(data))
            }
            Item::Key(key) => self.on_key(key),
            Item::Warn(w) => {
                tracing::warn!("{w}");
                false
            }
        }
    }

    fn latch(&mut self, data: &Data) {
        if let Some(stamp) = data.stamp_ns {
            self.latest_stamp_ns = Some(self.latest_stamp_ns.map_or(stamp, |s| s.max(stamp)));
        }
        if data.def.name == CameraInfo::DEF.name {
            if let Ok(info) = fiveshot_msgs::decode::<CameraInfo>(&data.cdr) {
                self.camera_info.insert(data.topic.clone(), info);
            }
        } else if data.def.name == RobotStatus::DEF.name {
            if let Ok(status) = fiveshot_msgs::decode::<RobotStatus>(&data.cdr) {
                self.status = Some(status);
            }
        } else {
            return;
        }
        self.latched.insert(
            data.topic.clone(),
            Data {
                topic: data.topic.clone(),
                def: data.def,
                log_ns: data.log_ns,
                stamp_ns: data.stamp_ns,
                cdr: data.cdr.clone(),
            },
        );
    }

    /// Keeps a data message back for [`HOLD`] before writing it, so that an END arriving after
    /// messages stamped later than it (they come from another process) still leaves them out.
    fn hold(&mut self, data: Data) {
        if self.current.is_some() {
            if let Some(stamp) = data.stamp_ns
                && (data.def.name == Image::DEF.name || data.def.name == CompressedImage::DEF.name)
            {
                let last = self
                    .camera_stamps
                    .entry(data.topic.clone())
                    .or_insert(i64::MIN);
                *last = (*last).max(stamp);
            }
            self.held.push_back((Instant::now() + HOLD, data));
        }
    }

    /// Writes the held messages whose hold has passed (`all`: every one).
    fn release(&mut self, all: bool) {
        let now = Instant::now();
        while let Some((due, _)) = self.held.front() {
            if !all && *due > now {
                break;
            }
            if let Some((_, data)) = self.held.pop_front() {
                self.write(&data);
            }
        }
    }

    /// Writes a data message if it belongs to the episode ([`Session::outside`]); counts it in
    /// the sync report otherwise.
    fn write(&mut self, data: &Data) {
        if self.current.is_none() {
            return;
        }
        if let Some(reason) = self.outside(data) {
            if let Some(w) = self.current.as_mut() {
                w.note_left_out(&data.topic, reason);
            }
            return;
        }
        if let Some(stamp) = data.stamp_ns {
            self.topic_stamps.insert(data.topic.clone(), stamp);
        }
        self.write_unchecked(data);
    }

    /// Why `data` lies outside the current episode, if it does: stamped (or, without a stamp,
    /// received) before its START, stamped after its END once the END has arrived, or stamped
    /// earlier than its topic's previous message.
    fn outside(&self, data: &Data) -> Option<LeftOutReason> {
        let end = self.closing.as_ref().and_then(|c| c.end_stamp_ns);
        let Some(stamp) = data.stamp_ns else {
            return (data.log_ns < self.start_log_ns).then_some(LeftOutReason::BeforeStart);
        };
        if self.span_start_ns.is_some_and(|start| stamp < start) {
            Some(LeftOutReason::BeforeStart)
        } else if end.is_some_and(|end| stamp > end) {
            Some(LeftOutReason::AfterEnd)
        } else if self
            .topic_stamps
            .get(&data.topic)
            .is_some_and(|&last| stamp < last)
        {
            Some(LeftOutReason::Backwards)
        } else {
            None
        }
    }

    fn write_unchecked(&mut self, data: &Data) {
        let Some(w) = self.current.as_mut() else {
            return;
        };
        if let Err(e) = w.write_cdr(&data.topic, data.def, data.log_ns, data.stamp_ns, &data.cdr) {
            self.fail(&e.to_string());
        }
    }

    /// An episode stopped by a write error: the part stays recoverable, the recorder goes on.
    fn fail(&mut self, message: &str) {
        self.recording.store(false, Ordering::Relaxed);
        self.held.clear();
        if let Some(w) = self.current.take() {
            w.abandon();
        }
        eprintln!("ERROR: {message}");
        tracing::error!("{message}");
        self.summary.errors.push(message.to_owned());
    }

    fn on_key(&mut self, key: char) -> bool {
        let event = |kind| EpisodeEvent {
            kind,
            ..EpisodeEvent::default()
        };
        match key {
            's' => {
                let index = next_free_index(&self.args.out, &self.args.task);
                let mut e = event(EpisodeEvent::START);
                e.episode_index = index;
                // A key has no robot clock: the latest stamp the robot sent stands in for it.
                e.header.stamp = fiveshot_msgs::builtin_interfaces::Time::from_nanos(
                    self.latest_stamp_ns.unwrap_or(0),
                );
                self.on_event(&e, None)
            }
            'g' => self.on_event(&event(EpisodeEvent::END_SUCCESS), None),
            'f' => self.on_event(&event(EpisodeEvent::END_FAILURE), None),
            'd' => self.on_event(&event(EpisodeEvent::DISCARD), None),
            'q' => self.on_event(&event(EpisodeEvent::QUIT), None),
            other => {
                println!("unknown key {other:?}: s start, g success, f failure, d discard, q quit");
                false
            }
        }
    }

    /// Acts on an episode event; `true` to quit.
    fn on_event(&mut self, event: &EpisodeEvent, data: Option<Data>) -> bool {
        match event.kind {
            EpisodeEvent::START => {
                if self.current.is_some() {
                    tracing::warn!("START while recording: ending the current episode unlabeled");
                    self.end_current(Label::Unlabeled, "a new episode started");
                }
                let start_log_ns = data.as_ref().map_or_else(format::unix_now_ns, |d| d.log_ns);
                self.start(event, start_log_ns);
                if let Some(d) = data {
                    self.write_unchecked(&d);
                }
            }
            EpisodeEvent::END_SUCCESS | EpisodeEvent::END_FAILURE => {
                let label = if event.kind == EpisodeEvent::END_SUCCESS {
                    Label::Success
                } else {
                    Label::Failure
                };
                let stamp = event.header.stamp.to_nanos();
                self.begin_close(label, &event.note, (stamp > 0).then_some(stamp));
            }
            EpisodeEvent::DISCARD => self.discard(),
            EpisodeEvent::NEXT_TASK => {
                println!("next task: {} {:?}", event.task_id, event.instruction);
            }
            EpisodeEvent::QUIT => {
                self.end_current(Label::Unlabeled, "recorder quit");
                return true;
            }
            other => tracing::warn!("ignoring episode event of unknown kind {other}"),
        }
        false
    }

    fn start(&mut self, event: &EpisodeEvent, start_log_ns: i64) {
        self.camera_stamps.clear();
        self.topic_stamps.clear();
        let span_start = event.header.stamp.to_nanos();
        self.span_start_ns = Some(span_start);
        self.start_log_ns = start_log_ns;
        let pick = |a: &str, b: &str| {
            if a.is_empty() {
                b.to_owned()
            } else {
                a.to_owned()
            }
        };
        let task_id = pick(&event.task_id, &self.args.task);
        // A saved take is never replaced by a new one: only a discard of that take (which
        // deletes it) frees its name. An index already on disk (a new session on the same
        // folder, a teleop restarted after a crash) records as the next free one instead.
        let mut index = event.episode_index;
        let mut path = self
            .args
            .out
            .join(format::episode_file_name(&task_id, index));
        if path.exists() {
            let free = next_free_index(&self.args.out, &task_id);
            let moved = self
                .args
                .out
                .join(format::episode_file_name(&task_id, free));
            println!(
                "episode {index} of {task_id} is already saved as {}: recording this take as episode {free} ({}); discard a take to record its index again",
                path.display(),
                moved.display()
            );
            (index, path) = (free, moved);
        }
        let model = self
            .args
            .robot_model
            .or_else(|| {
                self.status
                    .as_ref()
                    .and_then(|s| s.robot_model.parse().ok())
            })
            .unwrap_or(RobotModel::Ur3);
        let driver = self
            .status
            .as_ref()
            .map(|s| s.driver.clone())
            .unwrap_or_default();
        let serial = if self.args.robot_serial.is_empty() && driver == "sim" {
            "sim".to_owned()
        } else {
            self.args.robot_serial.clone()
        };
        let meta = EpisodeMeta {
            task_id: task_id.clone(),
            instruction: pick(&event.instruction, &self.args.instruction),
            episode_index: index,
            robot: self.robot.clone(),
            robot_model: model.name().to_owned(),
            robot_serial: serial,
            driver,
            operator: pick(&event.operator_name, &self.args.operator),
            seed: event.seed,
            tier: event.tier.clone(),
            software_version: format!("fiveshot {}", env!("CARGO_PKG_VERSION")),
            start_time_ns: format::unix_now_ns(),
            image_formats: Camera::ALL
                .iter()
                .map(|&c| {
                    (
                        c.name().to_owned(),
                        self.args.format_of(c).name().to_owned(),
                    )
                })
                .collect(),
        };
        let urdf = Attachment::urdf(model);
        let options = WriterOptions {
            flush_interval: Duration::from_millis(self.args.flush_interval_ms.max(1)),
            zstd_level: self.args.zstd_level,
            ..WriterOptions::default()
        };
        match EpisodeWriter::create(&path, meta, &[urdf], options) {
            Ok(w) => {
                self.current = Some(w);
                // The latched status and camera info hold at the START: written with its stamp
                // and receive time (their own stamps may predate a `sim/reset`, whose clock
                // restarts at 0; inside the episode they would run backwards).
                let latched: Vec<Data> = self.latched.drain().map(|(_, d)| d).collect();
                for d in latched {
                    let mut copy = Data {
                        topic: d.topic.clone(),
                        def: d.def,
                        log_ns: start_log_ns,
                        stamp_ns: d.stamp_ns,
                        cdr: d.cdr.clone(),
                    };
                    if format::set_cdr_stamp_ns(copy.def, &mut copy.cdr, span_start) {
                        copy.stamp_ns = Some(span_start);
                    }
                    self.write(&copy);
                    self.latched.insert(d.topic.clone(), d);
                }
                // Record once every forwarder has emptied its queue: what was queued before the
                // START (the scene before a `sim/reset`, a backlog) is not this episode's.
                let request = self.drain.request.fetch_add(1, Ordering::AcqRel) + 1;
                self.opening = Some((request, Instant::now() + DRAIN_TIMEOUT));
                println!(
                    "recording episode {index} of {task_id} -> {}",
                    path.display()
                );
            }
            Err(e) => {
                let message = format!("episode not started: {e}");
                eprintln!("ERROR: {message}");
                tracing::error!("{message}");
                self.summary.errors.push(message);
            }
        }
    }

    fn calibration(&self) -> Vec<Attachment> {
        let mut out = Vec::new();
        for camera in Camera::ALL {
            let topic = format::mcap_topic(topics::camera_info(camera).suffix());
            if let Some(info) = self.camera_info.get(&topic) {
                out.push(Attachment::calibration(camera.name(), info));
            }
        }
        out
    }

    fn end_current(&mut self, label: Label, note: &str) {
        self.end_current_at(label, note, format::unix_now_ns());
    }

    /// Saves the episode with `end_ns` (unix ns) as its end time.
    fn end_current_at(&mut self, label: Label, note: &str, end_ns: i64) {
        self.release(true);
        let Some(w) = self.current.take() else {
            return;
        };
        self.recording.store(false, Ordering::Relaxed);
        let attachments = self.calibration();
        match w.finish(label, note, end_ns, &attachments) {
            Ok(done) => {
                print!("{}", done.report);
                println!(
                    "saved {} ({label}, {} messages, {:.1} MB, saved in {:.0} ms)",
                    done.path.display(),
                    done.messages,
                    done.bytes as f64 / 1e6,
                    done.save_time.as_secs_f64() * 1e3
                );
                self.last_saved = Some(done.path.clone());
                self.summary.saved.push(done);
            }
            Err(e) => self.fail(&e.to_string()),
        }
    }

    fn discard(&mut self) {
        self.recording.store(false, Ordering::Relaxed);
        self.held.clear();
        if let Some(w) = self.current.take() {
            match w.discard() {
                Ok(path) => {
                    println!("discarded the episode in progress ({})", path.display());
                    self.summary.discarded.push(path);
                }
                Err(e) => self.fail(&e.to_string()),
            }
        } else if let Some(path) = self.last_saved.take() {
            match std::fs::remove_file(&path) {
                Ok(()) => {
                    println!("discarded the last saved episode {}", path.display());
                    self.summary.saved.retain(|s| s.path != path);
                    self.summary.discarded.push(path);
                }
                Err(e) => self.fail(&format!("discarding {}: {e}", path.display())),
            }
        } else {
            println!("discard: nothing to discard");
        }
    }
}

/// One more than the highest episode index of `task` in `dir` (0 if none).
fn next_free_index(dir: &Path, task: &str) -> u32 {
    let prefix = format!("{}_", format::file_stem_chunk(task));
    episode_paths(dir)
        .unwrap_or_default()
        .iter()
        .filter_map(|p| {
            let name = p.file_name()?.to_str()?;
            let rest = name.strip_prefix(&prefix)?;
            rest.split('.').next()?.parse::<u32>().ok()
        })
        .max()
        .map_or(0, |m| m + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The episode format names the events' MCAP topic without the bus; it must be where this
    /// recorder writes the bus's events.
    #[test]
    fn the_format_and_the_bus_agree_on_the_events_topic() {
        assert_eq!(
            format::mcap_topic(topics::episode_events().suffix()),
            format::EPISODE_EVENTS_TOPIC
        );
    }
}
