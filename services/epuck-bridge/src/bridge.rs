//! The bridge's loop: one exchange with the robot per frame period, each answer published on
//! `echoloc/sensors` with the simulator's semantics.
//!
//! - `seq` is the frame slot: slot k is due at k frame periods after the start. A slot without an
//!   answer (a timeout, a malformed answer, the link down) publishes nothing, so an outage is a
//!   gap in `seq` that the downsampler and the recorder count. No frame is ever made up.
//! - `stamp_ns` is the Unix time the answer arrived.
//! - Proximity goes through the robot's calibration onto the simulator's curve; wheel speeds are
//!   the encoder steps' change over the time between two answers (rad/s). The first answer of a
//!   connection only primes the encoders and is not published.
//! - A link that drops, or gives no answer for `silence` (1 s by default), is closed and opened
//!   again, with a backoff doubling from 0.25 s to 4 s.
//! - The wheels follow the built-in explorer, stay still, or follow `echoloc/cmd/wheels`; a
//!   command older than `stale_after` stops them (a dead controller must not leave the robot
//!   driving).

use crate::calibration::Calibration;
use crate::explorer::Explorer;
use crate::link::{self, Link, LinkError, LinkSpec, LinkStats};
use crate::protocol::{rad_per_s, steps_per_s, Reading};
use echoloc_schemas::bus::{self, BusError, Delivery, Subscriber};
use echoloc_schemas::robot::Actuator;
use echoloc_schemas::source::{SourcePublisher, SourceSpec};
use echoloc_schemas::{topic, Robot, SensorFrame, WheelCommand};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// What drives the wheels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Drive {
    /// The built-in obstacle-avoiding explorer.
    Explore(Explorer),
    /// Wheels stopped (the robot is pushed by hand, or only sensed).
    Stop,
    /// The latest `echoloc/cmd/wheels` command, if younger than `stale_after` (else stopped).
    Topic {
        /// Age at which a command no longer counts.
        stale_after: Duration,
    },
}

/// The wheel commands of `echoloc/cmd/wheels`, subscribed to once the topic exists.
struct Commands {
    port: Option<Subscriber<WheelCommand>>,
    latest: Option<((i16, i16), Instant)>,
    received: u64,
    refused: u64,
}

impl Commands {
    fn new() -> Commands {
        Commands {
            port: None,
            latest: None,
            received: 0,
            refused: 0,
        }
    }

    /// Takes what arrived since the last slot.
    fn poll(&mut self, node: &bus::BusNode) -> Result<(), BusError> {
        if self.port.is_none() {
            match topic::wheel_command().open_when_created(node, Duration::ZERO) {
                Ok(c) => {
                    tracing::info!("following {}", c.name());
                    let s = c.subscriber(bus::SubscribeFrom::Start)?;
                    self.port = Some(s);
                }
                Err(BusError::NotCreated { .. }) => return Ok(()),
                Err(e) => return Err(e),
            }
        }
        let Some(sub) = &self.port else {
            return Ok(());
        };
        let mut newest = None;
        let mut count = 0u64;
        sub.drain(|m: &WheelCommand, _| {
            newest = Some(*m);
            count += 1;
            Ok::<(), BusError>(())
        })?;
        self.received += count;
        if let Some(m) = newest {
            let [l, r] = m.wheel_speed;
            if l.is_finite() && r.is_finite() {
                self.latest = Some((
                    (steps_per_s(l as f64), steps_per_s(r as f64)),
                    Instant::now(),
                ));
            } else {
                self.refused += 1;
                tracing::warn!(
                    seq = m.seq,
                    "wheel command with a non-finite speed: ignored"
                );
            }
        }
        Ok(())
    }

    /// The speeds to drive at now, steps/s.
    fn current(&self, stale_after: Duration) -> (i16, i16) {
        match self.latest {
            Some((c, at)) if at.elapsed() <= stale_after => c,
            _ => (0, 0),
        }
    }
}

/// Everything the bridge needs.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The robot.
    pub link: LinkSpec,
    /// Time between frames (the simulator's and the models' frame period).
    pub period: Duration,
    /// Frame slots to run; None: until SIGINT/SIGTERM.
    pub frames: Option<u64>,
    /// Raw IR to proximity.
    pub calibration: Calibration,
    /// Wheel commands.
    pub drive: Drive,
    /// iceoryx2 prefix.
    pub iox_prefix: Option<String>,
    /// Timeout of one connection attempt.
    pub connect_timeout: Duration,
    /// No answer for this long: reconnect.
    pub silence: Duration,
    /// Subscribers `echoloc/sensors` must have before the first exchange (0: start at once).
    pub min_subscribers: usize,
    /// How long to wait for them.
    pub subscriber_timeout: Duration,
}

/// What a run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Report {
    /// Frame slots elapsed.
    pub slots: u64,
    /// Frames published.
    pub published: u64,
    /// Answers that only primed the encoders (the first of each connection).
    pub primed: u64,
    /// Slots without a published frame (the gaps downstream sees, priming included).
    pub missed: u64,
    /// Exchanges that timed out.
    pub timeouts: u64,
    /// Malformed answers (sercom: short or impossible).
    pub malformed: u64,
    /// Connections made.
    pub connections: u64,
    /// Connections lost (closed, errors, or silent for too long).
    pub drops: u64,
    /// Failed connection attempts.
    pub failed_connects: u64,
    /// Wheel commands received from `echoloc/cmd/wheels` (`--drive topic`).
    pub commands: u64,
    /// Wheel commands refused (a non-finite speed).
    pub refused_commands: u64,
    /// Answers whose encoders moved further than the wheels can turn (not published).
    pub implausible_speeds: u64,
    /// Frames published with a wheel speed at its bound, measured beyond it by no more than
    /// the answers' timing explains (see [`Framer`]).
    pub clamped_speeds: u64,
    /// What the links skipped, summed over connections.
    pub link: LinkStats,
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "slots={} published={} missed={} primed={} timeouts={} malformed={} connections={} \
             drops={} failed_connects={} commands={} refused_commands={} garbled_bytes={} \
             implausible={} implausible_speeds={} clamped_speeds={} short_or_stale={}",
            self.slots,
            self.published,
            self.missed,
            self.primed,
            self.timeouts,
            self.malformed,
            self.connections,
            self.drops,
            self.failed_connects,
            self.commands,
            self.refused_commands,
            self.link.garbled_bytes,
            // Every answer with an impossible value: a proximity beyond the sensor's scale or
            // a wheel faster than it turns.
            self.link.implausible + self.implausible_speeds,
            self.implausible_speeds,
            self.clamped_speeds,
            self.link.short_or_stale
        )
    }
}

/// What one answer of the robot gives.
#[derive(Debug, Clone, PartialEq)]
pub enum Framed {
    /// A frame to publish.
    Frame(SensorFrame),
    /// The first answer of a connection: it only primes the encoders.
    Priming,
    /// The encoders moved further than the wheels can turn in the time between two answers (an
    /// encoder glitch, a corrupt or crafted packet): no reading, and counted.
    Implausible {
        /// The wheel (its actuator's name).
        wheel: String,
        /// Its speed as the encoders tell it, rad/s.
        speed: f64,
        /// The most the wheel turns, rad/s (the robot description's bound).
        max: f64,
    },
}

/// Turns the robot's answers into frames: calibration and encoder differences.
///
/// A wheel's speed is its encoder's change between two answers over the time between them.
/// The robot reads its encoders at some moment between a request's sending and its answer's
/// arrival, which Wi-Fi delays by varying amounts: the time the encoders counted over lies
/// between the first exchange's answer and the second's request, and the first's request and
/// the second's answer. The published speed takes the middle of each exchange; a change of
/// more steps than the wheel's bound (the robot description's) turns in the longest interval
/// the timing allows, plus one step of counting, is no reading: the encoders moved further
/// than the wheel can turn (an encoder glitch, a corrupt or crafted packet:
/// [`Framed::Implausible`]). A change within that, whose speed over the middle interval is
/// beyond the bound, is the answers' timing: published at the bound and counted
/// ([`Framer::clamped`]).
#[derive(Debug)]
pub struct Framer {
    calibration: Calibration,
    /// The robot description's two wheels: their actuators' names and bounds, rad/s.
    wheels: [Actuator; 2],
    previous: Option<([i16; 2], Exchange)>,
    /// Frames with a speed beyond a wheel's bound that the answers' timing explains,
    /// published at the bound.
    pub clamped: u64,
}

/// When one exchange with the robot happened: the request sent, its answer received.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Exchange {
    /// The request went out.
    pub asked: Instant,
    /// Its answer came in.
    pub answered: Instant,
}

impl Exchange {
    fn middle(&self) -> Instant {
        self.asked + self.answered.saturating_duration_since(self.asked) / 2
    }
}

impl Framer {
    /// A framer for one e-puck2 of description `robot` (its first two actuators are the left
    /// and right wheel, in rad/s).
    pub fn new(calibration: Calibration, robot: &Robot) -> Framer {
        let wheel = |i: usize| robot.actuators[i].clone();
        Framer {
            calibration,
            wheels: [wheel(0), wheel(1)],
            previous: None,
            clamped: 0,
        }
    }

    /// Forgets the encoders (a new connection).
    pub fn reset(&mut self) {
        self.previous = None;
    }

    /// The frame of `reading`, the answer of exchange `at`, for slot `seq`.
    pub fn frame(&mut self, seq: u64, stamp_ns: u64, reading: &Reading, at: Exchange) -> Framed {
        let Some((steps, then)) = self.previous.replace((reading.steps, at)) else {
            return Framed::Priming;
        };
        let dt = at.middle().duration_since(then.middle()).as_secs_f64();
        let longest = at.answered.duration_since(then.asked).as_secs_f64();
        if dt <= 0.0 || longest <= 0.0 {
            return Framed::Priming;
        }
        let mut speeds = [0f32; 2];
        let mut clamped = false;
        for (i, wheel) in self.wheels.iter().enumerate() {
            let moved = reading.steps[i].wrapping_sub(steps[i]) as f64;
            // The steps the wheel turns at most in the longest interval, and one of counting.
            let most =
                crate::protocol::steps_per_s_exact(wheel.max.max(-wheel.min)) * longest + 1.0;
            let speed = rad_per_s(moved / dt);
            if moved.abs() > most {
                return Framed::Implausible {
                    wheel: wheel.name.clone(),
                    speed,
                    max: wheel.max.max(-wheel.min),
                };
            }
            let within = speed.clamp(wheel.min, wheel.max);
            clamped |= within != speed;
            speeds[i] = within as f32;
        }
        self.clamped += u64::from(clamped);
        let proximity: [f32; 8] =
            std::array::from_fn(|i| self.calibration.proximity(i, reading.proximity[i]));
        Framed::Frame(SensorFrame::new(seq, stamp_ns, &proximity, &speeds))
    }
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// The topic attributes of a bridge run (the recorder writes them as the run's metadata).
pub fn run_info(s: &Settings) -> Vec<(&'static str, String)> {
    vec![
        ("source", format!("epuck-bridge:{}", s.link)),
        ("frame_period_ns", s.period.as_nanos().to_string()),
        ("calibration", s.calibration.source.clone()),
    ]
}

/// Errors that end the bridge (the robot's misbehaviour never does).
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// Publishing the frames failed (another bridge runs on the prefix, …).
    #[error(transparent)]
    Source(#[from] echoloc_schemas::source::SourceError),
    /// The robot description cannot be made.
    #[error(transparent)]
    Robot(#[from] echoloc_schemas::robot::RobotError),
}

/// Runs the bridge until its frame count or SIGINT/SIGTERM.
pub fn run(s: &Settings) -> Result<Report, BridgeError> {
    let config = bus::config(s.iox_prefix.as_deref())?;
    let node = bus::node(&config, "epuck-bridge")?;
    let info = run_info(s);
    let identity: Vec<String> = info.iter().map(|(k, v)| format!("{k}={v}")).collect();
    // The e-puck it talks to, with the range its calibration maps proximities to.
    let robot = Robot::epuck(s.calibration.range())?;
    let mut out = SourcePublisher::open(
        &config,
        &node,
        SourceSpec {
            service: "epuck-bridge",
            robot: &robot,
            run_info: info,
            fingerprint: echoloc_schemas::shm::fnv1a(
                format!("{} robot={}", identity.join(" "), robot.attribute()).as_bytes(),
            ),
            delivery: Delivery::Live,
            truth: false,
            bodies: false,
            min_subscribers: s.min_subscribers,
            min_truth_subscribers: 0,
            stall_timeout: Duration::from_secs(1),
            first_seq: (0, 0),
            stream_id: None,
        },
    )?;
    tracing::info!(link = %s.link, period_ms = s.period.as_millis() as u64, "epuck-bridge ready: publishing {}", out.sensors_name());
    // A restarted bridge continues the slot clock: the slots it was down are the gap.
    let first_slot = out.resumed().last.map_or(0, |(seq, _, wall)| {
        let elapsed = echoloc_schemas::shm::unix_ns().saturating_sub(wall);
        seq + 1 + elapsed / (s.period.as_nanos() as u64).max(1)
    });
    if first_slot > 0 {
        tracing::warn!(
            "resuming {} at slot {first_slot}, where the wall clock is",
            out.resumed().sensors
        );
    }
    if !out.wait_declared(&node, s.subscriber_timeout)? {
        return Ok(Report::default());
    }
    let mut report = Report::default();
    let mut framer = Framer::new(s.calibration.clone(), &robot);
    let mut link: Option<Box<dyn Link>> = None;
    let mut summed = LinkStats::default();
    let mut backoff = Duration::from_millis(250);
    let mut next_attempt = Instant::now();
    let mut last_answer = Instant::now();
    let mut command = (0i16, 0i16);
    let mut commands = Commands::new();
    let start = Instant::now();
    let mut slot = first_slot;
    let close = |link: &mut Option<Box<dyn Link>>, summed: &mut LinkStats| {
        if let Some(l) = link.take() {
            let st = l.stats();
            summed.garbled_bytes += st.garbled_bytes;
            summed.implausible += st.implausible;
            summed.short_or_stale += st.short_or_stale;
        }
    };
    loop {
        // A slot is due at its time: after something blocked past it (a slow connection
        // attempt), the slots that went by are missed, not made up in a burst.
        let now_slot =
            first_slot + (start.elapsed().as_nanos() / s.period.as_nanos().max(1)) as u64;
        if now_slot > slot {
            let skipped = now_slot - slot;
            let skipped = s
                .frames
                .map_or(skipped, |n| skipped.min(n.saturating_sub(slot)));
            report.missed += skipped;
            slot += skipped;
            report.slots = slot;
        }
        if s.frames.is_some_and(|n| slot >= n) {
            break;
        }
        let mut published = false;
        if let Drive::Topic { stale_after } = s.drive {
            commands.poll(&node)?;
            command = commands.current(stale_after);
        }
        if link.is_none() && Instant::now() >= next_attempt {
            match link::connect(&s.link, s.connect_timeout) {
                Ok(l) => {
                    tracing::info!(link = %s.link, "connected");
                    report.connections += 1;
                    link = Some(l);
                    framer.reset();
                    backoff = Duration::from_millis(250);
                    last_answer = Instant::now();
                }
                Err(e) => {
                    report.failed_connects += 1;
                    tracing::warn!(link = %s.link, error = %e, retry_in = ?backoff, "cannot connect");
                    next_attempt = Instant::now() + backoff;
                    backoff = (backoff * 2).min(Duration::from_secs(4));
                }
            }
        }
        if let Some(l) = link.as_mut() {
            // Leave a little of the period for publishing and pacing.
            let asked = Instant::now();
            match l.exchange(command.0, command.1, s.period.mul_f64(0.9)) {
                Ok(reading) => {
                    let answered = Instant::now();
                    last_answer = answered;
                    let at = Exchange { asked, answered };
                    match framer.frame(slot, unix_ns(), &reading, at) {
                        Framed::Frame(frame) => {
                            if !out.publish(&frame, &[], &[])? {
                                break;
                            }
                            report.published += 1;
                            published = true;
                            // The bridge's own frames: always the e-puck's 8 proximities.
                            if let (Drive::Explore(e), Ok(p)) =
                                (s.drive, <&[f32; 8]>::try_from(frame.ranges()))
                            {
                                command = e.command(p);
                            }
                        }
                        Framed::Priming => report.primed += 1,
                        Framed::Implausible { wheel, speed, max } => {
                            report.implausible_speeds += 1;
                            tracing::warn!(
                                seq = slot,
                                "{wheel}: the encoders give {speed:.1} rad/s, beyond the \
                                 {max} rad/s the wheel turns at most: not a reading (an encoder \
                                 glitch or a corrupt packet); the slot is missed"
                            );
                        }
                    }
                }
                Err(LinkError::Timeout(_)) => report.timeouts += 1,
                Err(LinkError::Malformed(m)) => {
                    report.malformed += 1;
                    tracing::debug!("malformed answer: {m}");
                }
                Err(e) => {
                    tracing::warn!(link = %s.link, error = %e, "link lost; reconnecting");
                    report.drops += 1;
                    close(&mut link, &mut summed);
                }
            }
            if link.is_some() && last_answer.elapsed() >= s.silence {
                tracing::warn!(link = %s.link, silence = ?s.silence, "no answer; reconnecting");
                report.drops += 1;
                close(&mut link, &mut summed);
            }
        }
        if !published {
            report.missed += 1;
        }
        slot += 1;
        report.slots = slot;
        let wait = (start + s.period * (slot - first_slot) as u32)
            .saturating_duration_since(Instant::now());
        // node.wait sleeps until the next slot and reports SIGINT/SIGTERM.
        if bus::wait_or_stop(&node, wait) {
            break;
        }
    }
    if let Some(l) = link.as_mut() {
        let _ = l.exchange(0, 0, s.period); // stop the wheels
    }
    close(&mut link, &mut summed);
    out.stop();
    report.link = summed;
    report.commands = commands.received;
    report.refused_commands = commands.refused;
    report.clamped_speeds = framer.clamped;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn framer() -> Framer {
        Framer::new(Calibration::webots(0.07), &Robot::epuck(0.07).unwrap())
    }

    fn reading(steps: [i16; 2]) -> Reading {
        Reading {
            proximity: [4095, 2133, 0, 0, 0, 0, 0, 67],
            steps,
        }
    }

    fn frame(f: Framed) -> SensorFrame {
        match f {
            Framed::Frame(f) => f,
            other => panic!("not a frame: {other:?}"),
        }
    }

    /// An exchange asked at `ms` and answered `rtt` ms later.
    fn ex(t0: Instant, ms: u64, rtt: u64) -> Exchange {
        Exchange {
            asked: t0 + Duration::from_millis(ms),
            answered: t0 + Duration::from_millis(ms + rtt),
        }
    }

    #[test]
    fn the_first_answer_primes_and_the_next_give_encoder_speeds() {
        let mut f = framer();
        let t0 = Instant::now();
        let r = reading;
        assert_eq!(f.frame(0, 1, &r([0, 0]), ex(t0, 0, 2)), Framed::Priming);
        let fr = frame(f.frame(1, 2, &r([90, -50]), ex(t0, 100, 2)));
        assert_eq!((fr.seq, fr.stamp_ns), (1, 2));
        // 90 steps in 0.1 s = 900 steps/s = 0.9 · 2π rad/s
        assert!((fr.actuators()[0] as f64 - 0.9 * std::f64::consts::TAU).abs() < 1e-4);
        assert!((fr.actuators()[1] as f64 + std::f64::consts::PI).abs() < 1e-4);
        assert_eq!(fr.ranges()[0], 1.0);
        assert!((fr.ranges()[1] - 2133.0 / 4095.0).abs() < 1e-6);
        assert_eq!(fr.ranges()[2], 0.0);
        f.reset();
        assert_eq!(
            f.frame(3, 4, &r([i16::MAX - 10, 0]), ex(t0, 300, 2)),
            Framed::Priming
        );
        // The counters wrap around: 31 steps forward in 0.1 s.
        let w = frame(f.frame(4, 5, &r([i16::MIN + 20, 0]), ex(t0, 400, 2)));
        assert!((w.actuators()[0] as f64 - 0.31 * std::f64::consts::TAU).abs() < 1e-4);
    }

    #[test]
    fn encoders_that_move_further_than_a_wheel_turns_give_no_reading() {
        let mut f = framer();
        let t0 = Instant::now();
        assert_eq!(
            f.frame(0, 1, &reading([0, 0]), ex(t0, 0, 2)),
            Framed::Priming
        );
        // A jump of 16,000 steps in 64 ms (1,571 rad/s): a glitch or a crafted packet.
        match f.frame(1, 2, &reading([16_000, 0]), ex(t0, 64, 2)) {
            Framed::Implausible { wheel, speed, max } => {
                assert_eq!(wheel, "wheel_left");
                assert!((speed - 1570.8).abs() < 0.1, "{speed}");
                assert_eq!(max, echoloc_schemas::robot::EPUCK_MAX_WHEEL_SPEED);
            }
            other => panic!("{other:?}"),
        }
        // And back: the right wheel backwards as far.
        assert!(matches!(
            f.frame(2, 3, &reading([16_064, -16_000]), ex(t0, 128, 2)),
            Framed::Implausible { ref wheel, .. } if wheel == "wheel_right"
        ));
        // The fastest the wheel turns is 6.28 rad/s (64 steps in 64 ms). An answer that came
        // 40 ms late, then one on time: 64 steps in 64 ms of encoder counting look like 64
        // steps over a middle interval of 44 ms, 9.1 rad/s: the timing, published at the bound
        // and counted. 90 steps are more than the longest interval (66 ms) allows.
        let bound = echoloc_schemas::robot::EPUCK_MAX_WHEEL_SPEED as f32;
        let late = ex(t0, 192, 42);
        assert!(matches!(
            f.frame(3, 4, &reading([16_064, -16_000]), late),
            Framed::Frame(_)
        ));
        let fr = frame(f.frame(4, 5, &reading([16_064 + 64, -16_064]), ex(t0, 256, 2)));
        assert_eq!(fr.actuators(), &[bound, -bound]);
        assert_eq!(f.clamped, 1);
        assert!(matches!(
            f.frame(5, 6, &reading([16_128 + 90, -16_064]), ex(t0, 320, 2)),
            Framed::Implausible { .. }
        ));
        assert_eq!(f.clamped, 1);
    }
}
