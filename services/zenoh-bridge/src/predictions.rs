//! A robot's predictions across machines: `zenoh-bridge export --prediction TASK` on the
//! machine whose reservoir services make them puts `echoloc/prediction/<task>` on
//! `echoloc/<robot id>/prediction/<task>`, and `zenoh-bridge import --prediction TASK` on a
//! third machine (a planner's, a dashboard's) publishes them on its own prefix, where a
//! recorder, `monitor` or `viz` takes them as on the machine that made them. Any Zenoh client
//! can also subscribe to the keys: each payload is the CDR bytes of `echoloc_msgs/Prediction`
//! with the stream id as attachment, as the raw stream's are.
//!
//! The rules are the raw stream's ([`crate::export`], [`crate::import`]): live drops and
//! counts; lossless holds at most [`crate::export::MAX_UNACKNOWLEDGED`] unacknowledged per
//! task for one importer, whose acknowledgements it follows, and takes nothing before that
//! importer is there. The predictions have control keys of their own (`@predictions`, the
//! `@prediction-exporter` and `@prediction-importer` tokens), so that they never take a raw
//! stream's exporter or importer for theirs.

use crate::export::{Importers, Outgoing};
use crate::summary::Summary;
use crate::{
    decode, key, predictions_meta_key, BridgeError, Carriage, Carried, Common, Schema, Tokens,
};
use echoloc_schemas::bus::{self, BusError, Delivery, GapCounter, PublisherOptions};
use echoloc_schemas::bus::{SeqEvent, Stream, SubscribeFrom};
use echoloc_schemas::progress::{Direction, Phase, Progress, StateWriter};
use echoloc_schemas::{topic, Prediction, Task};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Version of [`PredictionsMeta`]'s layout; an importer refuses another.
pub const PREDICTIONS_META_VERSION: u32 = 1;

/// One task's predictions as the exporter has them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskStream {
    /// The task.
    pub task: Task,
    /// Its prediction stream.
    pub stream: Stream,
    /// The model its reservoir service serves (the topic's `model` attribute), if it says.
    pub model: Option<String>,
}

/// What a predictions' exporter tells an importer (`@predictions`, JSON).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictionsMeta {
    /// [`PREDICTIONS_META_VERSION`].
    pub version: u32,
    /// The robot id of the keys.
    pub robot_id: String,
    /// The delivery of the predictions on the exporter's machine, which the importer's take.
    pub delivery: Delivery,
    /// The tasks exported.
    pub tasks: Vec<TaskStream>,
    /// The message schema.
    pub schema: Schema,
    /// The sessions importing the predictions when the exporter answered.
    pub importers: Vec<String>,
    /// The exporter's Zenoh session.
    pub exporter: String,
}

impl PredictionsMeta {
    /// Parses and checks an exporter's answer: its version, robot id and schema.
    pub fn parse(key: &str, bytes: &[u8], robot_id: &str) -> Result<PredictionsMeta, BridgeError> {
        let bad = |message: String| BridgeError::Remote {
            key: key.to_string(),
            message,
        };
        let m: PredictionsMeta = serde_json::from_slice(bytes).map_err(|e| {
            bad(format!(
                "not an echoloc predictions' description ({e}); expected the JSON of version \
                 {PREDICTIONS_META_VERSION}"
            ))
        })?;
        if m.version != PREDICTIONS_META_VERSION {
            return Err(bad(format!(
                "predictions version {}: this bridge reads version {PREDICTIONS_META_VERSION} \
                 (update both sides to one echoloc)",
                m.version
            )));
        }
        if m.robot_id != robot_id {
            return Err(bad(format!(
                "answers for robot id '{}', not '{robot_id}'",
                m.robot_id
            )));
        }
        if m.schema != Schema::of::<Prediction>() {
            return Err(bad(format!(
                "its message schema {:?} is not this build's {:?} (update both sides to one \
                 echoloc)",
                m.schema,
                Schema::of::<Prediction>()
            )));
        }
        Ok(m)
    }

    /// The stream of `task`, if exported.
    pub fn task(&self, task: Task) -> Option<&TaskStream> {
        self.tasks.iter().find(|t| t.task == task)
    }
}

/// Checks a list of tasks: at least one, each once.
fn check_tasks(tasks: &[Task]) -> Result<(), BridgeError> {
    let bad = |message: String| BridgeError::Setting {
        field: "prediction",
        message,
    };
    if tasks.is_empty() {
        return Err(bad(
            "no task: give --prediction TASK (events, locations, rooms)".into(),
        ));
    }
    for (i, t) in tasks.iter().enumerate() {
        if tasks[..i].contains(t) {
            return Err(bad(format!("{t} is given twice")));
        }
    }
    Ok(())
}

/// Settings of a predictions' export.
#[derive(Debug, Clone)]
pub struct ExportSettings {
    /// What both directions share.
    pub common: Common,
    /// The tasks whose predictions go out.
    pub tasks: Vec<Task>,
    /// The service's name (its progress record's).
    pub name: String,
}

/// What a predictions' export or import carried, per task.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Report {
    /// Per task: what crossed.
    pub tasks: Vec<(Task, Carriage)>,
    /// Lossless export: put and not acknowledged when it stopped; import: dropped by a full
    /// queue (live).
    pub left: u64,
}

/// Runs a predictions' export until SIGINT/SIGTERM; lossless, then waits (at most the stall
/// timeout) until the importer has acknowledged everything put.
pub fn export(settings: &ExportSettings) -> Result<Report, BridgeError> {
    let c = &settings.common;
    crate::check_robot_id(&c.robot_id)?;
    check_tasks(&settings.tasks)?;
    let config = bus::config(c.iox_prefix.as_deref())?;
    let node = bus::node(&config, "zenoh-export")?;
    let names: Vec<&str> = settings.tasks.iter().map(|t| t.name()).collect();
    let fingerprint = echoloc_schemas::shm::fnv1a(
        format!(
            "zenoh export {} predictions {}",
            c.robot_id,
            names.join(",")
        )
        .as_bytes(),
    );
    let (mut record, saved) = Progress::open(&config, &settings.name, fingerprint)?;
    let session = c
        .link
        .open(crate::access_control(&c.robot_id, crate::Side::Export))?;
    record.set_phase(Phase::WaitingForInput);
    let prefix = echoloc_schemas::progress::iox_prefix(&config);
    let mut summary = Summary::declare(&session, &c.robot_id, &prefix)?;
    let Some(channels) = open_predictions(&node, &settings.tasks, c.connect_timeout, &mut summary)?
    else {
        return Ok(Report::default());
    };
    let delivery = channels[0].1.delivery();
    if let Some((_, ch)) = channels.iter().find(|(_, ch)| ch.delivery() != delivery) {
        return Err(BridgeError::Setting {
            field: "prediction",
            message: format!(
                "{} is {} and {} is {}: the tasks exported together go one way",
                ch.name(),
                ch.delivery().name(),
                topic::prediction(channels[0].0).name(),
                delivery.name()
            ),
        });
    }
    let lossless = delivery == Delivery::Lossless;
    let zid = session.zid().to_string();
    let importers = Arc::new(Importers::new(
        Tokens::watch(
            &session,
            &crate::prediction_importer_tokens(&c.robot_id),
            &zid,
            "predictions' importer",
        )?,
        &c.robot_id,
        lossless,
    ));
    let meta = PredictionsMeta {
        version: PREDICTIONS_META_VERSION,
        robot_id: c.robot_id.clone(),
        delivery,
        tasks: channels
            .iter()
            .map(|(t, ch)| TaskStream {
                task: *t,
                stream: ch.stream().unwrap_or(Stream {
                    id: 0,
                    first_seq: 0,
                }),
                model: ch.attribute("model"),
            })
            .collect(),
        schema: Schema::of::<Prediction>(),
        importers: Vec::new(),
        exporter: zid.clone(),
    };
    summary.carry(
        meta.tasks
            .iter()
            .map(|t| (t.task, t.model.clone()))
            .collect(),
    );
    let _answers = answer_meta(&session, &c.robot_id, &meta, &importers)?;
    let _token = session
        .liveliness()
        .declare_token(crate::prediction_exporter_token(&c.robot_id, &zid))
        .wait()
        .map_err(|e| BridgeError::zenoh("declaring the predictions' exporter's token", e))?;
    let saved = saved
        .as_deref()
        .and_then(|b| crate::export::decode(b, channels.len()));
    let mut outgoing = Vec::new();
    for (i, ts) in meta.tasks.iter().enumerate() {
        let what = Carried::Prediction(ts.task);
        let done = saved
            .as_ref()
            .and_then(|s| s.get(i).copied())
            .filter(|(id, _)| *id == ts.stream.id)
            .and_then(|(_, d)| d);
        let port = record.register(Direction::Input, &what.topic(), ts.stream.id);
        let out = Outgoing::declare(&session, &c.robot_id, what, ts.stream, &importers, port)?;
        outgoing.push(out.resuming(done));
    }
    let refused_importers = record.counter("refused importers");
    if lossless {
        record.set_phase(Phase::WaitingForSubscribers);
        // The truth is followed while the exporter waits.
        let keep_up = || summary.keep_up(&node);
        if !crate::export::await_importer(&node, &importers, &outgoing, c.connect_timeout, keep_up)?
        {
            return Ok(Report::default());
        }
    }
    let mut subs = Vec::new();
    for ((_, ch), o) in channels.into_iter().zip(&outgoing) {
        subs.push(ch.subscriber(o.done.map_or(SubscribeFrom::Start, SubscribeFrom::After))?);
    }
    record.set_phase(Phase::Running);
    tracing::info!(
        robot = c.robot_id,
        delivery = delivery.name(),
        "exporting the predictions of {} onto echoloc/{}/prediction/…",
        names.join(", "),
        c.robot_id
    );
    let mut buf = StateWriter::new();
    let stall = c.stall_timeout;
    let result = (|| -> Result<(), BridgeError> {
        loop {
            summary.keep_up(&node)?;
            for (sub, o) in subs.iter().zip(outgoing.iter_mut()) {
                sub.drain(|p: &Prediction, event| {
                    summary.prediction(p);
                    o.put(p, event, lossless, &record, stall)
                })?;
                record.gaps(o.port, &sub.gaps());
                summary.gaps(task_of(o.what), sub.gaps());
            }
            let mut any = false;
            for o in outgoing.iter_mut() {
                // Live, what was put is consumed: every round is checkpointed.
                any |= o.settle() || !lossless;
                o.resend_to_joined()?;
                importers.check(o.stream.id)?;
            }
            if any {
                let refs: Vec<&Outgoing> = outgoing.iter().collect();
                crate::export::encode(&mut buf, &refs);
                record.commit(buf.as_slice());
            }
            record.set_count(refused_importers, importers.refused());
            record.heartbeat();
            if bus::wait_or_stop(&node, Duration::from_millis(10)) {
                return Ok(());
            }
        }
    })();
    match result {
        Err(BridgeError::Bus(BusError::Interrupted)) | Ok(()) => {}
        Err(e) => return Err(e),
    }
    // The last figures, of everything carried.
    summary.finish();
    let left = crate::export::see_acknowledged(&mut outgoing, lossless, stall)?;
    record.close(Phase::Stopped);
    let report = Report {
        tasks: outgoing
            .iter()
            .zip(&subs)
            .map(|(o, s)| {
                let g = s.gaps();
                let mut carried = o.carriage;
                carried.gaps = g.gaps;
                carried.missing = g.missing;
                (task_of(o.what), carried)
            })
            .collect(),
        left,
    };
    drop((outgoing, subs));
    if let Err(e) = session.close().wait() {
        tracing::warn!("closing the Zenoh session: {e}");
    }
    Ok(report)
}

/// A task's prediction topic.
type TaskChannel = (Task, bus::Channel<Prediction>);

/// Opens each task's prediction topic once its reservoir service has created it (at most
/// `timeout`), following the run's truth meanwhile so that the first predictions are scored
/// against it. `None`: SIGINT/SIGTERM came first.
fn open_predictions(
    node: &bus::BusNode,
    tasks: &[Task],
    timeout: Duration,
    summary: &mut Summary,
) -> Result<Option<Vec<TaskChannel>>, BridgeError> {
    let start = Instant::now();
    let mut channels: Vec<Option<bus::Channel<Prediction>>> = tasks.iter().map(|_| None).collect();
    loop {
        summary.keep_up(node)?;
        for (t, ch) in tasks.iter().zip(channels.iter_mut()) {
            if ch.is_none() && topic::prediction(*t).exists(node)? {
                *ch = Some(topic::prediction(*t).open(node)?);
            }
        }
        if channels.iter().all(Option::is_some) {
            let open = channels.into_iter().map(|c| c.expect("all open"));
            return Ok(Some(tasks.iter().copied().zip(open).collect()));
        }
        if start.elapsed() >= timeout {
            let (missing, _) = tasks
                .iter()
                .zip(&channels)
                .find(|(_, c)| c.is_none())
                .expect("one is missing");
            return Err(BusError::NotCreated {
                topic: topic::prediction(*missing).name().to_string(),
                timeout,
            }
            .into());
        }
        if bus::wait_or_stop(node, Duration::from_millis(20)) {
            return Ok(None);
        }
    }
}

fn task_of(what: Carried) -> Task {
    match what {
        Carried::Prediction(t) => t,
        _ => unreachable!("a predictions' bridge carries predictions only"),
    }
}

/// Declares the `@predictions` queryable: `meta`, with the importers there now.
fn answer_meta(
    session: &zenoh::Session,
    robot_id: &str,
    meta: &PredictionsMeta,
    importers: &Arc<Importers>,
) -> Result<zenoh::query::Queryable<()>, BridgeError> {
    let (meta, importers) = (meta.clone(), importers.clone());
    let k = predictions_meta_key(robot_id);
    session
        .declare_queryable(k.clone())
        .callback(move |query| {
            let m = PredictionsMeta {
                importers: importers.sessions(),
                ..meta.clone()
            };
            let json = serde_json::to_vec(&m).expect("the meta serialises");
            if let Err(e) = query.reply(query.key_expr().clone(), json).wait() {
                tracing::warn!("answering {}: {e}", query.key_expr());
            }
        })
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("declaring {k}"), e))
}

/// Settings of a predictions' import.
#[derive(Debug, Clone)]
pub struct ImportSettings {
    /// What both directions share.
    pub common: Common,
    /// The tasks whose predictions come in.
    pub tasks: Vec<Task>,
    /// Lossless: consumers of each prediction topic the local graph declares.
    pub min_subscribers: usize,
}

/// Asks `@predictions` until one exporter answers (at most `timeout` from `started`); refuses
/// two. `settle`: see [`crate::answers`].
fn find_exporter(
    session: &zenoh::Session,
    robot_id: &str,
    (started, timeout): (Instant, Duration),
    settle: bool,
) -> Result<Option<PredictionsMeta>, BridgeError> {
    let k = predictions_meta_key(robot_id);
    let parse = |bytes: &[u8]| PredictionsMeta::parse(&k, bytes, robot_id);
    let same = |a: &PredictionsMeta, b: &PredictionsMeta| a.exporter == b.exporter;
    let deadline = started + timeout;
    let Some(mut found) = crate::answers(session, &k, deadline, settle, parse, same)? else {
        return Ok(None);
    };
    match found.len() {
        0 => Err(BridgeError::NotFound(format!(
            "no predictions' exporter answered on {k} within {timeout:?} (is `zenoh-bridge \
             export --robot-id {robot_id} --prediction …` running, and reachable?)"
        ))),
        1 => Ok(found.pop()),
        n => Err(BridgeError::Remote {
            key: k,
            message: format!(
                "the predictions of robot id '{robot_id}' are exported by {n} bridges at once: \
                 each robot needs its own id"
            ),
        }),
    }
}

/// One task's side of an import: its local publisher, ports, gap counter and acknowledgements.
struct Incoming {
    task: Task,
    stream: Stream,
    /// This importer's Zenoh session, in its acknowledgements.
    importer: String,
    publisher: bus::Publisher<Prediction>,
    out_port: echoloc_schemas::progress::PortId,
    link_port: echoloc_schemas::progress::PortId,
    gaps: GapCounter,
    acked: Option<u64>,
    ack: zenoh::pubsub::Publisher<'static>,
    carriage: Carriage,
}

/// What the Zenoh threads hand the publishing one: a prediction of a task (or why it was
/// refused).
type Delivered = (usize, Result<Prediction, String>);

/// Runs a predictions' import until SIGINT/SIGTERM.
pub fn import(settings: &ImportSettings) -> Result<Report, BridgeError> {
    let c = &settings.common;
    crate::check_robot_id(&c.robot_id)?;
    check_tasks(&settings.tasks)?;
    let config = bus::config(c.iox_prefix.as_deref())?;
    let node = bus::node(&config, "zenoh-import")?;
    let session = c
        .link
        .open(crate::access_control(&c.robot_id, crate::Side::Import))?;
    let started = Instant::now();
    let settle = c.link.wait_for_peers(&session, started + c.connect_timeout);
    let asked = (started, c.connect_timeout);
    let Some(meta) = find_exporter(&session, &c.robot_id, asked, settle)? else {
        return Ok(Report::default());
    };
    let lossless = meta.delivery == Delivery::Lossless;
    if lossless && !meta.importers.is_empty() {
        return Err(BridgeError::Remote {
            key: crate::prediction_importer_tokens(&c.robot_id),
            message: format!(
                "the predictions of robot '{}' are already imported by session {} (lossless): \
                 a lossless stream has one importer",
                c.robot_id,
                meta.importers.join(", ")
            ),
        });
    }
    let zid = session.zid().to_string();
    let name = echoloc_schemas::progress::service_name("zenoh-import");
    let streams: Vec<TaskStream> = settings
        .tasks
        .iter()
        .map(|&t| {
            meta.task(t).cloned().ok_or_else(|| BridgeError::Remote {
                key: predictions_meta_key(&c.robot_id),
                message: format!(
                    "the exporter carries no {t} predictions (it carries {})",
                    meta.tasks
                        .iter()
                        .map(|x| x.task.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            })
        })
        .collect::<Result<_, _>>()?;
    let ids: Vec<String> = streams
        .iter()
        .map(|s| format!("{:016x}", s.stream.id))
        .collect();
    let fingerprint = echoloc_schemas::shm::fnv1a(
        format!("zenoh import {} predictions {}", c.robot_id, ids.join(",")).as_bytes(),
    );
    let (mut record, _) = Progress::open(&config, &name, fingerprint)?;
    let mut incoming = Vec::new();
    for ts in &streams {
        let local = Local {
            node: &node,
            name: &name,
            delivery: meta.delivery,
            min_subscribers: settings.min_subscribers,
            stall: c.stall_timeout,
        };
        incoming.push(open_incoming(
            &local,
            &session,
            &mut record,
            &c.robot_id,
            &zid,
            ts,
        )?);
    }
    let refused_counter = record.counter("refused messages");
    let claims_counter = record.counter("refused exporters");
    for i in &incoming {
        if !i
            .publisher
            .wait_declared(&node, settings.min_subscribers, c.connect_timeout)?
        {
            record.close(Phase::Stopped);
            return Ok(Report::default());
        }
        i.publisher.resend_retained()?;
    }
    let (tx, rx) = std::sync::mpsc::sync_channel::<Delivered>(crate::import::QUEUE);
    let dropped = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let mut subs = Vec::new();
    for (index, ts) in streams.iter().enumerate() {
        subs.push(subscribe(
            &session,
            &c.robot_id,
            index,
            ts,
            lossless,
            &tx,
            &dropped,
        )?);
    }
    drop(tx);
    let _token = session
        .liveliness()
        .declare_token(crate::prediction_importer_token(&c.robot_id, &zid))
        .wait()
        .map_err(|e| BridgeError::zenoh("declaring the predictions' importer's token", e))?;
    let exporters = Tokens::watch(
        &session,
        &crate::prediction_exporter_tokens(&c.robot_id),
        &zid,
        "predictions' exporter",
    )?;
    record.set_phase(Phase::Running);
    let mut claimants = std::collections::BTreeSet::new();
    let mut stopping = false;
    loop {
        if bus::terminating() && !stopping {
            subs.clear();
            stopping = true;
        }
        let wait = if stopping {
            Duration::ZERO
        } else {
            Duration::from_millis(100)
        };
        let got = rx.recv_timeout(wait);
        for s in exporters.now() {
            if s != meta.exporter && claimants.insert(s.clone()) {
                tracing::warn!(
                    claimant = s,
                    "another exporter claims the predictions of robot id '{}': refused; the \
                     import goes on",
                    c.robot_id
                );
            }
        }
        record.set_count(claims_counter, claimants.len() as u64);
        record.heartbeat();
        let (index, item) = match got {
            Ok(d) => d,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) if !stopping => continue,
            Err(_) => break,
        };
        let inc = &mut incoming[index];
        let p = match item {
            Ok(p) => p,
            Err(why) => {
                inc.carriage.refused += 1;
                record.bump(refused_counter, 1);
                if inc.carriage.refused == 1 {
                    tracing::warn!(task = inc.task.name(), "refused: {why}");
                }
                continue;
            }
        };
        if !take(inc, &p, lossless, &record, &c.robot_id)? {
            break;
        }
    }
    let report = Report {
        tasks: incoming
            .iter()
            .map(|i| {
                let mut carried = i.carriage;
                carried.gaps = i.gaps.gaps;
                carried.missing = i.gaps.missing;
                (i.task, carried)
            })
            .collect(),
        left: dropped.load(std::sync::atomic::Ordering::Acquire),
    };
    drop(subs);
    record.close(Phase::Stopped);
    if let Err(e) = session.close().wait() {
        tracing::warn!("closing the Zenoh session: {e}");
    }
    Ok(report)
}

/// Publishes `p` on the local prefix unless it is a repeat, and acknowledges it; `Ok(false)`:
/// SIGINT/SIGTERM came while a lossless send waited.
fn take(
    inc: &mut Incoming,
    p: &Prediction,
    lossless: bool,
    record: &Progress,
    robot_id: &str,
) -> Result<bool, BridgeError> {
    let what = Carried::Prediction(inc.task);
    match inc.gaps.observe(p.seq) {
        SeqEvent::Duplicate => {
            record.gaps(inc.link_port, &inc.gaps);
            if let Some(a) = inc.acked {
                acknowledge(inc, a + 1)?;
            }
            return Ok(true);
        }
        SeqEvent::Gap { missing } if lossless => {
            return Err(crate::import::lossless_gap(robot_id, what, p.seq, missing));
        }
        SeqEvent::Gap { missing } => tracing::warn!(
            task = inc.task.name(),
            missing,
            seq = p.seq,
            "gap: predictions before this one never arrived"
        ),
        SeqEvent::InOrder => {}
    }
    record.count(inc.link_port, p.seq, p.stamp_ns);
    record.gaps(inc.link_port, &inc.gaps);
    match inc.publisher.send(p) {
        Err(BusError::Interrupted) => return Ok(false),
        r => r?,
    }
    record.count(inc.out_port, p.seq, p.stamp_ns);
    inc.carriage.messages += 1;
    inc.acked = Some(p.seq);
    acknowledge(inc, p.seq + 1)?;
    Ok(true)
}

/// Acknowledges every message of the task's stream before `next`.
fn acknowledge(inc: &Incoming, next: u64) -> Result<(), BridgeError> {
    let bytes = crate::Ack {
        stream: inc.stream.id,
        next,
        importer: inc.importer.clone(),
    }
    .encode();
    inc.ack
        .put(bytes)
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("acknowledging on {}", inc.ack.key_expr()), e))
}

/// Where an import publishes: the local bus, its service's name, and the remote delivery.
struct Local<'a> {
    node: &'a bus::BusNode,
    name: &'a str,
    delivery: Delivery,
    min_subscribers: usize,
    stall: Duration,
}

/// The local side of one task: its prediction topic published with the remote stream's
/// identity and model, its ports, its gap counter (after what a predecessor published), and
/// its acknowledgement publisher.
fn open_incoming(
    local: &Local<'_>,
    session: &zenoh::Session,
    record: &mut Progress,
    robot_id: &str,
    zid: &str,
    ts: &TaskStream,
) -> Result<Incoming, BridgeError> {
    let what = Carried::Prediction(ts.task);
    let t = topic::prediction(ts.task);
    let attrs: Vec<(&str, String)> = ts.model.iter().map(|m| ("model", m.clone())).collect();
    let wanted = match local.delivery {
        Delivery::Lossless => local.min_subscribers,
        Delivery::Live => 0,
    };
    let publisher = t
        .publish(local.node, local.delivery, &attrs, ts.stream)?
        .publisher(
            PublisherOptions::new(local.stall)
                .min_subscribers(wanted)
                .retain_as(local.name),
        )?;
    let out_port = record.register(Direction::Output, t.name(), ts.stream.id);
    let link_port = record.register(Direction::Input, &key(robot_id, what), ts.stream.id);
    let resumed = record.recorded_last_seq(out_port);
    let ak = crate::ack_key(robot_id, what);
    let ack = session
        .declare_publisher(ak.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("declaring {ak}"), e))?;
    Ok(Incoming {
        task: ts.task,
        stream: ts.stream,
        importer: zid.to_string(),
        publisher,
        out_port,
        link_port,
        gaps: GapCounter::expecting(Some(resumed.map_or(ts.stream.first_seq, |s| s + 1))),
        acked: resumed,
        ack,
        carriage: Carriage::default(),
    })
}

/// Subscribes to task `ts`'s key; what arrives goes to `tx` as `(index, …)`: lossless waits
/// while the queue is full (and so, through TCP and `Block`, does the exporter); live drops
/// what does not fit and counts it in `dropped`.
fn subscribe(
    session: &zenoh::Session,
    robot_id: &str,
    index: usize,
    ts: &TaskStream,
    lossless: bool,
    tx: &std::sync::mpsc::SyncSender<Delivered>,
    dropped: &Arc<std::sync::atomic::AtomicU64>,
) -> Result<zenoh::pubsub::Subscriber<()>, BridgeError> {
    let k = key(robot_id, Carried::Prediction(ts.task));
    let (tx, dropped, stream) = (tx.clone(), dropped.clone(), ts.stream.id);
    session
        .declare_subscriber(k.clone())
        .callback(move |sample| {
            let attachment = sample.attachment().map(|a| a.to_bytes());
            let item =
                match decode::<Prediction>(&sample.payload().to_bytes(), attachment.as_deref()) {
                    Ok((p, id)) if id == stream => Ok(p),
                    Ok((_, id)) => Err(format!(
                    "a prediction of stream {id:016x}, not the imported {stream:016x}: another \
                     exporter publishes under this robot id"
                )),
                    Err(e) => Err(e),
                };
            let mut item = Some((index, item));
            while let Some(d) = item.take() {
                match tx.try_send(d) {
                    Ok(()) => {}
                    Err(std::sync::mpsc::TrySendError::Full(d)) if lossless => {
                        if bus::terminating() {
                            return;
                        }
                        std::thread::sleep(Duration::from_millis(1));
                        item = Some(d);
                    }
                    Err(std::sync::mpsc::TrySendError::Full(_)) => {
                        dropped.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
                    }
                    Err(std::sync::mpsc::TrySendError::Disconnected(_)) => return,
                }
            }
        })
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("subscribing to {k}"), e))
}
