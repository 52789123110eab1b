//! # echoloc-recorder: every echoloc topic into MCAP, never losing what it received (binary `recorder`)
//!
//! Subscribes to the topics it is told, by default every `echoloc/` topic including ones that
//! appear later (it looks for new services every `discovery_interval`, backing off to
//! `max_discovery_interval` while nothing new appears), and writes each message
//! to MCAP as it arrives (see `echoloc_schemas::recording` for the format). The run's
//! configuration, which the simulator attaches to `echoloc/sensors`, becomes the `run` metadata.
//!
//! What it promises, and how:
//! - **A recording is never overwritten.** `--out` is the first segment; if it exists (a
//!   restarted recorder, or a second run with the same name) the recorder writes the next free
//!   segment `<stem>.<n>.mcap` (created exclusively, so two recorders never share one), and
//!   says which in its `segment` metadata.
//! - **Nothing it received is lost.** Every message it takes off a queue goes into its journal
//!   (shared memory, [`journal`]) before anything else; chunks are flushed to the file every
//!   `flush_interval`, then the journal is emptied. A recorder killed in between leaves the
//!   rest in the journal, and the next one (same service name) writes it first, then resumes
//!   each topic after the last message it has, taking the topic's history to fill the gap.
//! - **Every gap is counted where it happens**, in the file: a `gap` metadata record (topic,
//!   first missing `seq`, how many) as soon as a gap is seen, the file flushed right after; a
//!   missed start (a stream whose first `seq` the recorder never saw) is a gap too. The totals
//!   are in the `recorder` metadata at the end.
//! - **A file cut short by a crash stays readable** up to its last complete chunk (the linear,
//!   summary-less path every MCAP reader has; see the README); `Recording` reads it and says so.
//!
//! SIGINT and SIGTERM end the loop, the last samples are drained and the file is finished.
//!
//! ```no_run
//! let settings = echoloc_recorder::Settings::new("recordings/run.mcap");
//! let report = echoloc_recorder::run(&settings)?;
//! println!("{} messages in {}", report.messages, report.path.display());
//! # Ok::<(), echoloc_recorder::RecorderError>(())
//! ```
#![warn(missing_docs)]

pub mod journal;
pub mod scenery;

use echoloc_schemas::bus::{self, BusError, SeqEvent, SubscribeFrom, Subscriber};
use echoloc_schemas::progress::{
    self, Direction, Phase, PortId, Progress, StateReader, StateWriter,
};
use echoloc_schemas::recording::{
    self, ChannelId, RecordingError, RecordingOptions, RecordingWriter,
};
use echoloc_schemas::topic::{AnyTopic, Kind, RUN_INFO_KEYS};
use echoloc_schemas::{Message, Topic};
use iceoryx2::prelude::*;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as StaticPattern;
use iceoryx2::waitset::WaitSetRunResult;
use journal::Journal;
use scenery::Scenery;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Errors of the recorder.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// Writing the file failed (it stays readable up to its last complete chunk).
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The progress record cannot be used (another recorder with this name runs).
    #[error(transparent)]
    Progress(#[from] progress::ProgressError),
    /// The journal cannot be opened.
    #[error("{path}: {source}")]
    Journal {
        /// The journal file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A topic name that is not part of the contract.
    #[error("unknown topic '{0}': expected echoloc/sensors, echoloc/truth, echoloc/sensors/ds<N> or echoloc/prediction/<task>")]
    UnknownTopic(String),
    /// The `--world` world cannot be loaded or carried.
    #[error("--world: {0}")]
    World(String),
    /// `--world` and the stream's world differ.
    #[error("--world {flag} but the stream was made in world '{stream}': record it without --world, or with --world {stream}")]
    WorldConflict {
        /// What `--world` says.
        flag: String,
        /// What the stream's `world` attribute says.
        stream: String,
    },
    /// iceoryx2 itself failed (listing services, the WaitSet).
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
}

/// Which topics to record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Selection {
    /// Every `echoloc/` topic, including ones that appear while recording.
    All,
    /// Just these (recorded once they appear).
    Only(Vec<String>),
}

/// Settings of a recorder run.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The recording's first segment (a restarted recorder writes the next free one).
    pub out: PathBuf,
    /// Topics to record.
    pub topics: Selection,
    /// iceoryx2 prefix of the run to record.
    pub iox_prefix: Option<String>,
    /// The service's name (its progress record's and journal's).
    pub name: String,
    /// How often to look for new topics.
    pub discovery_interval: Duration,
    /// The longest wait between looks once nothing new has appeared for a while (listing the
    /// services costs CPU: at 50 ms it was most of the recorder's 11 % at the live rate).
    pub max_discovery_interval: Duration,
    /// How often to end the current chunk and push it to the OS.
    pub flush_interval: Duration,
    /// Uncompressed MCAP chunk size, bytes.
    pub chunk_size: u64,
    /// Bytes of messages the journal holds between flushes (it flushes early when full).
    pub journal_capacity: usize,
    /// The world (name or metadata path) to embed; by default the stream's `world` attribute.
    pub world: Option<String>,
    /// Only write what a dead predecessor's journal holds (into a new segment, if it holds
    /// anything) and end: what the supervisor runs before it removes a run's shared memory, so
    /// that a recorder that died for good loses nothing it had taken.
    pub recover_only: bool,
}

impl Settings {
    /// Records every topic into `out`, with the documented defaults: name `recorder` (or
    /// `ECHOLOC_SERVICE`), discovery every 50 ms (doubling up to 1 s while nothing new
    /// appears), a flush every second, 1 MiB chunks, a 16 MiB journal.
    pub fn new(out: impl Into<PathBuf>) -> Settings {
        Settings {
            out: out.into(),
            topics: Selection::All,
            iox_prefix: None,
            name: progress::service_name("recorder"),
            discovery_interval: Duration::from_millis(50),
            max_discovery_interval: Duration::from_secs(1),
            flush_interval: Duration::from_secs(1),
            chunk_size: recording::DEFAULT_CHUNK_SIZE,
            journal_capacity: 16 << 20,
            world: None,
            recover_only: false,
        }
    }

    /// Checks the topic names and the `--world` world before anything opens.
    pub fn validate(&self) -> Result<(), RecorderError> {
        if let Selection::Only(names) = &self.topics {
            for n in names {
                AnyTopic::parse(n).ok_or_else(|| RecorderError::UnknownTopic(n.clone()))?;
            }
        }
        if let Some(w) = &self.world {
            scenery::check(w).map_err(RecorderError::World)?;
        }
        Ok(())
    }

    fn wants(&self, name: &str) -> bool {
        match &self.topics {
            Selection::All => true,
            Selection::Only(names) => names.iter().any(|n| n == name),
        }
    }
}

/// Per-topic figures of a segment.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct TopicReport {
    /// Messages written (those recovered from a predecessor's journal included).
    pub messages: u64,
    /// Sequence gaps seen (a missed start included).
    pub gaps: u64,
    /// Messages missing in those gaps.
    pub missing: u64,
    /// Repeats dropped.
    pub duplicates: u64,
}

/// What a recorder run wrote.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Report {
    /// The segment written.
    pub path: PathBuf,
    /// Its number (0: the first).
    pub segment: u32,
    /// Whether it continued a recorder that did not end cleanly.
    pub resumed: bool,
    /// Messages recovered from that recorder's journal.
    pub recovered: u64,
    /// Messages written.
    pub messages: u64,
    /// Per iceoryx2 topic.
    pub topics: BTreeMap<String, TopicReport>,
    /// Size of the finished file, bytes.
    pub bytes: u64,
}

/// One subscription with its MCAP channel, journal index and progress port.
struct Recorded<T: Message> {
    sub: Subscriber<T>,
    channel: ChannelId,
    journal: usize,
    port: PortId,
}

enum AnySub {
    Sensors(Recorded<echoloc_schemas::SensorFrame>),
    Truth(Recorded<echoloc_schemas::Truth>),
    Bodies(Recorded<echoloc_schemas::Bodies>),
    Prediction(Recorded<echoloc_schemas::Prediction>),
    WheelCommand(Recorded<echoloc_schemas::WheelCommand>),
    Label(Recorded<echoloc_schemas::Label>),
}

macro_rules! each {
    ($self:expr, $r:ident => $e:expr) => {
        match $self {
            AnySub::Sensors($r) => $e,
            AnySub::Truth($r) => $e,
            AnySub::Bodies($r) => $e,
            AnySub::Prediction($r) => $e,
            AnySub::WheelCommand($r) => $e,
            AnySub::Label($r) => $e,
        }
    };
}

impl AnySub {
    fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service> {
        each!(self, r => r.sub.listener())
    }

    fn name(&self) -> &str {
        each!(self, r => r.sub.name())
    }

    fn gaps(&self) -> bus::GapCounter {
        each!(self, r => r.sub.gaps())
    }

    fn port(&self) -> PortId {
        each!(self, r => r.port)
    }

    fn has_pending(&self) -> Result<bool, BusError> {
        each!(self, r => r.sub.has_pending())
    }

    fn reconnect_if_orphaned(&mut self, node: &Node<ipc::Service>) -> Result<bool, BusError> {
        each!(self, r => r.sub.reconnect_if_orphaned(node))
    }

    fn drain(&self, max: usize, taken: &mut Taken) -> Result<usize, RecorderError> {
        match self {
            AnySub::Sensors(r) => drain(r, max, taken, Pending::Sensors),
            AnySub::Truth(r) => drain(r, max, taken, Pending::Truth),
            AnySub::Bodies(r) => drain(r, max, taken, Pending::Bodies),
            AnySub::Prediction(r) => drain(r, max, taken, Pending::Prediction),
            AnySub::WheelCommand(r) => drain(r, max, taken, Pending::WheelCommand),
            AnySub::Label(r) => drain(r, max, taken, Pending::Label),
        }
    }
}

/// A received message waiting to be written: each wake-up's messages from all topics are
/// written in stamp order, so the file's log times stay monotonic.
#[derive(Debug, Clone, Copy)]
#[allow(clippy::large_enum_variant)] // in a reused Vec: boxing would allocate per message
enum Pending {
    Sensors(ChannelId, echoloc_schemas::SensorFrame),
    Truth(ChannelId, echoloc_schemas::Truth),
    Bodies(ChannelId, echoloc_schemas::Bodies),
    Prediction(ChannelId, echoloc_schemas::Prediction),
    WheelCommand(ChannelId, echoloc_schemas::WheelCommand),
    Label(ChannelId, echoloc_schemas::Label),
}

impl Pending {
    fn stamp_ns(&self) -> u64 {
        match self {
            Pending::Sensors(_, m) => m.stamp_ns,
            Pending::Truth(_, m) => m.stamp_ns,
            Pending::Bodies(_, m) => m.stamp_ns,
            Pending::Prediction(_, m) => m.stamp_ns,
            Pending::WheelCommand(_, m) => m.stamp_ns,
            Pending::Label(_, m) => m.stamp_ns,
        }
    }

    fn write(&self, writer: &mut RecordingWriter) -> Result<(), RecordingError> {
        match self {
            Pending::Sensors(c, m) => writer.write(*c, m),
            Pending::Truth(c, m) => writer.write(*c, m),
            Pending::Bodies(c, m) => writer.write(*c, m),
            Pending::Prediction(c, m) => writer.write(*c, m),
            Pending::WheelCommand(c, m) => writer.write(*c, m),
            Pending::Label(c, m) => writer.write(*c, m),
        }
    }
}

/// The largest message of the contract, bytes (a journal entry's payload at most).
const LARGEST_MESSAGE: usize = {
    use echoloc_schemas::{Bodies, Label, Prediction, SensorFrame, Truth, WheelCommand};
    use std::mem::size_of;
    let sizes = [
        size_of::<SensorFrame>(),
        size_of::<Truth>(),
        size_of::<Bodies>(),
        size_of::<Prediction>(),
        size_of::<WheelCommand>(),
        size_of::<Label>(),
    ];
    let mut max = 0;
    let mut i = 0;
    while i < sizes.len() {
        if sizes[i] > max {
            max = sizes[i];
        }
        i += 1;
    }
    max
};

/// A gap as the file records it.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Gap {
    topic: String,
    first_missing: u64,
    missing: u64,
}

/// What one round of draining took: messages (journaled), gaps, and the last seq per topic.
struct Taken<'a> {
    journal: &'a mut Journal,
    pending: Vec<Pending>,
    gaps: Vec<Gap>,
    last: &'a mut BTreeMap<String, (u64, u64)>,
}

fn drain<T: Message>(
    r: &Recorded<T>,
    max: usize,
    taken: &mut Taken,
    wrap: fn(ChannelId, T) -> Pending,
) -> Result<usize, RecorderError> {
    let name = r.sub.name();
    let stream = r.sub.channel().stream().map_or(0, |s| s.id);
    r.sub.drain_at_most(max, |msg: &T, event| {
        // Off the queue: into the journal before anything else.
        taken.journal.append(r.journal, bytemuck::bytes_of(msg));
        if let SeqEvent::Gap { missing } = event {
            tracing::warn!(
                topic = name,
                missing,
                seq = msg.seq(),
                "gap: messages lost before this one"
            );
            taken.gaps.push(Gap {
                topic: name.to_string(),
                first_missing: msg.seq() - missing,
                missing,
            });
        }
        taken.last.insert(name.to_string(), (stream, msg.seq()));
        taken.pending.push(wrap(r.channel, *msg));
        Ok::<(), RecorderError>(())
    })
}

/// The run-info attributes a topic's creator attached (key, value).
type RunInfo = Vec<(String, String)>;

fn subscribe<T: Message>(
    node: &Node<ipc::Service>,
    topic: &Topic<T>,
    rec: &mut Segment,
) -> Result<(Recorded<T>, RunInfo), RecorderError> {
    let channel = topic.open(node)?;
    let mut attrs: RunInfo = RUN_INFO_KEYS
        .iter()
        .filter(|k| **k != "delivery")
        .filter_map(|k| channel.attribute(k).map(|v| (k.to_string(), v)))
        .collect();
    // A run is what a source (simulator, replay, bridge) says it is; a derived topic that
    // passes some of it on (a downsampler's `world`) is not another run.
    if !attrs.iter().any(|(k, _)| k == "source") {
        attrs.clear();
    }
    if !attrs.is_empty() {
        attrs.push(("delivery".into(), channel.delivery().name().into()));
        attrs.sort();
    }
    let stream = channel.stream().map_or(0, |s| s.id);
    // Continue after the last message recorded of this stream (by a predecessor too).
    let from = match rec.last.get(topic.name()) {
        Some((id, seq)) if *id == stream => SubscribeFrom::After(*seq),
        _ => SubscribeFrom::Start,
    };
    let sub = channel.subscriber(from)?;
    let id = rec.writer.channel(topic)?;
    let journal = rec.journal.topic(topic.name(), stream).ok_or_else(|| {
        RecorderError::Iceoryx(format!("more than {} topics", journal::MAX_TOPICS))
    })?;
    let port = rec.record.register(Direction::Input, topic.name(), stream);
    Ok((
        Recorded {
            sub,
            channel: id,
            journal,
            port,
        },
        attrs,
    ))
}

/// [`subscribe`] to a topic of any kind of the contract.
fn subscribe_any(
    node: &Node<ipc::Service>,
    topic: &AnyTopic,
    seg: &mut Segment,
) -> Result<(AnySub, RunInfo), RecorderError> {
    Ok(match topic {
        AnyTopic::Sensors(t) => subscribe(node, t, seg).map(|(r, i)| (AnySub::Sensors(r), i))?,
        AnyTopic::Truth(t) => subscribe(node, t, seg).map(|(r, i)| (AnySub::Truth(r), i))?,
        AnyTopic::Bodies(t) => subscribe(node, t, seg).map(|(r, i)| (AnySub::Bodies(r), i))?,
        AnyTopic::Prediction(t) => {
            subscribe(node, t, seg).map(|(r, i)| (AnySub::Prediction(r), i))?
        }
        AnyTopic::WheelCommand(t) => {
            subscribe(node, t, seg).map(|(r, i)| (AnySub::WheelCommand(r), i))?
        }
        AnyTopic::Label(t) => subscribe(node, t, seg).map(|(r, i)| (AnySub::Label(r), i))?,
    })
}

/// Names of the contract's publish-subscribe services that exist now.
fn discover(config: &Config) -> Result<Vec<AnyTopic>, RecorderError> {
    let mut found = Vec::new();
    ipc::Service::list(config, |details| {
        let s = &details.static_details;
        if matches!(s.messaging_pattern(), StaticPattern::PublishSubscribe(_)) {
            if let Some(t) = AnyTopic::parse(&s.name().to_string()) {
                found.push(t);
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| RecorderError::Iceoryx(format!("listing services: {e:?}")))?;
    Ok(found)
}

/// The segment being written, with what makes it durable.
struct Segment {
    writer: RecordingWriter,
    journal: Journal,
    record: Progress,
    /// Per topic: stream id and the last seq written.
    last: BTreeMap<String, (u64, u64)>,
    /// The robot descriptions (JSON) of the run, in the checkpoint too: a successor writes them
    /// into its segment before anything else, so every segment says which robot its frames are
    /// from, also one that only holds what a dead predecessor's journal held.
    robots: Vec<String>,
    state: StateWriter,
    unflushed: usize,
    last_flush: Instant,
    /// The world's files, scene and the robot on it.
    scenery: Scenery,
}

impl Segment {
    /// Ends the chunk, pushes the file to the OS, says so in the progress record, and only
    /// then empties the journal (a kill in between finds the messages in both: the file's
    /// copies win, see `recording::read_segments`).
    fn flush(&mut self) -> Result<(), RecorderError> {
        self.writer.flush()?;
        self.state.clear();
        encode_last(
            &mut self.state,
            &self.last,
            &self.robots,
            self.scenery.reference(),
        );
        self.record.commit(self.state.as_slice());
        self.journal.reset();
        self.unflushed = 0;
        self.last_flush = Instant::now();
        Ok(())
    }
}

fn encode_last(
    w: &mut StateWriter,
    last: &BTreeMap<String, (u64, u64)>,
    robots: &[String],
    world: Option<&str>,
) {
    w.u64(last.len() as u64);
    for (topic, (stream, seq)) in last {
        w.bytes(topic.as_bytes()).u64(*stream).u64(*seq);
    }
    w.u64(robots.len() as u64);
    for r in robots {
        w.bytes(r.as_bytes());
    }
    w.bytes(world.unwrap_or_default().as_bytes());
}

/// The checkpoint [`encode_last`] wrote: per topic the stream and last seq, the robots, and
/// the world embedded (if any).
#[derive(Debug, Default, PartialEq)]
struct Checkpoint {
    last: BTreeMap<String, (u64, u64)>,
    robots: Vec<String>,
    world: Option<String>,
}

fn decode_last(bytes: &[u8]) -> Option<Checkpoint> {
    let mut r = StateReader::new(bytes);
    let n = r.u64()?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let topic = String::from_utf8(r.bytes()?.to_vec()).ok()?;
        out.insert(topic, (r.u64()?, r.u64()?));
    }
    let robots = (0..r.u64()?)
        .map(|_| String::from_utf8(r.bytes()?.to_vec()).ok())
        .collect::<Option<Vec<_>>>()?;
    // A checkpoint without the world (a recorder of an older build) is still its runs'.
    let world = r
        .bytes()
        .and_then(|b| String::from_utf8(b.to_vec()).ok())
        .filter(|w| !w.is_empty());
    Some(Checkpoint {
        last: out,
        robots,
        world,
    })
}

/// Creates the first segment of `out` that does not exist yet; returns it and its number. An
/// `out` that exists and is not a regular file (a device) is written into: there is no
/// recording there to overwrite.
fn create_segment(
    out: &Path,
    options: RecordingOptions,
) -> Result<(RecordingWriter, u32), RecordingError> {
    if std::fs::metadata(out).is_ok_and(|m| !m.is_file()) {
        return Ok((options.create(out)?, 0));
    }
    for n in 0..10_000 {
        match options.clone().create_new(recording::segment_path(out, n)) {
            Ok(w) => return Ok((w, n)),
            Err(RecordingError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(e),
        }
    }
    Err(RecordingError::Io {
        path: out.to_path_buf(),
        source: std::io::Error::other("10,000 segments exist already"),
    })
}

/// Says in the record why the recorder stops writing `path`, for `status`: by name when the
/// disk is full (its successor waits for space; what it took and did not write stays in the
/// journal for it).
fn note_failure(record: &Progress, path: &Path, e: &RecorderError) {
    let text = e.to_string();
    let mut cause: Option<&dyn std::error::Error> = Some(e);
    let mut full = false;
    while let Some(c) = cause {
        full |= c
            .downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::StorageFull);
        cause = c.source();
    }
    // mcap wraps the OS's error in its own text.
    full |= text.contains("No space left on device");
    if full {
        record.set_note(&format!(
            "disk full: cannot write {} ({text}); what it took waits in its journal",
            path.display()
        ));
    } else {
        record.set_note(&format!("stopped writing {}: {text}", path.display()));
    }
}

/// Writes what a dead predecessor left in its journal, the messages not already recorded.
fn recover(
    recovered: &journal::Recovered,
    seg: &mut Segment,
    report: &mut Report,
) -> Result<(), RecorderError> {
    fn one<T: Message>(
        topic: &Topic<T>,
        stream: u64,
        bytes: &[u8],
        seg: &mut Segment,
    ) -> Result<Option<T>, RecorderError> {
        if bytes.len() != std::mem::size_of::<T>() {
            return Ok(None);
        }
        let msg: T = bytemuck::pod_read_unaligned(bytes);
        if let Some((id, last)) = seg.last.get(topic.name()) {
            if *id == stream && msg.seq() <= *last {
                return Ok(None); // in the file already
            }
        }
        let ch = seg.writer.channel(topic)?;
        seg.writer.write(ch, &msg)?;
        seg.last
            .insert(topic.name().to_string(), (stream, msg.seq()));
        Ok(Some(msg))
    }
    for (index, bytes) in &recovered.entries {
        let Some((name, stream)) = recovered.topics.get(*index) else {
            continue;
        };
        let written = match AnyTopic::parse(name) {
            Some(AnyTopic::Sensors(t)) => one(&t, *stream, bytes, seg)?.is_some(),
            Some(AnyTopic::Truth(t)) => match one(&t, *stream, bytes, seg)? {
                Some(truth) => {
                    seg.scenery.truth(&mut seg.writer, &truth)?;
                    true
                }
                None => false,
            },
            Some(AnyTopic::Bodies(t)) => match one(&t, *stream, bytes, seg)? {
                Some(b) => {
                    seg.scenery.bodies(&mut seg.writer, &b)?;
                    true
                }
                None => false,
            },
            Some(AnyTopic::Prediction(t)) => one(&t, *stream, bytes, seg)?.is_some(),
            Some(AnyTopic::WheelCommand(t)) => one(&t, *stream, bytes, seg)?.is_some(),
            Some(AnyTopic::Label(t)) => one(&t, *stream, bytes, seg)?.is_some(),
            None => false,
        };
        if written {
            report.recovered += 1;
            report.topics.entry(name.clone()).or_default().messages += 1;
        }
    }
    Ok(())
}

/// Records until SIGINT/SIGTERM, then finishes the file. On a write error the file is left
/// readable up to its last complete chunk and the error returned.
pub fn run(settings: &Settings) -> Result<Report, RecorderError> {
    settings.validate()?;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, "recorder")?;
    let selection = match &settings.topics {
        Selection::All => "all".to_string(),
        Selection::Only(t) => t.join(","),
    };
    let fingerprint = echoloc_schemas::shm::fnv1a(
        format!("recorder {} {selection}", settings.out.display()).as_bytes(),
    );
    let (record, saved) = Progress::open(&config, &settings.name, fingerprint)?;
    let journal_path = journal::path(&config, &settings.name);
    let (journal, recovered) = Journal::open(journal_path.clone(), settings.journal_capacity)
        .map_err(|source| RecorderError::Journal {
            path: journal_path,
            source,
        })?;
    let resumed = saved.is_some();
    let Checkpoint {
        last: saved_last,
        robots: saved_robots,
        world: saved_world,
    } = saved.as_deref().and_then(decode_last).unwrap_or_default();
    if settings.recover_only
        && (!resumed
            || (recovered.entries.is_empty() && unrecorded_tails(&config, &saved_last).is_empty()))
    {
        let mut record = record;
        record.close(Phase::Stopped);
        tracing::info!("recover only: the journal holds nothing to write");
        return Ok(Report::default());
    }
    let (writer, segment) = match create_segment(
        &settings.out,
        RecordingOptions::new().chunk_size(settings.chunk_size),
    ) {
        Ok(w) => w,
        Err(e) => {
            let e = RecorderError::from(e);
            note_failure(&record, &settings.out, &e);
            return Err(e);
        }
    };
    let mut seg = Segment {
        writer,
        journal,
        record,
        last: saved_last.clone(),
        robots: Vec::new(),
        state: StateWriter::new(),
        unflushed: 0,
        last_flush: Instant::now(),
        scenery: Scenery::new(settings.world.clone()),
    };
    let mut report = Report {
        path: seg.writer.path().to_path_buf(),
        segment,
        resumed,
        ..Default::default()
    };
    let mut meta = BTreeMap::from([
        ("segment".to_string(), segment.to_string()),
        (
            "first_segment".to_string(),
            settings
                .out
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        ),
    ]);
    // The run's robots, as the predecessor learned them from its sources.
    for json in saved_robots {
        match echoloc_schemas::Robot::from_json(&json, "the recorder's checkpoint") {
            Ok(robot) => {
                seg.writer.write_robot(&robot)?;
                seg.robots.push(json);
            }
            Err(e) => tracing::error!("a robot of the predecessor's checkpoint: {e}"),
        }
    }
    // The world first (the predecessor's, when the stream names it), so that what the journal
    // held is drawn on the map as the rest is.
    seg.scenery.start(&mut seg.writer)?;
    if let (None, Some(world)) = (&settings.world, &saved_world) {
        seg.scenery.stream_world(&mut seg.writer, world)?;
    }
    if resumed {
        // Only a predecessor that died leaves a journal that counts.
        recover(&recovered, &mut seg, &mut report)?;
        meta.insert("resumed".into(), "true".into());
        meta.insert("recovered_messages".into(), report.recovered.to_string());
        tracing::warn!(
            recovered = report.recovered,
            segment,
            "resuming a recorder that did not end cleanly: wrote what its journal held"
        );
    }
    seg.writer.write_metadata("segment", meta)?;
    if let Err(e) = seg.flush() {
        note_failure(&seg.record, seg.writer.path(), &e);
        return Err(e);
    }
    seg.journal.start();
    seg.record
        .set_note(&format!("recording {}", seg.writer.path().display()));
    tracing::info!(out = %seg.writer.path().display(), segment, "recorder ready");

    let mut subs: Vec<AnySub> = Vec::new();
    seg.record.set_phase(Phase::Running);
    let result = if settings.recover_only {
        // What the producers published after the last message any recorder took: nobody can
        // record it any more (the producers are gone), so it is counted, in the file.
        let tails = unrecorded_tails(&config, &seg.last);
        let gaps: Vec<Gap> = tails
            .iter()
            .map(|(topic, first, n)| Gap {
                topic: topic.clone(),
                first_missing: *first,
                missing: *n,
            })
            .collect();
        for g in &gaps {
            tracing::warn!(
                topic = g.topic,
                first_missing = g.first_missing,
                missing = g.missing,
                "published while no recorder ran: counted as a gap"
            );
            let t = report.topics.entry(g.topic.clone()).or_default();
            t.gaps += 1;
            t.missing += g.missing;
        }
        write_round(&mut [], &gaps, &mut seg)
    } else {
        record_loop(settings, &config, &node, &mut seg, &mut subs)
    };

    for s in &subs {
        let g = s.gaps();
        seg.record.gaps(s.port(), &g);
        let t = report.topics.entry(s.name().to_string()).or_default();
        t.messages += g.received - g.duplicates;
        t.gaps = g.gaps;
        t.missing = g.missing;
        t.duplicates = g.duplicates;
    }
    report.messages = report.topics.values().map(|t| t.messages).sum();
    if let Err(e) = result {
        // Leave what was written readable, and the journal consistent with it.
        if let Err(flush) = seg.flush() {
            tracing::warn!("could not flush the last chunk: {flush}");
        }
        note_failure(&seg.record, seg.writer.path(), &e);
        return Err(e);
    }
    // The record says what the file holds before the subscriptions go: a successor within
    // the run (`ECHOLOC_RESUME`, after a SIGTERM from outside) resumes after the last message
    // written, from the history, neither recording it again nor missing what followed. The
    // subscriptions go before the record closes, so the credit holds the producers until then.
    seg.flush()?;
    drop(std::mem::take(&mut subs));
    let mut stats = BTreeMap::new();
    for (topic, r) in &report.topics {
        stats.insert(
            topic.clone(),
            format!(
                "messages={} gaps={} missing={} duplicates={}",
                r.messages, r.gaps, r.missing, r.duplicates
            ),
        );
    }
    seg.writer.write_metadata("recorder", stats)?;
    let Segment {
        writer,
        mut journal,
        mut record,
        ..
    } = seg;
    writer.finish()?;
    journal.reset();
    record.close(Phase::Stopped);
    report.bytes = std::fs::metadata(&report.path)
        .map(|m| m.len())
        .unwrap_or(0);
    Ok(report)
}

/// Per topic the recorder had: the messages its producer (any progress record on the prefix
/// with that topic's stream as output) published after the last one recorded: (topic, first
/// missing seq, how many).
fn unrecorded_tails(
    config: &Config,
    last: &BTreeMap<String, (u64, u64)>,
) -> Vec<(String, u64, u64)> {
    last.iter()
        .filter_map(|(topic, (stream, seq))| {
            let published = progress::last_published(config, topic, *stream)?;
            (published > *seq).then(|| (topic.clone(), seq + 1, published - seq))
        })
        .collect()
}

/// Writes a round's messages in stamp order and its gaps (flushed at once: a gap must not be
/// lost with the chunk that follows it).
fn write_round(
    taken: &mut [Pending],
    gaps: &[Gap],
    seg: &mut Segment,
) -> Result<(), RecorderError> {
    taken.sort_by_key(Pending::stamp_ns); // stable: equal stamps keep topic order
    for p in taken.iter() {
        p.write(&mut seg.writer)?;
        match p {
            Pending::Truth(_, t) => seg.scenery.truth(&mut seg.writer, t)?,
            Pending::Bodies(_, b) => seg.scenery.bodies(&mut seg.writer, b)?,
            _ => {}
        }
    }
    seg.unflushed += taken.len();
    for g in gaps {
        seg.writer.write_metadata(
            "gap",
            BTreeMap::from([
                ("topic".to_string(), g.topic.clone()),
                ("first_missing".to_string(), g.first_missing.to_string()),
                ("missing".to_string(), g.missing.to_string()),
            ]),
        )?;
    }
    if !gaps.is_empty() {
        seg.flush()?;
    }
    Ok(())
}

/// Drains every subscription once (at most a journal's worth) and writes what came.
fn drain_all(
    subs: &[AnySub],
    seg: &mut Segment,
    pending: &mut Vec<Pending>,
) -> Result<usize, RecorderError> {
    // Room for a full queue of the largest message on every topic, or flush first.
    let reserve = subs.len() * bus::SUBSCRIBER_BUFFER * (16 + LARGEST_MESSAGE);
    if seg.journal.capacity() - seg.journal.used() < reserve {
        seg.flush()?;
    }
    pending.clear();
    let mut last = std::mem::take(&mut seg.last);
    let mut taken = Taken {
        journal: &mut seg.journal,
        pending: std::mem::take(pending),
        gaps: Vec::new(),
        last: &mut last,
    };
    let mut n = 0;
    for s in subs {
        let k = s.drain(bus::SUBSCRIBER_BUFFER, &mut taken)?;
        if k > 0 {
            if let Some((_, seq)) = taken.last.get(s.name()) {
                seg.record.count(s.port(), *seq, 0);
            }
        }
        n += k;
    }
    let Taken {
        pending: mut taken_msgs,
        gaps,
        ..
    } = taken;
    seg.last = last;
    write_round(&mut taken_msgs, &gaps, seg)?;
    *pending = taken_msgs;
    Ok(n)
}

fn record_loop(
    settings: &Settings,
    config: &Config,
    node: &Node<ipc::Service>,
    seg: &mut Segment,
    subs: &mut Vec<AnySub>,
) -> Result<(), RecorderError> {
    let ws_err = |e: &dyn core::fmt::Debug| RecorderError::Iceoryx(format!("waitset: {e:?}"));
    let mut pending = Vec::with_capacity(2 * bus::SUBSCRIBER_BUFFER);
    let mut run_infos: Vec<RunInfo> = Vec::new();
    let mut interval = settings.discovery_interval;
    loop {
        // Subscribe to topics that appeared since the last look.
        let known = subs.len();
        // The bodies before the frames: a lossless source starts once the frames' and the
        // truth's declared consumers are subscribed, and nobody declares the bodies' (they
        // follow the frames); subscribed to after the frames (and the world embedded in
        // between), their first messages could already be past the topic's history.
        let mut found = discover(config)?;
        found.sort_by_key(|t| t.kind() != Kind::Bodies);
        for t in found {
            if !settings.wants(t.name()) || subs.iter().any(|s| s.name() == t.name()) {
                continue;
            }
            let (sub, info) = subscribe_any(node, &t, seg)?;
            tracing::info!(topic = t.name(), "recording");
            if !info.is_empty() && !run_infos.contains(&info) {
                seg.writer
                    .write_metadata("run", info.iter().cloned().collect())?;
                if let Some((_, world)) = info.iter().find(|(k, _)| k == "world") {
                    seg.scenery.stream_world(&mut seg.writer, world)?;
                }
                match info.iter().find(|(k, _)| k == "robot") {
                    Some((_, attr)) => match echoloc_schemas::robot::lookup(config, attr) {
                        Ok(robot) => {
                            let json = robot.to_json();
                            if !seg.robots.contains(&json) {
                                seg.writer.write_robot(&robot)?;
                                seg.robots.push(json);
                                // Durable now, and in the checkpoint for a successor.
                                seg.flush()?;
                            }
                        }
                        // Record the frames anyway (nothing lost); the trainer will say what
                        // the recording lacks.
                        Err(e) => tracing::error!(
                            topic = t.name(),
                            "recording without its robot description: {e}"
                        ),
                    },
                    None => tracing::error!(
                        topic = t.name(),
                        "the source names no robot (no 'robot' attribute): the recording will \
                         not say which robot its frames are from"
                    ),
                }
                run_infos.push(info);
            }
            subs.push(sub);
        }
        // A subscription whose service was replaced under it follows the new one.
        for s in subs.iter_mut() {
            s.reconnect_if_orphaned(node)?;
        }
        // The gaps so far, for `status` while it runs (not only in the report at its end).
        for s in subs.iter() {
            seg.record.gaps(s.port(), &s.gaps());
        }
        seg.record.heartbeat();
        // Look often while topics are appearing, then back off.
        interval = if subs.len() > known {
            settings.discovery_interval
        } else {
            (interval * 2).min(
                settings
                    .max_discovery_interval
                    .max(settings.discovery_interval),
            )
        };

        // Wait on every listener, waking for discovery at the interval; rebuilt when topics
        // are added (the guards borrow the subscriptions).
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| ws_err(&e))?;
        let mut guards = Vec::with_capacity(subs.len());
        for s in subs.iter() {
            guards.push(
                waitset
                    .attach_notification(s.listener())
                    .map_err(|e| ws_err(&e))?,
            );
        }
        let _tick = waitset.attach_interval(interval).map_err(|e| ws_err(&e))?;
        let next_discovery = Instant::now() + interval;
        loop {
            let r = waitset
                .wait_and_process_once(|_| CallbackProgression::Continue)
                .map_err(|e| ws_err(&e))?;
            // Drain until the queues are empty (a round takes at most a queue per topic).
            loop {
                drain_all(subs, seg, &mut pending)?;
                let mut more = false;
                for s in subs.iter() {
                    more |= s.has_pending()?;
                }
                if !more {
                    break;
                }
            }
            if seg.unflushed > 0 && seg.last_flush.elapsed() >= settings.flush_interval {
                seg.flush()?;
            }
            // Only SIGINT/SIGTERM stop it; SIGCONT (after a SIGSTOP) and the like only woke it.
            if r == WaitSetRunResult::TerminationRequest || bus::terminating() {
                // Samples sent before the signal are already queued: take them too.
                drain_all(subs, seg, &mut pending)?;
                tracing::info!("recorder stopping");
                return Ok(());
            }
            if Instant::now() >= next_discovery {
                break;
            }
        }
    }
}

/// The path a recording without an explicit name gets: `recordings/<unix seconds>.mcap`.
pub fn default_path(dir: &Path) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    dir.join(format!("{secs}.mcap"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_last_seqs_round_trip() {
        let last = BTreeMap::from([
            ("echoloc/sensors".to_string(), (7, 41)),
            ("echoloc/prediction/rooms".to_string(), (9, 2)),
        ]);
        let robots = vec![echoloc_schemas::Robot::epuck(0.15).unwrap().to_json()];
        for world in [None, Some("e2-moving")] {
            let mut w = StateWriter::new();
            encode_last(&mut w, &last, &robots, world);
            let want = Checkpoint {
                last: last.clone(),
                robots: robots.clone(),
                world: world.map(str::to_string),
            };
            assert_eq!(decode_last(w.as_slice()), Some(want));
        }
        assert_eq!(decode_last(&[1, 0]), None);
    }

    #[test]
    fn an_existing_recording_is_never_overwritten_the_next_segment_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("live-7.mcap");
        std::fs::write(&out, b"someone's recording").unwrap();
        std::fs::write(dir.path().join("live-7.1.mcap"), b"another").unwrap();
        let (w, n) = create_segment(&out, RecordingOptions::new()).unwrap();
        assert_eq!(n, 2);
        assert_eq!(w.path(), dir.path().join("live-7.2.mcap"));
        w.finish().unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"someone's recording");
        assert_eq!(
            recording::segments(&out),
            vec![
                out.clone(),
                dir.path().join("live-7.1.mcap"),
                dir.path().join("live-7.2.mcap")
            ]
        );
    }
}
