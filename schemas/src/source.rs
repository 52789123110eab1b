//! Sources: what makes frames (the simulator, replay, a hardware bridge), and the one way they
//! reach the bus.
//!
//! - [`SourcePublisher`] is the bus half every source shares: its progress record and
//!   checkpoint, its robot description, the `echoloc/sensors` (and `echoloc/truth`) topics, the
//!   wait for the consumers the graph declares, each frame's publish-count-commit, and seeing the
//!   last frame through. The simulator, replay and `epuck-bridge` all publish through it, so
//!   nothing downstream knows which one runs, and a new robot's hardware publisher is its
//!   reading loop and a [`SourcePublisher`].
//! - How a source makes and paces its frames stays its own: the simulator steps physics (and
//!   restores its predecessor's), replay follows recorded stamps, a bridge keeps a slot clock
//!   against a robot that may not answer. [`FrameSource`] is the pull interface of a source
//!   whose frames come one after another (the simulator; `epuck-sim --no-bus` runs it bare).

use crate::msg::{SensorFrame, Truth};

/// One step of a source: what the robot sensed and, where known, the ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourceFrame {
    /// The sensor frame.
    pub sensors: SensorFrame,
    /// Ground truth, from a simulator or a recording that has it.
    pub truth: Option<Truth>,
}

/// A producer of frames. Time is the source's own (physics time, recorded time, robot time).
pub trait FrameSource {
    /// The error type of the source.
    type Error: std::error::Error + Send + Sync + 'static;

    /// Prepares the source (connects, loads, resets). Called once before [`FrameSource::next`].
    fn start(&mut self) -> Result<(), Self::Error>;

    /// The next frame, or `None` when the source has no more.
    fn next(&mut self) -> Result<Option<SourceFrame>, Self::Error>;

    /// Releases what the source holds. Called once at the end, also after an error.
    fn stop(&mut self) -> Result<(), Self::Error>;
}

use crate::bus::{BusError, Delivery, Publisher, PublisherOptions, Stream};
use crate::progress::{
    Direction, Phase, PortId, Progress, ProgressError, SourceCheckpoint, StateWriter,
};
use crate::{topic, Robot};
use iceoryx2::prelude::*;
use std::time::Duration;

/// Errors of publishing a source's frames.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The progress record cannot be used (another instance of the source runs on the prefix).
    #[error(transparent)]
    Progress(#[from] ProgressError),
    /// The robot description cannot be published.
    #[error(transparent)]
    Robot(#[from] crate::robot::RobotError),
    /// A frame that is not the robot's layout (a bug of the source: every frame it makes must
    /// be its robot's).
    #[error("{source_name}: {message}")]
    Layout {
        /// The source's service name.
        source_name: String,
        /// What the frame has and the robot has.
        message: String,
    },
}

/// What a source is, for [`SourcePublisher::open`].
#[derive(Debug, Clone)]
pub struct SourceSpec<'a> {
    /// Its service name when the supervisor does not set one (`epuck-sim`, `replay`, …).
    pub service: &'a str,
    /// The robot its frames are from: published on the run and named in the `robot` attribute.
    pub robot: &'a Robot,
    /// The run's attributes for the recorder's metadata (`source`, `world`, …; not `robot`).
    pub run_info: Vec<(&'a str, String)>,
    /// What makes a successor the same run (it resumes only a predecessor of the same one).
    pub fingerprint: u64,
    /// Live or lossless.
    pub delivery: Delivery,
    /// Whether it publishes ground truth (`echoloc/truth`) beside the frames.
    pub truth: bool,
    /// Whether it publishes where the world's moving bodies are (`echoloc/bodies`, with the
    /// frames' delivery; no consumer is declared for it: lossless, a recorder that takes it
    /// holds the run back while it runs, as an undeclared consumer of the frames does).
    pub bodies: bool,
    /// Lossless: consumers of the frames the graph declares (it starts once they are there,
    /// and waits for the slowest).
    pub min_subscribers: usize,
    /// The same for the truth.
    pub min_truth_subscribers: usize,
    /// Lossless: how long a publisher waits for a stalled consumer before giving up.
    pub stall_timeout: Duration,
    /// `seq` of the first frame and the first truth of a new stream.
    pub first_seq: (u64, u64),
    /// The identity of a new stream: `None` draws a new one (a source that makes its frames);
    /// `Some` keeps another's (a bridge importing a remote robot's stream, so that its
    /// recordings and teaching labels on both sides name one run).
    pub stream_id: Option<u64>,
}

/// The bus half that every source shares (the simulator, replay, a hardware bridge): its
/// progress record and checkpoint, the robot description, the `echoloc/sensors` (and
/// `echoloc/truth`) publishers with their ports, the wait for declared consumers, and seeing
/// the last frame through. A source makes frames its own way and paces them; it publishes each
/// through [`SourcePublisher::publish`], so a new robot's publisher is its reading loop only.
pub struct SourcePublisher {
    name: String,
    record: Progress,
    checkpoint: SourceCheckpoint,
    sensors: Publisher<crate::SensorFrame>,
    truth: Option<Publisher<crate::Truth>>,
    bodies: Option<Publisher<crate::Bodies>>,
    s_port: PortId,
    t_port: Option<PortId>,
    min: (usize, usize),
    robot: Robot,
    last_truth: Option<u64>,
    last_bodies: Option<u64>,
    buf: StateWriter,
}

impl std::fmt::Debug for SourcePublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "SourcePublisher({}, {})",
            self.name, self.checkpoint.sensors
        )
    }
}

impl SourcePublisher {
    /// Opens the source's record (resuming its predecessor's checkpoint when it is the same
    /// run), publishes its robot, and creates its topics. [`SourcePublisher::resumed`] tells
    /// what the predecessor had published.
    pub fn open(
        config: &iceoryx2::config::Config,
        node: &Node<ipc::Service>,
        spec: SourceSpec<'_>,
    ) -> Result<SourcePublisher, SourceError> {
        let name = crate::progress::service_name(spec.service);
        let (mut record, saved) = Progress::open(config, &name, spec.fingerprint)?;
        let checkpoint = saved
            .as_deref()
            .and_then(SourceCheckpoint::decode)
            .unwrap_or_else(|| {
                let sensors = match spec.stream_id {
                    Some(id) => Stream {
                        id,
                        first_seq: spec.first_seq.0,
                    },
                    None => Stream::new(spec.first_seq.0),
                };
                // The truth's stream has its frames' identity: a consumer of both (a learning
                // reservoir service) knows that they are one run's.
                let truth = Stream {
                    id: sensors.id,
                    first_seq: spec.first_seq.1,
                };
                SourceCheckpoint {
                    sensors,
                    truth,
                    last: None,
                    state: Vec::new(),
                }
            });
        let mut attrs = spec.run_info.clone();
        attrs.push(("robot", crate::robot::publish(config, spec.robot)?));
        let lossless = spec.delivery == Delivery::Lossless;
        let wanted = |n: usize| if lossless { n } else { 0 };
        let options = |n: usize| {
            PublisherOptions::new(spec.stall_timeout)
                .min_subscribers(wanted(n))
                .retain_as(&name)
        };
        // Before the frames: a consumer that finds the frames finds the bodies with them. The
        // bodies' stream is the frames' (their seqs are the frames').
        let bodies = if spec.bodies {
            let world: Vec<(&str, String)> = attrs
                .iter()
                .filter(|(k, _)| *k == "world")
                .cloned()
                .collect();
            let p = topic::bodies()
                .publish(node, spec.delivery, &world, checkpoint.sensors)?
                .publisher(options(0))?;
            Some(p)
        } else {
            None
        };
        let sensors = topic::sensors()
            .publish(node, spec.delivery, &attrs, checkpoint.sensors)?
            .publisher(options(spec.min_subscribers))?;
        let s_port = record.register(Direction::Output, sensors.name(), checkpoint.sensors.id);
        record.wanted(s_port, wanted(spec.min_subscribers));
        let (truth, t_port) = if spec.truth {
            let p = topic::truth()
                .publish(node, spec.delivery, &attrs, checkpoint.truth)?
                .publisher(options(spec.min_truth_subscribers))?;
            let port = record.register(Direction::Output, p.name(), checkpoint.truth.id);
            record.wanted(port, wanted(spec.min_truth_subscribers));
            (Some(p), Some(port))
        } else {
            (None, None)
        };
        Ok(SourcePublisher {
            name,
            record,
            checkpoint,
            sensors,
            truth,
            bodies,
            s_port,
            t_port,
            min: (spec.min_subscribers, spec.min_truth_subscribers),
            robot: spec.robot.clone(),
            last_truth: None,
            last_bodies: None,
            buf: StateWriter::new(),
        })
    }

    /// The checkpoint: the streams, and what the predecessor published last (`last`) with the
    /// state it saved (`state`), or `last: None` for a new stream.
    pub fn resumed(&self) -> &SourceCheckpoint {
        &self.checkpoint
    }

    /// The `seq` of the last truth published on this record (a resumed predecessor's, until
    /// this instance publishes one), if any was. A source whose truth crosses on its own (an
    /// import) resumes its truth from here: it need not be the last frame's `seq`.
    pub fn last_truth_published(&self) -> Option<u64> {
        self.record.recorded_last_seq(self.t_port?)
    }

    /// The progress record (phase, heartbeat).
    pub fn record(&mut self) -> &mut Progress {
        &mut self.record
    }

    /// The iceoryx2 name of the sensor topic.
    pub fn sensors_name(&self) -> &str {
        self.sensors.name()
    }

    /// The iceoryx2 name of the truth topic, if it publishes truth.
    pub fn truth_name(&self) -> Option<&str> {
        self.truth.as_ref().map(|p| p.name())
    }

    /// Waits (bounded by `timeout`) for the consumers the graph declares, also when live (a
    /// consumer that connects late counts what it missed; one there from the start misses
    /// nothing). `Ok(false)`: SIGINT/SIGTERM or the timeout came first.
    pub fn wait_declared(
        &mut self,
        node: &Node<ipc::Service>,
        timeout: Duration,
    ) -> Result<bool, SourceError> {
        self.record.set_phase(Phase::WaitingForSubscribers);
        let mut go = self.sensors.wait_declared(node, self.min.0, timeout)?;
        if let Some(p) = &self.truth {
            go = go && p.wait_declared(node, self.min.1, timeout)?;
        }
        if go {
            self.record.set_phase(Phase::Running);
        }
        Ok(go)
    }

    /// Publishes `frame` and the `truth` that goes with it, counts them, and commits the
    /// checkpoint with `state` (what the source needs to make the next frame exactly; empty for
    /// a source that needs nothing). `Ok(false)`: SIGINT/SIGTERM came while a lossless send
    /// waited for a consumer. A frame not of the robot's layout is an error, never sent.
    pub fn publish(
        &mut self,
        frame: &crate::SensorFrame,
        truth: &[crate::Truth],
        state: &[u8],
    ) -> Result<bool, SourceError> {
        self.publish_with(frame, truth, &[], state)
    }

    /// [`SourcePublisher::publish`], with the moving `bodies` that go with the frame (sent
    /// before the checkpoint is committed: a source killed after the frame re-sends both, never
    /// the frame without its bodies). A source without bodies sends none.
    pub fn publish_with(
        &mut self,
        frame: &crate::SensorFrame,
        truth: &[crate::Truth],
        bodies: &[crate::Bodies],
        state: &[u8],
    ) -> Result<bool, SourceError> {
        self.robot
            .check_frame(frame)
            .map_err(|message| SourceError::Layout {
                source_name: self.name.clone(),
                message,
            })?;
        match self.sensors.send(frame) {
            Err(BusError::Interrupted) => return Ok(false),
            r => r?,
        }
        self.record.count(self.s_port, frame.seq, frame.stamp_ns);
        if let (Some(p), Some(port)) = (&self.truth, self.t_port) {
            for t in truth {
                match p.send(t) {
                    Err(BusError::Interrupted) => return Ok(false),
                    r => r?,
                }
                self.record.count(port, t.seq, t.stamp_ns);
                self.last_truth = Some(t.seq);
            }
        }
        if let Some(p) = &self.bodies {
            for b in bodies {
                match p.send(b) {
                    Err(BusError::Interrupted) => return Ok(false),
                    r => r?,
                }
                self.last_bodies = Some(b.seq);
            }
        }
        self.checkpoint.last = Some((frame.seq, frame.stamp_ns, crate::shm::unix_ns()));
        self.checkpoint.state.clear();
        self.checkpoint.state.extend_from_slice(state);
        self.checkpoint.encode(&mut self.buf);
        self.record.commit(self.buf.as_slice());
        Ok(true)
    }

    /// Publishes a truth on its own, for a source whose truths do not come with their frames
    /// (a bridge's import, where each topic crosses the link on its own). `Ok(false)`:
    /// SIGINT/SIGTERM came while a lossless send waited for a consumer. A source without truth
    /// sends nothing.
    pub fn publish_truth(&mut self, truth: &crate::Truth) -> Result<bool, SourceError> {
        let (Some(p), Some(port)) = (&self.truth, self.t_port) else {
            return Ok(true);
        };
        match p.send(truth) {
            Err(BusError::Interrupted) => return Ok(false),
            r => r?,
        }
        self.record.count(port, truth.seq, truth.stamp_ns);
        self.last_truth = Some(truth.seq);
        Ok(true)
    }

    /// Tells the `seq` of the last truth of the whole stream, for [`SourcePublisher::finish`]
    /// to see through when this instance sent none (a successor with nothing left to send; a
    /// recording whose truth ends before its frames). Without it, the last truth sent, or else
    /// the last frame's `seq`.
    pub fn last_truth_is(&mut self, seq: u64) {
        self.last_truth = Some(seq);
    }

    /// Tells the `seq` of the last bodies message of the whole stream, as
    /// [`SourcePublisher::last_truth_is`] does for the truth.
    pub fn last_bodies_is(&mut self, seq: u64) {
        self.last_bodies = Some(seq);
    }

    /// A finished source's last duty, lossless: re-send what a predecessor retained (if this
    /// instance had nothing left to send), then stay until every consumer has taken the last
    /// frame (its history goes with it). Then closes the record: `Finished`, or `Stopped` if
    /// `interrupted` or SIGINT/SIGTERM came first. Returns whether it was interrupted.
    pub fn finish(mut self, interrupted: bool) -> Result<bool, SourceError> {
        let mut interrupted = interrupted;
        if !interrupted {
            if let Some((last, _, _)) = self.checkpoint.last {
                // Every ring re-sent before waiting on any: a consumer that takes a frame only
                // with its truth would otherwise wait for truth held back.
                let mut r = self.sensors.resend_retained().map(|_| ());
                for p in self.truth.iter() {
                    r = r.and_then(|_| p.resend_retained()).map(|_| ());
                }
                for p in self.bodies.iter() {
                    r = r.and_then(|_| p.resend_retained()).map(|_| ());
                }
                r = r.and_then(|_| self.sensors.await_taken(last));
                if let Some(p) = &self.truth {
                    let last_truth = self.last_truth.unwrap_or(last);
                    r = r.and_then(|_| p.await_taken(last_truth));
                }
                // The bodies go with the frames: the last frame's, unless this instance sent
                // none (then a predecessor's, which its ring re-sent).
                if let Some(p) = &self.bodies {
                    r = r.and_then(|_| p.await_taken(self.last_bodies.unwrap_or(last)));
                }
                interrupted = match r {
                    Ok(()) => false,
                    Err(BusError::Interrupted) => true,
                    Err(e) => return Err(e.into()),
                };
            }
        }
        self.record.close(if interrupted {
            Phase::Stopped
        } else {
            Phase::Finished
        });
        Ok(interrupted)
    }

    /// Closes the record as `Stopped` without seeing anything through (a live source, or one
    /// that gave up).
    pub fn stop(mut self) {
        self.record.close(Phase::Stopped);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::SubscribeFrom;
    use crate::{SensorFrame, Truth};

    fn spec(robot: &Robot) -> SourceSpec<'_> {
        SourceSpec {
            service: "test-source",
            robot,
            run_info: vec![("source", "test".into())],
            fingerprint: 7,
            delivery: Delivery::Live,
            truth: true,
            bodies: false,
            min_subscribers: 0,
            min_truth_subscribers: 0,
            stall_timeout: Duration::from_secs(1),
            first_seq: (0, 0),
            stream_id: None,
        }
    }

    #[test]
    fn frames_reach_the_bus_with_their_robot_and_a_successor_resumes_after_the_last() {
        let prefix = format!("echoloc_source_test_{}_", std::process::id());
        let config = crate::bus::config(Some(&prefix)).unwrap();
        let node = crate::bus::node(&config, "source-test").unwrap();
        let robot = Robot::epuck(0.15).unwrap();
        let mut out = SourcePublisher::open(&config, &node, spec(&robot)).unwrap();
        assert!(out.resumed().last.is_none());
        let channel = topic::sensors().open(&node).unwrap();
        assert_eq!(crate::robot::of_channel(&config, &channel).unwrap(), robot);
        let sub = channel.subscriber(SubscribeFrom::Start).unwrap();
        assert!(out.wait_declared(&node, Duration::from_secs(1)).unwrap());
        let frame = |seq| SensorFrame::new(seq, seq * 10, &[0.5; 8], &[1.0, -1.0]);
        let truth = |seq| Truth {
            seq,
            stamp_ns: seq * 10,
            ..Default::default()
        };
        for seq in 0..3 {
            assert!(out
                .publish(&frame(seq), &[truth(seq)], &[seq as u8])
                .unwrap());
        }
        // Another robot's layout is refused before it is sent.
        let e = out
            .publish(&SensorFrame::new(3, 30, &[0.5; 17], &[0.0]), &[], &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("17 range values") && e.contains("robot epuck has 8"),
            "{e}"
        );
        let mut got = Vec::new();
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        while got.len() < 3 && std::time::Instant::now() < deadline {
            sub.drain(|f: &SensorFrame, _| {
                got.push(*f);
                Ok::<(), BusError>(())
            })
            .unwrap();
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(got, vec![frame(0), frame(1), frame(2)]);
        drop(out); // killed: nothing closed
        let again = SourcePublisher::open(&config, &node, spec(&robot)).unwrap();
        let c = again.resumed();
        assert_eq!(c.last.map(|l| (l.0, l.1)), Some((2, 20)));
        assert_eq!(c.state, vec![2]);
        again.stop();
        drop((sub, node));
        let _ = std::fs::remove_file(crate::robot::path(&prefix, robot.fingerprint()));
        for e in std::fs::read_dir(crate::shm::SHM_DIR).unwrap().flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}
