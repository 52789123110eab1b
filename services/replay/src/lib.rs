//! # echoloc-replay: yesterday's data on today's bus (binary `replay`)
//!
//! Reads the `/epuck/sensors` (and, when present, `/epuck/truth`) messages of an MCAP recording
//! and publishes them on `epuck/sensors` and `epuck/truth` with their recorded `seq` and stamps,
//! so that downsamplers, inference services, the monitor and the recorder cannot tell it from
//! the live source. Pace: the recorded one, scaled by a speed factor, or none at all (lossless:
//! as fast as the slowest subscriber allows). The recording's `run` metadata becomes the topic
//! attributes (with `source` = `replay:<file>`), so a recording of a replay says where it came
//! from.
#![warn(missing_docs)]

use echoloc_schemas::bus::{self, BusError, Delivery};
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
    /// Lossless: subscribers `epuck/sensors` needs before the first message.
    pub min_subscribers: usize,
    /// Lossless: subscribers `epuck/truth` needs before the first message.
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

/// A recording's sensor frames, truth and run info (attribute key, value).
pub type Loaded = (Vec<SensorFrame>, Vec<Truth>, Vec<(String, String)>);

/// The stream of a recording, checked: sensors (required, non-empty), truth (optional).
pub fn load(settings: &Settings) -> Result<Loaded, ReplayError> {
    let path = &settings.recording;
    let rec = Recording::open(path)?;
    let frames = rec.read(&topic::sensors())?;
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
    let truth = if settings.no_truth {
        vec![]
    } else {
        rec.read(&topic::truth())?
    };
    let mut info: Vec<(String, String)> = rec.run_info()?.into_iter().collect();
    info.retain(|(k, _)| RUN_INFO_KEYS.contains(&k.as_str()) && k != "source" && k != "delivery");
    info.push(("source".into(), format!("replay:{}", path.display())));
    info.push(("delivery".into(), settings.delivery.name().into()));
    Ok((frames, truth, info))
}

/// Publishes the recording once, then returns (or earlier on SIGINT/SIGTERM).
pub fn run(settings: &Settings) -> Result<Report, ReplayError> {
    if let Pace::Speed(s) = settings.pace {
        if !(s.is_finite() && s > 0.0) {
            return Err(ReplayError::Setting {
                field: "speed",
                message: format!("{s}: expected a positive factor"),
            });
        }
    }
    let (frames, truth, info) = load(settings)?;
    let attrs: Vec<(&str, String)> = info.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, "replay")?;
    let sensors = topic::sensors().publish(&node, settings.delivery, &attrs)?;
    let sensors_pub = sensors.publisher(settings.stall_timeout)?;
    let truth_ch = if truth.is_empty() {
        None
    } else {
        Some(topic::truth().publish(&node, settings.delivery, &attrs)?)
    };
    let truth_pub = truth_ch
        .as_ref()
        .map(|c| c.publisher(settings.stall_timeout))
        .transpose()?;
    if settings.delivery == Delivery::Lossless && settings.min_subscribers > 0 {
        let channels = [Some(sensors.name()), truth_ch.as_ref().map(|c| c.name())];
        tracing::info!(
            "lossless: waiting for {} subscriber(s) on {:?}",
            settings.min_subscribers,
            channels.iter().flatten().collect::<Vec<_>>()
        );
        let wait = |r: Result<(), BusError>| match r {
            Err(BusError::Interrupted) => Ok(false),
            Err(e) => Err(e),
            Ok(()) => Ok(true),
        };
        let mut go = wait(sensors.wait_for_subscribers(
            &node,
            settings.min_subscribers,
            settings.connect_timeout,
        ))?;
        if let Some(c) = &truth_ch {
            go = go
                && wait(c.wait_for_subscribers(
                    &node,
                    settings.min_truth_subscribers,
                    settings.connect_timeout,
                ))?;
        }
        if !go {
            return Ok(Report {
                interrupted: true,
                ..Default::default()
            });
        }
        sensors_pub.update_connections()?;
        if let Some(p) = &truth_pub {
            p.update_connections()?;
        }
    }
    tracing::info!(
        recording = %settings.recording.display(),
        frames = frames.len(),
        truth = truth.len(),
        "replaying"
    );
    let start = Instant::now();
    let stamp0 = frames[0].stamp_ns;
    let mut report = Report::default();
    let mut t = truth.iter().peekable();
    for f in &frames {
        let wait = match settings.pace {
            Pace::Unpaced => Duration::ZERO,
            Pace::Speed(s) => {
                let due =
                    Duration::from_secs_f64(f.stamp_ns.saturating_sub(stamp0) as f64 * 1e-9 / s);
                due.saturating_sub(start.elapsed())
            }
        };
        // node.wait sleeps and reports SIGINT/SIGTERM.
        if node.wait(wait).is_err() {
            report.interrupted = true;
            break;
        }
        sensors_pub.send(f)?;
        report.sensors += 1;
        if let Some(p) = &truth_pub {
            // Truth up to this frame's seq (the recording interleaves them by stamp).
            while let Some(tr) = t.next_if(|tr| tr.seq <= f.seq) {
                p.send(tr)?;
                report.truth += 1;
            }
        }
    }
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}
