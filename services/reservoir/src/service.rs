//! The inference service (binary `reservoir`): `epuck/sensors/ds<d_t>` in, one [`Prediction`] per
//! downsampled frame out on `epuck/prediction/<task>`, through [`Predictor`], the trainer's code.
//!
//! The model is checked against the stream before anything is consumed (input size, d_t, the
//! number of classes a [`Prediction`] holds). A new model is loaded on SIGHUP or when the model
//! file changes (checked every `watch_interval`); it must be for the same task and d_t, else it
//! is refused and the old one keeps running. A new model restarts the reservoir from x = 0, as
//! in training; so does a restarted upstream (the downsampled `seq` going back).

use crate::model::{Model, ModelError, Predictor};
use echoloc_schemas::bus::{self, BusError, Delivery, GapCounter, SeqEvent};
use echoloc_schemas::{topic, Prediction, SensorFrame, Task, MAX_CLASSES, NONE, NUM_INPUTS};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime};

/// Errors of the inference service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The model file cannot be used.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The model does not fit the stream.
    #[error("{path}: {message}")]
    Mismatch {
        /// The model file.
        path: PathBuf,
        /// What does not fit.
        message: String,
    },
}

/// Settings of an inference service run.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The model file.
    pub model: PathBuf,
    /// The downsampled stream to consume; `None`: the model's d_t.
    pub d_t: Option<u32>,
    /// iceoryx2 prefix of the run.
    pub iox_prefix: Option<String>,
    /// How long to wait for the input topic (and, lossless, for subscribers).
    pub connect_timeout: Duration,
    /// Lossless: how long a send may wait for a full subscriber.
    pub stall_timeout: Duration,
    /// Lossless: subscribers the output needs before input is consumed.
    pub min_subscribers: usize,
    /// How often to look at the model file's modification time and log the counts.
    pub watch_interval: Duration,
}

impl Settings {
    /// Defaults: the model's d_t, 30 s timeouts, 1 subscriber, the model file checked every 1 s.
    pub fn new(model: impl Into<PathBuf>) -> Settings {
        Settings {
            model: model.into(),
            d_t: None,
            iox_prefix: None,
            connect_timeout: Duration::from_secs(30),
            stall_timeout: Duration::from_secs(30),
            min_subscribers: 1,
            watch_interval: Duration::from_secs(1),
        }
    }
}

/// Percentiles of a duration, µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Timing {
    /// Median.
    pub p50: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

impl Timing {
    fn of(ns: &mut [u32]) -> Timing {
        if ns.is_empty() {
            return Timing::default();
        }
        ns.sort_unstable();
        let at = |q: f64| {
            let rank = ((q * ns.len() as f64).ceil() as usize).clamp(1, ns.len());
            ns[rank - 1] as f64 / 1e3
        };
        Timing {
            p50: at(0.5),
            p99: at(0.99),
            max: at(1.0),
        }
    }
}

impl core::fmt::Display for Timing {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "p50 {:.1} / p99 {:.1} / max {:.1} us",
            self.p50, self.p99, self.max
        )
    }
}

/// What a run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Report {
    /// Downsampled frames received and the gaps in their `seq`.
    pub input: GapCounter,
    /// Predictions published.
    pub predictions: u64,
    /// Models loaded after the first.
    pub reloads: u64,
    /// New model files refused (the old model kept running).
    pub refused_reloads: u64,
    /// Time of one prediction: normalisation, reservoir step, readout, winner-take-all.
    pub step: Timing,
    /// Time of publishing it (loan, copy into shared memory, send, notify).
    pub send: Timing,
}

/// Durations kept for the report's percentiles (beyond: not recorded).
const TIMED: usize = 1 << 20;

/// Checks that `model` can serve the downsampled stream of factor `d_t`.
pub fn check_model(path: &Path, model: &Model, d_t: u32) -> Result<(), ServiceError> {
    let bad = |message: String| {
        Err(ServiceError::Mismatch {
            path: path.to_path_buf(),
            message,
        })
    };
    if model.reservoir.inputs() != NUM_INPUTS {
        return bad(format!(
            "the model takes {} inputs; the stream carries {NUM_INPUTS} (8 proximities, 2 wheel speeds)",
            model.reservoir.inputs()
        ));
    }
    if model.d_t != d_t {
        return bad(format!(
            "the model was trained with d_t = {}; the stream epuck/sensors/ds{d_t} has d_t = {d_t}",
            model.d_t
        ));
    }
    if model.class_names.len() > MAX_CLASSES {
        return bad(format!(
            "{} classes; a Prediction holds at most {MAX_CLASSES}",
            model.class_names.len()
        ));
    }
    Ok(())
}

/// Loads and checks a model for the stream of factor `d_t`.
pub fn load_model(path: &Path, d_t: Option<u32>) -> Result<Model, ServiceError> {
    let model = Model::load(path)?;
    check_model(path, &model, d_t.unwrap_or(model.d_t))?;
    Ok(model)
}

static RELOAD: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sighup(_: libc::c_int) {
    RELOAD.store(true, Ordering::Relaxed);
}

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

/// The prediction of one downsampled frame.
pub fn prediction(
    seq: u64,
    frame: &SensorFrame,
    (task, d_t): (Task, u32),
    scores: &[f32],
    winner: Option<usize>,
) -> Prediction {
    let d = d_t as u64;
    let mut p = Prediction {
        seq,
        // Block k covers raw frames k·d_t .. (k+1)·d_t − 1 (see echoloc-downsampler).
        frame_seq: (frame.seq + 1) * d - 1,
        stamp_ns: frame.stamp_ns,
        task: task as u32,
        num_classes: scores.len() as u32,
        winner: winner.map_or(NONE, |w| w as i32),
        frames_covered: d_t,
        ..Default::default()
    };
    p.scores[..scores.len()].copy_from_slice(scores);
    p
}

/// Runs until SIGINT/SIGTERM (after predicting what is queued).
pub fn run(settings: &Settings) -> Result<Report, ServiceError> {
    let model = load_model(&settings.model, settings.d_t)?;
    let (task, d_t) = (model.task, model.d_t);
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe { libc::signal(libc::SIGHUP, on_sighup as *const () as libc::sighandler_t) };
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, &format!("reservoir-{task}"))?;
    let in_topic = topic::downsampled(d_t);
    let input = match in_topic.open_when_created(&node, settings.connect_timeout) {
        Err(BusError::Interrupted) => return Ok(Report::default()),
        other => other?,
    };
    if let Some(v) = input.attribute("d_t") {
        if v != d_t.to_string() {
            return Err(ServiceError::Mismatch {
                path: settings.model.clone(),
                message: format!("{} says d_t = {v}; the model has {d_t}", in_topic.name()),
            });
        }
    }
    let delivery = input.delivery();
    let out_topic = topic::prediction(task);
    let output = out_topic.publish(
        &node,
        delivery,
        &[("model", settings.model.display().to_string())],
    )?;
    let publisher = output.publisher(settings.stall_timeout)?;
    if delivery == Delivery::Lossless && settings.min_subscribers > 0 {
        match output.wait_for_subscribers(&node, settings.min_subscribers, settings.connect_timeout)
        {
            Err(BusError::Interrupted) => return Ok(Report::default()),
            other => other?,
        }
        publisher.update_connections()?;
    }
    let sub = input.subscriber()?;
    tracing::info!(
        model = %settings.model.display(),
        %task,
        d_t,
        neurons = model.reservoir.neurons(),
        delivery = delivery.name(),
        "predicting {} from {}",
        out_topic.name(),
        in_topic.name()
    );
    let mut stamp = modified(&settings.model);
    // The tick replaces the predictor that the messages use.
    let state = std::cell::RefCell::new((Predictor::new(Box::new(model)), Report::default()));
    let (mut step_ns, mut send_ns) = (Vec::with_capacity(4096), Vec::with_capacity(4096));
    bus::consume(
        &sub,
        settings.watch_interval,
        |frame, event| {
            let (predictor, report) = &mut *state.borrow_mut();
            match event {
                SeqEvent::InOrder => {}
                SeqEvent::Gap { missing } => tracing::warn!(
                    missing,
                    seq = frame.seq,
                    "gap: downsampled frames lost before this one"
                ),
                SeqEvent::Restart => {
                    tracing::warn!(
                        seq = frame.seq,
                        "downsampled seq went back (upstream restarted): reservoir reset to x = 0"
                    );
                    predictor.reset();
                }
            }
            let t0 = std::time::Instant::now();
            let (scores, winner) = predictor.step(&frame.inputs());
            let p = prediction(report.predictions, frame, (task, d_t), scores, winner);
            let t1 = std::time::Instant::now();
            publisher.send(&p)?;
            if step_ns.len() < TIMED {
                step_ns.push((t1 - t0).as_nanos().min(u32::MAX as u128) as u32);
                send_ns.push(t1.elapsed().as_nanos().min(u32::MAX as u128) as u32);
            }
            report.predictions += 1;
            Ok::<(), ServiceError>(())
        },
        || {
            let (predictor, report) = &mut *state.borrow_mut();
            let now = modified(&settings.model);
            let hup = RELOAD.swap(false, Ordering::Relaxed);
            if hup || (now.is_some() && now != stamp) {
                stamp = now;
                match load_model(&settings.model, Some(d_t)) {
                    Ok(m) if m.task == task => {
                        *predictor = Predictor::new(Box::new(m));
                        report.reloads += 1;
                        tracing::info!(
                            model = %settings.model.display(),
                            reason = if hup { "SIGHUP" } else { "file changed" },
                            "new model loaded; reservoir restarts from x = 0"
                        );
                    }
                    Ok(m) => {
                        report.refused_reloads += 1;
                        tracing::error!(
                            "new model {} is for task {}, this service serves {task}: keeping the old model",
                            settings.model.display(),
                            m.task
                        );
                    }
                    Err(e) => {
                        report.refused_reloads += 1;
                        tracing::error!("new model refused, keeping the old one: {e}");
                    }
                }
            }
            tracing::info!(
                frames = sub.gaps().received,
                predictions = report.predictions,
                gaps = sub.gaps().gaps,
                "counts"
            );
            Ok(())
        },
    )?;
    let (_, mut report) = state.into_inner();
    report.input = sub.gaps();
    report.step = Timing::of(&mut step_ns);
    report.send = Timing::of(&mut send_ns);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::esn::{Reservoir, ReservoirConfig};
    use crate::model::Normalizer;
    use crate::readout::Readout;

    fn model(inputs: usize, classes: usize) -> Model {
        let reservoir = Reservoir::build(&ReservoirConfig {
            neurons: 20,
            inputs,
            ..Default::default()
        })
        .unwrap();
        Model {
            task: Task::Rooms,
            d_t: 20,
            class_names: (0..classes).map(|c| c.to_string()).collect(),
            allow_none: false,
            reservoir,
            readout: Readout::from_weights(20, classes, vec![0.0; classes * 21]).unwrap(),
            normalizer: Normalizer {
                mean: vec![0.0; inputs],
                std: vec![1.0; inputs],
            },
            provenance: Default::default(),
        }
    }

    #[test]
    fn a_model_that_does_not_fit_the_stream_is_refused_with_the_reason() {
        let p = Path::new("m.safetensors");
        assert!(check_model(p, &model(NUM_INPUTS, 4), 20).is_ok());
        let e = check_model(p, &model(9, 4), 20).unwrap_err().to_string();
        assert!(
            e.contains("m.safetensors") && e.contains("takes 9 inputs"),
            "{e}"
        );
        let e = check_model(p, &model(NUM_INPUTS, 4), 10)
            .unwrap_err()
            .to_string();
        assert!(e.contains("d_t = 20") && e.contains("ds10"), "{e}");
        let e = check_model(p, &model(NUM_INPUTS, 65), 20)
            .unwrap_err()
            .to_string();
        assert!(e.contains("65 classes"), "{e}");
    }

    #[test]
    fn a_prediction_covers_its_blocks_raw_frames() {
        let frame = SensorFrame {
            seq: 3,
            stamp_ns: 77,
            ..Default::default()
        };
        let p = prediction(5, &frame, (Task::Locations, 10), &[0.5, -1.0], Some(0));
        assert_eq!((p.seq, p.frame_seq, p.stamp_ns), (5, 39, 77));
        assert_eq!(
            (p.task, p.num_classes, p.winner, p.frames_covered),
            (1, 2, 0, 10)
        );
        assert_eq!(&p.scores[..3], &[0.5, -1.0, 0.0]);
        let none = prediction(0, &frame, (Task::Events, 15), &[-0.5], None);
        assert_eq!(none.winner, NONE);
    }
}
