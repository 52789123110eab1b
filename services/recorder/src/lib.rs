//! # echoloc-recorder: every echoloc topic into one MCAP file (binary `recorder`)
//!
//! Subscribes to the topics it is told, by default every `epuck/` topic including ones that
//! appear later (it looks for new services every `discovery_interval`, backing off to
//! `max_discovery_interval` while nothing new appears), and writes each message
//! to MCAP as it arrives (see `echoloc_schemas::recording` for the format). Sequence gaps are
//! logged as they happen and stored in the file's `recorder` metadata at the end; the run's
//! configuration, which the simulator attaches to `epuck/sensors`, becomes the `run` metadata.
//! Chunks are flushed every `flush_interval`, so a crash loses at most that much; SIGINT and
//! SIGTERM end the loop, the last samples are drained and the file is finished.
//!
//! ```no_run
//! let settings = echoloc_recorder::Settings::new("recordings/run.mcap");
//! let report = echoloc_recorder::run(&settings)?;
//! println!("{} messages", report.messages);
//! # Ok::<(), echoloc_recorder::RecorderError>(())
//! ```
#![warn(missing_docs)]

use echoloc_schemas::bus::{self, BusError, SeqEvent, Subscriber};
use echoloc_schemas::recording::{ChannelId, RecordingError, RecordingOptions, RecordingWriter};
use echoloc_schemas::topic::{AnyTopic, RUN_INFO_KEYS};
use echoloc_schemas::{Message, Topic};
use iceoryx2::prelude::*;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as StaticPattern;
use iceoryx2::waitset::WaitSetRunResult;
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
    /// A topic name that is not part of the contract.
    #[error("unknown topic '{0}': expected epuck/sensors, epuck/truth, epuck/sensors/ds<N> or epuck/prediction/<task>")]
    UnknownTopic(String),
    /// iceoryx2 itself failed (listing services, the WaitSet).
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
}

/// Which topics to record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Selection {
    /// Every `epuck/` topic, including ones that appear while recording.
    All,
    /// Just these (recorded once they appear).
    Only(Vec<String>),
}

/// Settings of a recorder run.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The MCAP file to write (truncated if it exists).
    pub out: PathBuf,
    /// Topics to record.
    pub topics: Selection,
    /// iceoryx2 prefix of the run to record.
    pub iox_prefix: Option<String>,
    /// How often to look for new topics.
    pub discovery_interval: Duration,
    /// The longest wait between looks once nothing new has appeared for a while (listing the
    /// services costs CPU: at 50 ms it was most of the recorder's 11 % at the live rate).
    pub max_discovery_interval: Duration,
    /// How often to end the current chunk and push it to the OS.
    pub flush_interval: Duration,
    /// Uncompressed MCAP chunk size, bytes.
    pub chunk_size: u64,
}

impl Settings {
    /// Records every topic into `out`, with the documented defaults: discovery every 50 ms
    /// (doubling up to 1 s while nothing new appears), a flush every second, 1 MiB chunks.
    pub fn new(out: impl Into<PathBuf>) -> Settings {
        Settings {
            out: out.into(),
            topics: Selection::All,
            iox_prefix: None,
            discovery_interval: Duration::from_millis(50),
            max_discovery_interval: Duration::from_secs(1),
            flush_interval: Duration::from_secs(1),
            chunk_size: echoloc_schemas::recording::DEFAULT_CHUNK_SIZE,
        }
    }

    /// Checks the topic names before anything opens.
    pub fn validate(&self) -> Result<(), RecorderError> {
        if let Selection::Only(names) = &self.topics {
            for n in names {
                AnyTopic::parse(n).ok_or_else(|| RecorderError::UnknownTopic(n.clone()))?;
            }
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

/// Per-topic figures of a recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct TopicReport {
    /// Messages written.
    pub messages: u64,
    /// Sequence gaps seen.
    pub gaps: u64,
    /// Messages missing in those gaps.
    pub missing: u64,
    /// Publisher restarts seen (seq went back).
    pub restarts: u64,
}

/// What a recorder run wrote.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Report {
    /// The file.
    pub path: PathBuf,
    /// Messages written.
    pub messages: u64,
    /// Per iceoryx2 topic.
    pub topics: BTreeMap<String, TopicReport>,
    /// Size of the finished file, bytes.
    pub bytes: u64,
}

/// One subscription with its MCAP channel.
struct Recorded<T: Message> {
    sub: Subscriber<T>,
    channel: ChannelId,
}

enum AnySub {
    Sensors(Recorded<echoloc_schemas::SensorFrame>),
    Truth(Recorded<echoloc_schemas::Truth>),
    Prediction(Recorded<echoloc_schemas::Prediction>),
    WheelCommand(Recorded<echoloc_schemas::WheelCommand>),
}

impl AnySub {
    fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service> {
        match self {
            AnySub::Sensors(r) => r.sub.listener(),
            AnySub::Truth(r) => r.sub.listener(),
            AnySub::Prediction(r) => r.sub.listener(),
            AnySub::WheelCommand(r) => r.sub.listener(),
        }
    }

    fn name(&self) -> &str {
        match self {
            AnySub::Sensors(r) => r.sub.name(),
            AnySub::Truth(r) => r.sub.name(),
            AnySub::Prediction(r) => r.sub.name(),
            AnySub::WheelCommand(r) => r.sub.name(),
        }
    }

    fn gaps(&self) -> bus::GapCounter {
        match self {
            AnySub::Sensors(r) => r.sub.gaps(),
            AnySub::Truth(r) => r.sub.gaps(),
            AnySub::Prediction(r) => r.sub.gaps(),
            AnySub::WheelCommand(r) => r.sub.gaps(),
        }
    }

    fn drain(&self, pending: &mut Vec<Pending>) -> Result<usize, RecorderError> {
        match self {
            AnySub::Sensors(r) => drain(r, pending, Pending::Sensors),
            AnySub::Truth(r) => drain(r, pending, Pending::Truth),
            AnySub::Prediction(r) => drain(r, pending, Pending::Prediction),
            AnySub::WheelCommand(r) => drain(r, pending, Pending::WheelCommand),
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
    Prediction(ChannelId, echoloc_schemas::Prediction),
    WheelCommand(ChannelId, echoloc_schemas::WheelCommand),
}

impl Pending {
    fn stamp_ns(&self) -> u64 {
        match self {
            Pending::Sensors(_, m) => m.stamp_ns,
            Pending::Truth(_, m) => m.stamp_ns,
            Pending::Prediction(_, m) => m.stamp_ns,
            Pending::WheelCommand(_, m) => m.stamp_ns,
        }
    }

    fn write(&self, writer: &mut RecordingWriter) -> Result<(), RecordingError> {
        match self {
            Pending::Sensors(c, m) => writer.write(*c, m),
            Pending::Truth(c, m) => writer.write(*c, m),
            Pending::Prediction(c, m) => writer.write(*c, m),
            Pending::WheelCommand(c, m) => writer.write(*c, m),
        }
    }
}

fn drain<T: Message>(
    r: &Recorded<T>,
    pending: &mut Vec<Pending>,
    wrap: fn(ChannelId, T) -> Pending,
) -> Result<usize, RecorderError> {
    let name = r.sub.name();
    r.sub.drain(|msg: &T, event| {
        match event {
            SeqEvent::InOrder => {}
            SeqEvent::Gap { missing } => {
                tracing::warn!(
                    topic = name,
                    missing,
                    seq = msg.seq(),
                    "gap: messages lost before this one"
                )
            }
            SeqEvent::Restart => {
                tracing::warn!(
                    topic = name,
                    seq = msg.seq(),
                    "sequence restarted: publisher restarted"
                )
            }
        }
        pending.push(wrap(r.channel, *msg));
        Ok::<(), RecorderError>(())
    })
}

/// Drains every subscription and writes what came, in stamp order. Returns how many.
fn drain_all(
    subs: &[AnySub],
    pending: &mut Vec<Pending>,
    writer: &mut RecordingWriter,
) -> Result<usize, RecorderError> {
    pending.clear();
    for s in subs {
        s.drain(pending)?;
    }
    pending.sort_by_key(Pending::stamp_ns); // stable: equal stamps keep topic order
    for p in pending.iter() {
        p.write(writer)?;
    }
    Ok(pending.len())
}

/// The run-info attributes a topic's creator attached (key, value).
type RunInfo = Vec<(String, String)>;

fn subscribe<T: Message>(
    node: &Node<ipc::Service>,
    topic: &Topic<T>,
    writer: &mut RecordingWriter,
) -> Result<(Recorded<T>, RunInfo), RecorderError> {
    let channel = topic.open(node)?;
    let attrs = RUN_INFO_KEYS
        .iter()
        .filter_map(|k| channel.attribute(k).map(|v| (k.to_string(), v)))
        .collect();
    let sub = channel.subscriber()?;
    let id = writer.channel(topic)?;
    Ok((Recorded { sub, channel: id }, attrs))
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

/// Records until SIGINT/SIGTERM, then finishes the file. On a write error the file is left
/// readable up to its last complete chunk and the error returned.
pub fn run(settings: &Settings) -> Result<Report, RecorderError> {
    settings.validate()?;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, "recorder")?;
    let mut writer = RecordingOptions::new()
        .chunk_size(settings.chunk_size)
        .create(&settings.out)?;
    tracing::info!(out = %settings.out.display(), "recorder ready");

    let mut subs: Vec<AnySub> = Vec::new();
    let result = record(settings, &config, &node, &mut writer, &mut subs);

    let mut report = Report {
        path: settings.out.clone(),
        ..Default::default()
    };
    for s in &subs {
        let g = s.gaps();
        report.topics.insert(
            s.name().to_string(),
            TopicReport {
                messages: g.received,
                gaps: g.gaps,
                missing: g.missing,
                restarts: g.restarts,
            },
        );
        report.messages += g.received;
    }
    if let Err(e) = result {
        // Leave what was written readable: end the chunk being filled, if the disk lets us.
        if let Err(flush) = writer.flush() {
            tracing::warn!("could not flush the last chunk: {flush}");
        }
        return Err(e);
    }
    let mut stats = BTreeMap::new();
    for (topic, r) in &report.topics {
        stats.insert(
            topic.clone(),
            format!(
                "messages={} gaps={} missing={} restarts={}",
                r.messages, r.gaps, r.missing, r.restarts
            ),
        );
    }
    writer.write_metadata("recorder", stats)?;
    writer.finish()?;
    report.bytes = std::fs::metadata(&settings.out)
        .map(|m| m.len())
        .unwrap_or(0);
    Ok(report)
}

fn record(
    settings: &Settings,
    config: &Config,
    node: &Node<ipc::Service>,
    writer: &mut RecordingWriter,
    subs: &mut Vec<AnySub>,
) -> Result<(), RecorderError> {
    let ws_err = |e: &dyn core::fmt::Debug| RecorderError::Iceoryx(format!("waitset: {e:?}"));
    let mut last_flush = Instant::now();
    let mut unflushed = 0usize;
    let mut pending = Vec::with_capacity(2 * bus::SUBSCRIBER_BUFFER);
    let mut run_infos: Vec<RunInfo> = Vec::new();
    let mut interval = settings.discovery_interval;
    loop {
        // Subscribe to topics that appeared since the last look.
        let known = subs.len();
        for t in discover(config)? {
            if !settings.wants(t.name()) || subs.iter().any(|s| s.name() == t.name()) {
                continue;
            }
            let (sub, info) = match &t {
                AnyTopic::Sensors(t) => {
                    subscribe(node, t, writer).map(|(r, i)| (AnySub::Sensors(r), i))
                }
                AnyTopic::Truth(t) => {
                    subscribe(node, t, writer).map(|(r, i)| (AnySub::Truth(r), i))
                }
                AnyTopic::Prediction(t) => {
                    subscribe(node, t, writer).map(|(r, i)| (AnySub::Prediction(r), i))
                }
                AnyTopic::WheelCommand(t) => {
                    subscribe(node, t, writer).map(|(r, i)| (AnySub::WheelCommand(r), i))
                }
            }?;
            tracing::info!(topic = t.name(), "recording");
            if !info.is_empty() && !run_infos.contains(&info) {
                writer.write_metadata("run", info.iter().cloned().collect())?;
                run_infos.push(info);
            }
            subs.push(sub);
        }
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
            unflushed += drain_all(subs, &mut pending, writer)?;
            if unflushed > 0 && last_flush.elapsed() >= settings.flush_interval {
                writer.flush()?;
                last_flush = Instant::now();
                unflushed = 0;
            }
            if matches!(
                r,
                WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
            ) {
                // Samples sent before the signal are already queued: take them too.
                drain_all(subs, &mut pending, writer)?;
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
