//! # echoloc-replay: yesterday's data on today's bus (binary `replay`)
//!
//! Reads the `/echoloc/sensors` (and, when present, `/echoloc/truth`) messages of an MCAP recording
//! and publishes them on `echoloc/sensors` and `echoloc/truth` with their recorded `seq` and stamps,
//! so that downsamplers, inference services, the monitor and the recorder cannot tell it from
//! the live source. Pace: the recorded one, scaled by a speed factor, or none at all (lossless:
//! as fast as the slowest subscriber allows). The recording's `run` metadata becomes the topic
//! attributes (with `source` = `replay:<file>`), so a recording of a replay says where it came
//! from. A restarted replay (after a crash) resumes after the last frame its predecessor
//! published. A replay that finished is a stream that ended: started again while the consumers of
//! the first one still hold its topics, it is refused (its `seq`s would repeat the first's).
#![warn(missing_docs)]

use echoloc_schemas::bus::{self, BusError, Delivery, PublisherOptions, Stream};
use echoloc_schemas::progress::{self, Direction, Phase, Progress, SourceCheckpoint, StateWriter};
use echoloc_schemas::recording::{Recording, RecordingError};
use echoloc_schemas::topic::{self, RUN_INFO_KEYS};
use echoloc_schemas::{SensorFrame, Truth};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Errors of a replay.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recording cannot be read.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The recording has nothing to replay.
    #[error("{path}: {message}")]
    Data {
        /// The recording.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The progress record cannot be used (another replay runs on the prefix).
    #[error(transparent)]
    Progress(#[from] echoloc_schemas::progress::ProgressError),
    /// The robot description cannot be published.
    #[error(transparent)]
    Robot(#[from] echoloc_schemas::robot::RobotError),
    /// A setting is impossible.
    #[error("invalid {field}: {message}")]
    Setting {
        /// The flag.
        field: &'static str,
        /// What is wrong and what is expected.
        message: String,
    },
}

/// How fast to publish.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// The recorded stamps, divided by this factor (1 = as recorded).
    Speed(f64),
    /// No waiting: as fast as the subscribers allow.
    Unpaced,
}

/// Settings of a replay.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The recording.
    pub recording: PathBuf,
    /// How fast.
    pub pace: Pace,
    /// Live or lossless delivery.
    pub delivery: Delivery,
    /// iceoryx2 prefix of the run.
    pub iox_prefix: Option<String>,
    /// Lossless: subscribers `echoloc/sensors` needs before the first message.
    pub min_subscribers: usize,
    /// Lossless: subscribers `echoloc/truth` needs before the first message.
    pub min_truth_subscribers: usize,
    /// Lossless: how long to wait for them.
    pub connect_timeout: Duration,
    /// Lossless: how long a send may wait for a full subscriber.
    pub stall_timeout: Duration,
    /// Skip truth even if the recording has it.
    pub no_truth: bool,
}

impl Settings {
    /// Recorded pace, live delivery, 1 subscriber, 30 s timeouts.
    pub fn new(recording: impl Into<PathBuf>) -> Settings {
        Settings {
            recording: recording.into(),
            pace: Pace::Speed(1.0),
            delivery: Delivery::Live,
            iox_prefix: None,
            min_subscribers: 1,
            min_truth_subscribers: 1,
            connect_timeout: Duration::from_secs(30),
            stall_timeout: Duration::from_secs(30),
            no_truth: false,
        }
    }
}

/// What a replay published.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Report {
    /// Sensor frames published.
    pub sensors: u64,
    /// Truth messages published.
    pub truth: u64,
    /// Wall time, s.
    pub seconds: f64,
    /// Whether SIGINT/SIGTERM ended it early.
    pub interrupted: bool,
}

/// A recording's sensor frames, truth, run info (attribute key, value) and robot.
pub type Loaded = (
    Vec<SensorFrame>,
    Vec<Truth>,
    Vec<(String, String)>,
    echoloc_schemas::Robot,
);

/// The stream of a recording, checked: sensors (required, non-empty), truth (optional). A
/// recording that was not finished (a crashed recorder) is read up to its last complete chunk,
/// and the log says so.
pub fn load(settings: &Settings) -> Result<Loaded, ReplayError> {
    let path = &settings.recording;
    let rec = Recording::open(path)?.settled()?;
    if !rec.is_complete() {
        tracing::warn!(
            recording = %path.display(),
            "not finished (a crashed recorder?): replaying what it holds up to its last complete chunk"
        );
    }
    // Every frame has the layout of the robot the recording names.
    let (robot, frames) = echoloc_schemas::recording::read_robot_frames(
        std::slice::from_ref(path),
        &topic::sensors(),
    )?;
    let frames = frames.messages;
    if frames.is_empty() {
        return Err(ReplayError::Data {
            path: path.clone(),
            message: format!(
                "no messages on {}: nothing to replay (topics: {:?})",
                topic::sensors().mcap_topic(),
                rec.topics()?.keys().collect::<Vec<_>>()
            ),
        });
    }
    if let Some(w) = frames.windows(2).find(|w| w[1].seq <= w[0].seq) {
        return Err(ReplayError::Data {
            path: path.clone(),
            message: format!(
                "{} goes from seq {} back to {}: a stream never does (two runs in one file?)",
                topic::sensors().mcap_topic(),
                w[0].seq,
                w[1].seq
            ),
        });
    }
    let truth = if settings.no_truth {
        vec![]
    } else {
        rec.read(&topic::truth())?
    };
    let mut info: Vec<(String, String)> = rec.run_info()?.into_iter().collect();
    // `robot` is named again when it is published on this run.
    info.retain(|(k, _)| {
        RUN_INFO_KEYS.contains(&k.as_str())
            && !["source", "delivery", "robot"].contains(&k.as_str())
    });
    info.push(("source".into(), format!("replay:{}", path.display())));
    // A world the recording carries is unpacked, and named by its path there, so the stages
    // downstream (the recorder, the live view) find it on a machine that lacks its files.
    if rec
        .metadata()?
        .iter()
        .any(|(n, m)| n == "world" && m.get("embedded").is_some_and(|v| v == "true"))
    {
        match echoloc_world::bundle::recorded_world(&rec, None) {
            Ok(w) => {
                // Named as recorded if this machine has that world, the same; else by the path
                // it was unpacked to.
                let local = info
                    .iter()
                    .find(|(k, _)| k == "world")
                    .and_then(|(_, r)| {
                        echoloc_world::resolve(r, &echoloc_world::default_worlds_dir()).ok()
                    })
                    .and_then(|p| echoloc_world::World::load(p).ok());
                let same = local.is_some_and(|l| {
                    l.name == w.world.name
                        && echoloc_world::bundle::differences(&l, &w.world).is_none()
                });
                let p = w.world.metadata_path.to_string_lossy().into_owned();
                if !same && p.len() < 256 {
                    info.retain(|(k, _)| k != "world");
                    info.push(("world".into(), p));
                }
            }
            Err(e) => tracing::warn!("the recording's world cannot be unpacked: {e}"),
        }
    }
    Ok((frames, truth, info, robot))
}

/// What makes a replay the same run again: the file (path, size, modification time) and how
/// it is played.
fn fingerprint(settings: &Settings) -> u64 {
    let meta = std::fs::metadata(&settings.recording).ok();
    let modified = meta
        .as_ref()
        .and_then(|m| m.modified().ok())
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    echoloc_schemas::shm::fnv1a(
        format!(
            "replay {} {} {modified} {:?} {} {}",
            settings.recording.display(),
            meta.map_or(0, |m| m.len()),
            settings.pace,
            settings.delivery.name(),
            settings.no_truth
        )
        .as_bytes(),
    )
}

/// Publishes the recording once, then returns (or earlier on SIGINT/SIGTERM). A restarted
/// replay resumes after the last frame its predecessor published.
pub fn run(settings: &Settings) -> Result<Report, ReplayError> {
    if let Pace::Speed(s) = settings.pace {
        if !(s.is_finite() && s > 0.0) {
            return Err(ReplayError::Setting {
                field: "speed",
                message: format!("{s}: expected a positive factor"),
            });
        }
    }
    let (frames, truth, info, robot) = load(settings)?;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let mut attrs: Vec<(&str, String)> =
        info.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
    attrs.push(("robot", echoloc_schemas::robot::publish(&config, &robot)?));
    let node = bus::node(&config, "replay")?;
    let name = progress::service_name("replay");
    let (mut record, saved) = Progress::open(&config, &name, fingerprint(settings))?;
    let mut checkpoint = saved
        .as_deref()
        .and_then(SourceCheckpoint::decode)
        .unwrap_or(SourceCheckpoint {
            sensors: Stream::new(frames[0].seq),
            truth: Stream::new(truth.first().map_or(0, |t| t.seq)),
            last: None,
            state: Vec::new(),
        });
    let lossless = settings.delivery == Delivery::Lossless;
    let options = |n: usize| {
        PublisherOptions::new(settings.stall_timeout)
            .min_subscribers(if lossless { n } else { 0 })
            .retain_as(&name)
    };
    let sensors_pub = topic::sensors()
        .publish(&node, settings.delivery, &attrs, checkpoint.sensors)?
        .publisher(options(settings.min_subscribers))?;
    let truth_pub = if truth.is_empty() {
        None
    } else {
        Some(
            topic::truth()
                .publish(&node, settings.delivery, &attrs, checkpoint.truth)?
                .publisher(options(settings.min_truth_subscribers))?,
        )
    };
    let s_port = record.register(Direction::Output, sensors_pub.name(), checkpoint.sensors.id);
    record.wanted(
        s_port,
        if lossless {
            settings.min_subscribers
        } else {
            0
        },
    );
    let t_port = truth_pub.as_ref().map(|p| {
        let port = record.register(Direction::Output, p.name(), checkpoint.truth.id);
        record.wanted(
            port,
            if lossless {
                settings.min_truth_subscribers
            } else {
                0
            },
        );
        port
    });
    let skip = checkpoint.last.map(|(seq, _, _)| seq);
    if let Some(last) = skip {
        tracing::info!(
            "resuming {} after frame {last}, where the previous replay stopped",
            checkpoint.sensors
        );
    }
    record.set_phase(Phase::WaitingForSubscribers);
    let timeout = settings.connect_timeout;
    let mut go = sensors_pub.wait_declared(&node, settings.min_subscribers, timeout)?;
    if let Some(p) = &truth_pub {
        go = go && p.wait_declared(&node, settings.min_truth_subscribers, timeout)?;
    }
    if !go {
        return Ok(Report {
            interrupted: true,
            ..Default::default()
        });
    }
    record.set_phase(Phase::Running);
    let todo: Vec<&SensorFrame> = frames
        .iter()
        .filter(|f| skip.is_none_or(|s| f.seq > s))
        .collect();
    tracing::info!(
        recording = %settings.recording.display(),
        frames = todo.len(),
        truth = truth.len(),
        "replaying"
    );
    let start = Instant::now();
    let stamp0 = todo.first().map_or(0, |f| f.stamp_ns);
    let mut report = Report::default();
    let mut t = truth
        .iter()
        .filter(|tr| skip.is_none_or(|s| tr.seq > s))
        .peekable();
    let mut state = StateWriter::new();
    let interrupted = |r: Result<(), BusError>| match r {
        Err(BusError::Interrupted) => Ok(true),
        Err(e) => Err(e),
        Ok(()) => Ok(false),
    };
    for f in todo {
        let wait = match settings.pace {
            Pace::Unpaced => Duration::ZERO,
            Pace::Speed(s) => {
                let due =
                    Duration::from_secs_f64(f.stamp_ns.saturating_sub(stamp0) as f64 * 1e-9 / s);
                due.saturating_sub(start.elapsed())
            }
        };
        // node.wait sleeps and reports SIGINT/SIGTERM.
        if bus::wait_or_stop(&node, wait) || interrupted(sensors_pub.send(f))? {
            report.interrupted = true;
            break;
        }
        record.count(s_port, f.seq, f.stamp_ns);
        report.sensors += 1;
        if let (Some(p), Some(port)) = (&truth_pub, t_port) {
            // Truth up to this frame's seq (the recording interleaves them by stamp).
            while let Some(tr) = t.next_if(|tr| tr.seq <= f.seq) {
                if interrupted(p.send(tr))? {
                    report.interrupted = true;
                    break;
                }
                record.count(port, tr.seq, tr.stamp_ns);
                report.truth += 1;
            }
            if report.interrupted {
                break;
            }
        }
        checkpoint.last = Some((f.seq, f.stamp_ns, echoloc_schemas::shm::unix_ns()));
        checkpoint.encode(&mut state);
        record.commit(state.as_slice());
    }
    if !report.interrupted {
        // Its history goes with it: stay until every consumer has taken the last frame (after
        // re-sending what a predecessor retained, if this instance had nothing left to send).
        let mut see_through = sensors_pub
            .resend_retained()
            .and_then(|_| sensors_pub.await_taken(frames[frames.len() - 1].seq));
        if let (Some(p), Some(last)) = (&truth_pub, truth.last()) {
            see_through = see_through
                .and_then(|_| p.resend_retained())
                .and_then(|_| p.await_taken(last.seq));
        }
        report.interrupted = interrupted(see_through)?;
    }
    record.close(if report.interrupted {
        Phase::Stopped
    } else {
        Phase::Finished
    });
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}
