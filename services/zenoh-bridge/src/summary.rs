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

/// The exporter's scoring and the puts of its figures.
pub struct Summary {
    session: zenoh::Session,
    robot_id: String,
    iox_prefix: String,
    tasks: Vec<(Task, Option<String>)>,
    monitor: Monitor,
    truth: Option<Subscriber<Truth>>,
    truth_figures: TruthFigures,
    latest: Latest,
    _queryables: Vec<zenoh::query::Queryable<()>>,
    since_unix_ns: u64,
    last_put: Option<Instant>,
}

impl Summary {
    /// Declares the queryables of the accuracy and of the run's health; nothing is put before
    /// the first [`Summary::tick`].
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
        Ok(Summary {
            session: session.clone(),
            robot_id: robot_id.to_string(),
            iox_prefix: iox_prefix.to_string(),
            tasks: Vec::new(),
            monitor: Monitor::new(WINDOW),
            truth: None,
            truth_figures: TruthFigures::default(),
            latest,
            _queryables: queryables,
            since_unix_ns: echoloc_schemas::shm::unix_ns(),
            last_put: None,
        })
    }

    /// The tasks whose figures go out, each with the model its reservoir service serves.
    pub fn carry(&mut self, tasks: Vec<(Task, Option<String>)>) {
        self.tasks = tasks;
    }

    /// Follows the run's truth (subscribes once it is there, follows a source that replaced
    /// it) and takes what came: called before the predictions are taken, so that each is
    /// scored against what is known, and while the exporter waits, so that truth is followed
    /// from the run's first frame.
    pub fn keep_up(&mut self, node: &BusNode) -> Result<(), BridgeError> {
        self.follow_truth(node)?;
        if let Some(s) = &self.truth {
            let (monitor, figures) = (&mut self.monitor, &mut self.truth_figures);
            s.drain(|t, _| {
                monitor.truth(t);
                figures.received += 1;
                figures.first_seq = Some(figures.first_seq.map_or(t.seq, |f| f.min(t.seq)));
                Ok::<(), BusError>(())
            })?;
            let g = s.gaps();
            (figures.gaps, figures.missing) = (g.gaps, g.missing);
        }
        Ok(())
    }

    /// Scores a prediction that was carried.
    pub fn prediction(&mut self, p: &Prediction) {
        self.monitor.prediction(p, Instant::now());
    }

    /// Once an [`INTERVAL`] (or now, if `now`): puts the figures of the tasks carried (none
    /// before [`Summary::carry`], while the exporter waits for its topics) and the health.
    pub fn tick(&mut self, now: bool) -> Result<(), BridgeError> {
        if !now && self.last_put.is_some_and(|t| t.elapsed() < INTERVAL) {
            return Ok(());
        }
        let elapsed = self.last_put.map_or(INTERVAL, |t| t.elapsed());
        self.last_put = Some(Instant::now());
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
            supervision: echoloc_schemas::health::read(&self.iox_prefix, unix_ns),
        };
        docs.push((health_key(&self.robot_id), to_json(&health)));
        for (key, bytes) in &docs {
            self.session
                .put(key, bytes.clone())
                .wait()
                .map_err(|e| BridgeError::zenoh(format!("put on {key}"), e))?;
        }
        *self.latest.lock().expect("no panic holds the lock") = docs;
        Ok(())
    }

    /// Subscribes to the run's truth once it is there (undeclared: the source never waits for
    /// it to join), and follows a source that replaced it.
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
            truth: self.truth_figures,
        }
    }

    /// Records the predictions' gap counters, as their subscriptions count them.
    pub fn gaps(&mut self, task: Task, gaps: echoloc_schemas::bus::GapCounter) {
        self.monitor.prediction_gaps(task, gaps);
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
