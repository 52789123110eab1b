//! A run's accuracy and health across machines, beside its predictions: the predictions'
//! exporter scores each prediction it carries against the run's truth (as `monitor` and `viz`
//! do, with [`echoloc_monitor::Monitor`]) and puts, every [`INTERVAL`] and once more when it
//! stops, each task's figures on `echoloc/<robot id>/accuracy/<task>` and the run's health as
//! its supervisor judges it ([`echoloc_schemas::health`]) on `echoloc/<robot id>/health`, both
//! JSON. A Zenoh `get` on either key answers the latest at once, so a dashboard that joins
//! need not wait for the next put. They are figures of now, not a stream: a put that is lost
//! is made good by the next, so they go as Zenoh's best effort, never holding the predictions.

use crate::BridgeError;
use echoloc_monitor::{Monitor, TaskFigures};
use echoloc_schemas::bus::{BusError, BusNode, SubscribeFrom, Subscriber};
use echoloc_schemas::health::Supervision;
use echoloc_schemas::{topic, Prediction, Task, Truth};
use serde::Serialize;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Version of the accuracy and health documents' layouts.
pub const SUMMARY_VERSION: u32 = 1;
/// How often the figures are put.
pub const INTERVAL: Duration = Duration::from_secs(1);
/// Raw frames in the recent accuracy (`monitor`'s default window).
pub const WINDOW: usize = 1000;

/// The key of a task's accuracy.
pub fn accuracy_key(robot_id: &str, task: Task) -> String {
    format!("echoloc/{robot_id}/accuracy/{}", task.name())
}

/// The key of the run's health.
pub fn health_key(robot_id: &str) -> String {
    format!("echoloc/{robot_id}/health")
}

/// One task's figures on `echoloc/<robot id>/accuracy/<task>`: scored the paper's way, every
/// raw frame a prediction covers against that frame's truth, since `since_unix_ns` (when this
/// exporter started).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AccuracyReport {
    /// [`SUMMARY_VERSION`].
    pub version: u32,
    /// The robot.
    pub robot_id: String,
    /// The task.
    pub task: Task,
    /// When these figures were made (Unix ns).
    pub unix_ns: u64,
    /// Since when the exporter scores (Unix ns).
    pub since_unix_ns: u64,
    /// The model the reservoir service serves, if it says.
    pub model: Option<String>,
    /// Predictions received, the gaps in their seq and the predictions missing in them.
    pub predictions: u64,
    /// Gaps in the predictions' seq.
    pub gaps: u64,
    /// Predictions missing in those gaps.
    pub missing: u64,
    /// Predictions whose raw-frame range is impossible: not scored.
    pub malformed: u64,
    /// Raw frames scored against their truth.
    pub scored: u64,
    /// Of them, predicted right.
    pub correct: u64,
    /// Raw frames predicted without truth to score them against (a robot without truth, or
    /// truth from before this exporter).
    pub unscored: u64,
    /// `correct / scored` (`None`: nothing scored).
    pub accuracy: Option<f64>,
    /// Over the last [`WINDOW`](Self::window) scored raw frames.
    pub recent_accuracy: Option<f64>,
    /// Raw frames in the recent accuracy.
    pub window: usize,
    /// The latest prediction's online updates (0: a trained readout).
    pub updates: u64,
    /// The latest prediction's classes.
    pub classes: u32,
    /// The truth the frames were scored against.
    pub truth: TruthFigures,
}

/// The truth an exporter took: frames before `first_seq` are not scored.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TruthFigures {
    /// Truth messages taken.
    pub received: u64,
    /// The first frame's (`None`: no truth yet).
    pub first_seq: Option<u64>,
    /// Gaps in their seq since the first.
    pub gaps: u64,
    /// Truth messages missing in those gaps.
    pub missing: u64,
}

/// The run's health on `echoloc/<robot id>/health`: the supervisor's word on each service
/// (`"supervisor": "running"` and `run`), its last word if it is silent (`"not-responding"`,
/// `silent_s`), `"none"` for an exporter started by hand, outside a supervised run, or
/// `"unreadable"` with the `error`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HealthReport {
    /// [`SUMMARY_VERSION`].
    pub version: u32,
    /// The robot.
    pub robot_id: String,
    /// When it was read (Unix ns).
    pub unix_ns: u64,
    /// What the supervisor says.
    #[serde(flatten)]
    pub supervision: Supervision,
}

/// The latest documents, by key, for the queryables.
type Latest = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

/// What the exporter's loop scores and the putting thread reads.
struct Scores {
    robot_id: String,
    since_unix_ns: u64,
    tasks: Vec<(Task, Option<String>)>,
    monitor: Monitor,
    truth: TruthFigures,
    last_truth: Option<u64>,
}

impl Scores {
    /// A truth message taken: scored against, and counted (gaps from the first one taken).
    fn truth(&mut self, t: &Truth) {
        self.monitor.truth(t);
        self.truth.first_seq.get_or_insert(t.seq);
        match self.last_truth {
            // Again (a subscription that followed a replaced topic takes its history).
            Some(last) if t.seq <= last => return,
            Some(last) if t.seq > last + 1 => {
                self.truth.gaps += 1;
                self.truth.missing += t.seq - last - 1;
            }
            _ => {}
        }
        self.truth.received += 1;
        self.last_truth = Some(t.seq);
    }

    /// The documents of now: each task's accuracy, and the run's health.
    fn documents(&mut self, elapsed: Duration, iox_prefix: &str) -> Vec<(String, Vec<u8>)> {
        let figures = self.monitor.figures(elapsed);
        let unix_ns = echoloc_schemas::shm::unix_ns();
        let mut docs = Vec::new();
        for (task, model) in &self.tasks {
            let f = figures.tasks.get(task.name()).cloned().unwrap_or_default();
            let report = self.accuracy(*task, model.clone(), &f, unix_ns);
            docs.push((accuracy_key(&self.robot_id, *task), to_json(&report)));
        }
        let health = HealthReport {
            version: SUMMARY_VERSION,
            robot_id: self.robot_id.clone(),
            unix_ns,
            supervision: echoloc_schemas::health::read(iox_prefix, unix_ns),
        };
        docs.push((health_key(&self.robot_id), to_json(&health)));
        docs
    }

    fn accuracy(
        &self,
        task: Task,
        model: Option<String>,
        f: &TaskFigures,
        unix_ns: u64,
    ) -> AccuracyReport {
        AccuracyReport {
            version: SUMMARY_VERSION,
            robot_id: self.robot_id.clone(),
            task,
            unix_ns,
            since_unix_ns: self.since_unix_ns,
            model,
            predictions: f.predictions,
            gaps: f.gaps,
            missing: f.missing,
            malformed: f.malformed,
            scored: f.scored,
            correct: f.correct,
            unscored: f.unscored,
            accuracy: f.accuracy,
            recent_accuracy: f.rolling_accuracy,
            window: WINDOW,
            updates: f.updates,
            classes: f.classes,
            truth: self.truth,
        }
    }
}

/// The exporter's scoring, and the thread that puts its figures every [`INTERVAL`] from the
/// exporter's start (the health while it waits for its topics or importer too) and once more
/// when it is finished: a put that waits for an importer's acknowledgements never holds them.
pub struct Summary {
    scores: Arc<Mutex<Scores>>,
    truth: Option<Subscriber<Truth>>,
    stop: std::sync::mpsc::Sender<()>,
    putter: Option<std::thread::JoinHandle<()>>,
    _queryables: Vec<zenoh::query::Queryable<()>>,
}

impl Summary {
    /// Declares the queryables of the accuracy and of the run's health and starts putting.
    pub fn declare(
        session: &zenoh::Session,
        robot_id: &str,
        iox_prefix: &str,
    ) -> Result<Summary, BridgeError> {
        let latest: Latest = Arc::default();
        let keys = [
            format!("echoloc/{robot_id}/accuracy/*"),
            health_key(robot_id),
        ];
        let queryables = keys
            .iter()
            .map(|k| answer_latest(session, k, &latest))
            .collect::<Result<_, _>>()?;
        let scores = Arc::new(Mutex::new(Scores {
            robot_id: robot_id.to_string(),
            since_unix_ns: echoloc_schemas::shm::unix_ns(),
            tasks: Vec::new(),
            monitor: Monitor::new(WINDOW),
            truth: TruthFigures::default(),
            last_truth: None,
        }));
        let (stop, stopped) = std::sync::mpsc::channel();
        let putting = Putting {
            session: session.clone(),
            iox_prefix: iox_prefix.to_string(),
            scores: scores.clone(),
            latest,
        };
        let putter = std::thread::Builder::new()
            .name("figures".into())
            .spawn(move || putting.run(stopped))
            .map_err(|e| BridgeError::zenoh("starting the figures' thread", e))?;
        Ok(Summary {
            scores,
            truth: None,
            stop,
            putter: Some(putter),
            _queryables: queryables,
        })
    }

    fn scores(&self) -> std::sync::MutexGuard<'_, Scores> {
        self.scores.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The tasks whose figures go out, each with the model its reservoir service serves.
    pub fn carry(&mut self, tasks: Vec<(Task, Option<String>)>) {
        self.scores().tasks = tasks;
    }

    /// Follows the run's truth (subscribes once it is there, follows a source that replaced
    /// it) and takes what came: called before the predictions are taken, so that each is
    /// scored against what is known, and while the exporter waits, so that truth is followed
    /// from the run's first frame.
    pub fn keep_up(&mut self, node: &BusNode) -> Result<(), BridgeError> {
        self.follow_truth(node)?;
        if let Some(s) = &self.truth {
            let mut scores = self.scores.lock().unwrap_or_else(|e| e.into_inner());
            s.drain(|t, _| {
                scores.truth(t);
                Ok::<(), BusError>(())
            })?;
        }
        Ok(())
    }

    /// Scores a prediction that was carried.
    pub fn prediction(&mut self, p: &Prediction) {
        self.scores().monitor.prediction(p, Instant::now());
    }

    /// Records the predictions' gap counters, as their subscriptions count them.
    pub fn gaps(&mut self, task: Task, gaps: echoloc_schemas::bus::GapCounter) {
        self.scores().monitor.prediction_gaps(task, gaps);
    }

    /// Puts the last figures, of everything carried, and stops putting.
    pub fn finish(mut self) {
        let _ = self.stop.send(());
        if let Some(t) = self.putter.take() {
            if t.join().is_err() {
                tracing::error!("the figures' thread panicked");
            }
        }
    }

    /// Subscribes to the run's truth once it is there, and follows a source that replaced it.
    /// It is an observer: a lossless source passes it over (a gap it counts) when it falls
    /// behind while a counted consumer keeps up, as it does `monitor`.
    fn follow_truth(&mut self, node: &BusNode) -> Result<(), BridgeError> {
        match &mut self.truth {
            Some(s) => {
                s.reconnect_if_orphaned(node)?;
            }
            None => {
                // With the topic's history: the frames just before it was found are scored too.
                self.truth = topic::truth()
                    .open(node)
                    .and_then(|c| c.subscriber(SubscribeFrom::StartWithHistory))
                    .ok();
                if self.truth.is_some() {
                    tracing::info!("scoring the predictions against echoloc/truth");
                }
            }
        }
        Ok(())
    }
}

impl Drop for Summary {
    fn drop(&mut self) {
        let _ = self.stop.send(());
    }
}

/// The putting thread's side.
struct Putting {
    session: zenoh::Session,
    iox_prefix: String,
    scores: Arc<Mutex<Scores>>,
    latest: Latest,
}

impl Putting {
    /// Puts the documents every [`INTERVAL`] until told to stop (or the exporter is gone),
    /// then once more.
    fn run(self, stopped: std::sync::mpsc::Receiver<()>) {
        let mut last = Instant::now();
        loop {
            let finished = !matches!(
                stopped.recv_timeout(INTERVAL.saturating_sub(last.elapsed())),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout)
            );
            let elapsed = last.elapsed();
            last = Instant::now();
            let docs = self
                .scores
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .documents(elapsed, &self.iox_prefix);
            for (key, bytes) in &docs {
                if let Err(e) = self.session.put(key, bytes.clone()).wait() {
                    tracing::warn!("put on {key}: {e}");
                }
            }
            *self.latest.lock().unwrap_or_else(|e| e.into_inner()) = docs;
            if finished {
                return;
            }
        }
    }
}

fn to_json(v: &impl Serialize) -> Vec<u8> {
    serde_json::to_vec(v).expect("the figures serialise")
}

/// Declares a queryable on `key` that answers each latest document whose key it matches.
fn answer_latest(
    session: &zenoh::Session,
    key: &str,
    latest: &Latest,
) -> Result<zenoh::query::Queryable<()>, BridgeError> {
    let latest = latest.clone();
    session
        .declare_queryable(key.to_string())
        .callback(move |query| {
            let docs = latest.lock().expect("no panic holds the lock").clone();
            for (k, bytes) in docs {
                let Ok(ke) = zenoh::key_expr::KeyExpr::try_from(k.as_str()) else {
                    continue;
                };
                if !query.key_expr().intersects(&ke) {
                    continue;
                }
                if let Err(e) = query.reply(ke.clone(), bytes).wait() {
                    tracing::warn!("answering {}: {e}", query.key_expr());
                }
            }
        })
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("declaring {key}"), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_truth_taken_counts_its_gaps_from_the_first_message_taken_and_once_each() {
        let mut s = Scores {
            robot_id: "r".into(),
            since_unix_ns: 0,
            tasks: vec![(Task::Locations, None)],
            monitor: Monitor::new(WINDOW),
            truth: TruthFigures::default(),
            last_truth: None,
        };
        for seq in [6627, 6628, 6631, 6630, 6631, 6632] {
            s.truth(&Truth {
                seq,
                ..Default::default()
            });
        }
        assert_eq!(
            s.truth,
            TruthFigures {
                received: 4,
                first_seq: Some(6627),
                gaps: 1,
                missing: 2,
            }
        );
        let docs = s.documents(INTERVAL, "summary_test_no_such_prefix_");
        let keys: Vec<&str> = docs.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(keys, ["echoloc/r/accuracy/locations", "echoloc/r/health"]);
        let health: serde_json::Value = serde_json::from_slice(&docs[1].1).unwrap();
        assert_eq!(health["supervisor"], "none");
        let a: serde_json::Value = serde_json::from_slice(&docs[0].1).unwrap();
        assert_eq!(a["truth"]["missing"], 2);
        assert_eq!(a["accuracy"], serde_json::Value::Null, "nothing scored");
    }
}
