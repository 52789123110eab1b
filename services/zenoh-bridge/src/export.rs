//! `zenoh-bridge export`: a local robot's raw stream onto Zenoh.
//!
//! A consumer of `echoloc/sensors` and `echoloc/truth` on the local prefix, like the recorder:
//! its progress record registers both inputs, so a lossless source waits for it. Each message
//! goes out as it is taken and counts as taken then, as in every stage; lossless, at most
//! [`MAX_UNACKNOWLEDGED`] wait for the importer's acknowledgement (that it published them on its
//! own prefix) before it takes more. So what is in flight always stays within the topic's
//! history, and a restarted exporter resumes after the last acknowledged message of the same
//! stream (the importer drops what it already has); and on SIGINT/SIGTERM it stays until the
//! importer has acknowledged everything it put.

use crate::{ack_key, attachment, key, meta_key, payload, BridgeError, Carriage, Carried, Common};
use crate::{Ack, Meta, Tokens, META_VERSION};
use echoloc_schemas::bus::{self, BusError, Delivery, SeqEvent, Stream, SubscribeFrom};
use echoloc_schemas::progress::{Direction, Phase, PortId, Progress, StateReader, StateWriter};
use echoloc_schemas::topic::{self, RUN_INFO_KEYS};
use echoloc_schemas::{Message, SensorFrame, Truth};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Settings of an export.
#[derive(Debug, Clone)]
pub struct ExportSettings {
    /// What both directions share.
    pub common: Common,
    /// Whether to carry `echoloc/truth` too (a simulator's or replay's run has it; a hardware
    /// robot's has not).
    pub truth: bool,
    /// The service's name (its progress record's).
    pub name: String,
}

/// What an export carried.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ExportReport {
    /// `echoloc/sensors`.
    pub sensors: Carriage,
    /// `echoloc/truth`.
    pub truth: Carriage,
    /// Lossless: messages put but not acknowledged when it stopped (0 after a clean end).
    pub unacknowledged: u64,
    /// Whether it resumed a predecessor's stream.
    pub resumed: bool,
}

/// One carried topic: the Zenoh publisher, the acknowledgements and what waits for them.
pub(crate) struct Outgoing {
    pub(crate) what: Carried,
    pub(crate) publisher: zenoh::pubsub::Publisher<'static>,
    pub(crate) port: PortId,
    pub(crate) stream: Stream,
    /// `seq` + 1 of the last message the importer acknowledged (0: none).
    acked: Arc<AtomicU64>,
    /// Lossless: what was put and not yet acknowledged (seq, payload), for an importer that
    /// joins (a restarted one) to get again.
    unacked: VecDeque<(u64, Vec<u8>)>,
    /// The importers there (their liveliness tokens), and how many joins this topic has put
    /// its window again for.
    importers: Arc<Importers>,
    joins_seen: u64,
    /// The last `seq` counted consumed (what a successor resumes after).
    pub(crate) done: Option<u64>,
    pub(crate) carriage: Carriage,
    /// Keeps the acknowledgement subscription declared.
    _acks: zenoh::pubsub::Subscriber<()>,
}

/// Lossless: messages put and not yet acknowledged, at most, per topic. A message counts as
/// taken (the source's credit) when it is put, as in every stage; holding no more than this
/// unacknowledged keeps what a successor must put again within the topic's history:
/// sent − acknowledged ≤ [`LOSSLESS_CREDIT`] + this ≤ [`HISTORY`]. It bounds the rate by the
/// round trip (8 per round trip: 0.3 ms here, 27,000 messages/s; 5 ms on a Wi-Fi LAN, 1,600,
/// against the 31 a simulated e-puck sends).
///
/// [`LOSSLESS_CREDIT`]: echoloc_schemas::bus::LOSSLESS_CREDIT
/// [`HISTORY`]: echoloc_schemas::bus::HISTORY
pub const MAX_UNACKNOWLEDGED: usize = echoloc_schemas::bus::RESUME_SLACK;

/// Lossless: how long a second importer of one robot waits for the one there to go (a
/// restarted importer's predecessor) before it refuses itself: longer than Zenoh's default
/// lease (10 s), the longest a dead importer's token outlives it (its machine gone without
/// closing the link). A lossless stream has one importer: the exporter forgets what the one it
/// follows acknowledged, so another would silently miss it.
pub const TWO_IMPORTERS_GRACE: Duration = Duration::from_secs(12);

/// The importers of the exported robot, as their liveliness tokens say, and whose
/// acknowledgements count.
pub(crate) struct Importers {
    tokens: Tokens,
    joins: Arc<AtomicU64>,
    robot_id: String,
    lossless: bool,
    /// Lossless: the importer whose acknowledgements count: the first to acknowledge, and
    /// another only once that one's token is gone (its successor, after a restart).
    followed: std::sync::Mutex<Option<String>>,
    /// Importers whose acknowledgements were refused while another was followed.
    refused: std::sync::Mutex<std::collections::BTreeSet<String>>,
    /// An acknowledgement of another stream under this robot id (the stream, the importer):
    /// another exporter's stream is imported under the id this one claims.
    foreign: std::sync::Mutex<Option<(u64, String)>>,
}

impl Importers {
    pub(crate) fn new(tokens: Tokens, robot_id: &str, lossless: bool) -> Importers {
        Importers {
            joins: tokens.joins(),
            tokens,
            robot_id: robot_id.to_string(),
            lossless,
            followed: std::sync::Mutex::new(None),
            refused: std::sync::Mutex::new(std::collections::BTreeSet::new()),
            foreign: std::sync::Mutex::new(None),
        }
    }

    /// Whether `ack` counts for this export's stream `stream`: its stream's, and (lossless)
    /// from the importer followed.
    fn counts(&self, ack: &Ack, stream: u64) -> bool {
        if ack.stream != stream {
            let mut f = self.foreign.lock().unwrap_or_else(|e| e.into_inner());
            f.get_or_insert_with(|| (ack.stream, ack.importer.clone()));
            return false;
        }
        if !self.lossless {
            return true;
        }
        let mut followed = self.followed.lock().unwrap_or_else(|e| e.into_inner());
        match followed.as_deref() {
            Some(z) if z == ack.importer => true,
            Some(z) if self.tokens.now().iter().any(|t| t == z) => {
                let mut refused = self.refused.lock().unwrap_or_else(|e| e.into_inner());
                if refused.insert(ack.importer.clone()) {
                    tracing::warn!(
                        importer = ack.importer,
                        followed = z,
                        "a second importer of robot {} acknowledges: refused (a lossless \
                         stream has one importer; the one there goes on)",
                        self.robot_id
                    );
                }
                false
            }
            _ => {
                tracing::info!(importer = ack.importer, "following the acknowledgements of");
                *followed = Some(ack.importer.clone());
                true
            }
        }
    }

    /// The importers there now (their sessions).
    pub(crate) fn sessions(&self) -> Vec<String> {
        self.tokens.now()
    }

    /// Importers refused so far.
    pub(crate) fn refused(&self) -> u64 {
        self.refused.lock().unwrap_or_else(|e| e.into_inner()).len() as u64
    }

    /// An error once an importer acknowledges another stream under this robot id: the id is
    /// another exporter's, whose stream is imported, and this exporter is the newcomer.
    pub(crate) fn check(&self, stream: u64) -> Result<(), BridgeError> {
        let f = self.foreign.lock().unwrap_or_else(|e| e.into_inner());
        let Some((theirs, importer)) = f.as_ref() else {
            return Ok(());
        };
        Err(BridgeError::Remote {
            key: crate::ack_key(&self.robot_id, Carried::Sensors),
            message: format!(
                "robot id '{}' is already exported: importer {importer} acknowledges stream \
                 {theirs:016x} under it, not this export's {stream:016x}; each robot needs its \
                 own id (or stop the other exporter first)",
                self.robot_id
            ),
        })
    }

    /// Why a message waits for its acknowledgement, for a stall's error.
    fn why_unacknowledged(&self, seq: u64) -> String {
        if self.tokens.is_empty() {
            format!(
                "no importer of robot '{}' is connected (none has a liveliness token), and seq \
                 {seq} waits for one to acknowledge it: start `zenoh-bridge import --robot-id \
                 {}`, or check the link",
                self.robot_id, self.robot_id
            )
        } else {
            format!("the importer has not acknowledged seq {seq} (is its side's consumer stalled?)")
        }
    }
}

impl Outgoing {
    /// Declares topic `what`'s publisher and acknowledgement subscription for robot `robot_id`'s
    /// stream `stream`, counted on `port`: lossless (`importers.lossless`) blocks on a full
    /// link and goes out at once; live drops. Acknowledgements count as `importers` says.
    pub(crate) fn declare(
        session: &zenoh::Session,
        robot_id: &str,
        what: Carried,
        stream: Stream,
        importers: &Arc<Importers>,
        port: PortId,
    ) -> Result<Outgoing, BridgeError> {
        let lossless = importers.lossless;
        let k = key(robot_id, what);
        let publisher = session
            .declare_publisher(k.clone())
            .congestion_control(if lossless {
                CongestionControl::Block
            } else {
                CongestionControl::Drop
            })
            // Lossless holds few messages in flight: each goes at once, not batched.
            .express(lossless)
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("declaring a publisher on {k}"), e))?;
        let acked = Arc::new(AtomicU64::new(0));
        let ak = ack_key(robot_id, what);
        let acks = {
            let (acked, importers) = (acked.clone(), importers.clone());
            session
                .declare_subscriber(ak.clone())
                .callback(move |sample| {
                    let Some(ack) = Ack::decode(&sample.payload().to_bytes()) else {
                        return;
                    };
                    if importers.counts(&ack, stream.id) {
                        acked.fetch_max(ack.next, Ordering::AcqRel);
                    }
                })
                .wait()
                .map_err(|e| BridgeError::zenoh(format!("declaring {ak}"), e))?
        };
        Ok(Outgoing {
            what,
            publisher,
            port,
            stream,
            acked,
            unacked: VecDeque::new(),
            importers: importers.clone(),
            joins_seen: 0,
            done: None,
            carriage: Carriage::default(),
            _acks: acks,
        })
    }

    /// It resumes a predecessor that had consumed `done` last (of the same stream).
    pub(crate) fn resuming(mut self, done: Option<u64>) -> Outgoing {
        if let Some(d) = done {
            self.acked.store(d + 1, Ordering::Release);
        }
        self.done = done;
        self
    }

    /// Puts `msg` once fewer than [`MAX_UNACKNOWLEDGED`] wait for their acknowledgement
    /// (lossless; waits at most `stall`, then fails as a stalled lossless send does).
    pub(crate) fn put<T: Message>(
        &mut self,
        msg: &T,
        event: SeqEvent,
        lossless: bool,
        record: &Progress,
        stall: Duration,
    ) -> Result<(), BridgeError> {
        if let SeqEvent::Gap { missing } = event {
            tracing::warn!(
                topic = self.what.name(),
                missing,
                seq = msg.seq(),
                "gap on the local topic: messages lost before this one"
            );
        }
        if lossless {
            let start = Instant::now();
            while {
                self.settle();
                self.resend_to_joined()?;
                self.unacked.len() >= MAX_UNACKNOWLEDGED
            } {
                if bus::terminating() {
                    return Err(BusError::Interrupted.into());
                }
                // Waiting for acknowledgements that never come, when the importer takes
                // another exporter's stream under this robot id.
                self.importers.check(self.stream.id)?;
                if start.elapsed() >= stall {
                    return Err(BusError::Stalled {
                        topic: self.publisher.key_expr().to_string(),
                        timeout: stall,
                        reason: self
                            .importers
                            .why_unacknowledged(self.unacked.front().map_or(0, |u| u.0)),
                    }
                    .into());
                }
                std::thread::sleep(Duration::from_micros(20));
            }
        }
        let bytes = payload(msg);
        if lossless {
            // Kept for an importer that joins later; live sends the one buffer. (A shared
            // `ZBytes` instead of the copy measured slower: 9,000 against 13,000 frames/s.)
            self.send(bytes.clone())?;
            self.carriage.messages += 1;
            record.count(self.port, msg.seq(), msg.stamp_ns());
            self.unacked.push_back((msg.seq(), bytes));
        } else {
            self.send(bytes)?;
            self.carriage.messages += 1;
            record.count(self.port, msg.seq(), msg.stamp_ns());
            self.done = Some(msg.seq());
        }
        Ok(())
    }

    fn send(&self, bytes: Vec<u8>) -> Result<(), BridgeError> {
        self.publisher
            .put(bytes)
            .attachment(attachment(self.stream.id).to_vec())
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("put on {}", self.publisher.key_expr()), e))
    }

    /// Puts the unacknowledged window again once an importer has joined since the last time:
    /// a restarted importer never got what its predecessor had not published (it drops what
    /// it has).
    pub(crate) fn resend_to_joined(&mut self) -> Result<(), BridgeError> {
        let joins = self.importers.joins.load(Ordering::Acquire);
        if joins == self.joins_seen {
            return Ok(());
        }
        self.joins_seen = joins;
        if !self.unacked.is_empty() {
            tracing::info!(
                topic = self.what.name(),
                messages = self.unacked.len(),
                first = self.unacked.front().map(|u| u.0),
                "an importer joined: putting the unacknowledged messages again"
            );
        }
        for (_, bytes) in &self.unacked {
            self.send(bytes.clone())?;
        }
        Ok(())
    }

    /// Forgets what the importer acknowledged; whether anything was.
    pub(crate) fn settle(&mut self) -> bool {
        let acked = self.acked.load(Ordering::Acquire);
        let mut any = false;
        while let Some(&(seq, _)) = self.unacked.front() {
            if seq >= acked {
                break;
            }
            self.done = Some(seq);
            self.unacked.pop_front();
            any = true;
        }
        any
    }
}

/// The checkpoint: per topic, its stream id and the last `seq` counted consumed (+1; 0 none).
pub(crate) fn encode(w: &mut StateWriter, out: &[&Outgoing]) {
    w.clear();
    for o in out {
        w.u64(o.stream.id).u64(o.done.map_or(0, |s| s + 1));
    }
}

pub(crate) fn decode(bytes: &[u8], n: usize) -> Option<Vec<(u64, Option<u64>)>> {
    let mut r = StateReader::new(bytes);
    (0..n)
        .map(|_| {
            let id = r.u64()?;
            let done = r.u64()?;
            Some((id, done.checked_sub(1)))
        })
        .collect()
}

/// Runs until SIGINT/SIGTERM; lossless, then waits (at most the stall timeout) until the
/// importer has acknowledged everything put.
pub fn run(settings: &ExportSettings) -> Result<ExportReport, BridgeError> {
    let c = &settings.common;
    crate::check_robot_id(&c.robot_id)?;
    let config = bus::config(c.iox_prefix.as_deref())?;
    let node = bus::node(&config, "zenoh-export")?;
    let fingerprint = echoloc_schemas::shm::fnv1a(
        format!("zenoh export {} truth={}", c.robot_id, settings.truth).as_bytes(),
    );
    let (mut record, saved) = Progress::open(&config, &settings.name, fingerprint)?;
    // The link first: a bad endpoint is told at once, and peers can connect while the local
    // source is still starting.
    let session = c
        .link
        .open(crate::access_control(&c.robot_id, crate::Side::Export))?;
    record.set_phase(Phase::WaitingForInput);
    let sensors = match topic::sensors().open_when_created(&node, c.connect_timeout) {
        Err(BusError::Interrupted) => return Ok(ExportReport::default()),
        other => other?,
    };
    let truth = if settings.truth {
        match topic::truth().open_when_created(&node, c.connect_timeout) {
            Err(BusError::Interrupted) => return Ok(ExportReport::default()),
            Err(BusError::NotCreated { topic, timeout }) => {
                return Err(BridgeError::Setting {
                    field: "truth",
                    message: format!(
                        "{topic} was not created within {timeout:?} although echoloc/sensors \
                         was: a hardware robot's run has no truth (export it with --no-truth)"
                    ),
                })
            }
            other => Some(other?),
        }
    } else {
        refuse_local_truth(&node)?;
        None
    };
    let no_stream = Stream {
        id: 0,
        first_seq: 0,
    };
    let robot = echoloc_schemas::robot::of_channel(&config, &sensors)?;
    let delivery = sensors.delivery();
    let lossless = delivery == Delivery::Lossless;
    let meta = Meta {
        version: META_VERSION,
        robot_id: c.robot_id.clone(),
        robot: robot.to_json(),
        delivery,
        run_info: RUN_INFO_KEYS
            .iter()
            .filter(|k| !matches!(**k, "robot" | "delivery"))
            .filter_map(|k| sensors.attribute(k).map(|v| (k.to_string(), v)))
            .collect(),
        sensors: sensors.stream().unwrap_or(no_stream),
        truth: truth.as_ref().map(|t| t.stream().unwrap_or(no_stream)),
        schemas: Meta::our_schemas(),
        importers: Vec::new(),
        exporter: session.zid().to_string(),
    };
    // The importers there now (their liveliness tokens), and how many ever joined.
    let importers = {
        let tokens = Tokens::watch(
            &session,
            &crate::importer_tokens(&c.robot_id),
            &session.zid().to_string(),
            "importer",
        )?;
        Arc::new(Importers::new(tokens, &c.robot_id, lossless))
    };
    let queryable = {
        let (meta, importers) = (meta.clone(), importers.clone());
        session
            .declare_queryable(meta_key(&c.robot_id))
            .callback(move |query| {
                let meta = Meta {
                    importers: importers.tokens.now(),
                    ..meta.clone()
                };
                let json = serde_json::to_vec(&meta).expect("Meta serialises");
                if let Err(e) = query.reply(query.key_expr().clone(), json).wait() {
                    tracing::warn!("answering {}: {e}", query.key_expr());
                }
            })
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("declaring {}", meta_key(&c.robot_id)), e))?
    };
    // Its presence, for an importer to tell one exporter of this robot id from two.
    let token = session
        .liveliness()
        .declare_token(crate::exporter_token(
            &c.robot_id,
            &session.zid().to_string(),
        ))
        .wait()
        .map_err(|e| BridgeError::zenoh("declaring the exporter's liveliness token", e))?;
    let saved = saved
        .as_deref()
        .and_then(|b| decode(b, 1 + usize::from(settings.truth)));
    let mut outgoing = Vec::new();
    for (i, (what, stream)) in [
        (Carried::Sensors, Some(meta.sensors)),
        (Carried::Truth, meta.truth),
    ]
    .into_iter()
    .enumerate()
    {
        let Some(stream) = stream else { continue };
        // Resume after the last consumed message of the same stream only.
        let done = saved
            .as_ref()
            .and_then(|s| s.get(i).copied())
            .filter(|(id, _)| *id == stream.id)
            .and_then(|(_, done)| done);
        let port = record.register(Direction::Input, &what.topic(), stream.id);
        let out = Outgoing::declare(&session, &c.robot_id, what, stream, &importers, port)?;
        outgoing.push(out.resuming(done));
    }
    let resumed = outgoing.iter().any(|o| o.done.is_some());
    let refused_importers = record.counter("refused importers");

    if lossless {
        // Nothing is taken before the importer is there: it declares its subscribers only once
        // the consumers on its side are.
        record.set_phase(Phase::WaitingForSubscribers);
        let keep_checking = || {
            if !settings.truth {
                refuse_local_truth(&node)?;
            }
            importers.check(meta.sensors.id)
        };
        if !await_importer(
            &node,
            &importers,
            &outgoing,
            c.connect_timeout,
            keep_checking,
        )? {
            return Ok(ExportReport::default());
        }
    }
    let from = |o: &Outgoing| o.done.map_or(SubscribeFrom::Start, SubscribeFrom::After);
    let mut sensors_sub = sensors.subscriber(from(&outgoing[0]))?;
    let mut truth_sub = match truth {
        Some(t) => Some(t.subscriber(from(&outgoing[1]))?),
        None => None,
    };
    record.set_phase(Phase::Running);
    tracing::info!(
        robot = c.robot_id,
        delivery = delivery.name(),
        resumed,
        "exporting {} onto {}",
        outgoing
            .iter()
            .map(|o| o.what.topic())
            .collect::<Vec<_>>()
            .join(" and "),
        outgoing
            .iter()
            .map(|o| o.publisher.key_expr().to_string())
            .collect::<Vec<_>>()
            .join(" and ")
    );

    struct Stage {
        outgoing: Vec<Outgoing>,
        record: Progress,
        buf: StateWriter,
    }
    impl Stage {
        /// Counts what was acknowledged and, if anything was, commits the checkpoint.
        fn settle(&mut self) -> Result<(), BridgeError> {
            let mut any = false;
            for o in &mut self.outgoing {
                any |= o.settle();
                o.resend_to_joined()?;
            }
            if any {
                let refs: Vec<&Outgoing> = self.outgoing.iter().collect();
                encode(&mut self.buf, &refs);
                self.record.commit(self.buf.as_slice());
            }
            Ok(())
        }
        fn unacked(&self) -> u64 {
            self.outgoing.iter().map(|o| o.unacked.len() as u64).sum()
        }
    }
    let stage = std::cell::RefCell::new(Stage {
        outgoing,
        record,
        buf: StateWriter::new(),
    });
    let stall = c.stall_timeout;
    let live_commit = |s: &mut Stage| {
        if !lossless {
            let refs: Vec<&Outgoing> = s.outgoing.iter().collect();
            encode(&mut s.buf, &refs);
            s.record.commit(s.buf.as_slice());
        }
    };
    let on_frame = |f: &SensorFrame, event: SeqEvent| {
        let s = &mut *stage.borrow_mut();
        let Stage {
            outgoing, record, ..
        } = s;
        outgoing[0].put(f, event, lossless, record, stall)?;
        s.settle()?;
        live_commit(s);
        Ok::<(), BridgeError>(())
    };
    let on_truth = |t: &Truth, event: SeqEvent| {
        let s = &mut *stage.borrow_mut();
        let Stage {
            outgoing, record, ..
        } = s;
        outgoing[1].put(t, event, lossless, record, stall)?;
        s.settle()?;
        live_commit(s);
        Ok::<(), BridgeError>(())
    };
    let mut last_report = Instant::now();
    let mut last_truth_check = Instant::now();
    // A short tick: acknowledgements arrive on Zenoh's threads, and the source's credit waits
    // for them to be counted (10 ms ≥ 24,800 messages/s through a 248-message credit).
    let consumed = bus::consume_with_side(
        &node,
        &mut sensors_sub,
        &mut truth_sub,
        Duration::from_millis(10),
        on_frame,
        on_truth,
        |g, side| {
            let mut s = stage.borrow_mut();
            s.settle()?;
            importers.check(meta.sensors.id)?;
            s.record.set_count(refused_importers, importers.refused());
            if !settings.truth && last_truth_check.elapsed() >= Duration::from_secs(1) {
                refuse_local_truth(&node)?;
                last_truth_check = Instant::now();
            }
            s.record.heartbeat();
            let port = s.outgoing[0].port;
            s.record.gaps(port, g);
            if let (Some(side), Some(o)) = (side, s.outgoing.get(1)) {
                s.record.gaps(o.port, &side.gaps());
            }
            if last_report.elapsed() >= Duration::from_secs(10) {
                tracing::info!(
                    frames = g.received,
                    gaps = g.gaps,
                    missing = g.missing,
                    unacknowledged = s.unacked(),
                    "counts"
                );
                last_report = Instant::now();
            }
            Ok(None)
        },
    );
    match consumed {
        // SIGINT/SIGTERM while waiting for an acknowledgement: a stop like any other.
        Err(BridgeError::Bus(BusError::Interrupted)) | Ok(()) => {}
        Err(e) => {
            let s = stage.borrow();
            tracing::error!(
                sensors = s.outgoing[0].carriage.messages,
                truth = s.outgoing.get(1).map_or(0, |o| o.carriage.messages),
                unacknowledged = s.unacked(),
                "the export ends on an error; counts so far"
            );
            return Err(e);
        }
    }
    let mut s = stage.into_inner();
    see_acknowledged(&mut s.outgoing, lossless, c.stall_timeout)?;
    {
        let refs: Vec<&Outgoing> = s.outgoing.iter().collect();
        encode(&mut s.buf, &refs);
        s.record.commit(s.buf.as_slice());
    }
    let gaps = |g: echoloc_schemas::bus::GapCounter, mut c: Carriage| {
        c.gaps = g.gaps;
        c.missing = g.missing;
        c
    };
    let report = ExportReport {
        sensors: gaps(sensors_sub.gaps(), s.outgoing[0].carriage),
        truth: match (&truth_sub, s.outgoing.get(1)) {
            (Some(t), Some(o)) => gaps(t.gaps(), o.carriage),
            _ => Carriage::default(),
        },
        unacknowledged: s.unacked(),
        resumed,
    };
    s.record.close(Phase::Stopped);
    drop((queryable, token));
    drop(s);
    if let Err(e) = session.close().wait() {
        tracing::warn!("closing the Zenoh session: {e}");
    }
    Ok(report)
}

/// Lossless: waits (at most `timeout`) until an importer is there (its liveliness token: a
/// viewer of the keys does not acknowledge) and every key of `outgoing` has a subscriber,
/// calling `check` as it waits. `Ok(false)`: SIGINT/SIGTERM came first.
pub(crate) fn await_importer(
    node: &bus::BusNode,
    importers: &Importers,
    outgoing: &[Outgoing],
    timeout: Duration,
    mut check: impl FnMut() -> Result<(), BridgeError>,
) -> Result<bool, BridgeError> {
    let keys = || {
        outgoing
            .iter()
            .map(|o| o.publisher.key_expr().to_string())
            .collect::<Vec<_>>()
            .join(" and ")
    };
    tracing::info!(
        "lossless: waiting for an importer of {} to subscribe",
        keys()
    );
    let start = Instant::now();
    loop {
        check()?;
        let mut all = !importers.tokens.is_empty();
        for o in outgoing {
            all &= o
                .publisher
                .matching_status()
                .wait()
                .map_err(|e| BridgeError::zenoh("matching status", e))?
                .matching();
        }
        if all {
            return Ok(true);
        }
        if start.elapsed() >= timeout {
            return Err(BridgeError::NotFound(format!(
                "lossless: no importer subscribed to {} within {timeout:?} (is `zenoh-bridge \
                 import --robot-id {}` running, and can it reach this machine on the endpoints \
                 given?)",
                keys(),
                importers.robot_id
            )));
        }
        if bus::wait_or_stop(node, Duration::from_millis(20)) {
            return Ok(false);
        }
    }
}

/// A stopping export's last duty, lossless: what was put goes on being delivered, so it stays
/// (at most `stall`) until the importer has acknowledged it all. What is still unacknowledged
/// then (a successor puts it again) is said and returned.
pub(crate) fn see_acknowledged(
    outgoing: &mut [Outgoing],
    lossless: bool,
    stall: Duration,
) -> Result<u64, BridgeError> {
    let unacked = |o: &[Outgoing]| o.iter().map(|o| o.unacked.len() as u64).sum::<u64>();
    if !lossless || unacked(outgoing) == 0 {
        return Ok(0);
    }
    tracing::info!(
        unacknowledged = unacked(outgoing),
        "stopping: waiting (at most {stall:?}) for the importer to acknowledge what was put"
    );
    let start = Instant::now();
    loop {
        for o in outgoing.iter_mut() {
            o.settle();
            o.resend_to_joined()?;
        }
        if unacked(outgoing) == 0 || start.elapsed() >= stall {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let left = unacked(outgoing);
    if left > 0 {
        let first = outgoing
            .iter()
            .filter_map(|o| o.unacked.front())
            .map(|u| u.0)
            .min()
            .unwrap_or(0);
        tracing::error!(
            unacknowledged = left,
            "stopping with messages the importer has not acknowledged within {stall:?} ({}): a \
             successor puts them again",
            outgoing[0].importers.why_unacknowledged(first)
        );
    }
    Ok(left)
}

/// `--no-truth` on a prefix whose source publishes truth: the importing side's graph would be
/// made for a run without it, and the source would wait for a truth consumer that never comes.
fn refuse_local_truth(node: &bus::BusNode) -> Result<(), BridgeError> {
    if topic::truth().exists(node)? {
        return Err(BridgeError::Setting {
            field: "no-truth",
            message: format!(
                "{} exists on this prefix: its source publishes ground truth (a simulator's or \
                 replay's run), so export it without --no-truth",
                topic::truth().name()
            ),
        });
    }
    Ok(())
}
