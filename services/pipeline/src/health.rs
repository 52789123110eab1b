//! Health, observed: a service is healthy only while its inputs arrive and its outputs go out,
//! judged from the progress records the stages keep (see `echoloc_schemas::progress`) and the
//! graph (a consumer is compared with the producer of each of its inputs). A live pid proves
//! nothing: a consumer orphaned on a removed service has one too.

use crate::graph::Graph;
use echoloc_schemas::progress::{Direction, Phase, PortSnapshot, Snapshot};

/// How long a service may show no progress (while it has work) before it is unhealthy, at the
/// least: the slowest of our streams (a 20-frame block at 64 ms frames) comes every 1.3 s.
pub const STALL: u64 = 5_000_000_000;
/// How long a lossless publisher may wait for its consumers to take what it published before
/// it is shown held back (a consumer busy for a moment is not worth a word).
pub const HELD: u64 = 1_000_000_000;
/// How long a service may take to open its record and topics.
pub const START: u64 = 20_000_000_000;

/// What a service is doing, as `status` shows it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "state", content = "reason", rename_all = "kebab-case")]
pub enum Health {
    /// Started, not yet consuming and publishing.
    Starting(String),
    /// Waiting for something that is not its fault (its input to appear, subscribers).
    Waiting(String),
    /// Held back by a slower consumer downstream (lossless backpressure): working.
    HeldBack(String),
    /// Its inputs arrive and its outputs go out.
    Healthy,
    /// Not doing its work (alive, or gone since the supervisor last looked): why.
    Unhealthy(String),
    /// Exited; starting again after a back-off.
    Restarting(String),
    /// Could not write: its disk is full; starting again until there is space.
    DiskFull(String),
    /// A finite source that published everything.
    Finished,
    /// Gave up: it failed again and again right after starting (why), or may not restart.
    Failed(String),
    /// Stopped by `down`.
    Stopped,
}

impl Health {
    /// Whether `up` may call the service started: doing its work, or done with it.
    pub fn is_ok(&self) -> bool {
        matches!(
            self,
            Health::Healthy | Health::HeldBack(_) | Health::Finished
        )
    }

    /// The one-word state.
    pub fn name(&self) -> &'static str {
        match self {
            Health::Starting(_) => "starting",
            Health::Waiting(_) => "waiting",
            Health::HeldBack(_) => "held-back",
            Health::Healthy => "healthy",
            Health::Unhealthy(_) => "unhealthy",
            Health::Restarting(_) => "restarting",
            Health::DiskFull(_) => "disk full",
            Health::Finished => "finished",
            Health::Failed(_) => "failed",
            Health::Stopped => "stopped",
        }
    }

    /// What `status` shows for a service recorded as `self` whose process is `running` or not:
    /// a service recorded as alive whose process is gone (it exited since the supervisor last
    /// looked) is not shown as alive.
    pub fn as_seen(self, running: bool) -> Health {
        let alive = matches!(
            self,
            Health::Starting(_)
                | Health::Waiting(_)
                | Health::HeldBack(_)
                | Health::Healthy
                | Health::Unhealthy(_)
        );
        if alive && !running {
            Health::Unhealthy(
                "not running: it exited since the supervisor last looked (the supervisor \
                 restarts it or says why not)"
                    .into(),
            )
        } else {
            self
        }
    }

    /// Why, if there is a why.
    pub fn reason(&self) -> Option<&str> {
        match self {
            Health::Starting(r)
            | Health::Waiting(r)
            | Health::HeldBack(r)
            | Health::Unhealthy(r)
            | Health::Restarting(r)
            | Health::DiskFull(r)
            | Health::Failed(r) => Some(r),
            _ => None,
        }
    }
}

/// What the supervisor knows of one running service.
#[derive(Debug, Clone, Copy)]
pub struct Observed<'a> {
    /// Its pid.
    pub pid: u32,
    /// When it started, ns since the Unix epoch.
    pub started_ns: u64,
    /// Its progress record, if it exists.
    pub record: Option<&'a Snapshot>,
    /// Stopped by a signal (SIGSTOP, SIGTSTP, a debugger): it does nothing until SIGCONT.
    pub stopped: bool,
}

/// Whether process `pid` is stopped by a signal or a tracer (`T` or `t` in /proc/<pid>/stat).
pub fn is_stopped(pid: u32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // The state follows the command name, which is in parentheses and may contain any byte.
    stat.rsplit_once(')')
        .and_then(|(_, rest)| rest.trim_start().chars().next())
        .is_some_and(|c| c == 'T' || c == 't')
}

fn secs(ns: u64) -> String {
    format!("{:.0} s", ns as f64 * 1e-9)
}

/// How long a stream may be silent before its consumer or producer counts as stalled: at
/// least [`STALL`], and four of its mean intervals.
fn stall_after(port: &PortSnapshot, started_ns: u64) -> u64 {
    let mean = port.last_unix_ns.saturating_sub(started_ns) / port.count.max(1);
    STALL.max(mean.saturating_mul(4))
}

/// A consumer on the run's prefix that the graph does not declare (a recorder or a tool started
/// by hand): a lossless publisher waits for it too while it runs.
#[derive(Debug, Clone)]
pub struct Outsider {
    /// Its record's name.
    pub name: String,
    /// Its record.
    pub record: Snapshot,
    /// Stopped by a signal.
    pub stopped: bool,
}

/// The health of running service `i` at `now_ns`, given every service's observation (`None`:
/// not running now).
pub fn evaluate(graph: &Graph, all: &[Option<Observed>], i: usize, now_ns: u64) -> Health {
    evaluate_with(graph, all, &[], i, now_ns)
}

/// [`evaluate`], with the consumers outside the graph that a held-back service may be waiting
/// for.
pub fn evaluate_with(
    graph: &Graph,
    all: &[Option<Observed>],
    outsiders: &[Outsider],
    i: usize,
    now_ns: u64,
) -> Health {
    let Some(me) = all[i] else {
        return Health::Restarting("not running".into());
    };
    if me.stopped {
        return Health::Unhealthy(
            "stopped by a signal (SIGSTOP or SIGTSTP): it does nothing until SIGCONT".into(),
        );
    }
    let age = now_ns.saturating_sub(me.started_ns);
    let Some(rec) = me.record.filter(|r| r.pid == me.pid as u64) else {
        if age > START {
            return Health::Unhealthy(format!("no progress record {} after it started", secs(age)));
        }
        return Health::Starting("opening its topics".into());
    };
    let node = &graph.nodes[i];
    let phase = rec.phase.unwrap_or(Phase::Starting);
    match phase {
        Phase::Starting | Phase::WaitingForInput => {
            let what = match node.inputs.first() {
                Some(t) => format!("waiting for {t} to appear"),
                None => "opening its topics".into(),
            };
            return if age > START {
                Health::Unhealthy(format!("{what} for {}", secs(age)))
            } else {
                Health::Waiting(what)
            };
        }
        Phase::WaitingForSubscribers => {
            let want: Vec<String> = rec
                .ports
                .iter()
                .filter(|p| p.direction == Direction::Output && p.wanted > 0)
                .map(|p| format!("{} on {}", p.wanted, p.topic))
                .collect();
            return Health::Waiting(format!(
                "waiting for the subscribers the graph declares ({})",
                want.join(", ")
            ));
        }
        Phase::Finished | Phase::Stopped => return Health::Finished,
        Phase::Stalled => {
            return Health::Unhealthy(
                "its lossless delivery gave up on a consumer that stopped consuming".into(),
            )
        }
        Phase::Resuming => {
            return Health::Waiting("re-making what its predecessor had published".into())
        }
        Phase::Running => {}
    }
    if node.observer {
        // An observer (monitor, viz) takes what it sees and is judged by nothing else.
        return Health::Healthy;
    }
    // Waiting for its consumers (lossless credit) now: said at once, not after the stall floor.
    if let Some(since) = held_for(rec, now_ns) {
        let why = held_back(graph, all, outsiders, i, rec)
            .unwrap_or_else(|| "its consumers have not taken what it published".into());
        return Health::HeldBack(format!("{why} (waiting for {})", secs(since)));
    }
    // Its work is held back upstream: a producer of its input (or of theirs) waits for a
    // consumer; this one took everything it was given.
    if let Some(r) = held_upstream(graph, all, i, now_ns, graph.nodes.len()) {
        return Health::HeldBack(r);
    }
    // Its inputs: is it keeping up with their producers?
    let mut fed = node.inputs.is_empty();
    for topic in &node.inputs {
        let Some(mine) = rec.port(Direction::Input, topic) else {
            // Not subscribed yet (the recorder discovers topics as they appear).
            continue;
        };
        let producer = graph
            .producer(topic)
            .and_then(|p| all[p])
            .and_then(|p| p.record);
        let Some(theirs) = producer.and_then(|r| r.port(Direction::Output, topic)) else {
            fed = true; // its producer is down or gone: nothing to judge it by
            continue;
        };
        let done =
            producer.is_some_and(|r| matches!(r.phase, Some(Phase::Finished | Phase::Stopped)));
        let behind = match (theirs.last_seq, mine.last_seq) {
            (Some(t), Some(m)) => t.saturating_sub(m),
            (Some(_), None) => theirs.count,
            (None, _) => 0,
        };
        // Healthy needs a first message (end to end, before `up` says so), unless its producer
        // finished without one.
        if mine.count > 0 || (done && behind == 0) {
            fed = true;
        }
        let quiet = now_ns.saturating_sub(mine.last_unix_ns.max(me.started_ns));
        if behind > 0 && quiet > stall_after(theirs, me.started_ns) {
            // Stuck behind a consumer of its own output is backpressure, not its fault.
            if let Some(r) = held_back(graph, all, outsiders, i, rec) {
                return Health::HeldBack(r);
            }
            return Health::Unhealthy(format!(
                "input {topic} stalled: its publisher is at seq {}, this service at {}, nothing for {}",
                theirs.last_seq.map_or("-".into(), |s| s.to_string()),
                mine.last_seq.map_or("-".into(), |s| s.to_string()),
                secs(quiet)
            ));
        }
    }
    if !fed {
        return Health::Waiting("no input yet".into());
    }
    // Its outputs: does what comes in go out?
    for out in rec
        .ports
        .iter()
        .filter(|p| p.direction == Direction::Output)
    {
        let quiet = now_ns.saturating_sub(out.last_unix_ns.max(me.started_ns));
        if node.inputs.is_empty() {
            // A source: live sources publish at their own pace; a lossless one may wait for
            // its consumers.
            if out.count == 0 {
                return Health::Waiting(format!("nothing published on {} yet", out.topic));
            }
            if quiet > stall_after(out, me.started_ns) {
                if let Some(r) = held_back(graph, all, outsiders, i, rec) {
                    return Health::HeldBack(r);
                }
                return Health::Unhealthy(format!(
                    "publishes nothing on {} for {}",
                    out.topic,
                    secs(quiet)
                ));
            }
            continue;
        }
        let newest_in = rec
            .ports
            .iter()
            .filter(|p| p.direction == Direction::Input)
            .filter_map(|p| p.last_seq)
            .max();
        if let Some(input) = newest_in {
            let due = input / node.ratio.max(1);
            let done = out.last_seq.map_or(0, |s| s + 1);
            if due > done + 1 && quiet > STALL {
                if let Some(r) = held_back(graph, all, outsiders, i, rec) {
                    return Health::HeldBack(r);
                }
                return Health::Unhealthy(format!(
                    "consumes but publishes nothing on {} for {} (input at seq {input}, output at {})",
                    out.topic,
                    secs(quiet),
                    out.last_seq.map_or("-".into(), |s| s.to_string())
                ));
            }
        }
    }
    Health::Healthy
}

/// How long (ns) the service of `rec` has been waiting for its consumers, if more than [`HELD`].
fn held_for(rec: &Snapshot, now_ns: u64) -> Option<u64> {
    rec.held_since_unix_ns
        .map(|t| now_ns.saturating_sub(t))
        .filter(|d| *d > HELD)
}

/// Whether a producer upstream of service `i` (`depth` levels at most: the graph has no
/// cycles, this bounds the walk anyway) is held back while `i` took all it published: why.
fn held_upstream(
    graph: &Graph,
    all: &[Option<Observed>],
    i: usize,
    now_ns: u64,
    depth: usize,
) -> Option<String> {
    let rec = all[i]?.record?;
    for topic in &graph.nodes[i].inputs {
        let Some(p) = graph.producer(topic) else {
            continue;
        };
        let Some(theirs) = all[p].and_then(|o| o.record) else {
            continue;
        };
        let sent = theirs
            .port(Direction::Output, topic)
            .and_then(|x| x.last_seq);
        let taken = rec.port(Direction::Input, topic).and_then(|x| x.last_seq);
        if sent.is_none() || taken < sent {
            continue; // it has work: judged by its own progress
        }
        let name = graph.names.get(p).map_or("?", |n| n.as_str());
        if held_for(theirs, now_ns).is_some() {
            return Some(format!(
                "its input {topic} comes from {name}, which is held back"
            ));
        }
        if depth > 0 {
            if let Some(r) = held_upstream(graph, all, p, now_ns, depth - 1) {
                return Some(format!("its input {topic} comes from {name}: {r}"));
            }
        }
    }
    None
}

/// Whether service `i` is held back by a consumer of one of its outputs that has not taken
/// everything it published (lossless backpressure); the reason if so.
fn held_back(
    graph: &Graph,
    all: &[Option<Observed>],
    outsiders: &[Outsider],
    i: usize,
    rec: &Snapshot,
) -> Option<String> {
    for out in rec
        .ports
        .iter()
        .filter(|p| p.direction == Direction::Output)
    {
        let Some(sent) = out.last_seq else { continue };
        for (j, node) in graph.nodes.iter().enumerate() {
            if j == i || node.observer || !node.inputs.contains(&out.topic) {
                continue;
            }
            let taken = all[j]
                .and_then(|o| o.record)
                .and_then(|r| r.port(Direction::Input, &out.topic))
                .and_then(|p| p.last_seq);
            if all[j].is_none() || taken.is_none_or(|t| t < sent) {
                let stopped = all[j].is_some_and(|o| o.stopped);
                return Some(format!(
                    "its consumer {} has not taken everything on {}{}",
                    graph.names.get(j).map_or("?", |n| n.as_str()),
                    out.topic,
                    if stopped {
                        " (it is stopped by a signal)"
                    } else {
                        ""
                    }
                ));
            }
        }
        for o in outsiders {
            let Some(p) = o.record.port(Direction::Input, &out.topic) else {
                continue;
            };
            if p.stream_id == out.stream_id && p.last_seq.is_none_or(|t| t < sent) {
                return Some(format!(
                    "'{}' (pid {}), a consumer the config does not declare, has not taken everything on {}{}",
                    o.name,
                    o.record.pid,
                    out.topic,
                    if o.stopped {
                        " (it is stopped by a signal)"
                    } else {
                        ""
                    }
                ));
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_service_recorded_alive_whose_process_is_gone_is_not_shown_alive() {
        use super::Health;
        let gone = Health::Healthy.as_seen(false);
        assert!(
            matches!(&gone, Health::Unhealthy(r) if r.contains("not running")),
            "{gone:?}"
        );
        assert!(!gone.is_ok());
        assert_eq!(Health::Healthy.as_seen(true), Health::Healthy);
        // What already says it is not running stays as it is.
        for h in [
            Health::Restarting("exit 1".into()),
            Health::Finished,
            Health::Failed("x".into()),
            Health::Stopped,
        ] {
            assert_eq!(h.clone().as_seen(false), h);
        }
    }

    use super::*;
    use crate::graph::Node;

    const S: u64 = 1_000_000_000;

    fn port(
        direction: Direction,
        topic: &str,
        last: Option<u64>,
        at: u64,
        count: u64,
    ) -> PortSnapshot {
        PortSnapshot {
            direction,
            topic: topic.into(),
            stream_id: 1,
            last_seq: last,
            last_stamp_ns: 0,
            last_unix_ns: at,
            count,
            gaps: 0,
            missing: 0,
            duplicates: 0,
            wanted: 0,
        }
    }

    fn snap(pid: u64, ports: Vec<PortSnapshot>) -> Snapshot {
        Snapshot {
            pid,
            phase: Some(Phase::Running),
            closed: false,
            started_unix_ns: 0,
            heartbeat_unix_ns: 0,
            starts: 1,
            held_since_unix_ns: None,
            ports,
            counters: vec![],
            note: None,
        }
    }

    fn graph() -> Graph {
        Graph {
            nodes: vec![
                Node {
                    inputs: vec![],
                    outputs: vec!["echoloc/sensors".into()],
                    observer: false,
                    ratio: 1,
                },
                Node {
                    inputs: vec!["echoloc/sensors".into()],
                    outputs: vec!["echoloc/sensors/ds10".into()],
                    observer: false,
                    ratio: 10,
                },
            ],
            names: vec!["sim".into(), "downsampler-10".into()],
        }
    }

    #[test]
    fn a_consumer_that_stops_receiving_while_its_producer_goes_on_is_unhealthy() {
        let g = graph();
        let now = 100 * S;
        let sim = snap(
            1,
            vec![port(
                Direction::Output,
                "echoloc/sensors",
                Some(1500),
                now,
                1501,
            )],
        );
        // The case of the orphaned downsampler: alive, its last frame 60 s ago.
        let ds = snap(
            2,
            vec![
                port(Direction::Input, "echoloc/sensors", Some(560), 40 * S, 561),
                port(
                    Direction::Output,
                    "echoloc/sensors/ds10",
                    Some(55),
                    40 * S,
                    56,
                ),
            ],
        );
        let all = [
            Some(Observed {
                pid: 1,
                started_ns: 0,
                record: Some(&sim),
                stopped: false,
            }),
            Some(Observed {
                pid: 2,
                started_ns: 0,
                record: Some(&ds),
                stopped: false,
            }),
        ];
        let h = evaluate(&g, &all, 1, now);
        assert!(
            matches!(&h, Health::Unhealthy(r) if r.contains("input echoloc/sensors stalled") && r.contains("1500") && r.contains("560")),
            "{h:?}"
        );
        assert_eq!(evaluate(&g, &all, 0, now), Health::Healthy);
        // Caught up: healthy.
        let ds = snap(
            2,
            vec![
                port(Direction::Input, "echoloc/sensors", Some(1500), now, 1501),
                port(
                    Direction::Output,
                    "echoloc/sensors/ds10",
                    Some(149),
                    now,
                    150,
                ),
            ],
        );
        let all = [
            all[0],
            Some(Observed {
                pid: 2,
                started_ns: 0,
                record: Some(&ds),
                stopped: false,
            }),
        ];
        assert_eq!(evaluate(&g, &all, 1, now), Health::Healthy);
    }

    #[test]
    fn a_stage_that_consumes_without_publishing_is_unhealthy() {
        let g = graph();
        let now = 100 * S;
        let sim = snap(
            1,
            vec![port(
                Direction::Output,
                "echoloc/sensors",
                Some(1500),
                now,
                1501,
            )],
        );
        let ds = snap(
            2,
            vec![
                port(Direction::Input, "echoloc/sensors", Some(1500), now, 1501),
                port(
                    Direction::Output,
                    "echoloc/sensors/ds10",
                    Some(20),
                    30 * S,
                    21,
                ),
            ],
        );
        let all = [
            Some(Observed {
                pid: 1,
                started_ns: 0,
                record: Some(&sim),
                stopped: false,
            }),
            Some(Observed {
                pid: 2,
                started_ns: 0,
                record: Some(&ds),
                stopped: false,
            }),
        ];
        assert!(
            matches!(evaluate(&g, &all, 1, now), Health::Unhealthy(r) if r.contains("publishes nothing"))
        );
    }

    /// A source waiting on its consumer's credit is held back as soon as the wait lasts
    /// [`HELD`] (before, it read healthy at 0 Hz until the stall floor), and so is a stage
    /// downstream of it that took everything it was given; a blink of a wait is nothing.
    #[test]
    fn a_wait_on_consumers_is_shown_held_back_at_once_and_downstream_too() {
        let mut g = graph();
        g.nodes.push(Node {
            inputs: vec!["echoloc/sensors/ds10".into()],
            outputs: vec![],
            observer: false,
            ratio: 1,
        });
        g.names.push("recorder".into());
        let now = 100 * S;
        // Published 0.5 s ago: far inside the stall floor.
        let at = now - S / 2;
        let mut sim = snap(
            1,
            vec![port(
                Direction::Output,
                "echoloc/sensors",
                Some(1500),
                at,
                1501,
            )],
        );
        let ds = snap(
            2,
            vec![
                port(Direction::Input, "echoloc/sensors", Some(1500), at, 1501),
                port(
                    Direction::Output,
                    "echoloc/sensors/ds10",
                    Some(149),
                    at,
                    150,
                ),
            ],
        );
        let rec = snap(
            3,
            vec![port(
                Direction::Input,
                "echoloc/sensors/ds10",
                Some(149),
                at,
                150,
            )],
        );
        fn observe(pid: u32, r: &Snapshot) -> Option<Observed<'_>> {
            Some(Observed {
                pid,
                started_ns: 0,
                record: Some(r),
                stopped: false,
            })
        }
        for (held, expect) in [
            (None, false),
            (Some(now - S / 2), false),
            (Some(now - 2 * S), true),
        ] {
            sim.held_since_unix_ns = held;
            let all = [observe(1, &sim), observe(2, &ds), observe(3, &rec)];
            if expect {
                let h = evaluate(&g, &all, 0, now);
                assert!(
                    matches!(&h, Health::HeldBack(r) if r.contains("waiting for 2 s")),
                    "{h:?}"
                );
                for i in [1, 2] {
                    let h = evaluate(&g, &all, i, now);
                    assert!(
                        matches!(&h, Health::HeldBack(r) if r.contains("sim, which is held back")),
                        "{i}: {h:?}"
                    );
                }
            } else {
                for i in 0..3 {
                    assert_eq!(evaluate(&g, &all, i, now), Health::Healthy, "{i} {held:?}");
                }
            }
        }
    }

    #[test]
    fn a_silent_source_is_unhealthy_unless_its_consumers_hold_it_back() {
        let g = graph();
        let now = 100 * S;
        let sim = snap(
            1,
            vec![port(
                Direction::Output,
                "echoloc/sensors",
                Some(1500),
                50 * S,
                1501,
            )],
        );
        let ds_behind = snap(
            2,
            vec![port(
                Direction::Input,
                "echoloc/sensors",
                Some(1200),
                50 * S,
                1201,
            )],
        );
        let ds_done = snap(
            2,
            vec![port(
                Direction::Input,
                "echoloc/sensors",
                Some(1500),
                50 * S,
                1501,
            )],
        );
        let obs = |r| {
            Some(Observed {
                pid: 2,
                started_ns: 0,
                record: Some(r),
                stopped: false,
            })
        };
        let src = Some(Observed {
            pid: 1,
            started_ns: 0,
            record: Some(&sim),
            stopped: false,
        });
        assert!(matches!(
            evaluate(&g, &[src, obs(&ds_behind)], 0, now),
            Health::HeldBack(_)
        ));
        assert!(
            matches!(evaluate(&g, &[src, obs(&ds_done)], 0, now), Health::Unhealthy(r) if r.contains("publishes nothing"))
        );
        // A record of an earlier instance (another pid) is not this one's.
        let h = evaluate(
            &g,
            &[
                Some(Observed {
                    pid: 9,
                    started_ns: now - S,
                    record: Some(&sim),
                    stopped: false,
                }),
                None,
            ],
            0,
            now,
        );
        assert!(matches!(h, Health::Starting(_)), "{h:?}");
        let h = evaluate(
            &g,
            &[
                Some(Observed {
                    pid: 9,
                    started_ns: 0,
                    record: Some(&sim),
                    stopped: false,
                }),
                None,
            ],
            0,
            now,
        );
        assert!(matches!(h, Health::Unhealthy(r) if r.contains("no progress record")));
    }

    #[test]
    fn a_stopped_service_is_unhealthy_and_its_producer_held_back_by_it_says_so() {
        let g = graph();
        let now = 100 * S;
        let sim = snap(
            1,
            vec![port(
                Direction::Output,
                "echoloc/sensors",
                Some(1500),
                50 * S,
                1501,
            )],
        );
        let ds = snap(
            2,
            vec![port(
                Direction::Input,
                "echoloc/sensors",
                Some(1252),
                50 * S,
                1253,
            )],
        );
        let obs = |pid, r, stopped| {
            Some(Observed {
                pid,
                started_ns: 0,
                record: Some(r),
                stopped,
            })
        };
        let all = [obs(1, &sim, false), obs(2, &ds, true)];
        let h = evaluate(&g, &all, 1, now);
        assert!(
            matches!(&h, Health::Unhealthy(r) if r.contains("SIGCONT")),
            "{h:?}"
        );
        let h = evaluate(&g, &all, 0, now);
        assert!(
            matches!(&h, Health::HeldBack(r) if r.contains("downsampler-10") && r.contains("stopped")),
            "{h:?}"
        );
    }

    #[test]
    fn a_producer_held_back_by_a_consumer_outside_the_graph_names_it() {
        let g = graph();
        let now = 100 * S;
        let sim = snap(
            1,
            vec![port(
                Direction::Output,
                "echoloc/sensors",
                Some(1500),
                50 * S,
                1501,
            )],
        );
        let ds = snap(
            2,
            vec![port(
                Direction::Input,
                "echoloc/sensors",
                Some(1500),
                50 * S,
                1501,
            )],
        );
        let obs = |pid, r| {
            Some(Observed {
                pid,
                started_ns: 0,
                record: Some(r),
                stopped: false,
            })
        };
        let all = [obs(1, &sim), obs(2, &ds)];
        let tool = Outsider {
            name: "my-recorder".into(),
            record: snap(
                7,
                vec![port(
                    Direction::Input,
                    "echoloc/sensors",
                    Some(1252),
                    50 * S,
                    1253,
                )],
            ),
            stopped: true,
        };
        let h = evaluate_with(&g, &all, std::slice::from_ref(&tool), 0, now);
        assert!(
            matches!(&h, Health::HeldBack(r) if r.contains("'my-recorder' (pid 7)") && r.contains("does not declare") && r.contains("stopped")),
            "{h:?}"
        );
        // Without it, nothing explains the silence.
        assert!(matches!(evaluate(&g, &all, 0, now), Health::Unhealthy(_)));
    }

    #[test]
    fn a_process_stopped_by_sigstop_is_seen_stopped_until_sigcont() {
        assert!(!is_stopped(std::process::id()));
        assert!(!is_stopped(u32::MAX), "no such process");
        let mut child = std::process::Command::new("sleep")
            .arg("30")
            .spawn()
            .unwrap();
        let pid = child.id();
        use nix::sys::signal::Signal;
        let signal = |s| crate::supervisor::signal(pid, s);
        signal(Signal::SIGSTOP);
        let seen = |want: bool| {
            (0..200).any(|_| {
                std::thread::sleep(std::time::Duration::from_millis(10));
                is_stopped(pid) == want
            })
        };
        assert!(seen(true), "stopped");
        signal(Signal::SIGCONT);
        assert!(seen(false), "continued");
        child.kill().unwrap();
        child.wait().unwrap();
    }
}
