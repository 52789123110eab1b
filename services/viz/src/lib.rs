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
//! - `/world/bodies`: the world's moving and blinking obstacles and its targets where the
//!   simulator's `echoloc/bodies` puts them (drawn again once one has moved 2 mm, turned, come
//!   or gone: `echoloc_scene::bodies`), and `/echoloc/bodies` itself;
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
use echoloc_schemas::{topic, Bodies, Message, Prediction, SensorFrame, Task, Topic, Truth};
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
    /// `--robot` lists a robot twice (its id or its prefix).
    #[error("{0}")]
    Robots(String),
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
    /// A fleet's robots, each on its own prefix (empty: the run's own, on `iox_prefix`, under
    /// the recordings' topic names).
    pub robots: Vec<FleetRobot>,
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
            robots: Vec::new(),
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
    /// The view of the robot the sensor topic's `robot` attribute names (its named values on
    /// `named_topic`); `None` (logged) when it names none or its description cannot be found:
    /// the values then go unnamed.
    fn of(
        config: &iceoryx2::config::Config,
        sensors: &Relay<SensorFrame>,
        named_topic: &str,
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
            named_topic,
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

/// A bus topic relayed to a Foxglove channel of the same schema and bytes, named as the
/// recordings name it (under a fleet robot's id, for a fleet).
struct Relay<T: Message> {
    sub: Subscriber<T>,
    channel: Arc<RawChannel>,
}

impl<T: Message> Relay<T> {
    /// The relay of `topic` as Foxglove topic `ns` + its recorded name, once its publisher has
    /// created it.
    fn open(
        node: &iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
        topic: &Topic<T>,
        ns: &str,
    ) -> Result<Option<Relay<T>>, VizError> {
        let Ok(c) = topic.open(node) else {
            return Ok(None);
        };
        let sub = c.subscriber(SubscribeFrom::Observe)?;
        let name = format!("{ns}{}", topic.mcap_topic());
        let channel = raw_channel(&name, T::SCHEMA_NAME, T::DEFINITION)?;
        tracing::info!(topic = topic.name(), foxglove = %name, "relaying");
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

/// A robot viz shows: on a prefix of its own for a fleet's, each Foxglove topic under
/// `/<id>` and its map in frame `<id>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetRobot {
    /// Its id (a fleet's `{robot}`): lowercase letters, digits and `-`.
    pub id: String,
    /// The iceoryx2 prefix of the run its stream and predictions are on.
    pub iox_prefix: String,
}

impl core::str::FromStr for FleetRobot {
    type Err = String;
    /// `ID=IOX_PREFIX`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (id, prefix) = s
            .split_once('=')
            .ok_or_else(|| format!("'{s}': expected ID=IOX_PREFIX"))?;
        echoloc_schemas::robot::check_robot_id(id).map_err(|e| format!("robot id {e}"))?;
        if id == echoloc_scene::FRAME {
            return Err(format!(
                "robot id '{id}': the frame the robots' maps are laid out in; give it another"
            ));
        }
        if prefix.is_empty() {
            return Err(format!("robot {id}: an empty iceoryx2 prefix"));
        }
        Ok(FleetRobot {
            id: id.into(),
            iox_prefix: prefix.into(),
        })
    }
}

/// The frame transforms that lay a fleet's robots' frames out on a grid in [`echoloc_scene::FRAME`]
/// (row by row, `pitch` m apart), so that one 3D panel shows every robot's map side by side.
pub fn fleet_layout(ids: &[&str], pitch: f64) -> foxglove::messages::FrameTransforms {
    use foxglove::messages::{FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3};
    let columns = (ids.len() as f64).sqrt().ceil().max(1.0) as usize;
    FrameTransforms {
        transforms: ids
            .iter()
            .enumerate()
            .map(|(i, id)| FrameTransform {
                timestamp: Some(Timestamp::now()),
                parent_frame_id: echoloc_scene::FRAME.into(),
                child_frame_id: (*id).into(),
                translation: Some(Vector3 {
                    x: (i % columns) as f64 * pitch,
                    y: -((i / columns) as f64) * pitch,
                    z: 0.0,
                }),
                rotation: Some(Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                }),
            })
            .collect(),
    }
}

/// The topic of a fleet's frame transforms ([`fleet_layout`]).
pub const TF_TOPIC: &str = "/tf";

/// Metres between two robots' maps on the fleet's grid, for a world: its labelled points',
/// rooms' and events' extent, and a margin.
fn pitch_of(w: &World) -> f64 {
    let xy = w
        .points
        .iter()
        .map(|p| [p.x, p.y])
        .chain(w.rooms.iter().flat_map(|r| r.polygon.iter().copied()))
        .chain(w.events.iter().flat_map(|e| e.polygon.iter().copied()));
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for [x, y] in xy {
        lo = [lo[0].min(x), lo[1].min(y)];
        hi = [hi[0].max(x), hi[1].max(y)];
    }
    let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    if extent.is_finite() && extent > 0.0 {
        extent * 1.25
    } else {
        1.5
    }
}

/// The topics of one robot that viz relays (apart from [`Watch`], which the relaying changes,
/// while the WaitSet holds these).
#[derive(Default)]
struct Relays {
    sensors: Option<Relay<SensorFrame>>,
    truth: Option<Relay<Truth>>,
    bodies: Option<Relay<Bodies>>,
    preds: Vec<(Task, Relay<Prediction>)>,
}

impl Relays {
    /// The listeners of every topic it relays.
    fn listeners(
        &self,
    ) -> impl Iterator<Item = &iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>>
    {
        self.sensors
            .iter()
            .map(|s| s.sub.listener())
            .chain(self.truth.iter().map(|s| s.sub.listener()))
            .chain(self.bodies.iter().map(|s| s.sub.listener()))
            .chain(self.preds.iter().map(|(_, s)| s.sub.listener()))
    }
}

/// One robot's stream as viz shows it: its map, its robot and its predictions judged.
struct Watch {
    /// Foxglove topics' prefix: "" for the run's own robot, `/<id>` for a fleet's.
    ns: String,
    /// The frame its map is drawn in.
    frame: String,
    /// The fleet robot's id.
    id: Option<String>,
    config: iceoryx2::config::Config,
    /// Its node on the robot's bus; a fleet's robot's only while its stream is there (see
    /// [`Watch::discover`]).
    node: Option<iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>>,
    view: Option<View>,
    /// The sensor topic's `world` attribute `view` was made for.
    view_world: Option<String>,
    robot: Option<RobotView>,
    /// The sensor topic's `robot` attribute `robot` was made for (looked up once, found or not).
    robot_attribute: Option<Option<String>>,
    /// Predictions scored against the truth, as the monitor scores them.
    scorer: echoloc_monitor::Monitor,
    /// Raw frames in the recent accuracy.
    window: usize,
    accuracy_ch: Vec<(Task, Arc<RawChannel>)>,
    scene_ch: Arc<RawChannel>,
    robot_ch: Arc<RawChannel>,
    /// Advertised once the bodies topic is there (a world with moving bodies).
    bodies_ch: Option<Arc<RawChannel>>,
    /// Whether moving bodies are drawn on the map now (to be cleared with their world).
    bodies_shown: bool,
    highlight_ch: Arc<RawChannel>,
    description_ch: Arc<RawChannel>,
    named_buf: Vec<u8>,
}

impl Watch {
    /// The watch of the robot on `config`'s bus; `id` names a fleet's robot.
    fn new(
        config: iceoryx2::config::Config,
        id: Option<&str>,
        window: usize,
    ) -> Result<Watch, VizError> {
        use echoloc_scene::foxglove::{SCHEMA, SCHEMA_NAME};
        // A fleet's robot's bus is joined once its stream is there.
        let node = match id {
            None => Some(bus::node(&config, "viz")?),
            Some(_) => None,
        };
        let ns = id.map_or(String::new(), |id| format!("/{id}"));
        Ok(Watch {
            frame: id.unwrap_or(echoloc_scene::FRAME).to_string(),
            id: id.map(str::to_string),
            scene_ch: raw_channel(
                &format!("{ns}{}", echoloc_scene::SCENE_TOPIC),
                SCHEMA_NAME,
                SCHEMA,
            )?,
            robot_ch: raw_channel(
                &format!("{ns}{}", echoloc_scene::ROBOT_TOPIC),
                SCHEMA_NAME,
                SCHEMA,
            )?,
            bodies_ch: None,
            bodies_shown: false,
            highlight_ch: raw_channel(
                &format!("{ns}{}", view::PREDICTION_TOPIC),
                SCHEMA_NAME,
                SCHEMA,
            )?,
            description_ch: json_channel(
                &format!("{ns}{}", named::ROBOT_TOPIC),
                "echoloc/RobotDescription",
                named::robot_schema(),
            )?,
            // A task's accuracy channel is advertised once its prediction topic is there (a
            // reservoir service of the task has started): only the tasks that run have one.
            accuracy_ch: Vec::new(),
            ns,
            config,
            node,
            view: None,
            view_world: None,
            robot: None,
            robot_attribute: None,
            scorer: echoloc_monitor::Monitor::new(window),
            window,
            named_buf: Vec::new(),
        })
    }

    /// Subscribes to what has appeared (a missing topic is simply not there yet), draws the
    /// stream's world, names its robot's values; `true` when a new map is to be sent.
    ///
    /// A fleet's robot's bus is held only while its stream has a publisher: once the robot's
    /// source is gone (its run stopped), viz lets go of every topic and its node there, so
    /// that the run's `down` removes the run's shared memory and a later `up` starts it fresh;
    /// it joins again when the stream is back.
    fn discover(
        &mut self,
        relays: &mut Relays,
        world_flag: &Option<String>,
    ) -> Result<bool, VizError> {
        let mut new_map = false;
        if let Some(id) = &self.id {
            let gone = relays
                .sensors
                .as_ref()
                .is_some_and(|s| s.sub.channel().publishers() == 0);
            if gone {
                tracing::info!(robot = %id, "the robot's stream is gone: letting go of its bus until it is back");
                *relays = Relays::default();
                self.node = None;
                // The next stream is another run, whose seqs start again: its predictions are
                // judged by its own truth, and its accuracy counts from its start.
                self.scorer = echoloc_monitor::Monitor::new(self.window);
                self.view = None;
            }
            if self.node.is_none() {
                if !topic::sensors().exists_in(&self.config)? {
                    return Ok(false);
                }
                let node = bus::node(&self.config, "viz")?;
                let live = topic::sensors()
                    .open(&node)
                    .is_ok_and(|c| c.publishers() > 0);
                if !live {
                    return Ok(false);
                }
                self.node = Some(node);
            }
        }
        let node = self.node.as_ref().expect("a node once the stream is there");
        if relays.sensors.is_none() {
            relays.sensors = Relay::open(node, &topic::sensors(), &self.ns)?;
        }
        if self.view.is_none() {
            // The world: the stream's (the simulator names it), else --world (a real robot).
            let stream = relays
                .sensors
                .as_ref()
                .and_then(|s| s.sub.channel().attribute("world"));
            let stream_world = stream.clone();
            let world = match (world_flag, stream) {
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
                tracing::info!(world = %w.name, robot = ?self.id, "drawing the world");
                self.view_world = stream_world;
                let view = View::in_frame(Some(w), &self.frame, self.id.clone()).map_err(|e| {
                    VizError::World {
                        reference: world_flag.clone().unwrap_or_default(),
                        reason: e.to_string(),
                    }
                })?;
                // The last world's moving bodies go with it.
                if let (true, Some(ch)) = (self.bodies_shown, &self.bodies_ch) {
                    ch.log(&view.bodies_cleared(echoloc_schemas::shm::unix_ns()));
                    self.bodies_shown = false;
                }
                self.view = Some(view);
                new_map = true;
            }
        }
        if relays.truth.is_none() {
            relays.truth = Relay::open(node, &topic::truth(), &self.ns)?;
        }
        if relays.bodies.is_none() {
            relays.bodies = Relay::open(node, &topic::bodies(), &self.ns)?;
            if relays.bodies.is_some() && self.bodies_ch.is_none() {
                use echoloc_scene::foxglove::{SCHEMA, SCHEMA_NAME};
                self.bodies_ch = Some(raw_channel(
                    &format!("{}{}", self.ns, echoloc_scene::bodies::BODIES_TOPIC),
                    SCHEMA_NAME,
                    SCHEMA,
                )?);
            }
        }
        for task in Task::ALL {
            if !relays.preds.iter().any(|(t, _)| *t == task) {
                if let Some(r) = Relay::open(node, &topic::prediction(task), &self.ns)? {
                    relays.preds.push((task, r));
                }
            }
        }
        if let Some(s) = relays.sensors.as_mut() {
            s.sub.reconnect_if_orphaned(node)?;
            // A new source may be another robot in another world: name its values as its
            // description does, and draw its world.
            let attribute = s.sub.channel().attribute("robot");
            if self.robot_attribute.as_ref() != Some(&attribute) {
                // Closed before the next is made: a channel of the same topic and schema
                // would be handed back as the old one.
                if let Some(old) = self.robot.take() {
                    old.named.close();
                }
                let named_topic = format!("{}{}", self.ns, named::NAMED_TOPIC);
                self.robot = RobotView::of(&self.config, s, &named_topic)?;
                if let Some(r) = &self.robot {
                    self.description_ch.log(&r.message);
                }
                self.robot_attribute = Some(attribute);
            }
            let world = s.sub.channel().attribute("world");
            if self.view.is_some() && world.is_some() && world != self.view_world {
                tracing::info!(world = ?world, robot = ?self.id, "the stream's world changed: drawing it");
                self.view = None;
            }
        }
        if let Some(s) = relays.truth.as_mut() {
            s.sub.reconnect_if_orphaned(node)?;
        }
        if let Some(s) = relays.bodies.as_mut() {
            s.sub.reconnect_if_orphaned(node)?;
        }
        for (_, s) in relays.preds.iter_mut() {
            s.sub.reconnect_if_orphaned(node)?;
        }
        Ok(new_map)
    }

    /// The map, the moving bodies and the description again, for clients that connected since.
    fn resend(&self, report: &mut Report) {
        if let Some(scene) = self.view.as_ref().and_then(|v| v.scene()) {
            self.scene_ch.log(scene);
            report.scenes += 1;
        }
        if let (Some(bodies), Some(ch)) = (
            self.view.as_ref().and_then(|v| v.bodies_drawn()),
            &self.bodies_ch,
        ) {
            ch.log(bodies);
        }
        if let Some(r) = &self.robot {
            self.description_ch.log(&r.message);
        }
    }

    /// Relays what is queued: truth first (a prediction is judged by what is known), then the
    /// sensor frames, then the predictions, each drawn and scored.
    fn relay(
        &mut self,
        relays: &Relays,
        buf: &mut Vec<u8>,
        report: &mut Report,
    ) -> Result<(), VizError> {
        let now_ns = echoloc_schemas::shm::unix_ns();
        let Relays {
            sensors,
            truth,
            bodies,
            preds,
        } = relays;
        let Watch {
            view,
            robot,
            scorer,
            accuracy_ch,
            robot_ch,
            bodies_ch,
            bodies_shown,
            highlight_ch,
            named_buf,
            ns,
            ..
        } = self;
        if let Some(s) = truth {
            s.drain(buf, &mut report.relayed, |t| {
                scorer.truth(t);
                if let Some(v) = view.as_mut() {
                    robot_ch.log(&v.truth(t, now_ns));
                }
            })?;
        }
        if let Some(s) = bodies {
            s.drain(buf, &mut report.relayed, |b| {
                if let (Some(bytes), Some(ch)) = (
                    view.as_mut().and_then(|v| v.bodies(b, now_ns)),
                    bodies_ch.as_ref(),
                ) {
                    ch.log(&bytes);
                    *bodies_shown = true;
                }
            })?;
        }
        if let Some(s) = sensors {
            s.drain(buf, &mut report.relayed, |f| {
                if let Some(r) = robot.as_mut() {
                    match r.namer.write(f, named_buf) {
                        Ok(()) => r.named.log(named_buf),
                        Err(e) if !r.warned => {
                            tracing::warn!(
                                "{e}: left unnamed on {} (warned once)",
                                r.named.topic()
                            );
                            r.warned = true;
                        }
                        Err(_) => {}
                    }
                }
            })?;
        }
        for (task, s) in preds.iter() {
            let ch = match accuracy_ch.iter().find(|(t, _)| t == task) {
                Some((_, ch)) => ch.clone(),
                None => {
                    let ch = json_channel(
                        &format!("{ns}{}", accuracy_topic(*task)),
                        "echoloc/Accuracy",
                        accuracy_schema(),
                    )?;
                    accuracy_ch.push((*task, ch.clone()));
                    ch
                }
            };
            s.drain(buf, &mut report.relayed, |p| {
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
        Ok(())
    }
}

/// Runs the live view until SIGINT/SIGTERM (or `settings.duration`); `on_listen` is told the
/// port once the server listens.
pub fn run(settings: &Settings, on_listen: impl FnOnce(u16)) -> Result<Report, VizError> {
    use iceoryx2::prelude::*;
    use iceoryx2::waitset::WaitSetRunResult;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    // The robots: the run's own, or a fleet's, each on its own bus.
    let mut watches = Vec::new();
    if settings.robots.is_empty() {
        watches.push(Watch::new(config.clone(), None, settings.window)?);
    }

    for (i, r) in settings.robots.iter().enumerate() {
        if let Some(o) = settings.robots[..i]
            .iter()
            .find(|o| o.id == r.id || o.iox_prefix == r.iox_prefix)
        {
            return Err(VizError::Robots(format!(
                "--robot {}={} and --robot {}={}: each robot needs its own id and prefix",
                o.id, o.iox_prefix, r.id, r.iox_prefix
            )));
        }
        let c = bus::config(Some(&r.iox_prefix))?;
        watches.push(Watch::new(c, Some(&r.id), settings.window)?);
    }
    let mut relays: Vec<Relays> = watches.iter().map(|_| Relays::default()).collect();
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
    // A fleet's robots side by side: a frame each, laid out on a grid in the world's frame.
    let tf = if settings.robots.is_empty() {
        None
    } else {
        Some(ChannelBuilder::new(TF_TOPIC).build::<foxglove::messages::FrameTransforms>())
    };
    let ids: Vec<&str> = settings.robots.iter().map(|r| r.id.as_str()).collect();
    let mut pitch = 0.0_f64;
    let mut buf = Vec::new();
    let start = Instant::now();
    let mut last_scene: Option<Instant> = None;
    let ws_err = |e: &dyn core::fmt::Debug| VizError::Iceoryx(format!("waitset: {e:?}"));
    loop {
        for (w, r) in watches.iter_mut().zip(relays.iter_mut()) {
            if w.discover(r, &settings.world)? {
                last_scene = None;
            }
        }
        // The grid is as wide as the largest map drawn so far.
        let widest = watches
            .iter()
            .filter_map(|w| w.view.as_ref().and_then(View::world).map(pitch_of))
            .fold(1.5_f64, f64::max);
        if widest != pitch {
            pitch = widest;
            last_scene = None;
        }
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| ws_err(&e))?;
        let mut guards = Vec::new();
        for l in relays.iter().flat_map(Relays::listeners) {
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
            if last_scene.is_none_or(|t| t.elapsed() >= settings.scene_every) {
                if let Some(tf) = &tf {
                    tf.log(&fleet_layout(&ids, pitch));
                }
                for w in &watches {
                    w.resend(&mut report);
                }
                last_scene = Some(Instant::now());
            }
            for (w, r) in watches.iter_mut().zip(&relays) {
                w.relay(r, &mut buf, &mut report)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fleets_maps_are_laid_out_row_by_row_a_pitch_apart() {
        let t = fleet_layout(&["a", "b", "c", "d", "e"], 2.0).transforms;
        let at: Vec<(&str, f64, f64)> = t
            .iter()
            .map(|f| {
                let v = f.translation.as_ref().unwrap();
                assert_eq!(f.parent_frame_id, echoloc_scene::FRAME);
                assert_eq!(f.rotation.as_ref().unwrap().w, 1.0);
                (f.child_frame_id.as_str(), v.x, v.y)
            })
            .collect();
        // 5 robots: 3 columns.
        assert_eq!(
            at,
            [
                ("a", 0.0, 0.0),
                ("b", 2.0, 0.0),
                ("c", 4.0, 0.0),
                ("d", 0.0, -2.0),
                ("e", 2.0, -2.0)
            ]
        );
        // The e-puck arena (1.24 m square) and a margin.
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim/worlds");
        let p2 = World::load(dir.join("p2.toml")).unwrap();
        let pitch = pitch_of(&p2);
        assert!((1.24..2.0).contains(&pitch), "{pitch}");
    }

    #[test]
    fn a_fleet_robot_is_an_id_and_a_prefix() {
        let r: FleetRobot = "epuck-2=el1234abcd_".parse().unwrap();
        assert_eq!(
            (r.id.as_str(), r.iox_prefix.as_str()),
            ("epuck-2", "el1234abcd_")
        );
        for (bad, says) in [
            ("epuck-2", "expected ID=IOX_PREFIX"),
            ("Epuck=x", "robot id 'Epuck'"),
            ("-x=y", "not starting with '-'"),
            ("a=", "an empty iceoryx2 prefix"),
            ("world=x", "robot id 'world': the frame"),
        ] {
            let e = bad.parse::<FleetRobot>().unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }
}
