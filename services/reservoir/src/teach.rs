//! A person's labelling tool (binary `teach`): labels the frames the robot senses from now on
//! with one class, on `echoloc/teach/<task>`, for a learning inference service
//! (`reservoir --learn-from labels`). Put the robot at a place, run `teach --task locations
//! --label 5`, stop it (Ctrl-C, or `--frames N`) when the robot leaves.
//!
//! It follows `echoloc/sensors` as an observer and sends one [`Label`] per `every` frames,
//! covering the frames since the last one, and the rest when it stops. The teaching topic
//! names the sensor stream it labels (`sensors_stream`), so a learning service takes its
//! labels only for that run. While a learning service holds the topic, the next `teach` goes
//! on with its stream, after the last label this one sent (its progress record, `teach-<task>`,
//! counts them).

use echoloc_schemas::bus::{self, BusError, Delivery, PublisherOptions, Stream, SubscribeFrom};
use echoloc_schemas::progress::{self, Direction, Phase, Progress, ProgressError};
use echoloc_schemas::{topic, Label, SensorFrame, Task};
use std::time::Duration;

/// Errors of the labelling tool.
#[derive(Debug, thiserror::Error)]
pub enum TeachError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The progress record cannot be used (another `teach` of this task runs).
    #[error(transparent)]
    Progress(#[from] ProgressError),
    /// The teaching topic labels another run's frames.
    #[error("{topic} labels the frames of sensor stream {theirs}, but the robot now streams {ours}: stop the learning service that still holds it, then label again")]
    AnotherRun {
        /// The teaching topic.
        topic: String,
        /// The sensor stream it names.
        theirs: String,
        /// The sensor stream now.
        ours: String,
    },
    /// A setting is impossible.
    #[error("invalid {field}: {message}")]
    Config {
        /// The flag.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// `--frames` are labelled (not an error: ends the loop).
    #[error("done")]
    Done,
}

/// Settings of a labelling run.
#[derive(Debug, Clone)]
pub struct TeachSettings {
    /// The task the label is of.
    pub task: Task,
    /// The class (an index in the task's class list), or −1 (none).
    pub label: i32,
    /// Label this many frames, then stop (`None`: until SIGINT/SIGTERM).
    pub frames: Option<u64>,
    /// Frames per label message.
    pub every: u64,
    /// iceoryx2 prefix of the run.
    pub iox_prefix: Option<String>,
    /// How long to wait for the robot's sensor topic.
    pub connect_timeout: Duration,
}

/// What a labelling run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TeachReport {
    /// Frames labelled.
    pub frames: u64,
    /// Label messages sent.
    pub labels: u64,
    /// The first and last frame labelled.
    pub range: Option<(u64, u64)>,
}

/// Labels frames until `settings.frames` are or SIGINT/SIGTERM.
pub fn run(settings: &TeachSettings) -> Result<TeachReport, TeachError> {
    if settings.label < -1 || settings.label >= echoloc_schemas::MAX_CLASSES as i32 {
        return Err(TeachError::Config {
            field: "label",
            message: format!(
                "{}: expected -1 (none) or a class from 0 to {}",
                settings.label,
                echoloc_schemas::MAX_CLASSES - 1
            ),
        });
    }
    if settings.every == 0 || settings.frames == Some(0) {
        return Err(TeachError::Config {
            field: "every / frames",
            message: "0: expected at least 1 frame".into(),
        });
    }
    let task = settings.task;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, &format!("teach-{task}"))?;
    let name = progress::service_name(&format!("teach-{task}"));
    let fingerprint = echoloc_schemas::shm::fnv1a(format!("teach task={task}").as_bytes());
    let sensors = match topic::sensors().open_when_created(&node, settings.connect_timeout) {
        Err(BusError::Interrupted) => return Ok(TeachReport::default()),
        other => other?,
    };
    let ours = topic::sensors_stream_value(sensors.stream().map_or(0, |s| s.id));
    let teach_topic = topic::teach(task);
    // A teaching topic a learning service still holds goes on: its stream, after the last
    // label a predecessor sent on it (its record says which; read before ours starts afresh).
    let (stream, mut next_seq) = if teach_topic.exists(&node)? {
        let existing = teach_topic.open(&node)?;
        let theirs = existing
            .attribute(topic::SENSORS_STREAM)
            .unwrap_or_default();
        if theirs != ours {
            return Err(TeachError::AnotherRun {
                topic: teach_topic.name().to_string(),
                theirs,
                ours,
            });
        }
        let stream = existing.stream().unwrap_or(Stream::new(0));
        let next = progress::last_published(&config, teach_topic.name(), stream.id)
            .map_or(stream.first_seq, |s| s + 1);
        (stream, next)
    } else {
        (Stream::new(0), 0)
    };
    let (mut record, _) = Progress::open(&config, &name, fingerprint)?;
    let port = record.register(Direction::Output, teach_topic.name(), stream.id);
    let publisher = teach_topic
        .publish(
            &node,
            Delivery::Live,
            &[(topic::SENSORS_STREAM, ours.clone())],
            stream,
        )?
        .publisher(PublisherOptions::new(settings.connect_timeout))?;
    let mut sub = sensors.subscriber(SubscribeFrom::Observe)?;
    record.set_phase(Phase::Running);
    tracing::info!(
        label = settings.label,
        "labelling the frames of sensor stream {ours} on {}",
        teach_topic.name()
    );
    let mut report = TeachReport::default();
    let mut pending: Option<(u64, u64, u64)> = None; // first, last, stamp of last
    let mut send = |pending: &mut Option<(u64, u64, u64)>,
                    report: &mut TeachReport,
                    record: &mut Progress|
     -> Result<(), TeachError> {
        if let Some((first, last, stamp_ns)) = pending.take() {
            publisher.send(&Label {
                seq: next_seq,
                stamp_ns,
                first_frame: first,
                last_frame: last,
                task: task as u32,
                label: settings.label,
            })?;
            record.count(port, next_seq, stamp_ns);
            next_seq += 1;
            report.labels += 1;
        }
        Ok(())
    };
    let result = bus::consume(
        &node,
        &mut sub,
        Duration::from_millis(200),
        |f: &SensorFrame, _| {
            let p = pending.get_or_insert((f.seq, f.seq, f.stamp_ns));
            (p.1, p.2) = (f.seq, f.stamp_ns);
            report.frames += 1;
            report.range = Some((report.range.map_or(f.seq, |r| r.0), f.seq));
            let done = settings.frames.is_some_and(|n| report.frames >= n);
            if done || p.1 - p.0 + 1 >= settings.every {
                send(&mut pending, &mut report, &mut record)?;
            }
            if done {
                return Err(TeachError::Done);
            }
            Ok(())
        },
        |_| Ok(()),
    );
    match result {
        Ok(()) | Err(TeachError::Done) => {}
        Err(e) => return Err(e),
    }
    send(&mut pending, &mut report, &mut record)?;
    // The learning service takes the last label on its next wake-up; a live topic keeps it.
    publisher.update_connections()?;
    record.close(Phase::Stopped);
    Ok(report)
}
