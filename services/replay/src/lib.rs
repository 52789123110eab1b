//! # echoloc-replay: yesterday's data on today's bus (binary `replay`)
//!
//! Reads the `/echoloc/sensors` (and, when present, `/echoloc/truth` and `/echoloc/bodies`)
//! messages of an MCAP recording and publishes them on `echoloc/sensors`, `echoloc/truth` and
//! `echoloc/bodies` with their recorded `seq` and stamps,
//! so that downsamplers, inference services, the monitor and the recorder cannot tell it from
//! the live source. Pace: the recorded one, scaled by a speed factor, or none at all (lossless:
//! as fast as the slowest subscriber allows). The recording's `run` metadata becomes the topic
//! attributes (with `source` = `replay:<file>`), so a recording of a replay says where it came
//! from. A restarted replay (after a crash) resumes after the last frame its predecessor
//! published. A replay that finished is a stream that ended: started again while the consumers of
//! the first one still hold its topics, it is refused (its `seq`s would repeat the first's).
#![warn(missing_docs)]

use echoloc_schemas::bus::{self, BusError, Delivery};
use echoloc_schemas::recording::{Recording, RecordingError};
use echoloc_schemas::source::{SourcePublisher, SourceSpec};
use echoloc_schemas::topic::{self, RUN_INFO_KEYS};
use echoloc_schemas::{Bodies, SensorFrame, Truth};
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
    /// Publishing the frames failed.
    #[error(transparent)]
    Source(#[from] echoloc_schemas::source::SourceError),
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
    /// Bodies messages published (a recording of a world with moving bodies).
    pub bodies: u64,
    /// Wall time, s.
    pub seconds: f64,
    /// Whether SIGINT/SIGTERM ended it early.
    pub interrupted: bool,
}

/// A recording's sensor frames, truth, moving bodies, run info (attribute key, value) and
/// robot.
pub type Loaded = (
    Vec<SensorFrame>,
    Vec<Truth>,
    Vec<Bodies>,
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
    let (robot, frames) = rec.read_robot_frames(&topic::sensors())?;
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
    // The bodies are ground truth too: a replay as a real robot has neither.
    let (truth, bodies) = if settings.no_truth {
        (vec![], vec![])
    } else {
        (rec.read(&topic::truth())?, rec.read(&topic::bodies())?)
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
    Ok((frames, truth, bodies, info, robot))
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
    let (frames, truth, bodies, info, robot) = load(settings)?;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, "replay")?;
    let mut out = SourcePublisher::open(
        &config,
        &node,
        SourceSpec {
            service: "replay",
            robot: &robot,
            run_info: info.iter().map(|(k, v)| (k.as_str(), v.clone())).collect(),
            fingerprint: fingerprint(settings),
            delivery: settings.delivery,
            truth: !truth.is_empty(),
            bodies: !bodies.is_empty(),
            min_subscribers: settings.min_subscribers,
            min_truth_subscribers: settings.min_truth_subscribers,
            stall_timeout: settings.stall_timeout,
            first_seq: (frames[0].seq, truth.first().map_or(0, |t| t.seq)),
            stream_id: None,
        },
    )?;
    let skip = out.resumed().last.map(|(seq, _, _)| seq);
    if let Some(last) = skip {
        tracing::info!(
            "resuming {} after frame {last}, where the previous replay stopped",
            out.resumed().sensors
        );
    }
    if !out.wait_declared(&node, settings.connect_timeout)? {
        return Ok(Report {
            interrupted: true,
            ..Default::default()
        });
    }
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
    let mut b = bodies
        .iter()
        .filter(|b| skip.is_none_or(|s| b.seq > s))
        .peekable();
    let (mut with, mut bodies_with) = (Vec::new(), Vec::new());
    for f in todo {
        let wait = match settings.pace {
            Pace::Unpaced => Duration::ZERO,
            Pace::Speed(s) => {
                let due =
                    Duration::from_secs_f64(f.stamp_ns.saturating_sub(stamp0) as f64 * 1e-9 / s);
                due.saturating_sub(start.elapsed())
            }
        };
        // Truth up to this frame's seq (the recording interleaves them by stamp).
        with.clear();
        while let Some(tr) = t.next_if(|tr| tr.seq <= f.seq) {
            with.push(*tr);
        }
        bodies_with.clear();
        while let Some(body) = b.next_if(|b| b.seq <= f.seq) {
            bodies_with.push(*body);
        }
        // node.wait sleeps and reports SIGINT/SIGTERM.
        if bus::wait_or_stop(&node, wait) || !out.publish_with(f, &with, &bodies_with, &[])? {
            report.interrupted = true;
            break;
        }
        report.sensors += 1;
        report.truth += with.len() as u64;
        report.bodies += bodies_with.len() as u64;
    }
    if let Some(last) = truth.last() {
        out.last_truth_is(last.seq);
    }
    if let Some(last) = bodies.last() {
        out.last_bodies_is(last.seq);
    }
    report.interrupted = out.finish(report.interrupted)?;
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}
