//! The inference service (binary `reservoir`): `echoloc/sensors/ds<d_t>` in, one [`Prediction`] per
//! downsampled frame out on `echoloc/prediction/<task>`, through [`Predictor`], the trainer's code.
//!
//! The model is checked against the stream before anything is consumed (input size, d_t, the
//! number of classes a [`Prediction`] holds). A new model is loaded on SIGHUP or when the model
//! file changes (checked every `watch_interval`); it must be for the same task and d_t, else it
//! is refused and the old one keeps running. A new model restarts the reservoir from x = 0, as
//! in training.
//!
//! A prediction's `seq` is its block's. A restarted service resumes: its progress record holds
//! the reservoir state x and the block it was working on, the topic's history the blocks its
//! predecessor had not taken, so it predicts each block once, from the state an uninterrupted
//! run would have had: the live predictions still equal the trainer's offline ones.

use crate::learner::{LearnCounts, Learner, Start};
use crate::model::{Model, ModelError, Predictor};
use crate::rls::RlsSettings;
use echoloc_schemas::bus::{
    self, BusError, Delivery, GapCounter, PublisherOptions, SeqEvent, Stream, SubscribeFrom,
};
use echoloc_schemas::progress::{
    self, Direction, Phase, Progress, ProgressError, StageCheckpoint, StateReader, StateWriter,
};
use echoloc_schemas::{
    topic, Label, Message, Prediction, Robot, SensorFrame, Task, Topic, Truth, MAX_CLASSES, NONE,
};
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
    /// The progress record cannot be used (another instance runs).
    #[error(transparent)]
    Progress(#[from] ProgressError),
    /// The SIGHUP (reload the model) or SIGUSR1 (snapshot) handler cannot be installed.
    #[error("cannot handle SIGHUP and SIGUSR1: {0}")]
    Signal(String),
    /// The online learner cannot be built on the model.
    #[error("cannot learn online: {0}")]
    Learner(#[from] crate::ReservoirError),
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
    /// The service's name (its progress record's); default `reservoir-<task>` (or
    /// `ECHOLOC_SERVICE`).
    pub name: Option<String>,
    /// How long to wait for the input topic (and, lossless, for subscribers).
    pub connect_timeout: Duration,
    /// Lossless: how long a send may wait for a full subscriber.
    pub stall_timeout: Duration,
    /// Lossless: subscribers the output needs before input is consumed.
    pub min_subscribers: usize,
    /// How often to look at the model file's modification time and log the counts.
    pub watch_interval: Duration,
    /// Learn the readout online (`None`: predict with the model's readout).
    pub learn: Option<LearnSettings>,
}

/// Where a learning service's teaching labels come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Teacher {
    /// The simulator's (or a replayed recording's) ground truth, `echoloc/truth`.
    Truth,
    /// [`Label`]s a person's tool or another system publishes on `echoloc/teach/<task>`.
    Labels,
}

impl std::str::FromStr for Teacher {
    type Err = String;
    fn from_str(s: &str) -> Result<Teacher, String> {
        match s {
            "truth" => Ok(Teacher::Truth),
            "labels" => Ok(Teacher::Labels),
            _ => Err(format!("'{s}': expected 'truth' or 'labels'")),
        }
    }
}

/// Settings of online learning.
#[derive(Debug, Clone)]
pub struct LearnSettings {
    /// From the model's readout or from nothing.
    pub start: Start,
    /// Where the labels come from.
    pub teacher: Teacher,
    /// The recursive least squares' settings; its δ is the model's ridge λ when `delta` is
    /// `None`.
    pub rls: RlsSettings,
    /// δ, the regulariser (`None`: the model's λ, which it equals with no forgetting; 1 for a
    /// model without one).
    pub delta: Option<f64>,
    /// The model file the learned readout is written to, with the learner's whole state, on
    /// SIGUSR1, every `snapshot_every` and at exit (atomically: written aside, then renamed).
    /// Must not be the model file the service started from. If it exists it must be a snapshot
    /// of the same reservoir, and learning continues from it (a restarted service resumes).
    pub snapshot: PathBuf,
    /// How often to write a snapshot while learning (`None`: only on SIGUSR1 and at exit).
    pub snapshot_every: Option<Duration>,
}

/// A message that teaches: which raw frames it labels, with which class, for which task.
pub trait Teaching: Message {
    /// (first frame, last frame, label) for `task`, or why it cannot teach it.
    fn lesson(&self, task: Task) -> Result<(u64, u64, i32), String>;
}

impl Teaching for Truth {
    fn lesson(&self, task: Task) -> Result<(u64, u64, i32), String> {
        Ok((self.seq, self.seq, self.label(task)))
    }
}

impl Teaching for Label {
    fn lesson(&self, task: Task) -> Result<(u64, u64, i32), String> {
        if self.task != task as u32 {
            return Err(format!(
                "label {} is for task {} (wire value), this service learns {task} ({})",
                self.seq, self.task, task as u32
            ));
        }
        Ok((self.first_frame, self.last_frame, self.label))
    }
}

impl Settings {
    /// Defaults: the model's d_t, 30 s timeouts, 1 subscriber, the model file checked every 1 s.
    pub fn new(model: impl Into<PathBuf>) -> Settings {
        Settings {
            model: model.into(),
            d_t: None,
            iox_prefix: None,
            name: None,
            connect_timeout: Duration::from_secs(30),
            stall_timeout: Duration::from_secs(30),
            min_subscribers: 1,
            watch_interval: Duration::from_secs(1),
            learn: None,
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
        let us = |v: u32| v as f64 / 1e3;
        echoloc_schemas::stats::p50_p99_max(ns).map_or(Timing::default(), |(p50, p99, max)| {
            Timing {
                p50: us(p50),
                p99: us(p99),
                max: us(max),
            }
        })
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
    /// Frames refused for not having the robot's layout (not predicted).
    pub refused_frames: u64,
    /// Whether it resumed a predecessor that did not end cleanly.
    pub resumed: bool,
    /// Time of one prediction: normalisation, reservoir step, readout, winner-take-all.
    pub step: Timing,
    /// Time of publishing it (loan, copy into shared memory, send, notify).
    pub send: Timing,
    /// Learning: what the learner did (all 0 when not learning).
    pub learned: LearnCounts,
    /// Learning: teaching messages received and the gaps in their `seq`.
    pub teaching: GapCounter,
    /// Learning: teaching messages refused (another task; the error is logged).
    pub refused_teaching: u64,
    /// Learning: time of learning one block (the update), µs.
    pub update: Timing,
    /// Learning: snapshots written, and ones that failed (the error is logged).
    pub snapshots: u64,
    /// Snapshots that could not be written.
    pub failed_snapshots: u64,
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
    if model.d_t != d_t {
        return bad(format!(
            "the model was trained with d_t = {}; the stream echoloc/sensors/ds{d_t} has d_t = {d_t}",
            model.d_t
        ));
    }
    if model.class_names.len() > MAX_CLASSES {
        return bad(format!(
            "{} classes; a Prediction holds at most {MAX_CLASSES}",
            model.class_names.len()
        ));
    }
    // Its classes are its world's places of its task, when that world is one this build knows.
    if let Some(world) = model.provenance.get("world") {
        match echoloc_world::load_reference(world) {
            Ok(w) => model
                .check_classes(world, &w.class_names(model.task))
                .or_else(|e| bad(e.to_string()))?,
            Err(e) => tracing::warn!(
                world,
                "the model's classes are not checked against its world: {e}"
            ),
        }
    }
    Ok(())
}

/// Checks that `model` takes the frames of `robot`, whose stream `topic` is: a model trained on
/// one robot (or on the same robot with other sensors, such as another IR range) is refused on
/// another's, naming both.
pub fn check_robot(
    path: &Path,
    model: &Model,
    robot: &Robot,
    topic: &str,
) -> Result<(), ServiceError> {
    match model.robot.difference(robot) {
        None => Ok(()),
        Some(d) => Err(ServiceError::Mismatch {
            path: path.to_path_buf(),
            message: format!(
                "the model is for robot {}, but {topic} comes from robot {} ({d})",
                model.robot.summary(),
                robot.summary()
            ),
        }),
    }
}

/// Loads and checks a model for the stream of factor `d_t` (and, once known, its robot).
pub fn load_model(
    path: &Path,
    d_t: Option<u32>,
    robot: Option<(&Robot, &str)>,
) -> Result<Model, ServiceError> {
    let model = Model::load(path)?;
    check_model(path, &model, d_t.unwrap_or(model.d_t))?;
    if let Some((robot, topic)) = robot {
        check_robot(path, &model, robot, topic)?;
    }
    Ok(model)
}

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

/// The prediction of one downsampled frame (its seq is the block's).
pub fn prediction(
    frame: &SensorFrame,
    (task, d_t): (Task, u32),
    scores: &[f32],
    winner: Option<usize>,
) -> Prediction {
    let mut p = Prediction {
        seq: frame.seq,
        // The block's last raw frame (a block beyond u64's raw frames: no stream gets there).
        frame_seq: echoloc_schemas::blocks::raw_frames(frame.seq, d_t)
            .map_or(u64::MAX, |r| *r.end()),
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

/// The identity of a model file's contents: a restarted service continues the reservoir state
/// only from the same model.
/// What `status` shows of the model in use: its file and the fnv of the bytes it was loaded
/// from, and, when the file on disk was refused since, why (a restart would load that file).
fn model_note(path: &Path, in_use: u64, refused: Option<&str>) -> String {
    let using = format!("model {} (fnv {in_use:016x})", path.display());
    match refused {
        None => using,
        Some(why) => {
            format!("{using}; the file on disk now was refused ({why}): a restart would fail on it")
        }
    }
}

fn model_id(path: &Path) -> u64 {
    std::fs::read(path)
        .map(|b| echoloc_schemas::shm::fnv1a(&b))
        .unwrap_or(0)
}

/// What steps the reservoir: the model as trained, or a learner.
enum Engine {
    Fixed(Box<Predictor<Box<Model>>>),
    Learning(Box<Learner>),
}

impl Engine {
    fn state(&self) -> (&[f32], &[f32]) {
        match self {
            Engine::Fixed(p) => p.state(),
            Engine::Learning(l) => l.state(),
        }
    }

    fn restore(&mut self, x: &[f32], y: &[f32]) -> bool {
        match self {
            Engine::Fixed(p) => p.restore(x, y),
            Engine::Learning(l) => l.restore(x, y),
        }
    }

    /// The scores, the winner and the readout's online updates so far.
    fn step(&mut self, block: u64, input: &[f32]) -> (&[f32], Option<usize>, u64) {
        match self {
            Engine::Fixed(p) => {
                let (s, w) = p.step(input);
                (s, w, 0)
            }
            Engine::Learning(l) => {
                let updates = l.updates();
                let (s, w) = l.predict(block, input);
                (s, w, updates)
            }
        }
    }
}

/// Checks the learning settings before anything starts.
fn check_learning(settings: &Settings, learn: &LearnSettings) -> Result<(), ServiceError> {
    let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    if same(&learn.snapshot, &settings.model) {
        return Err(ServiceError::Mismatch {
            path: settings.model.clone(),
            message: "the snapshot path is the model file the service starts from: a snapshot \
                      would be taken for a new model and restart the reservoir; give another path"
                .into(),
        });
    }
    Ok(())
}

/// Writes the learner's readout and state to the snapshot path; logs and counts a failure.
fn snapshot(learner: &Learner, path: &Path, report: &mut Report, why: &str) {
    match learner.save_snapshot(path) {
        Ok(()) => {
            report.snapshots += 1;
            tracing::info!(
                path = %path.display(),
                updates = learner.updates(),
                classes = learner.classes(),
                "snapshot of the learned readout written ({why})"
            );
        }
        Err(e) if learner.classes() == 0 => {
            tracing::warn!("no snapshot ({why}): nothing learned yet ({e})");
        }
        Err(e) => {
            report.failed_snapshots += 1;
            tracing::error!(
                path = %path.display(),
                "snapshot ({why}) not written, still predicting and learning: {e}"
            );
        }
    }
}

/// The learner a learning service starts with: the snapshot's, continued, when the snapshot
/// path holds one of this model's reservoir; else a new one on the model. A file there that
/// is not such a snapshot is refused: a snapshot would overwrite it.
fn start_learner(
    settings: &Settings,
    learn: &LearnSettings,
    model: Model,
    rls: RlsSettings,
) -> Result<Learner, ServiceError> {
    let path = &learn.snapshot;
    if !path.exists() {
        // A model that is itself a snapshot goes on with what it learned.
        return Learner::open(&settings.model, model, learn.start, rls).map_err(|e| {
            ServiceError::Mismatch {
                path: settings.model.clone(),
                message: e.to_string(),
            }
        });
    }
    let refuse = |message: String| {
        Err(ServiceError::Mismatch {
            path: path.clone(),
            message: format!(
                "{message}; a snapshot would overwrite it: remove it or give another --snapshot"
            ),
        })
    };
    let snap = match Model::load(path) {
        Ok(m) => m,
        Err(e) => return refuse(format!("exists and is not a model file ({e})")),
    };
    let same = snap.reservoir == model.reservoir
        && snap.normalizer == model.normalizer
        && snap.task == model.task
        && snap.d_t == model.d_t
        && snap.robot.difference(&model.robot).is_none();
    if !same {
        return refuse(format!(
            "exists and is not a snapshot of {}'s reservoir",
            settings.model.display()
        ));
    }
    let state = match crate::learner::snapshot_state(path, &snap) {
        Ok(Some(state)) => state,
        Ok(None) => return refuse("exists and holds no online learning state".into()),
        Err(e) => return refuse(e.to_string()),
    };
    tracing::info!(
        snapshot = %path.display(),
        updates = state.updates,
        classes = state.classes,
        "continuing the learning this snapshot holds (blocks learned after it was written are \
         not in it)"
    );
    Ok(Learner::continuing(snap, &state, rls)?)
}

/// Opens the teaching topic if it is there and labels the run the service predicts (its
/// `sensors_stream` is the downsampled stream's); a topic of another run is refused, once
/// logged, and looked at again at the next tick.
fn open_teaching<S: Teaching>(
    node: &bus::BusNode,
    topic: &Topic<S>,
    teacher: Teacher,
    run: Option<&str>,
    refused: &mut Option<String>,
) -> Option<bus::Subscriber<S>> {
    if !topic.exists(node).unwrap_or(false) {
        return None;
    }
    let channel = topic.open(node).ok()?;
    let theirs = match teacher {
        // The truth's stream has its frames' id.
        Teacher::Truth => channel.stream().map(|s| topic::sensors_stream_value(s.id)),
        Teacher::Labels => channel.attribute(topic::SENSORS_STREAM),
    };
    if theirs.as_deref() != run || run.is_none() {
        let why = format!(
            "{} labels frames of sensor stream {}, but the frames predicted are of sensor stream {}: not learning from it (labels of another run)",
            topic.name(),
            theirs.as_deref().unwrap_or("(not given)"),
            run.unwrap_or("(not given by the downsampler)")
        );
        if refused.as_deref() != Some(&why) {
            tracing::error!("{why}");
            *refused = Some(why);
        }
        return None;
    }
    // With the history: the truth flows before the first block reaches the service.
    match channel.subscriber(SubscribeFrom::StartWithHistory) {
        Ok(s) => {
            tracing::info!("learning from {}", topic.name());
            Some(s)
        }
        Err(e) => {
            tracing::error!("cannot subscribe to {}: {e}", topic.name());
            None
        }
    }
}

/// What a signal asked of the service, kept until it is acted on.
#[derive(Clone)]
struct Requests {
    /// SIGHUP: load the model file again (`pipeline retrain` sends it).
    reload: std::sync::Arc<AtomicBool>,
    /// SIGUSR1: write a snapshot of the learned readout.
    snapshot: std::sync::Arc<AtomicBool>,
}

/// Blocks SIGHUP and SIGUSR1 until [`catch_signals`] catches them: `main` calls it first, so
/// that a request during start-up waits instead of ending the process (their default action).
pub fn hold_signals() {
    // Nothing to report to yet: a failure leaves them unblocked, as before this existed.
    let _ = mask_requests(libc::SIG_BLOCK);
}

/// Blocks (`SIG_BLOCK`) or unblocks (`SIG_UNBLOCK`) SIGHUP and SIGUSR1 on this thread; the
/// error number if pthread_sigmask fails.
fn mask_requests(how: libc::c_int) -> Result<(), i32> {
    // SAFETY: sigemptyset/sigaddset fill a local set; pthread_sigmask only reads it.
    let rc = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGHUP);
        libc::sigaddset(&mut set, libc::SIGUSR1);
        libc::pthread_sigmask(how, &set, std::ptr::null_mut())
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(rc)
    }
}

/// Catches SIGHUP and SIGUSR1 from now on, whose default action ends the process: the first
/// call installs the handlers, later ones return the same flags. [`run`] calls it first;
/// `main` calls it before anything else, so that a request sent while the service starts
/// (loading its model, waiting for its input) is kept and answered, not fatal.
pub fn catch_signals() -> Result<(), ServiceError> {
    catch_requests().map(|_| ())
}

fn catch_requests() -> Result<Requests, ServiceError> {
    static REQUESTS: std::sync::OnceLock<Requests> = std::sync::OnceLock::new();
    if let Some(r) = REQUESTS.get() {
        return Ok(r.clone());
    }
    // iceoryx2 installs its own handlers on the first use of its signal handling, replacing
    // any there were; signal-hook's must come after them to be called (and then calls
    // iceoryx2's too). The latch makes that first use now.
    bus::latch_termination();
    let r = Requests {
        reload: std::sync::Arc::new(AtomicBool::new(false)),
        snapshot: std::sync::Arc::new(AtomicBool::new(false)),
    };
    for (signal, flag) in [
        (signal_hook::consts::SIGHUP, &r.reload),
        (signal_hook::consts::SIGUSR1, &r.snapshot),
    ] {
        signal_hook::flag::register(signal, std::sync::Arc::clone(flag))
            .map_err(|e| ServiceError::Signal(e.to_string()))?;
    }
    // A spawner may block the two until now (the supervisor does: a signal between its fork
    // and this point would otherwise end the process); pending ones are delivered now.
    mask_requests(libc::SIG_UNBLOCK).map_err(|e| {
        ServiceError::Signal(format!(
            "pthread_sigmask: {}",
            std::io::Error::from_raw_os_error(e)
        ))
    })?;
    Ok(REQUESTS.get_or_init(|| r).clone())
}

/// Runs until SIGINT/SIGTERM (after predicting what is queued).
pub fn run(settings: &Settings) -> Result<Report, ServiceError> {
    match settings.learn.as_ref().map(|l| l.teacher) {
        None | Some(Teacher::Truth) => serve::<Truth>(settings, topic::truth()),
        Some(Teacher::Labels) => {
            let task = Model::load(&settings.model)?.task;
            serve::<Label>(settings, topic::teach(task))
        }
    }
}

/// [`run`], taught (when learning) by messages `S` on `teach_topic`.
fn serve<S: Teaching>(settings: &Settings, teach_topic: Topic<S>) -> Result<Report, ServiceError> {
    if let Some(learn) = &settings.learn {
        check_learning(settings, learn)?;
    }
    let Requests {
        reload,
        snapshot: snapshot_now,
    } = catch_requests()?;
    let model = load_model(&settings.model, settings.d_t, None)?;
    let model_hash = model_id(&settings.model);
    let (task, d_t) = (model.task, model.d_t);
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, &format!("reservoir-{task}"))?;
    let name = settings
        .name
        .clone()
        .unwrap_or_else(|| progress::service_name(&format!("reservoir-{task}")));
    let fingerprint =
        echoloc_schemas::shm::fnv1a(format!("reservoir task={task} d_t={d_t}").as_bytes());
    let (record, saved) = Progress::open(&config, &name, fingerprint)?;
    record.set_phase(Phase::WaitingForInput);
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
    // The model takes one robot's frames (checked first: another robot's frames are not even
    // the model's inputs).
    let robot = echoloc_schemas::robot::of_channel(&config, &input).map_err(|e| {
        ServiceError::Mismatch {
            path: settings.model.clone(),
            message: format!(
                "cannot tell which robot {} comes from: {e}",
                in_topic.name()
            ),
        }
    })?;
    check_robot(&settings.model, &model, &robot, in_topic.name())?;
    // The classes are the places of the world the model was trained in: its name, and its
    // files where both are known.
    if let (Some(stream), Some(trained)) = (
        input.attribute("world"),
        echoloc_world::identity::WorldId::from_provenance(&model.provenance),
    ) {
        let ours = echoloc_world::identity::WorldId::of_reference(&stream);
        if let Err(why) = ours.check_model(&trained) {
            return Err(ServiceError::Mismatch {
                path: settings.model.clone(),
                message: format!("{} ({stream}): {why}", in_topic.name()),
            });
        }
    }
    // The learner is made (and its settings and snapshot path checked) before anything is
    // published: a refusal holds no consumer up.
    let neurons = model.reservoir.neurons();
    let mut engine = match &settings.learn {
        None => Engine::Fixed(Box::new(Predictor::new(Box::new(model)))),
        Some(learn) => {
            let delta = learn
                .delta
                .unwrap_or_else(|| crate::learner::default_delta(&model));
            let rls = RlsSettings { delta, ..learn.rls };
            let learner = start_learner(settings, learn, model, rls)?;
            tracing::info!(
                start = learner.start().name(),
                classes = learner.classes(),
                updates = learner.updates(),
                forgetting = rls.forgetting,
                delta = learner.delta(),
                snapshot = %learn.snapshot.display(),
                "learning the readout online from {}",
                teach_topic.name()
            );
            Engine::Learning(Box::new(learner))
        }
    };
    let in_stream = input.stream().unwrap_or(Stream {
        id: 0,
        first_seq: 0,
    });
    let resume = saved
        .as_deref()
        .and_then(StageCheckpoint::<SensorFrame>::decode)
        .filter(|c| c.input == in_stream.id);
    let delivery = input.delivery();
    let out_topic = topic::prediction(task);
    // A prediction's seq is its block's: the output stream starts where the input does.
    let out_stream = resume
        .as_ref()
        .map_or_else(|| Stream::new(in_stream.first_seq), |c| c.output);
    let output = out_topic.publish(
        &node,
        delivery,
        &[("model", settings.model.display().to_string())],
        out_stream,
    )?;
    let wanted = match delivery {
        Delivery::Lossless => settings.min_subscribers,
        Delivery::Live => 0,
    };
    let publisher = output.publisher(
        PublisherOptions::new(settings.stall_timeout)
            .min_subscribers(wanted)
            .retain_as(&name),
    )?;
    let mut record = record;
    let in_port = record.register(Direction::Input, in_topic.name(), in_stream.id);
    let out_port = record.register(Direction::Output, out_topic.name(), out_stream.id);
    record.wanted(out_port, wanted);
    if delivery == Delivery::Lossless && settings.min_subscribers > 0 {
        record.set_phase(Phase::WaitingForSubscribers);
        match publisher.wait_for_subscribers(
            &node,
            settings.min_subscribers,
            settings.connect_timeout,
        ) {
            Err(BusError::Interrupted) => return Ok(Report::default()),
            other => other?,
        }
    }
    // What the predecessor sent and a consumer had not taken, before anything new.
    publisher.resend_retained()?;
    let mut report = Report::default();
    let (from, pending, done) = match resume {
        Some(c) => {
            // The state: the model's id, then x and y (absent if they did not fit the record).
            let mut r = StateReader::new(&c.state);
            let same_model = r.u64() == Some(model_hash);
            let (x, y) = (r.f32s(), r.f32s());
            let restored = same_model && x.zip(y).is_some_and(|(x, y)| engine.restore(&x, &y));
            report.resumed = true;
            if let Engine::Learning(l) = &engine {
                if l.updates() == 0 {
                    tracing::warn!(
                        "the predecessor's learned readout is not restored (no snapshot of it \
                         at the snapshot path): learning starts again"
                    );
                }
            }
            tracing::info!(
                done = ?c.done,
                pending = ?c.pending.map(|p| p.seq),
                state = if restored { "x restored" } else { "x = 0 (another model)" },
                "resuming the predecessor's {}",
                c.output
            );
            (
                c.resume_after()
                    .map_or(SubscribeFrom::Start, SubscribeFrom::After),
                c.pending,
                c.done,
            )
        }
        None => (SubscribeFrom::Start, None, None),
    };
    // Which run's frames these are: teaching labels must be for that run.
    let run_stream = input.attribute(topic::SENSORS_STREAM);
    let mut sub = input.subscriber(from)?;
    // The teaching topic, if it is there (the truth is, once the downsampler streams): taken
    // before the first block, so that no label is missed for want of a subscription (the tick
    // looks again until it is there).
    let mut refused_topic = None;
    let mut teaching: Option<bus::Subscriber<S>> = None;
    let mut teach_port = None;
    if let Some(learn) = &settings.learn {
        teaching = open_teaching(
            &node,
            &teach_topic,
            learn.teacher,
            run_stream.as_deref(),
            &mut refused_topic,
        );
        if let Some(t) = &teaching {
            let id = t.channel().stream().map_or(0, |st| st.id);
            teach_port = Some(record.register(Direction::Input, teach_topic.name(), id));
        }
    }
    tracing::info!(
        model = %settings.model.display(),
        %task,
        d_t,
        neurons,
        delivery = delivery.name(),
        "predicting {} from {}",
        out_topic.name(),
        in_topic.name()
    );
    record.set_phase(Phase::Running);
    let refused_counter = record.counter("refused reloads");
    record.set_note(&model_note(&settings.model, model_hash, None));
    let mut stamp = modified(&settings.model);
    struct Stage {
        engine: Engine,
        record: Progress,
        report: Report,
        done: Option<u64>,
        model_hash: u64,
        buf: StateWriter,
        state: StateWriter,
        step_ns: Vec<u32>,
        send_ns: Vec<u32>,
        update_ns: Vec<u32>,
        teach_port: Option<progress::PortId>,
    }
    impl Stage {
        /// Learns what the labels taught so far allow (timed per block).
        fn learn(&mut self) {
            if let Engine::Learning(l) = &mut self.engine {
                loop {
                    let t0 = std::time::Instant::now();
                    if l.apply(Some(l.updates() + 1)) == 0 {
                        break;
                    }
                    if self.update_ns.len() < TIMED {
                        self.update_ns
                            .push(t0.elapsed().as_nanos().min(u32::MAX as u128) as u32);
                    }
                }
            }
        }

        /// Commits x, the last block finished and the block taken (if any).
        fn checkpoint(&mut self, input: u64, output: Stream, taken: Option<&SensorFrame>) {
            let (x, y) = self.engine.state();
            self.state.clear().u64(self.model_hash).f32s(x).f32s(y);
            if self.state.as_slice().len() + 256 > progress::STATE_CAPACITY {
                // Too big to keep: a successor starts from x = 0 (it still resumes the stream).
                self.state.clear().u64(0);
            }
            StageCheckpoint::encode_parts(
                &mut self.buf,
                input,
                output,
                self.done,
                taken,
                self.state.as_slice(),
            );
            self.record.commit(self.buf.as_slice());
        }
    }
    // The tick replaces the predictor that the messages use.
    let stage = std::cell::RefCell::new(Stage {
        engine,
        record,
        report,
        done,
        model_hash,
        buf: StateWriter::new(),
        state: StateWriter::new(),
        step_ns: Vec::with_capacity(4096),
        send_ns: Vec::with_capacity(4096),
        update_ns: Vec::with_capacity(if settings.learn.is_some() { 4096 } else { 0 }),
        teach_port,
    });
    let on_block = |frame: &SensorFrame, event: SeqEvent| {
        let s = &mut *stage.borrow_mut();
        if let SeqEvent::Gap { missing } = event {
            tracing::warn!(
                missing,
                seq = frame.seq,
                "gap: downsampled frames lost before this one"
            );
        }
        s.record.count(in_port, frame.seq, frame.stamp_ns);
        // A frame that is not the robot's layout is not predicted (its block is a gap in the
        // predictions) and is counted; exiting would only make a successor meet it again.
        if let Err(message) = robot.check_frame(frame) {
            tracing::error!(
                "{}: {message}: not predicted (a gap in {})",
                in_topic.name(),
                out_topic.name()
            );
            s.report.refused_frames += 1;
            s.done = Some(frame.seq);
            s.checkpoint(in_stream.id, out_stream, None);
            return Ok(());
        }
        s.checkpoint(in_stream.id, out_stream, Some(frame));
        let t0 = std::time::Instant::now();
        let (scores, winner, updates) = s.engine.step(frame.seq, frame.inputs());
        let mut p = prediction(frame, (task, d_t), scores, winner);
        p.updates = updates;
        let t1 = std::time::Instant::now();
        publisher.send(&p)?;
        if s.step_ns.len() < TIMED {
            s.step_ns
                .push((t1 - t0).as_nanos().min(u32::MAX as u128) as u32);
            s.send_ns
                .push(t1.elapsed().as_nanos().min(u32::MAX as u128) as u32);
        }
        s.record.count(out_port, p.seq, p.stamp_ns);
        s.report.predictions += 1;
        s.done = Some(frame.seq);
        s.checkpoint(in_stream.id, out_stream, None);
        // Predicted first, then learned: the block's label may be here already.
        s.learn();
        Ok::<(), ServiceError>(())
    };
    let on_lesson = |m: &S, event: SeqEvent| {
        let s = &mut *stage.borrow_mut();
        if let Some(port) = s.teach_port {
            s.record.count(port, m.seq(), m.stamp_ns());
        }
        if let SeqEvent::Gap { missing } = event {
            tracing::warn!(
                missing,
                seq = m.seq(),
                "gap: teaching messages lost before this one"
            );
        }
        let Engine::Learning(l) = &mut s.engine else {
            return Ok(());
        };
        let taught = m
            .lesson(task)
            .inspect_err(|_| s.report.refused_teaching += 1)
            .and_then(|(first, last, label)| {
                l.teach(first, last, label).map_err(|e| e.to_string())
            });
        if let Err(e) = taught {
            // Every refusal is counted; the log shows the first ten and then every 1000th.
            let refused = s.report.refused_teaching + l.counts().refused_labels;
            if refused <= 10 || refused.is_multiple_of(1000) {
                tracing::error!(
                    "{}: not learned ({refused} refused so far), still predicting: {e}",
                    teach_topic.name()
                );
            }
            return Ok(());
        }
        s.learn();
        Ok::<(), ServiceError>(())
    };
    if let Some(p) = pending {
        on_block(&p, SeqEvent::InOrder)?;
    }
    let mut last_snapshot = (std::time::Instant::now(), 0u64);
    let on_tick = |g: &GapCounter, side: Option<&bus::Subscriber<S>>| {
        let s = &mut *stage.borrow_mut();
        s.record.gaps(in_port, g);
        s.record.heartbeat();
        let learn = settings.learn.as_ref();
        let mut opened = None;
        if let (Some(learn), Engine::Learning(l)) = (learn, &s.engine) {
            match side {
                Some(side) => {
                    if let Some(port) = s.teach_port {
                        s.record.gaps(port, &side.gaps());
                    }
                }
                None => {
                    opened = open_teaching(
                        &node,
                        &teach_topic,
                        learn.teacher,
                        run_stream.as_deref(),
                        &mut refused_topic,
                    );
                    if let Some(o) = &opened {
                        let id = o.channel().stream().map_or(0, |st| st.id);
                        s.teach_port =
                            Some(s.record.register(Direction::Input, teach_topic.name(), id));
                    }
                }
            }
            if snapshot_now.swap(false, Ordering::Relaxed) {
                snapshot(l, &learn.snapshot, &mut s.report, "SIGUSR1");
                last_snapshot = (std::time::Instant::now(), l.updates());
            } else if learn
                .snapshot_every
                .is_some_and(|every| last_snapshot.0.elapsed() >= every)
                && l.updates() != last_snapshot.1
            {
                snapshot(l, &learn.snapshot, &mut s.report, "periodic");
                last_snapshot = (std::time::Instant::now(), l.updates());
            }
            let c = l.counts();
            tracing::debug!(
                taught = c.taught,
                accuracy = ?c.accuracy(),
                late = c.late,
                classes = l.classes(),
                "learning"
            );
        }
        let now = modified(&settings.model);
        let hup = reload.swap(false, Ordering::Relaxed);
        if learn.is_some() && hup {
            tracing::warn!(
                "learning: SIGHUP does not load another model (SIGUSR1 writes a snapshot of the \
                 learned readout; a new model needs a restart)"
            );
        } else if learn.is_none() && (hup || (now.is_some() && now != stamp)) {
            stamp = now;
            let on_disk = model_id(&settings.model);
            let refused = if on_disk == s.model_hash {
                // The same bytes (a SIGHUP, a touch, the good file put back): the same model,
                // and x goes on.
                tracing::info!(
                    model = %settings.model.display(),
                    "the model file is the model in use: nothing to load"
                );
                s.record
                    .set_note(&model_note(&settings.model, on_disk, None));
                None
            } else {
                match load_model(&settings.model, Some(d_t), Some((&robot, in_topic.name()))) {
                    Ok(m) if m.task == task => {
                        s.engine = Engine::Fixed(Box::new(Predictor::new(Box::new(m))));
                        s.model_hash = on_disk;
                        s.report.reloads += 1;
                        s.record
                            .set_note(&model_note(&settings.model, on_disk, None));
                        tracing::info!(
                            model = %settings.model.display(),
                            reason = if hup { "SIGHUP" } else { "file changed" },
                            "new model loaded; reservoir restarts from x = 0"
                        );
                        None
                    }
                    Ok(m) => Some(format!(
                        "it is for task {}, this service serves {task}",
                        m.task
                    )),
                    Err(e) => Some(e.to_string()),
                }
            };
            if let Some(why) = refused {
                s.report.refused_reloads += 1;
                s.record.bump(refused_counter, 1);
                s.record
                    .set_note(&model_note(&settings.model, s.model_hash, Some(&why)));
                tracing::error!(
                    "new model {} refused, keeping the one in use: {why}",
                    settings.model.display()
                );
            }
        }
        tracing::debug!(
            frames = g.received,
            predictions = s.report.predictions,
            gaps = g.gaps,
            "counts"
        );
        Ok(opened)
    };
    // Snapshots come on the tick: as often as they are asked for.
    let tick = settings
        .learn
        .as_ref()
        .and_then(|l| l.snapshot_every)
        .map_or(settings.watch_interval, |e| e.min(settings.watch_interval));
    bus::consume_with_side(
        &node,
        &mut sub,
        &mut teaching,
        tick,
        on_block,
        on_lesson,
        on_tick,
    )?;
    let mut s = stage.into_inner();
    let g = sub.gaps();
    s.record.gaps(in_port, &g);
    if let (Some(t), Some(port)) = (&teaching, s.teach_port) {
        s.record.gaps(port, &t.gaps());
    }
    if let (Engine::Learning(l), Some(learn)) = (&s.engine, &settings.learn) {
        snapshot(l, &learn.snapshot, &mut s.report, "at exit");
        s.report.learned = l.counts();
    }
    s.record.close(Phase::Stopped);
    let mut report = s.report;
    report.input = g;
    report.teaching = teaching.map(|t| t.gaps()).unwrap_or_default();
    report.step = Timing::of(&mut s.step_ns);
    report.send = Timing::of(&mut s.send_ns);
    report.update = Timing::of(&mut s.update_ns);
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
            robot: Robot::epuck(0.15).unwrap(),
            provenance: Default::default(),
        }
    }

    #[test]
    fn a_model_that_does_not_fit_the_stream_is_refused_with_the_reason() {
        let p = Path::new("m.safetensors");
        assert!(check_model(p, &model(10, 4), 20).is_ok());
        let epuck = Robot::epuck(0.15).unwrap();
        assert!(check_robot(p, &model(10, 4), &epuck, "echoloc/sensors/ds20").is_ok());
        let mut other = epuck.clone();
        other.name = "sinar".into();
        let e = check_robot(p, &model(10, 4), &other, "echoloc/sensors/ds20")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("m.safetensors")
                && e.contains("the model is for robot epuck (8 range sensors")
                && e.contains("comes from robot sinar"),
            "{e}"
        );
        let near = Robot::epuck(0.05).unwrap();
        let e = check_robot(p, &model(10, 4), &near, "echoloc/sensors/ds20")
            .unwrap_err()
            .to_string();
        assert!(e.contains("to 0.15 m") && e.contains("to 0.05 m"), "{e}");
        let e = check_model(p, &model(10, 4), 10).unwrap_err().to_string();
        assert!(e.contains("d_t = 20") && e.contains("ds10"), "{e}");
        let e = check_model(p, &model(10, 65), 20).unwrap_err().to_string();
        assert!(e.contains("65 classes"), "{e}");
    }

    #[test]
    fn a_prediction_covers_its_blocks_raw_frames() {
        let frame = SensorFrame {
            seq: 3,
            stamp_ns: 77,
            ..Default::default()
        };
        let p = prediction(&frame, (Task::Locations, 10), &[0.5, -1.0], Some(0));
        assert_eq!((p.seq, p.frame_seq, p.stamp_ns), (3, 39, 77));
        assert_eq!(
            (p.task, p.num_classes, p.winner, p.frames_covered),
            (1, 2, 0, 10)
        );
        assert_eq!(&p.scores[..3], &[0.5, -1.0, 0.0]);
        let none = prediction(&frame, (Task::Events, 15), &[-0.5], None);
        assert_eq!(none.winner, NONE);
    }
}
