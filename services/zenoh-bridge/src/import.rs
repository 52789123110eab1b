//! `zenoh-bridge import`: a remote robot's raw stream onto the local prefix.
//!
//! It asks the exporter for the robot ([`Meta`]), refuses a schema it does not have or a robot
//! id two exporters answer for, and then publishes as a source does, through
//! [`SourcePublisher`]: the robot's description on this run, the remote's run attributes and
//! stream identity on `echoloc/sensors` and `echoloc/truth`, the wait for the consumers the
//! graph declares, and the lossless wait for the slowest. Only once those consumers are there
//! does it subscribe on Zenoh, which is what lets a lossless exporter start. Each message it
//! publishes is acknowledged back, cumulatively.
//!
//! Each topic crosses the link on its own, and goes out on B as it arrives: a frame and its
//! truth (the same `seq`) are paired by the consumers that need both, as on any prefix.

use crate::Tokens;
use crate::{ack_key, decode, key, meta_key, Ack, BridgeError, Carriage, Carried, Common, Meta};
use echoloc_schemas::bus::{self, Delivery, GapCounter, SeqEvent, Stream};
use echoloc_schemas::progress::Direction;
use echoloc_schemas::source::{SourcePublisher, SourceSpec};
use echoloc_schemas::{Robot, SensorFrame, Truth};
use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Messages received from Zenoh and not yet published, at most. Lossless: Zenoh's receiving
/// thread waits when it is full (and so, through TCP and `Block`, does the exporter); live: the
/// oldest is dropped, and counted by `seq` where it lands.
pub const QUEUE: usize = 1024;

/// Settings of an import.
#[derive(Debug, Clone)]
pub struct ImportSettings {
    /// What both directions share.
    pub common: Common,
    /// Lossless: consumers of `echoloc/sensors` the local graph declares.
    pub min_subscribers: usize,
    /// Lossless: consumers of `echoloc/truth` the local graph declares.
    pub min_truth_subscribers: usize,
    /// Whether the remote run has truth (a simulator's or replay's) or not (a hardware
    /// robot's); the other kind is refused, as the local graph was made for this one.
    pub truth: bool,
}

/// What an import carried.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ImportReport {
    /// `echoloc/sensors`.
    pub sensors: Carriage,
    /// `echoloc/truth`.
    pub truth: Carriage,
    /// Live: messages the queue dropped (the oldest) because publishing fell behind.
    pub dropped: u64,
    /// Whether it resumed a predecessor's stream.
    pub resumed: bool,
}

enum Incoming {
    Frame(SensorFrame),
    Truth(Truth),
}

/// The queue between Zenoh's threads and the publishing one. What is refused (another stream's
/// messages, undecodable ones) is counted where it arrives and never queued: a stranger's
/// flood neither pushes the stream's own messages out of a live queue nor blocks a lossless
/// one.
struct Queue {
    items: Mutex<(VecDeque<Incoming>, u64)>,
    changed: Condvar,
    lossless: bool,
    /// Refused on the sensors' and the truth's keys.
    refused: [std::sync::atomic::AtomicU64; 2],
}

impl Queue {
    /// Counts a refused message on `what`'s key; the first one's reason is logged.
    fn refuse(&self, what: Carried, why: String) {
        let i = usize::from(what == Carried::Truth);
        let n = self.refused[i].fetch_add(1, std::sync::atomic::Ordering::AcqRel);
        if n == 0 || (n + 1).is_multiple_of(1000) {
            tracing::warn!(topic = what.name(), refused = n + 1, "refused: {why}");
        }
    }

    /// Refused so far on the sensors' and the truth's keys.
    fn refused(&self) -> (u64, u64) {
        let r = |i: usize| self.refused[i].load(std::sync::atomic::Ordering::Acquire);
        (r(0), r(1))
    }

    fn push(&self, item: Incoming) {
        let mut q = self.items.lock().unwrap_or_else(|e| e.into_inner());
        while self.lossless && q.0.len() >= QUEUE {
            if bus::terminating() {
                return;
            }
            q = self
                .changed
                .wait_timeout(q, Duration::from_millis(100))
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        if q.0.len() >= QUEUE {
            q.0.pop_front();
            q.1 += 1;
        }
        q.0.push_back(item);
        self.changed.notify_all();
    }

    /// Everything queued, waiting at most `d` for something.
    fn take(&self, d: Duration) -> Vec<Incoming> {
        let mut q = self.items.lock().unwrap_or_else(|e| e.into_inner());
        if q.0.is_empty() {
            q = self
                .changed
                .wait_timeout(q, d)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        let items = q.0.drain(..).collect();
        self.changed.notify_all();
        items
    }

    fn dropped(&self) -> u64 {
        self.items.lock().unwrap_or_else(|e| e.into_inner()).1
    }
}

/// Asks for the robot's description until an exporter answers (at most `timeout` from
/// `started`); refuses two exporters of one robot id. `settle`: see [`crate::answers`].
fn find_exporter(
    session: &zenoh::Session,
    robot_id: &str,
    (started, timeout): (Instant, Duration),
    settle: bool,
) -> Result<Option<Meta>, BridgeError> {
    let k = meta_key(robot_id);
    let deadline = started + timeout;
    let parse = |bytes: &[u8]| Meta::parse(&k, bytes, robot_id);
    let same = |a: &Meta, b: &Meta| a.sensors == b.sensors;
    let Some(mut metas) = crate::answers(session, &k, deadline, settle, parse, same)? else {
        return Ok(None);
    };
    match metas.len() {
        0 => Err(BridgeError::NotFound(format!(
            "no exporter answered on {k} within {timeout:?} (is `zenoh-bridge export \
             --robot-id {robot_id}` running, and reachable on the endpoints given?)"
        ))),
        1 => Ok(metas.pop()),
        n => Err(BridgeError::Remote {
            key: k,
            message: format!(
                "robot id '{robot_id}' is exported by {n} bridges at once ({}): each robot \
                 needs its own id, or two robots' frames would mix",
                metas
                    .iter()
                    .map(|m| format!(
                        "{} of world {}",
                        m.sensors,
                        m.run_info
                            .iter()
                            .find(|(k, _)| k == "world")
                            .map_or("?", |(_, v)| v.as_str())
                    ))
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
        }),
    }
}

/// Lossless: asks the exporter again until no other importer of the robot is there (at most
/// [`TWO_IMPORTERS_GRACE`], the longest a dead one's token outlives it); the exporter's
/// answer, or `None` if stopped meanwhile. A lossless stream has one importer: the exporter
/// forgets what one acknowledged, which the other would then miss. The exporter says who
/// imports ([`Meta::importers`]): it is the one every importer reaches.
///
/// [`TWO_IMPORTERS_GRACE`]: crate::export::TWO_IMPORTERS_GRACE
fn alone(
    session: &zenoh::Session,
    robot_id: &str,
    mut meta: Meta,
    timeout: Duration,
) -> Result<Option<Meta>, BridgeError> {
    let start = Instant::now();
    while !meta.importers.is_empty() {
        if start.elapsed() >= crate::export::TWO_IMPORTERS_GRACE {
            return Err(BridgeError::Remote {
                key: crate::importer_tokens(robot_id),
                message: format!(
                    "robot '{robot_id}' is already imported by session {} (lossless): a lossless \
                     stream has one importer, or the other would miss what this one \
                     acknowledged; stop that import, or run this one in another robot's name",
                    meta.importers.join(", ")
                ),
            });
        }
        if bus::terminating() {
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(200));
        let Some(again) = find_exporter(session, robot_id, (Instant::now(), timeout), false)?
        else {
            return Ok(None);
        };
        meta = again;
    }
    Ok(Some(meta))
}

/// A gap in a lossless import: what the exporter put before `seq` went to another importer,
/// or this one joined a stream already under way (its predecessor's, or another's). Published,
/// it would make B's lossless run silently incomplete, so the import ends instead.
pub(crate) fn lossless_gap(robot_id: &str, what: Carried, seq: u64, missing: u64) -> BridgeError {
    BridgeError::Remote {
        key: key(robot_id, what),
        message: format!(
            "lossless: the {missing} messages before seq {seq} never reached this import (another \
             importer of the robot acknowledged them, or this import joined a stream already \
             under way); a lossless run cannot go on with a gap"
        ),
    }
}

/// The exporters of the imported robot id as the import judges them: the one whose stream it
/// imports (whose session changes when it restarts), and those that claim the id meanwhile.
struct Exporters {
    /// The session exporting the imported stream now.
    current: String,
    /// Every other session seen, and whether it was a claim.
    judged: std::collections::BTreeMap<String, bool>,
}

impl Exporters {
    fn new(meta: &Meta) -> Exporters {
        Exporters {
            current: meta.exporter.clone(),
            judged: Default::default(),
        }
    }

    /// Judges each exporter's token not judged yet, by the stream its `@meta` says it
    /// exports: the imported one is its exporter restarted (followed from now on); another
    /// is a claim on the id, refused and counted, while the imported stream's exporter is
    /// there, and the end of that stream once it is gone (an error: a new import takes the
    /// new stream). A token whose session does not answer is a claim.
    fn judge(
        &mut self,
        tokens: &Tokens,
        session: &zenoh::Session,
        robot_id: &str,
        stream: Stream,
    ) -> Result<(), BridgeError> {
        let now = tokens.now();
        for s in &now {
            if *s == self.current || self.judged.contains_key(s) {
                continue;
            }
            let theirs = ask_session(session, robot_id, s)?.map(|m| m.sensors);
            let current_there = now.contains(&self.current);
            if theirs == Some(stream) {
                tracing::info!(exporter = s, "the exporter of stream {stream} restarted");
                self.judged
                    .insert(std::mem::replace(&mut self.current, s.clone()), false);
                continue;
            }
            if let (Some(other), false) = (theirs, current_there) {
                return Err(BridgeError::Remote {
                    key: meta_key(robot_id),
                    message: format!(
                        "the imported stream {stream} ended (its exporter is gone), and robot id                          '{robot_id}' is exported again as stream {other}: a new import takes it"
                    ),
                });
            }
            tracing::warn!(
                claimant = s,
                exporter = self.current,
                "another exporter claims robot id '{robot_id}': refused (its messages are \
                 another stream's); the import of stream {stream} goes on"
            );
            self.judged.insert(s.clone(), true);
        }
        Ok(())
    }

    /// Claims refused so far.
    fn claims(&self) -> u64 {
        self.judged.values().filter(|c| **c).count() as u64
    }
}

/// The description exporter session `zid` gives (its answer among every exporter's), if it
/// answers within half a second.
fn ask_session(
    session: &zenoh::Session,
    robot_id: &str,
    zid: &str,
) -> Result<Option<Meta>, BridgeError> {
    let k = meta_key(robot_id);
    let replies = session
        .get(k.clone())
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(Duration::from_millis(500))
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("asking {k}"), e))?;
    let mut found = None;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            if let Ok(m) = Meta::parse(&k, &sample.payload().to_bytes(), robot_id) {
                if m.exporter == zid {
                    found = Some(m);
                }
            }
        }
    }
    Ok(found)
}

/// Runs until SIGINT/SIGTERM.
pub fn run(settings: &ImportSettings) -> Result<ImportReport, BridgeError> {
    let c = &settings.common;
    crate::check_robot_id(&c.robot_id)?;
    let config = bus::config(c.iox_prefix.as_deref())?;
    // The node first: it installs the handling of SIGINT/SIGTERM that the waits look at.
    let node = bus::node(&config, "zenoh-import")?;
    let session = c
        .link
        .open(crate::access_control(&c.robot_id, crate::Side::Import))?;
    let started = Instant::now();
    let settle = c.link.wait_for_peers(&session, started + c.connect_timeout);
    let asked = (started, c.connect_timeout);
    let Some(meta) = find_exporter(&session, &c.robot_id, asked, settle)? else {
        return Ok(ImportReport::default());
    };
    let meta = if meta.delivery == Delivery::Lossless {
        match alone(&session, &c.robot_id, meta, c.connect_timeout)? {
            Some(m) => m,
            None => return Ok(ImportReport::default()),
        }
    } else {
        meta
    };
    let robot = Robot::from_json(&meta.robot, &meta_key(&c.robot_id))?;
    match (settings.truth, meta.truth.is_some()) {
        (true, false) => {
            return Err(BridgeError::Remote {
                key: meta_key(&c.robot_id),
                message: "the exporter carries no truth (a hardware robot's run): import it \
                          with --no-truth"
                    .into(),
            })
        }
        (false, true) => {
            return Err(BridgeError::Remote {
                key: meta_key(&c.robot_id),
                message: "the exporter carries truth, and this import was told there is none \
                          (--no-truth): export with --no-truth too, or import without it"
                    .into(),
            })
        }
        _ => {}
    }
    // Every exporter of this robot id, as long as it runs: another than the one imported is
    // a claim on the id, refused (its messages are another stream's), counted and told, and
    // the import goes on.
    let zid = session.zid().to_string();
    let exporters = Tokens::watch(
        &session,
        &crate::exporter_tokens(&c.robot_id),
        &zid,
        "exporter",
    )?;
    let mut claims = Exporters::new(&meta);
    let lossless = meta.delivery == Delivery::Lossless;
    tracing::info!(
        robot = c.robot_id,
        delivery = meta.delivery.name(),
        "importing {} ({}) of {}",
        robot.name,
        meta.sensors,
        meta.run_info
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    let spec = SourceSpec {
        service: "zenoh-import",
        robot: &robot,
        run_info: meta
            .run_info
            .iter()
            .map(|(k, v)| (k.as_str(), v.clone()))
            .collect(),
        fingerprint: echoloc_schemas::shm::fnv1a(
            format!("zenoh import {} {:016x}", c.robot_id, meta.sensors.id).as_bytes(),
        ),
        delivery: meta.delivery,
        truth: meta.truth.is_some(),
        // A remote run's bodies do not cross: only its viewers draw them.
        bodies: false,
        min_subscribers: settings.min_subscribers,
        min_truth_subscribers: settings.min_truth_subscribers,
        stall_timeout: c.stall_timeout,
        first_seq: (
            meta.sensors.first_seq,
            meta.truth.map_or(0, |t| t.first_seq),
        ),
        stream_id: Some(meta.sensors.id),
    };
    let mut out = SourcePublisher::open(&config, &node, spec)?;
    // The link's own ports, for `status`: what arrived on each key, and its gaps, counted where
    // they land (the local topics' ports count what went out).
    let link_port = |out: &mut SourcePublisher, what: Carried| {
        out.record()
            .register(Direction::Input, &key(&c.robot_id, what), meta.sensors.id)
    };
    let link_ports = (
        link_port(&mut out, Carried::Sensors),
        meta.truth.map(|_| link_port(&mut out, Carried::Truth)),
    );
    let claims_counter = out.record().counter("refused exporters");
    let refused_counter = out.record().counter("refused messages");
    let resumed_after = out.resumed().last.map(|l| l.0);
    // Each topic crosses on its own, so the predecessor's last truth need not be its last
    // frame's seq (it may be ahead or behind): the truth resumes after the last truth it
    // published, or from the stream's start if it published none.
    let resumed_truth = resumed_after.map(|_| out.last_truth_published());
    if !out.wait_declared(&node, c.connect_timeout)? {
        if bus::terminating() {
            out.stop();
            return Ok(ImportReport::default());
        }
        return Err(BridgeError::Setting {
            field: "min-subscribers",
            message: format!(
                "the {} (and {}) consumer(s) of {} the graph declares did not subscribe within \
                 {:?}",
                settings.min_subscribers,
                settings.min_truth_subscribers,
                out.sensors_name(),
                c.connect_timeout
            ),
        });
    }

    let queue = Arc::new(Queue {
        items: Mutex::new((VecDeque::new(), 0)),
        changed: Condvar::new(),
        lossless,
        refused: Default::default(),
    });
    let subscribe = |what: Carried| {
        let queue = queue.clone();
        let k = key(&c.robot_id, what);
        session
            .declare_subscriber(k.clone())
            .callback(move |sample| {
                let payload = sample.payload().to_bytes();
                let attachment = sample.attachment().map(|a| a.to_bytes());
                let item = match what {
                    Carried::Sensors => decode::<SensorFrame>(&payload, attachment.as_deref())
                        .map(|(f, id)| (Incoming::Frame(f), id)),
                    Carried::Truth => decode::<Truth>(&payload, attachment.as_deref())
                        .map(|(t, id)| (Incoming::Truth(t), id)),
                    Carried::Prediction(_) => Err("a prediction on a raw stream's key".into()),
                };
                match item {
                    Ok((item, id)) if id == meta.sensors.id => queue.push(item),
                    Ok((_, id)) => queue.refuse(
                        what,
                        format!(
                            "a message of stream {id:016x}, not the imported {:016x}: another \
                             exporter publishes under this robot id",
                            meta.sensors.id
                        ),
                    ),
                    Err(e) => queue.refuse(what, e),
                }
            })
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("subscribing to {k}"), e))
    };
    let ack_publisher = |what: Carried| {
        let k = ack_key(&c.robot_id, what);
        session
            .declare_publisher(k.clone())
            .congestion_control(CongestionControl::Block)
            // Sent at once, not batched: the exporter holds back until it hears.
            .express(true)
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("declaring {k}"), e))
    };
    let ack_sensors = ack_publisher(Carried::Sensors)?;
    let ack_truth = ack_publisher(Carried::Truth)?;
    let ack = |p: &zenoh::pubsub::Publisher<'_>, next: u64| -> Result<(), BridgeError> {
        let bytes = Ack {
            stream: meta.sensors.id,
            next,
            importer: zid.clone(),
        }
        .encode();
        p.put(bytes)
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("acknowledging on {}", p.key_expr()), e))
    };
    let mut subs = vec![subscribe(Carried::Sensors)?];
    if meta.truth.is_some() {
        subs.push(subscribe(Carried::Truth)?);
    }
    // After the subscribers, on the same session: an exporter that sees it sees them.
    let token = session
        .liveliness()
        .declare_token(crate::importer_token(
            &c.robot_id,
            &session.zid().to_string(),
        ))
        .wait()
        .map_err(|e| BridgeError::zenoh("declaring the importer's liveliness token", e))?;
    tracing::info!(
        "publishing {} on {}",
        key(&c.robot_id, Carried::Sensors),
        out.sensors_name()
    );

    let mut report = ImportReport {
        resumed: resumed_after.is_some(),
        ..ImportReport::default()
    };
    let mut frame_gaps = GapCounter::expecting(Some(
        resumed_after.map_or(meta.sensors.first_seq, |s| s + 1),
    ));
    let mut truth_gaps = GapCounter::expecting(meta.truth.map(|t| match resumed_truth {
        Some(Some(last)) => last + 1,
        _ => t.first_seq,
    }));
    // A resumed import goes on counting its predecessor's gaps, as its ports go on counting
    // its messages.
    if resumed_after.is_some() {
        let seed = |g: &mut GapCounter, (gaps, missing, duplicates): (u64, u64, u64)| {
            g.gaps = gaps;
            g.missing = missing;
            g.duplicates = duplicates;
        };
        seed(&mut frame_gaps, out.record().recorded_gaps(link_ports.0));
        if let Some(p) = link_ports.1 {
            seed(&mut truth_gaps, out.record().recorded_gaps(p));
        }
    }
    let mut acked = (None::<u64>, None::<u64>);
    let mut last_report = Instant::now();
    let mut stopping = false;
    let mut interrupted = false;
    loop {
        if bus::terminating() && !stopping {
            // What Zenoh has delivered goes out; nothing more is taken.
            subs.clear();
            stopping = true;
        }
        let items = queue.take(if stopping {
            Duration::ZERO
        } else {
            Duration::from_millis(100)
        });
        let idle = items.is_empty();
        claims.judge(&exporters, &session, &c.robot_id, meta.sensors)?;
        out.record().set_count(claims_counter, claims.claims());
        for item in items {
            match item {
                Incoming::Frame(f) => match frame_gaps.observe(f.seq) {
                    SeqEvent::Duplicate => {
                        // A resumed exporter puts again what it had not seen acknowledged.
                        out.record().gaps(link_ports.0, &frame_gaps);
                        if let Some(a) = acked.0 {
                            ack(&ack_sensors, a + 1)?;
                        }
                    }
                    event => {
                        let r = out.record();
                        r.count(link_ports.0, f.seq, f.stamp_ns);
                        r.gaps(link_ports.0, &frame_gaps);
                        if let SeqEvent::Gap { missing } = event {
                            if lossless {
                                return Err(lossless_gap(
                                    &c.robot_id,
                                    Carried::Sensors,
                                    f.seq,
                                    missing,
                                ));
                            }
                            tracing::warn!(
                                missing,
                                seq = f.seq,
                                "gap: frames before this one never arrived (lost on a live \
                                 link, or sent before this import joined a live stream)"
                            );
                        }
                        if !out.publish(&f, &[], &[])? {
                            interrupted = true;
                            break;
                        }
                        report.sensors.messages += 1;
                        acked.0 = Some(f.seq);
                        ack(&ack_sensors, f.seq + 1)?;
                    }
                },
                Incoming::Truth(t) => match truth_gaps.observe(t.seq) {
                    SeqEvent::Duplicate => {
                        if let Some(p) = link_ports.1 {
                            out.record().gaps(p, &truth_gaps);
                        }
                        if let Some(a) = acked.1 {
                            ack(&ack_truth, a + 1)?;
                        }
                    }
                    event => {
                        if let Some(p) = link_ports.1 {
                            let r = out.record();
                            r.count(p, t.seq, t.stamp_ns);
                            r.gaps(p, &truth_gaps);
                        }
                        if let SeqEvent::Gap { missing } = event {
                            if lossless {
                                return Err(lossless_gap(
                                    &c.robot_id,
                                    Carried::Truth,
                                    t.seq,
                                    missing,
                                ));
                            }
                            tracing::warn!(
                                missing,
                                seq = t.seq,
                                "gap: truth before this one never arrived (lost on a live \
                                 link, or sent before this import joined a live stream)"
                            );
                        }
                        if !out.publish_truth(&t)? {
                            interrupted = true;
                            break;
                        }
                        report.truth.messages += 1;
                        acked.1 = Some(t.seq);
                        ack(&ack_truth, t.seq + 1)?;
                    }
                },
            }
        }
        let (rs, rt) = queue.refused();
        (report.sensors.refused, report.truth.refused) = (rs, rt);
        out.record().set_count(refused_counter, rs + rt);
        if interrupted || (stopping && idle) {
            break;
        }
        if last_report.elapsed() >= Duration::from_secs(10) {
            out.record().heartbeat();
            tracing::info!(
                frames = frame_gaps.received,
                gaps = frame_gaps.gaps,
                missing = frame_gaps.missing,
                refused = report.sensors.refused,
                "counts"
            );
            last_report = Instant::now();
        } else if idle {
            out.record().heartbeat();
        }
    }
    report.sensors.gaps = frame_gaps.gaps;
    report.sensors.missing = frame_gaps.missing;
    report.truth.gaps = truth_gaps.gaps;
    report.truth.missing = truth_gaps.missing;
    report.dropped = queue.dropped();
    drop((subs, token));
    out.finish(interrupted)?;
    if let Err(e) = session.close().wait() {
        tracing::warn!("closing the Zenoh session: {e}");
    }
    Ok(report)
}
