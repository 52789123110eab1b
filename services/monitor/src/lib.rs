//! # echoloc-monitor: is it working? (binary `monitor`)
//!
//! Subscribes to `echoloc/sensors`, `echoloc/truth` (when a simulator or replay publishes it) and
//! every `echoloc/prediction/<task>`, and shows every `interval`: the frame and prediction rates,
//! the gaps, each task's accuracy over the last `window` raw frames and overall (scored the
//! paper's way, every raw frame a prediction covers against that frame's truth), and the
//! end-to-end latency: from receiving a raw sensor frame to receiving the prediction that covers
//! it (both seen by the monitor, so one transport hop less than publication to prediction).

#![warn(missing_docs)]

use echoloc_schemas::bus::{self, BusError, SubscribeFrom, Subscriber};
use echoloc_schemas::{topic, Prediction, SensorFrame, Task, Truth};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::time::{Duration, Instant};

/// Errors of the monitor.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// iceoryx2 itself failed (the WaitSet).
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
}

/// Settings of the monitor.
#[derive(Debug, Clone)]
pub struct Settings {
    /// iceoryx2 prefix of the run.
    pub iox_prefix: Option<String>,
    /// How often to show the figures.
    pub interval: Duration,
    /// Raw frames in the rolling accuracy.
    pub window: usize,
    /// Stop after this long (`None`: at SIGINT/SIGTERM).
    pub duration: Option<Duration>,
    /// The robot's id in its fleet, shown with its description (the stream does not carry it).
    pub robot_id: Option<String>,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            iox_prefix: None,
            interval: Duration::from_secs(1),
            window: 1000,
            duration: None,
            robot_id: None,
        }
    }
}

/// Figures of one task.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TaskFigures {
    /// Predictions received.
    pub predictions: u64,
    /// Gaps in their seq, and predictions missing in them.
    pub gaps: u64,
    /// Predictions missing in the gaps.
    pub missing: u64,
    /// Raw frames scored against truth, and how many were right.
    pub scored: u64,
    /// Raw frames right.
    pub correct: u64,
    /// Raw frames a prediction covered whose truth was not there to score them against (a
    /// source without truth, or truth that came before the monitor or was lost).
    pub unscored: u64,
    /// Accuracy over the last `window` scored raw frames.
    pub rolling_accuracy: Option<f64>,
    /// Accuracy over all scored raw frames.
    pub accuracy: Option<f64>,
    /// Latency percentiles (p50, p99, max) over the last [`LATENCIES_KEPT`] predictions, ms
    /// (recent: an outage shows while it is recent, not for the rest of the run).
    pub latency_ms: Option<(f64, f64, f64)>,
    /// Predictions whose raw-frame range is impossible (`frame_seq + 1 < frames_covered`, or
    /// more than [`MAX_COVERED`] frames): not scored.
    pub malformed: u64,
    /// Predictions per second over the last interval.
    pub rate_hz: f64,
    /// The latest prediction's online updates (a learning service's; 0: a trained readout).
    pub updates: u64,
    /// The latest prediction's classes (a learning service's grow as labels name new ones).
    pub classes: u32,
}

/// Everything the monitor shows.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Figures {
    /// The robot's id in its fleet, if it is a fleet's.
    pub robot_id: Option<String>,
    /// The robot the frames are from (its description's summary), once the sensor topic is
    /// there.
    pub robot: Option<String>,
    /// Raw sensor frames received, and gaps.
    pub sensors: u64,
    /// Gaps in the sensor seq.
    pub sensor_gaps: u64,
    /// Sensor frames missing in them.
    pub sensor_missing: u64,
    /// Sensor frames per second over the last interval.
    pub sensor_rate_hz: f64,
    /// Truth messages received.
    pub truth: u64,
    /// Per task.
    pub tasks: BTreeMap<String, TaskFigures>,
}

#[derive(Default)]
struct TaskState {
    figures: TaskFigures,
    recent: VecDeque<bool>,
    latencies_us: VecDeque<u32>,
    last_count: u64,
    // Live predictions (not history), for the rate.
    live_count: u64,
}

impl TaskState {
    /// Over the recent window, and over everything scored.
    fn accuracies(&self) -> (Option<f64>, Option<f64>) {
        let f = &self.figures;
        (
            (!self.recent.is_empty()).then(|| {
                self.recent.iter().filter(|r| **r).count() as f64 / self.recent.len() as f64
            }),
            (f.scored > 0).then(|| f.correct as f64 / f.scored as f64),
        )
    }
}

/// One task's accuracy ([`Monitor::accuracy`]), as `viz` plots it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Accuracy {
    /// Over the last `window` scored raw frames (a fraction; `None`: nothing scored).
    pub recent: Option<f64>,
    /// Over every scored raw frame (a fraction).
    pub all: Option<f64>,
    /// Raw frames scored against the truth.
    pub scored: u64,
    /// The latest prediction's online updates (0: a trained readout).
    pub updates: u64,
    /// The latest prediction's classes.
    pub classes: u32,
}

const KEEP: usize = 8192;
/// How long a prediction waits for the truth of the frames it covers once truth flows: the
/// source sends a frame's truth just after the frame, so a prediction can come first.
pub const TRUTH_WAIT: Duration = Duration::from_secs(1);
/// Latencies kept per task for the percentiles: the recent ones.
pub const LATENCIES_KEPT: usize = 512;
/// The most raw frames one prediction may cover (a d_t beyond is not a model's).
pub const MAX_COVERED: u32 = 100_000;

/// The monitor's state: what it has seen, bounded.
#[derive(Default)]
pub struct Monitor {
    window: usize,
    sensor_seen: HashMap<u64, Instant>,
    sensor_order: VecDeque<u64>,
    truth: HashMap<u64, Truth>,
    truth_order: VecDeque<u64>,
    newest_truth: Option<u64>,
    // Predictions that came before the truth of their last frame, with when they came.
    pending: VecDeque<(Task, Prediction, Instant)>,
    tasks: BTreeMap<Task, TaskState>,
    figures: Figures,
    last_sensors: u64,
    live_sensors: u64,
}

impl Monitor {
    /// A monitor with a rolling window of `window` raw frames.
    pub fn new(window: usize) -> Monitor {
        Monitor {
            window: window.max(1),
            ..Default::default()
        }
    }

    /// A raw sensor frame arrived now.
    pub fn sensor(&mut self, f: &SensorFrame, now: Instant) {
        self.figures.sensors += 1;
        self.live_sensors += 1;
        self.sensor_seen.insert(f.seq, now);
        self.sensor_order.push_back(f.seq);
        if self.sensor_order.len() > KEEP {
            let old = self.sensor_order.pop_front().expect("non-empty");
            self.sensor_seen.remove(&old);
        }
    }

    /// A truth message arrived.
    pub fn truth(&mut self, t: &Truth) {
        self.figures.truth += 1;
        self.truth.insert(t.seq, *t);
        self.truth_order.push_back(t.seq);
        if self.truth_order.len() > KEEP {
            let old = self.truth_order.pop_front().expect("non-empty");
            self.truth.remove(&old);
        }
        let newest = self.newest_truth.map_or(t.seq, |n| n.max(t.seq));
        self.newest_truth = Some(newest);
        while let Some((_, p, _)) = self.pending.front() {
            if p.frame_seq > newest {
                break;
            }
            let (task, p, _) = self.pending.pop_front().expect("non-empty");
            self.score(task, &p);
        }
    }

    /// Scores the predictions that waited longer than [`TRUTH_WAIT`] for their truth against
    /// what truth there is (the frames without are counted unscored).
    pub fn settle(&mut self, now: Instant) {
        while let Some((_, _, came)) = self.pending.front() {
            if now.saturating_duration_since(*came) < TRUTH_WAIT && self.pending.len() <= KEEP {
                break;
            }
            let (task, p, _) = self.pending.pop_front().expect("non-empty");
            self.score(task, &p);
        }
    }

    /// A prediction arrived now.
    pub fn prediction(&mut self, p: &Prediction, now: Instant) {
        let Some(task) = Task::from_wire(p.task) else {
            return;
        };
        let state = self.tasks.entry(task).or_default();
        state.figures.predictions += 1;
        state.live_count += 1;
        state.figures.updates = p.updates;
        state.figures.classes = p.num_classes;
        // The raw frames it covers, from untrusted numbers: an impossible range is not scored.
        if p.raw_frames().is_none() || p.frames_covered > MAX_COVERED {
            state.figures.malformed += 1;
            return;
        }
        if let Some(seen) = self.sensor_seen.get(&p.frame_seq) {
            let us = now.saturating_duration_since(*seen).as_micros();
            if state.latencies_us.len() == LATENCIES_KEPT {
                state.latencies_us.pop_front();
            }
            state
                .latencies_us
                .push_back(us.min(u32::MAX as u128) as u32);
        }
        // Truth flows but has not reached its last frame yet: it comes just after.
        if self.newest_truth.is_some_and(|n| n < p.frame_seq) {
            self.pending.push_back((task, *p, now));
            self.settle(now);
            return;
        }
        self.score(task, p);
    }

    /// Scores a well-formed prediction against the truth of every raw frame it covers.
    fn score(&mut self, task: Task, p: &Prediction) {
        let Some(covered) = p.raw_frames() else {
            return;
        };
        let window = self.window;
        let state = self.tasks.entry(task).or_default();
        for seq in covered {
            let Some(t) = self.truth.get(&seq) else {
                state.figures.unscored += 1;
                continue;
            };
            let right = t.label(task) == p.winner;
            state.figures.scored += 1;
            state.figures.correct += right as u64;
            state.recent.push_back(right);
            if state.recent.len() > window {
                state.recent.pop_front();
            }
        }
    }

    /// Task `task`'s accuracy so far (`None` before any prediction of it): over the last
    /// `window` scored raw frames, over all of them, and how far a learning readout has got.
    pub fn accuracy(&self, task: Task) -> Option<Accuracy> {
        let s = self.tasks.get(&task)?;
        let (recent, all) = s.accuracies();
        Some(Accuracy {
            recent,
            all,
            scored: s.figures.scored,
            updates: s.figures.updates,
            classes: s.figures.classes,
        })
    }

    /// Records the gap counter of `task`'s prediction subscription.
    pub fn prediction_gaps(&mut self, task: Task, g: bus::GapCounter) {
        let s = self.tasks.entry(task).or_default();
        s.figures.gaps = g.gaps;
        s.figures.missing = g.missing;
    }

    /// Records the gap counters of the subscriptions.
    fn gaps(&mut self, sensors: Option<bus::GapCounter>, tasks: &[(Task, bus::GapCounter)]) {
        if let Some(g) = sensors {
            self.figures.sensor_gaps = g.gaps;
            self.figures.sensor_missing = g.missing;
        }
        for (task, g) in tasks {
            self.prediction_gaps(*task, *g);
        }
    }

    /// The figures now; rates over `elapsed` since the last call.
    pub fn figures(&mut self, elapsed: Duration) -> Figures {
        self.settle(Instant::now());
        let secs = elapsed.as_secs_f64().max(1e-9);
        // Rates count live messages only: a new subscription's history burst is not a rate.
        self.figures.sensor_rate_hz = (self.live_sensors - self.last_sensors) as f64 / secs;
        self.last_sensors = self.live_sensors;
        for (task, s) in self.tasks.iter_mut() {
            s.figures.rate_hz = (s.live_count - s.last_count) as f64 / secs;
            s.last_count = s.live_count;
            let (recent, all) = s.accuracies();
            let f = &mut s.figures;
            (f.rolling_accuracy, f.accuracy) = (recent, all);
            let mut l: Vec<u32> = s.latencies_us.iter().copied().collect();
            let ms = |v: u32| v as f64 / 1e3;
            f.latency_ms = echoloc_schemas::stats::p50_p99_max(&mut l)
                .map(|(p50, p99, max)| (ms(p50), ms(p99), ms(max)));
            self.figures
                .tasks
                .insert(task.name().to_string(), f.clone());
        }
        self.figures.clone()
    }
}

/// The figures as the terminal shows them.
pub fn render(f: &Figures) -> String {
    let pct =
        |v: Option<f64>| v.map_or("    –  ".to_string(), |v| format!("{:5.1} %", v * 100.0));
    let mut s = match (&f.robot_id, &f.robot) {
        (Some(id), Some(r)) => format!("robot {id}: {r}\n"),
        (Some(id), None) => format!("robot {id}\n"),
        (None, Some(r)) => format!("robot {r}\n"),
        (None, None) => String::new(),
    };
    s += &format!(
        "sensors {:7.1} Hz  {} frames, {} gaps ({} missing)   truth {}\n",
        f.sensor_rate_hz, f.sensors, f.sensor_gaps, f.sensor_missing, f.truth
    );
    s.push_str("task        rate Hz  predictions  gaps  accuracy (recent)  (all)    latency p50 / p99 / max ms\n");
    if f.tasks.is_empty() {
        s.push_str("(no predictions yet)\n");
    }
    for (name, t) in &f.tasks {
        let lat = t.latency_ms.map_or("–".to_string(), |(a, b, c)| {
            format!("{a:.2} / {b:.2} / {c:.2}")
        });
        s.push_str(&format!(
            "{name:<10} {:8.1}  {:11}  {:4}  {:>17}  {:>7}  {lat}\n",
            t.rate_hz,
            t.predictions,
            t.gaps,
            pct(t.rolling_accuracy),
            pct(t.accuracy)
        ));
    }
    // A learning service's readout changes as it goes: how far it has learned.
    for (name, t) in f.tasks.iter().filter(|(_, t)| t.updates > 0) {
        s.push_str(&format!(
            "{name:<10} learning online: {} blocks learned, {} classes\n",
            t.updates, t.classes
        ));
    }
    s
}

/// Runs until SIGINT/SIGTERM or `duration`, calling `show` every interval; returns the last
/// figures.
pub fn run(settings: &Settings, mut show: impl FnMut(&Figures)) -> Result<Figures, MonitorError> {
    use iceoryx2::prelude::*;
    use iceoryx2::waitset::WaitSetRunResult;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, "monitor")?;
    let mut monitor = Monitor::new(settings.window);
    monitor.figures.robot_id.clone_from(&settings.robot_id);
    let mut sensors: Option<Subscriber<SensorFrame>> = None;
    let mut truth: Option<Subscriber<Truth>> = None;
    let mut preds: Vec<(Task, Subscriber<Prediction>)> = Vec::new();
    let start = Instant::now();
    let mut last_show = Instant::now();
    let observe = SubscribeFrom::Observe;
    // The sensor topic's `robot` attribute the shown robot was looked up by.
    let mut robot_attribute: Option<Option<String>> = None;
    loop {
        // Subscribe to what has appeared (a missing topic is simply not there yet).
        if sensors.is_none() {
            sensors = topic::sensors()
                .open(&node)
                .and_then(|c| c.subscriber(observe))
                .ok();
        }
        if truth.is_none() {
            truth = topic::truth()
                .open(&node)
                .and_then(|c| c.subscriber(observe))
                .ok();
        }
        for task in Task::ALL {
            if !preds.iter().any(|(t, _)| *t == task) {
                if let Ok(s) = topic::prediction(task)
                    .open(&node)
                    .and_then(|c| c.subscriber(observe))
                {
                    preds.push((task, s));
                }
            }
        }
        // A subscription whose service was replaced under it follows the new one.
        if let Some(s) = sensors.as_mut() {
            s.reconnect_if_orphaned(&node)?;
            // The robot the source names; a new source may be another robot.
            let attribute = s.channel().attribute("robot");
            if robot_attribute.as_ref() != Some(&attribute) {
                monitor.figures.robot = Some(
                    echoloc_schemas::robot::of_channel(&config, s.channel())
                        .map_or_else(|e| format!("unknown ({e})"), |r| r.summary()),
                );
                robot_attribute = Some(attribute);
            }
        }
        if let Some(s) = truth.as_mut() {
            s.reconnect_if_orphaned(&node)?;
        }
        for (_, s) in preds.iter_mut() {
            s.reconnect_if_orphaned(&node)?;
        }
        let ws_err = |e: &dyn core::fmt::Debug| MonitorError::Iceoryx(format!("waitset: {e:?}"));
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| ws_err(&e))?;
        let mut guards = Vec::new();
        if let Some(s) = &sensors {
            guards.push(
                waitset
                    .attach_notification(s.listener())
                    .map_err(|e| ws_err(&e))?,
            );
        }
        if let Some(s) = &truth {
            guards.push(
                waitset
                    .attach_notification(s.listener())
                    .map_err(|e| ws_err(&e))?,
            );
        }
        for (_, s) in &preds {
            guards.push(
                waitset
                    .attach_notification(s.listener())
                    .map_err(|e| ws_err(&e))?,
            );
        }
        let _tick = waitset
            .attach_interval(settings.interval)
            .map_err(|e| ws_err(&e))?;
        let rediscover = Instant::now() + Duration::from_secs(1);
        loop {
            let r = waitset
                .wait_and_process_once(|_| CallbackProgression::Continue)
                .map_err(|e| ws_err(&e))?;
            // Truth and sensors first: a prediction is scored against what is known.
            if let Some(s) = &truth {
                s.drain(|t, _| {
                    monitor.truth(t);
                    Ok::<(), MonitorError>(())
                })?;
            }
            let now = Instant::now();
            if let Some(s) = &sensors {
                s.drain(|f, _| {
                    monitor.sensor(f, now);
                    Ok::<(), MonitorError>(())
                })?;
            }
            for (_, s) in &preds {
                s.drain(|p, _| {
                    monitor.prediction(p, Instant::now());
                    Ok::<(), MonitorError>(())
                })?;
            }
            let done = settings.duration.is_some_and(|d| start.elapsed() >= d);
            let stop = done || r == WaitSetRunResult::TerminationRequest || bus::terminating();
            if last_show.elapsed() >= settings.interval || stop {
                let gaps: Vec<_> = preds.iter().map(|(t, s)| (*t, s.gaps())).collect();
                monitor.gaps(sensors.as_ref().map(|s| s.gaps()), &gaps);
                let f = monitor.figures(last_show.elapsed());
                last_show = Instant::now();
                show(&f);
                if stop {
                    return Ok(f);
                }
            }
            if Instant::now() >= rediscover {
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fleet_robots_id_heads_the_figures_with_its_description() {
        let mut f = Figures {
            robot_id: Some("epuck-2".into()),
            ..Figures::default()
        };
        assert!(render(&f).starts_with("robot epuck-2\n"));
        f.robot = Some("epuck (8 range sensors)".into());
        assert!(render(&f).starts_with("robot epuck-2: epuck (8 range sensors)\n"));
        f.robot_id = None;
        assert!(render(&f).starts_with("robot epuck (8 range sensors)\n"));
    }

    #[test]
    fn predictions_are_scored_on_every_raw_frame_they_cover() {
        let mut m = Monitor::new(4);
        let t0 = Instant::now();
        for seq in 0..6u64 {
            m.sensor(
                &SensorFrame {
                    seq,
                    ..Default::default()
                },
                t0,
            );
            m.truth(&Truth {
                seq,
                location: if seq < 4 { 1 } else { 2 },
                ..Default::default()
            });
        }
        let p = |seq: u64, frame_seq: u64, winner: i32| Prediction {
            seq,
            frame_seq,
            task: Task::Locations as u32,
            winner,
            frames_covered: 3,
            ..Default::default()
        };
        m.prediction(&p(0, 2, 1), t0 + Duration::from_millis(2));
        m.prediction(&p(1, 5, 1), t0 + Duration::from_millis(4));
        let f = m.figures(Duration::from_secs(1));
        let l = &f.tasks["locations"];
        // frames 0-2 right, 3 right, 4-5 wrong
        assert_eq!((l.scored, l.correct), (6, 4));
        assert_eq!(l.accuracy, Some(4.0 / 6.0));
        assert_eq!(
            l.rolling_accuracy,
            Some(0.5),
            "the last 4: right, right, wrong, wrong"
        );
        assert_eq!(l.latency_ms, Some((2.0, 4.0, 4.0)));
        assert_eq!(l.rate_hz, 2.0);
        // The same figures for viz's plot, without the rates.
        assert_eq!(
            m.accuracy(Task::Locations),
            Some(Accuracy {
                recent: Some(0.5),
                all: Some(4.0 / 6.0),
                scored: 6,
                updates: 0,
                classes: 0
            })
        );
        assert_eq!(m.accuracy(Task::Rooms), None);
        assert!(render(&f).contains("locations"));
        assert!(
            !render(&f).contains("learning"),
            "a trained readout learns nothing"
        );
        let mut learning = p(2, 8, 1);
        (learning.updates, learning.num_classes) = (41, 7);
        m.prediction(&learning, t0);
        let f = m.figures(Duration::from_secs(1));
        assert!(
            render(&f).contains("locations  learning online: 41 blocks learned, 7 classes"),
            "{}",
            render(&f)
        );
        // Impossible ranges from the wire are counted, never scored (no wrap, no huge loop).
        let mut bad = p(3, 1, 1);
        m.prediction(&bad, t0);
        bad.frame_seq = u64::MAX;
        bad.frames_covered = 0;
        m.prediction(&bad, t0);
        bad.frame_seq = 10;
        bad.frames_covered = u32::MAX;
        m.prediction(&bad, t0);
        let l = &m.figures(Duration::from_secs(1)).tasks["locations"];
        assert_eq!((l.malformed, l.scored), (3, 6));
    }

    #[test]
    fn a_prediction_before_its_truth_is_scored_when_the_truth_comes_and_a_missing_one_is_counted() {
        let mut m = Monitor::new(100);
        let t0 = Instant::now();
        let truth = |seq: u64| Truth {
            seq,
            location: 3,
            ..Default::default()
        };
        let p = |frame_seq: u64| Prediction {
            frame_seq,
            task: Task::Locations as u32,
            winner: 3,
            frames_covered: 2,
            ..Default::default()
        };
        // No truth flows: nothing waits, the frames are unscored.
        m.prediction(&p(1), t0);
        let l = m.figures(Duration::from_secs(1)).tasks["locations"].clone();
        assert_eq!((l.scored, l.unscored), (0, 2));
        // Truth flows: frame 3's comes after the prediction that covers it.
        m.truth(&truth(2));
        m.prediction(&p(3), t0);
        assert_eq!(m.accuracy(Task::Locations).unwrap().scored, 0, "it waits");
        m.truth(&truth(3));
        let l = m.figures(Duration::from_secs(1)).tasks["locations"].clone();
        assert_eq!((l.scored, l.correct, l.unscored), (2, 2, 2));
        // Truth that never comes: scored against what there is once it waited long enough.
        m.prediction(&p(5), t0);
        m.settle(t0 + TRUTH_WAIT / 2);
        assert_eq!(m.accuracy(Task::Locations).unwrap().scored, 2);
        m.settle(t0 + TRUTH_WAIT);
        let l = m.figures(Duration::from_secs(1)).tasks["locations"].clone();
        assert_eq!((l.scored, l.unscored), (2, 4));
    }
}
