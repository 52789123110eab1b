//! # echoloc-viz: the run, live, in Foxglove (binary `viz`)
//!
//! A Foxglove WebSocket server (the Foxglove SDK's, on `127.0.0.1:8765` by default: the address
//! Foxglove's "Open connection" offers) that shows a running pipeline:
//! - the bus topics under the names, schemas and encodings the recordings use
//!   (`/echoloc/sensors`, `/echoloc/truth`, `/echoloc/prediction/<task>`: `ros2msg` schemas, `cdr`
//!   messages, the same bytes), so a layout made on a recording works live and back;
//! - `/world/scene`: the world's walls, obstacles, labelled points and rooms with their names
//!   (`foxglove_msgs/msg/SceneUpdate`, as `echoloc_scene` makes it for the recordings), sent again
//!   every `scene_every` so a client that connects later gets the map;
//! - `/world/robot`: the robot's true pose, at every truth message;
//! - `/world/prediction`: the predicted point, room and event on the map, green when right, red
//!   when wrong, blue when there is no truth to judge by (a real robot) ([`view`]);
//! - `/echoloc/accuracy/<task>`: after each prediction, the task's accuracy against the truth
//!   over the last `window` raw frames and over all since viz saw the truth (live only: a
//!   recording does not hold it), scored as the monitor scores it
//!   (every raw frame a prediction covers, against that frame's truth; `echoloc_monitor`), and
//!   a learning readout's updates and classes: the curve of a service learning online, in JSON;
//! - `/echoloc/robot` and `/echoloc/sensors/named`: the robot's description and each frame's
//!   values by the names it gives them, in JSON ([`named`]). Both are read again, like the
//!   map, whenever the sensor topic's service is replaced under viz. (A source of another
//!   stream, such as another robot, is refused while subscribers of the old one hold the topic,
//!   viz among them: swapping robots restarts the run, viz included.)
//!
//! It is an observer, like the monitor: it subscribes to what appears, is never waited for, and
//! never slows the pipeline (Foxglove's `log` queues per client and drops a slow client's
//! oldest messages; the client sees the gap in the messages' `seq`).

#![warn(missing_docs)]

pub mod named;
pub mod view;

use echoloc_schemas::bus::{self, BusError, SubscribeFrom, Subscriber};
use echoloc_schemas::progress::{self, Phase, Progress};
use echoloc_schemas::recording::encode_into;
use echoloc_schemas::{topic, Message, Prediction, SensorFrame, Task, Topic, Truth};
use echoloc_world::World;
use foxglove::{ChannelBuilder, RawChannel, Schema, WebSocketServer};
use std::sync::Arc;
use std::time::{Duration, Instant};
use view::View;

/// Errors of the live view.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// iceoryx2 itself failed (the WaitSet), or the progress record could not be opened.
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    /// The WebSocket server could not listen.
    #[error("cannot listen on {host}:{port} for Foxglove: {reason} (is another viz or Foxglove bridge running? `--port` chooses another)")]
    Listen {
        /// The host asked for.
        host: String,
        /// The port asked for.
        port: u16,
        /// Why.
        reason: String,
    },
    /// A Foxglove channel could not be made.
    #[error("Foxglove channel {topic}: {reason}")]
    Channel {
        /// The topic.
        topic: String,
        /// Why.
        reason: String,
    },
    /// The world to draw could not be found, read or drawn.
    #[error("world '{reference}': {reason}")]
    World {
        /// As `--world` or the stream named it.
        reference: String,
        /// Why.
        reason: String,
    },
    /// `--world` names another world than the stream's.
    #[error("--world {flag} is not the world the stream comes from ({stream}): drop --world, or give the stream's")]
    WorldConflict {
        /// The flag's world.
        flag: String,
        /// The stream's.
        stream: String,
    },
}

/// Settings of the live view.
#[derive(Debug, Clone)]
pub struct Settings {
    /// iceoryx2 prefix of the run.
    pub iox_prefix: Option<String>,
    /// Address to listen on.
    pub host: String,
    /// Port to listen on (0: any free one, for tests; the one taken is logged).
    pub port: u16,
    /// The world to draw when the stream names none (a real robot); must agree with the stream's.
    pub world: Option<String>,
    /// How often the static scene is sent again.
    pub scene_every: Duration,
    /// Stop after this long (`None`: at SIGINT/SIGTERM).
    pub duration: Option<Duration>,
    /// Raw frames in the recent accuracy.
    pub window: usize,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            iox_prefix: None,
            host: "127.0.0.1".into(),
            port: 8765,
            world: None,
            scene_every: Duration::from_secs(2),
            duration: None,
            window: 1000,
        }
    }
}

/// The topic of task `task`'s accuracy.
pub fn accuracy_topic(task: Task) -> String {
    format!("/echoloc/accuracy/{}", task.name())
}

/// The JSON schema of the accuracy messages ([`echoloc_monitor::Accuracy`]).
pub fn accuracy_schema() -> Vec<u8> {
    serde_json::json!({
        "type": "object",
        "properties": {
            "recent": {"type": ["number", "null"], "description": "fraction of the last window's raw frames right"},
            "all": {"type": ["number", "null"], "description": "fraction of every raw frame scored since viz started right"},
            "scored": {"type": "integer", "description": "raw frames scored against the truth"},
            "updates": {"type": "integer", "description": "online updates of the readout (0: trained offline)"},
            "classes": {"type": "integer", "description": "classes the readout has"}
        }
    })
    .to_string()
    .into_bytes()
}

/// What the live view sent.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Report {
    /// The port it listened on.
    pub port: u16,
    /// Bus messages relayed (sensors, truth, predictions).
    pub relayed: u64,
    /// Static scenes sent.
    pub scenes: u64,
    /// Prediction highlights sent.
    pub highlights: u64,
    /// The most clients connected at once.
    pub max_clients: usize,
}

/// Loads a world by name (built in) or metadata path.
fn load_world(reference: &str) -> Result<World, VizError> {
    echoloc_world::load_reference(reference).map_err(|e| VizError::World {
        reference: reference.to_string(),
        reason: e.to_string(),
    })
}

/// A Foxglove channel of `topic`: messages in `encoding`, the schema in `schema_encoding`.
fn channel(
    topic: &str,
    encoding: &str,
    schema_name: &str,
    schema_encoding: &str,
    schema: Vec<u8>,
) -> Result<Arc<RawChannel>, VizError> {
    ChannelBuilder::new(topic)
        .message_encoding(encoding)
        .schema(Schema::new(schema_name, schema_encoding, schema))
        .build_raw()
        .map_err(|e| VizError::Channel {
            topic: topic.to_string(),
            reason: e.to_string(),
        })
}

/// A channel of CDR messages with a ROS 2 `.msg` schema (the recordings' encoding).
fn raw_channel(
    topic: &str,
    schema_name: &str,
    definition: &str,
) -> Result<Arc<RawChannel>, VizError> {
    channel(
        topic,
        "cdr",
        schema_name,
        "ros2msg",
        definition.as_bytes().to_vec(),
    )
}

/// A channel of JSON messages with a JSON schema.
fn json_channel(
    topic: &str,
    schema_name: &str,
    schema: Vec<u8>,
) -> Result<Arc<RawChannel>, VizError> {
    channel(topic, "json", schema_name, "jsonschema", schema)
}

/// The robot the sensor topic names, with its named-values channel and description message.
struct RobotView {
    namer: named::Namer,
    named: Arc<RawChannel>,
    message: Vec<u8>,
    /// Whether a frame that is not this robot's has been logged.
    warned: bool,
}

impl RobotView {
    /// The view of the robot the sensor topic's `robot` attribute names; `None` (logged) when
    /// it names none or its description cannot be found: the values then go unnamed.
    fn of(
        config: &iceoryx2::config::Config,
        sensors: &Relay<SensorFrame>,
    ) -> Result<Option<RobotView>, VizError> {
        let robot = match echoloc_schemas::robot::of_channel(config, sensors.sub.channel()) {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!("the sensor topic's robot: {e}: its values are not named");
                return Ok(None);
            }
        };
        tracing::info!(robot = %robot.summary(), "naming the sensor values");
        let named = json_channel(
            named::NAMED_TOPIC,
            &format!("echoloc/{}/NamedSensorFrame", robot.name),
            named::named_schema(&robot),
        )?;
        Ok(Some(RobotView {
            message: named::robot_message(&robot),
            namer: named::Namer::new(robot),
            named,
            warned: false,
        }))
    }
}

/// A bus topic relayed to a Foxglove channel of the same name, schema and bytes.
struct Relay<T: Message> {
    sub: Subscriber<T>,
    channel: Arc<RawChannel>,
}

impl<T: Message> Relay<T> {
    /// The relay of `topic`, once its publisher has created it.
    fn open(
        node: &iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
        topic: &Topic<T>,
    ) -> Result<Option<Relay<T>>, VizError> {
        let Ok(c) = topic.open(node) else {
            return Ok(None);
        };
        let sub = c.subscriber(SubscribeFrom::Observe)?;
        let channel = raw_channel(&topic.mcap_topic(), T::SCHEMA_NAME, T::DEFINITION)?;
        tracing::info!(topic = topic.name(), "relaying");
        Ok(Some(Relay { sub, channel }))
    }

    /// Relays what is queued, handing each message to `also`.
    fn drain(
        &self,
        buf: &mut Vec<u8>,
        relayed: &mut u64,
        mut also: impl FnMut(&T),
    ) -> Result<(), VizError> {
        self.sub.drain(|m: &T, _| {
            encode_into(m, buf);
            self.channel.log(buf);
            *relayed += 1;
            also(m);
            Ok::<(), VizError>(())
        })?;
        Ok(())
    }
}

/// Runs the live view until SIGINT/SIGTERM (or `settings.duration`); `on_listen` is told the
/// port once the server listens.
pub fn run(settings: &Settings, on_listen: impl FnOnce(u16)) -> Result<Report, VizError> {
    use echoloc_scene::foxglove::{SCHEMA, SCHEMA_NAME};
    use iceoryx2::prelude::*;
    use iceoryx2::waitset::WaitSetRunResult;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, "viz")?;
    // A record for the supervisor (phase, heartbeat), with no inputs: lossless publishers
    // never wait for an observer.
    let name = progress::service_name("viz");
    let (mut record, _) =
        Progress::open(&config, &name, 0).map_err(|e| VizError::Iceoryx(e.to_string()))?;
    let server = WebSocketServer::new()
        .name("echoloc")
        .bind(settings.host.clone(), settings.port)
        .start_blocking()
        .map_err(|e| VizError::Listen {
            host: settings.host.clone(),
            port: settings.port,
            reason: e.to_string(),
        })?;
    let mut report = Report {
        port: server.port(),
        ..Report::default()
    };
    tracing::info!(
        "Foxglove: open ws://{}:{} (Open connection → Foxglove WebSocket)",
        settings.host,
        report.port
    );
    on_listen(report.port);
    record.set_phase(Phase::Running);
    let scene_ch = raw_channel(echoloc_scene::SCENE_TOPIC, SCHEMA_NAME, SCHEMA)?;
    let robot_ch = raw_channel(echoloc_scene::ROBOT_TOPIC, SCHEMA_NAME, SCHEMA)?;
    let highlight_ch = raw_channel(view::PREDICTION_TOPIC, SCHEMA_NAME, SCHEMA)?;
    let description_ch = json_channel(
        named::ROBOT_TOPIC,
        "echoloc/RobotDescription",
        named::robot_schema(),
    )?;
    let mut robot: Option<RobotView> = None;
    // The sensor topic's `robot` attribute `robot` was made for (looked up once, found or not).
    let mut robot_attribute: Option<Option<String>> = None;
    // The sensor topic's `world` attribute `view` was made for.
    let mut view_world: Option<String> = None;
    let mut named_buf = Vec::new();
    // Predictions scored against the truth, as the monitor scores them.
    let mut scorer = echoloc_monitor::Monitor::new(settings.window);
    let mut accuracy_ch = Vec::new();
    for task in Task::ALL {
        accuracy_ch.push((
            task,
            json_channel(&accuracy_topic(task), "echoloc/Accuracy", accuracy_schema())?,
        ));
    }

    let mut view: Option<View> = None;
    let mut sensors: Option<Relay<SensorFrame>> = None;
    let mut truth: Option<Relay<Truth>> = None;
    let mut preds: Vec<(Task, Relay<Prediction>)> = Vec::new();
    let mut buf = Vec::new();
    let start = Instant::now();
    let mut last_scene: Option<Instant> = None;
    let ws_err = |e: &dyn core::fmt::Debug| VizError::Iceoryx(format!("waitset: {e:?}"));
    loop {
        // Subscribe to what has appeared (a missing topic is simply not there yet).
        if sensors.is_none() {
            sensors = Relay::open(&node, &topic::sensors())?;
        }
        if view.is_none() {
            // The world: the stream's (the simulator names it), else --world (a real robot).
            let stream = sensors
                .as_ref()
                .and_then(|s| s.sub.channel().attribute("world"));
            let stream_world = stream.clone();
            let world = match (&settings.world, stream) {
                (Some(flag), Some(stream)) => {
                    let (ours, theirs) = (load_world(flag)?, load_world(&stream)?);
                    if ours.name != theirs.name {
                        return Err(VizError::WorldConflict {
                            flag: flag.clone(),
                            stream,
                        });
                    }
                    Some(theirs)
                }
                (None, Some(stream)) => Some(load_world(&stream)?),
                (Some(flag), None) => Some(load_world(flag)?),
                (None, None) => None,
            };
            if let Some(w) = world {
                tracing::info!(world = %w.name, "drawing the world");
                view_world = stream_world;
                view = Some(View::new(Some(w)).map_err(|e| VizError::World {
                    reference: settings.world.clone().unwrap_or_default(),
                    reason: e.to_string(),
                })?);
                last_scene = None;
            }
        }
        if truth.is_none() {
            truth = Relay::open(&node, &topic::truth())?;
        }
        for task in Task::ALL {
            if !preds.iter().any(|(t, _)| *t == task) {
                if let Some(r) = Relay::open(&node, &topic::prediction(task))? {
                    preds.push((task, r));
                }
            }
        }
        if let Some(s) = sensors.as_mut() {
            s.sub.reconnect_if_orphaned(&node)?;
            // A new source may be another robot in another world: name its values as its
            // description does, and draw its world.
            let attribute = s.sub.channel().attribute("robot");
            if robot_attribute.as_ref() != Some(&attribute) {
                // Closed before the next is made: a channel of the same topic and schema
                // would be handed back as the old one.
                if let Some(old) = robot.take() {
                    old.named.close();
                }
                robot = RobotView::of(&config, s)?;
                if let Some(r) = &robot {
                    description_ch.log(&r.message);
                }
                robot_attribute = Some(attribute);
            }
            let world = s.sub.channel().attribute("world");
            if view.is_some() && world.is_some() && world != view_world {
                tracing::info!(world = ?world, "the stream's world changed: drawing it");
                view = None;
            }
        }
        if let Some(s) = truth.as_mut() {
            s.sub.reconnect_if_orphaned(&node)?;
        }
        for (_, s) in preds.iter_mut() {
            s.sub.reconnect_if_orphaned(&node)?;
        }
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| ws_err(&e))?;
        let mut guards = Vec::new();
        for l in sensors
            .iter()
            .map(|s| s.sub.listener())
            .chain(truth.iter().map(|s| s.sub.listener()))
            .chain(preds.iter().map(|(_, s)| s.sub.listener()))
        {
            guards.push(waitset.attach_notification(l).map_err(|e| ws_err(&e))?);
        }
        let _tick = waitset
            .attach_interval(Duration::from_millis(500))
            .map_err(|e| ws_err(&e))?;
        let rediscover = Instant::now() + Duration::from_secs(1);
        loop {
            let r = waitset
                .wait_and_process_once(|_| CallbackProgression::Continue)
                .map_err(|e| ws_err(&e))?;
            let now_ns = echoloc_schemas::shm::unix_ns();
            // The map and the description again, for clients that connected since.
            if last_scene.is_none_or(|t| t.elapsed() >= settings.scene_every) {
                if let Some(scene) = view.as_ref().and_then(|v| v.scene()) {
                    scene_ch.log(scene);
                    report.scenes += 1;
                }
                if let Some(r) = &robot {
                    description_ch.log(&r.message);
                }
                last_scene = Some(Instant::now());
            }
            // Truth first: a prediction is judged by what is known.
            if let Some(s) = &truth {
                s.drain(&mut buf, &mut report.relayed, |t| {
                    scorer.truth(t);
                    if let Some(v) = view.as_mut() {
                        robot_ch.log(&v.truth(t, now_ns));
                    }
                })?;
            }
            if let Some(s) = &sensors {
                s.drain(&mut buf, &mut report.relayed, |f| {
                    if let Some(r) = robot.as_mut() {
                        match r.namer.write(f, &mut named_buf) {
                            Ok(()) => r.named.log(&named_buf),
                            Err(e) if !r.warned => {
                                tracing::warn!(
                                    "{e}: left unnamed on {} (warned once)",
                                    named::NAMED_TOPIC
                                );
                                r.warned = true;
                            }
                            Err(_) => {}
                        }
                    }
                })?;
            }
            for (task, s) in &preds {
                let ch = &accuracy_ch
                    .iter()
                    .find(|(t, _)| t == task)
                    .expect("every task")
                    .1;
                s.drain(&mut buf, &mut report.relayed, |p| {
                    if let Some(bytes) = view.as_ref().and_then(|v| v.prediction(p, now_ns)) {
                        highlight_ch.log(&bytes);
                        report.highlights += 1;
                    }
                    scorer.prediction(p, Instant::now());
                    if let Some(a) = scorer.accuracy(*task) {
                        ch.log(&serde_json::to_vec(&a).expect("plain numbers"));
                    }
                })?;
            }
            report.max_clients = report.max_clients.max(server.client_count());
            record.heartbeat();
            let done = settings.duration.is_some_and(|d| start.elapsed() >= d);
            if done || r == WaitSetRunResult::TerminationRequest || bus::terminating() {
                server.stop().wait_blocking();
                record.close(Phase::Stopped);
                return Ok(report);
            }
            if Instant::now() >= rediscover {
                break;
            }
        }
    }
}
