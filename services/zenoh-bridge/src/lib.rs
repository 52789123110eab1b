//! # echoloc-zenoh-bridge: a robot's raw stream across machines
//!
//! `zenoh-bridge export` runs on the robot's machine (A): it consumes `echoloc/sensors` and
//! `echoloc/truth` of a local iceoryx2 prefix and puts every message on Zenoh.
//! `zenoh-bridge import` runs on the machine that does the inference (B): it takes them from
//! Zenoh and publishes them on its own prefix as a source does ([`SourcePublisher`], the
//! simulator's and replay's bus half), so a downsampler, reservoir service, recorder or `viz`
//! on B consumes the robot on A unchanged.
//!
//! What crosses, and how ([`key`]):
//! - `echoloc/<robot id>/sensors` and `echoloc/<robot id>/truth`: each message as the same CDR
//!   bytes a recording holds (`00 01 00 00` + the `#[repr(C)]` struct), so its `seq` and stamp
//!   cross with it and every consumer on B counts gaps end to end. The attachment is the
//!   stream's id (8 bytes, little endian): an importer takes only the stream it was told of.
//! - `echoloc/<robot id>/@meta`: a queryable answering [`Meta`] (JSON): the robot's
//!   description, the run's attributes (world, seed, source, …), the delivery mode, each
//!   stream's identity, and the message schemas. The importer refuses a schema it does not
//!   have, and a robot id two exporters answer for.
//! - `echoloc/<robot id>/@exporter/<session id>`: each exporter's liveliness token. An
//!   importer that finds two when it starts ends with an error (two robots exported under one
//!   id would mix); one that is importing keeps its stream, and refuses and counts an exporter
//!   that claims the id later. That newcomer sees the importer acknowledge another stream
//!   under its robot id, and ends with an error.
//! - `echoloc/<robot id>/@importer/<session id>`: each importer's liveliness token, declared
//!   once its subscribers are. A lossless exporter takes nothing before one is there: another
//!   subscriber of the keys (a viewer, the Python client) must not start the stream without
//!   the importer, whose acknowledgements the exporter waits for.
//! - `echoloc/<robot id>/@ack/<topic>`: the importer's cumulative acknowledgement ([`Ack`]:
//!   the stream's id, the last `seq` it published on B + 1, its session). Lossless, the exporter
//!   follows one importer's acknowledgements (a second one's are refused and counted), and
//!   holds at most [`export::MAX_UNACKNOWLEDGED`] messages unacknowledged, so what is in flight
//!   stays within what a restarted exporter can take again from the topic's history, and it
//!   stops only once B has everything it put. (`@` chunks are verbatim in Zenoh: `echoloc/**`
//!   does not match them.)
//!
//! Delivery: lossless is reliable with `CongestionControl::Block` on every hop and a FIFO
//! handler on B that blocks when full, so a slow consumer on B slows the source on A and
//! nothing is dropped (measured in the probe: the default `Drop` lost 37 % at full rate
//! although "reliable"); live is `Drop` and a ring on B that drops its oldest, each gap
//! counted by `seq` where it lands.
//!
//! [`SourcePublisher`]: echoloc_schemas::source::SourcePublisher
#![warn(missing_docs)]

pub mod export;
pub mod import;
pub mod predictions;
pub mod summary;

use echoloc_schemas::bus::{Delivery, Stream};
use echoloc_schemas::{Message, SensorFrame, Task, Truth};
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Errors of the bridge.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The local bus failed.
    #[error(transparent)]
    Bus(#[from] echoloc_schemas::bus::BusError),
    /// A source's bus half failed (import).
    #[error(transparent)]
    Source(#[from] echoloc_schemas::source::SourceError),
    /// The progress record cannot be used (another instance runs).
    #[error(transparent)]
    Progress(#[from] echoloc_schemas::progress::ProgressError),
    /// The robot description cannot be read.
    #[error(transparent)]
    Robot(#[from] echoloc_schemas::robot::RobotError),
    /// Zenoh failed (opening the session, declaring, putting).
    #[error("zenoh: {what}: {reason}")]
    Zenoh {
        /// What was being done.
        what: String,
        /// Zenoh's error.
        reason: String,
    },
    /// A flag or setting is impossible.
    #[error("invalid {field}: {message}")]
    Setting {
        /// The flag.
        field: &'static str,
        /// What is wrong and what is expected.
        message: String,
    },
    /// What the other side sent cannot be taken.
    #[error("{key}: {message}")]
    Remote {
        /// The key expression it came on.
        key: String,
        /// What is wrong and what was expected.
        message: String,
    },
    /// No exporter answered.
    #[error("{0}")]
    NotFound(String),
}

impl BridgeError {
    fn zenoh(what: impl Into<String>, e: impl std::fmt::Display) -> BridgeError {
        BridgeError::Zenoh {
            what: what.into(),
            reason: e.to_string(),
        }
    }
}

/// The topics a bridge carries: a robot's raw stream, or its predictions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Carried {
    /// `echoloc/sensors`.
    Sensors,
    /// `echoloc/truth`.
    Truth,
    /// `echoloc/prediction/<task>`.
    Prediction(Task),
}

impl Carried {
    /// The topic's name after `echoloc/`, which is also its key's last chunks.
    pub fn name(self) -> &'static str {
        match self {
            Carried::Sensors => "sensors",
            Carried::Truth => "truth",
            Carried::Prediction(Task::Events) => "prediction/events",
            Carried::Prediction(Task::Locations) => "prediction/locations",
            Carried::Prediction(Task::Rooms) => "prediction/rooms",
        }
    }

    /// The local iceoryx2 topic's name.
    pub fn topic(self) -> String {
        match self {
            Carried::Sensors => echoloc_schemas::topic::sensors().name().to_string(),
            Carried::Truth => echoloc_schemas::topic::truth().name().to_string(),
            Carried::Prediction(t) => echoloc_schemas::topic::prediction(t).name().to_string(),
        }
    }
}

/// Checks a robot id ([`echoloc_schemas::robot::check_robot_id`]), as the `robot-id` setting.
pub fn check_robot_id(id: &str) -> Result<(), BridgeError> {
    echoloc_schemas::robot::check_robot_id(id).map_err(|message| BridgeError::Setting {
        field: "robot-id",
        message,
    })
}

/// The data key of `topic` for robot `robot_id`: `echoloc/<robot id>/<topic>`.
pub fn key(robot_id: &str, topic: Carried) -> String {
    format!("echoloc/{robot_id}/{}", topic.name())
}

/// The key of the robot's predictions' [`predictions::PredictionsMeta`] queryable.
pub fn predictions_meta_key(robot_id: &str) -> String {
    format!("echoloc/{robot_id}/@predictions")
}

/// The liveliness token of the predictions' exporter in session `zid` (their own: a robot's
/// raw stream and its predictions are exported from different machines).
pub fn prediction_exporter_token(robot_id: &str, zid: &str) -> String {
    format!("echoloc/{robot_id}/@prediction-exporter/{zid}")
}

/// The key expression of every predictions' exporter's token of `robot_id`.
pub fn prediction_exporter_tokens(robot_id: &str) -> String {
    format!("echoloc/{robot_id}/@prediction-exporter/*")
}

/// The liveliness token of a predictions' importer in session `zid`.
pub fn prediction_importer_token(robot_id: &str, zid: &str) -> String {
    format!("echoloc/{robot_id}/@prediction-importer/{zid}")
}

/// The key expression of every predictions' importer's token of `robot_id`.
pub fn prediction_importer_tokens(robot_id: &str) -> String {
    format!("echoloc/{robot_id}/@prediction-importer/*")
}

/// The key of the robot's [`Meta`] queryable.
pub fn meta_key(robot_id: &str) -> String {
    format!("echoloc/{robot_id}/@meta")
}

/// The liveliness token of the exporter in session `zid`; one robot id has one at a time.
pub fn exporter_token(robot_id: &str, zid: &str) -> String {
    format!("echoloc/{robot_id}/@exporter/{zid}")
}

/// The key expression of every exporter's token of `robot_id`.
pub fn exporter_tokens(robot_id: &str) -> String {
    format!("echoloc/{robot_id}/@exporter/*")
}

/// The liveliness token of the importer in session `zid`, declared once its subscribers are.
pub fn importer_token(robot_id: &str, zid: &str) -> String {
    format!("echoloc/{robot_id}/@importer/{zid}")
}

/// The key expression of every importer's token of `robot_id`.
pub fn importer_tokens(robot_id: &str) -> String {
    format!("echoloc/{robot_id}/@importer/*")
}

/// The sessions whose liveliness tokens match a key expression, kept up to date by Zenoh's
/// threads: who exports or imports a robot id now.
pub struct Tokens {
    sessions: std::sync::Arc<std::sync::Mutex<std::collections::BTreeSet<String>>>,
    joins: std::sync::Arc<std::sync::atomic::AtomicU64>,
    _watch: zenoh::pubsub::Subscriber<()>,
}

impl Tokens {
    /// Watches the tokens of `expr` (those declared before included); `own`, this session's id,
    /// is left out. `what` names them in the log (`importer`), where each one's coming and
    /// going is told.
    pub fn watch(
        session: &zenoh::Session,
        expr: &str,
        own: &str,
        what: &'static str,
    ) -> Result<Tokens, BridgeError> {
        use std::sync::atomic::Ordering;
        use zenoh::Wait;
        let sessions = std::sync::Arc::new(std::sync::Mutex::new(std::collections::BTreeSet::<
            String,
        >::new()));
        let joins = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let own = own.to_string();
        let watch = {
            let sessions = sessions.clone();
            let joins = joins.clone();
            session
                .liveliness()
                .declare_subscriber(expr)
                .history(true)
                .callback(move |sample| {
                    let k = sample.key_expr().as_str();
                    let zid = k.rsplit('/').next().unwrap_or(k).to_string();
                    if zid == own {
                        return;
                    }
                    let mut set = sessions.lock().unwrap_or_else(|e| e.into_inner());
                    match sample.kind() {
                        zenoh::sample::SampleKind::Put => {
                            tracing::info!(session = zid, "an {what} joined");
                            if set.insert(zid) {
                                joins.fetch_add(1, Ordering::AcqRel);
                            }
                        }
                        zenoh::sample::SampleKind::Delete => {
                            tracing::info!(session = zid, "an {what} left (or its link dropped)");
                            set.remove(&zid);
                        }
                    }
                })
                .wait()
                .map_err(|e| BridgeError::zenoh(format!("watching the liveliness of {expr}"), e))?
        };
        Ok(Tokens {
            sessions,
            joins,
            _watch: watch,
        })
    }

    /// How many sessions are there now.
    pub fn len(&self) -> usize {
        self.sessions
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .len()
    }

    /// Whether none is.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The sessions there now.
    pub fn now(&self) -> Vec<String> {
        let set = self.sessions.lock().unwrap_or_else(|e| e.into_inner());
        set.iter().cloned().collect()
    }

    /// How many sessions ever appeared (a session that comes back counts again).
    pub fn joins(&self) -> std::sync::Arc<std::sync::atomic::AtomicU64> {
        self.joins.clone()
    }
}

/// The key of the importer's acknowledgements of `topic`.
pub fn ack_key(robot_id: &str, topic: Carried) -> String {
    format!("echoloc/{robot_id}/@ack/{}", topic.name())
}

/// An importer's acknowledgement: every message of `stream` before `next` is published on its
/// side. 16 bytes (both little endian), then the importer's session id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ack {
    /// The stream acknowledged.
    pub stream: u64,
    /// `seq` + 1 of the last message published.
    pub next: u64,
    /// The importer's Zenoh session.
    pub importer: String,
}

impl Ack {
    /// Its payload.
    pub fn encode(&self) -> Vec<u8> {
        let mut bytes = self.stream.to_le_bytes().to_vec();
        bytes.extend_from_slice(&self.next.to_le_bytes());
        bytes.extend_from_slice(self.importer.as_bytes());
        bytes
    }

    /// The acknowledgement of `bytes`; `None` for what is not one.
    pub fn decode(bytes: &[u8]) -> Option<Ack> {
        if bytes.len() <= 16 {
            return None;
        }
        Some(Ack {
            stream: u64::from_le_bytes(bytes[..8].try_into().ok()?),
            next: u64::from_le_bytes(bytes[8..16].try_into().ok()?),
            importer: std::str::from_utf8(&bytes[16..]).ok()?.to_string(),
        })
    }
}

/// Version of [`Meta`]'s layout; an importer refuses another.
pub const META_VERSION: u32 = 3;

/// A message type as both sides must have it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Schema {
    /// ROS 2 type name (`echoloc_msgs/msg/SensorFrame`).
    pub name: String,
    /// Bytes of the struct (the CDR payload is 4 more).
    pub size: usize,
    /// FNV-1a of its `.msg` definition: another field list is another schema.
    pub definition_hash: u64,
}

impl Schema {
    /// This build's schema of `T`.
    pub fn of<T: Message>() -> Schema {
        Schema {
            name: T::SCHEMA_NAME.to_string(),
            size: std::mem::size_of::<T>(),
            definition_hash: echoloc_schemas::shm::fnv1a(T::DEFINITION.as_bytes()),
        }
    }
}

/// What an exporter tells an importer about the robot it exports (`@meta`, JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Meta {
    /// [`META_VERSION`].
    pub version: u32,
    /// The robot id of the keys.
    pub robot_id: String,
    /// The robot's description ([`echoloc_schemas::Robot::to_json`]).
    pub robot: String,
    /// The delivery mode of the source on A, which B's topics take.
    pub delivery: Delivery,
    /// The run's attributes on A's `echoloc/sensors` (source, world, seed, …), without `robot`
    /// (B names its own copy of the description) and `delivery` (above).
    pub run_info: Vec<(String, String)>,
    /// The frames' stream.
    pub sensors: Stream,
    /// The truth's stream, if A exports truth.
    pub truth: Option<Stream>,
    /// The schema of each topic: `[sensors, truth]`.
    pub schemas: Vec<Schema>,
    /// The Zenoh sessions importing the robot when the exporter answered (their liveliness
    /// tokens): a lossless stream has one importer, and the exporter is the one every
    /// importer reaches (peers need not reach each other).
    pub importers: Vec<String>,
    /// The exporter's Zenoh session: an importer takes any other exporter's token of the
    /// robot id for a claim on its stream.
    pub exporter: String,
}

impl Meta {
    /// The schemas this build has, in [`Meta::schemas`]' order.
    pub fn our_schemas() -> Vec<Schema> {
        vec![Schema::of::<SensorFrame>(), Schema::of::<Truth>()]
    }

    /// Parses and checks an exporter's answer: its version, its robot id, its schemas against
    /// ours, its robot description.
    pub fn parse(key: &str, bytes: &[u8], robot_id: &str) -> Result<Meta, BridgeError> {
        let bad = |message: String| BridgeError::Remote {
            key: key.to_string(),
            message,
        };
        let meta: Meta = serde_json::from_slice(bytes).map_err(|e| {
            bad(format!(
                "not an echoloc bridge's description ({e}); expected the JSON of meta version \
                 {META_VERSION}"
            ))
        })?;
        if meta.version != META_VERSION {
            return Err(bad(format!(
                "meta version {}: this bridge reads version {META_VERSION} (update both sides \
                 to one echoloc)",
                meta.version
            )));
        }
        if meta.robot_id != robot_id {
            return Err(bad(format!(
                "answers for robot id '{}', not '{robot_id}'",
                meta.robot_id
            )));
        }
        let ours = Meta::our_schemas();
        if meta.schemas != ours {
            return Err(bad(format!(
                "its message schemas {:?} are not this build's {:?} (update both sides to one \
                 echoloc)",
                meta.schemas, ours
            )));
        }
        echoloc_schemas::Robot::from_json(&meta.robot, key)?;
        Ok(meta)
    }
}

/// A message's Zenoh payload: its CDR bytes (as a recording holds them).
pub fn payload<T: Message>(msg: &T) -> Vec<u8> {
    echoloc_schemas::recording::encode(msg)
}

/// The attachment of a stream's messages: its id, little endian.
pub fn attachment(stream_id: u64) -> [u8; 8] {
    stream_id.to_le_bytes()
}

/// Decodes a message and its attachment; `Err` names what is wrong.
pub fn decode<T: Message>(payload: &[u8], attachment: Option<&[u8]>) -> Result<(T, u64), String> {
    let msg = echoloc_schemas::recording::decode::<T>(payload)?;
    let stream = match attachment {
        Some(a) if a.len() == 8 => u64::from_le_bytes(a.try_into().expect("8 bytes")),
        Some(a) => {
            return Err(format!(
                "attachment of {} bytes, expected the stream id's 8",
                a.len()
            ))
        }
        None => return Err("no attachment, expected the stream id".into()),
    };
    Ok((msg, stream))
}

/// How a bridge reaches the others: where it listens, whom it connects to, and how its peers
/// prove who they are.
///
/// Nothing is reached that was not named: no listener unless `listen` names one, no multicast
/// scouting unless asked for, and no gossip (peers telling each other of more peers to connect
/// to). Beyond this machine, peers authenticate with Zenoh's own user/password authentication
/// (an HMAC of the password over a fresh nonce, never the password itself): a side that
/// listens beyond loopback needs the users it accepts ([`Auth::users_file`]), a side that
/// connects beyond loopback needs its own credentials ([`Auth::credentials`]). [`Link::check`]
/// refuses a link that would go beyond the machine without them.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Link {
    /// Endpoints to listen on (`tcp/127.0.0.1:7447`; port 0 takes a free one); none: no
    /// listener.
    pub listen: Vec<String>,
    /// Endpoints to connect to (a peer's, or a router's).
    pub connect: Vec<String>,
    /// A `zenohd` router to go through (client mode); `None`: peer to peer.
    pub router: Option<String>,
    /// Multicast scouting (finding peers on the LAN without endpoints); off unless asked for.
    pub multicast: bool,
    /// How peers prove who they are.
    pub auth: Auth,
}

/// Zenoh's user/password authentication of a link.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Auth {
    /// This side's user name and password, proven to every peer or router it connects to.
    pub credentials: Option<Credentials>,
    /// A file of `user:password` lines: the peers allowed to connect to this side (Zenoh's
    /// `dictionary_file`). With it, a peer that does not prove one of them is refused.
    pub users_file: Option<std::path::PathBuf>,
}

/// A user name and its password.
#[derive(Clone, PartialEq, Eq)]
pub struct Credentials {
    /// The user name.
    pub user: String,
    /// The password.
    pub password: String,
}

/// The auth file's fields (`--auth`).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct AuthFile {
    user: Option<String>,
    password_file: Option<std::path::PathBuf>,
    users_file: Option<std::path::PathBuf>,
}

impl Auth {
    /// Reads an auth file: `user` and `password-file` (this side's credentials), `users-file`
    /// (the peers it accepts), paths relative to the file; every field is optional, and an
    /// empty file authenticates nothing (a link on loopback).
    pub fn load(path: &std::path::Path) -> Result<Auth, BridgeError> {
        let bad = |message: String| BridgeError::Setting {
            field: "auth",
            message: format!("{}: {message}", path.display()),
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let file: AuthFile = toml::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let dir = path.parent().unwrap_or(std::path::Path::new("."));
        let credentials = match (file.user, file.password_file) {
            (Some(user), Some(pw)) => Some(Credentials::load(&user, &dir.join(pw))?),
            (None, None) => None,
            _ => {
                return Err(bad(
                    "user and password-file go together: this side's name and its password".into(),
                ))
            }
        };
        let auth = Auth {
            credentials,
            users_file: file.users_file.map(|f| dir.join(f)),
        };
        if let Some(f) = &auth.users_file {
            check_users_file(f)?;
        }
        Ok(auth)
    }
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Credentials({}, ***)", self.user)
    }
}

impl Credentials {
    /// `user` with the password on the first line of `password_file` (kept off the command
    /// line, where every user of the machine sees it).
    pub fn load(user: &str, password_file: &std::path::Path) -> Result<Credentials, BridgeError> {
        let bad = |message: String| BridgeError::Setting {
            field: "password-file",
            message: format!("{}: {message}", password_file.display()),
        };
        let text = std::fs::read_to_string(password_file).map_err(|e| bad(e.to_string()))?;
        let password = text.lines().next().unwrap_or("").trim().to_string();
        if password.is_empty() {
            return Err(bad("empty: expected the password on its first line".into()));
        }
        if user.is_empty() || user.contains(':') || user.chars().any(char::is_whitespace) {
            return Err(BridgeError::Setting {
                field: "user",
                message: format!(
                    "'{user}': expected a user name without spaces or ':' (the users file's \
                     separator)"
                ),
            });
        }
        Ok(Credentials {
            user: user.to_string(),
            password,
        })
    }
}

/// Checks a users file as Zenoh reads it: one `user:password` per line, neither empty; the
/// number of users.
fn check_users_file(path: &std::path::Path) -> Result<usize, BridgeError> {
    let bad = |message: String| BridgeError::Setting {
        field: "users-file",
        message: format!("{}: {message}", path.display()),
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let mut users = 0;
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match line.split_once(':') {
            Some((u, p)) if !u.trim().is_empty() && !p.trim().is_empty() => users += 1,
            _ => {
                return Err(bad(format!(
                    "line {}: expected user:password, both non-empty",
                    i + 1
                )))
            }
        }
    }
    if users == 0 {
        return Err(bad(
            "no users: expected a user:password line per peer".into()
        ));
    }
    Ok(users)
}

/// The host of a TCP endpoint (`tcp/host:port`, an IPv6 host in brackets), and whether it is
/// this machine's loopback; an error names an endpoint that is not one.
pub fn endpoint_host(endpoint: &str) -> Result<(String, bool), String> {
    let address = endpoint.strip_prefix("tcp/").ok_or_else(|| {
        format!("'{endpoint}': expected tcp/<host>:<port> (the bridge speaks TCP)")
    })?;
    let address = address.split(['#', '?']).next().unwrap_or(address);
    let (host, port) = address
        .rsplit_once(':')
        .ok_or_else(|| format!("'{endpoint}': expected tcp/<host>:<port>"))?;
    port.parse::<u16>()
        .map_err(|_| format!("'{endpoint}': port '{port}' is not a number in 0..=65535"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() {
        return Err(format!("'{endpoint}': no host"));
    }
    let loopback = host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback());
    Ok((host.to_string(), loopback))
}

impl Link {
    /// Refuses a link that reaches nothing, an endpoint that is not TCP, and any way beyond
    /// this machine without authentication.
    pub fn check(&self) -> Result<(), BridgeError> {
        let setting =
            |field: &'static str, message: String| BridgeError::Setting { field, message };
        if self.listen.is_empty()
            && self.connect.is_empty()
            && self.router.is_none()
            && !self.multicast
        {
            return Err(setting(
                "listen",
                "the bridge would reach nothing: give --listen tcp/127.0.0.1:<port> (the side \
                 the other connects to), --connect tcp/<host>:<port>, or --router"
                    .into(),
            ));
        }
        let beyond = |field: &'static str, eps: &[String]| -> Result<Vec<String>, BridgeError> {
            let mut out = Vec::new();
            for e in eps {
                let (_, loopback) = endpoint_host(e).map_err(|m| setting(field, m))?;
                if !loopback {
                    out.push(e.clone());
                }
            }
            Ok(out)
        };
        let listen_beyond = beyond("listen", &self.listen)?;
        let mut connect_beyond = beyond("connect", &self.connect)?;
        connect_beyond.extend(beyond("router", self.router.as_slice())?);
        if let Some(f) = &self.auth.users_file {
            check_users_file(f)?;
        }
        if !listen_beyond.is_empty() && self.auth.users_file.is_none() {
            return Err(setting(
                "listen",
                format!(
                    "{} reaches beyond this machine, where anyone could connect and export or \
                     import a robot: give --auth FILE with a users-file (user:password lines, \
                     the peers allowed to connect; deploy/zenoh-auth makes one), or listen on \
                     loopback (tcp/127.0.0.1:<port>)",
                    listen_beyond.join(", ")
                ),
            ));
        }
        if !connect_beyond.is_empty() && self.auth.credentials.is_none() {
            return Err(setting(
                "connect",
                format!(
                    "{} is beyond this machine, whose bridge accepts only authenticated peers: \
                     give --auth FILE with this side's user and password-file (deploy/zenoh-auth \
                     makes one)",
                    connect_beyond.join(", ")
                ),
            ));
        }
        if self.multicast && (self.auth.users_file.is_none() || self.auth.credentials.is_none()) {
            return Err(setting(
                "multicast",
                "multicast scouting finds and connects to peers beyond this machine both ways: \
                 give --auth FILE with a users-file, a user and a password-file"
                    .into(),
            ));
        }
        Ok(())
    }

    /// The Zenoh configuration, with access control `acl` (see [`access_control`]).
    pub fn config(&self, acl: serde_json::Value) -> Result<zenoh::Config, BridgeError> {
        self.check()?;
        let mut c = zenoh::Config::default();
        let set = |c: &mut zenoh::Config, key: &str, value: String| {
            c.insert_json5(key, &value)
                .map_err(|e| BridgeError::zenoh(format!("config {key}"), e))
        };
        let mut connect = self.connect.clone();
        match &self.router {
            Some(router) => {
                set(&mut c, "mode", json(&"client"))?;
                connect.push(router.clone());
            }
            None => set(&mut c, "mode", json(&"peer"))?,
        }
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast.to_string(),
        )?;
        // Peers learn of other peers only from the multicast scouting asked for.
        set(
            &mut c,
            "scouting/gossip/enabled",
            self.multicast.to_string(),
        )?;
        // An empty list: no listener (Zenoh's default listens on every interface).
        set(&mut c, "listen/endpoints", json(&self.listen))?;
        set(&mut c, "connect/endpoints", json(&connect))?;
        if let Some(cr) = &self.auth.credentials {
            set(&mut c, "transport/auth/usrpwd/user", json(&cr.user))?;
            set(&mut c, "transport/auth/usrpwd/password", json(&cr.password))?;
        }
        if let Some(f) = &self.auth.users_file {
            let path = f.to_string_lossy().into_owned();
            set(&mut c, "transport/auth/usrpwd/dictionary_file", json(&path))?;
        }
        set(&mut c, "access_control", acl.to_string())?;
        Ok(c)
    }

    /// Opens a session with access control `acl`, and logs where it listens.
    pub fn open(&self, acl: serde_json::Value) -> Result<zenoh::Session, BridgeError> {
        use zenoh::Wait;
        let session = zenoh::open(self.config(acl)?)
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("opening a session ({self:?})"), e))?;
        if !self.listen.is_empty() {
            let at: Vec<String> = session
                .info()
                .locators()
                .wait()
                .iter()
                .map(|l| l.to_string())
                .collect();
            // Zenoh names a listener on every interface by this machine's other addresses,
            // and a machine may have none: then the endpoints as given.
            let at = if at.is_empty() {
                self.listen.clone()
            } else {
                at
            };
            tracing::info!("listening on {}", at.join(" "));
        }
        Ok(session)
    }
}

/// How long an import asks again before it takes a lone exporter, when it was given several
/// endpoints: a second exporter whose declarations come a moment after the first's is still
/// met at the start (and both refused together), not taken for a newcomer to the stream.
const SETTLE: Duration = Duration::from_millis(500);

impl Link {
    /// Waits, at most until `deadline`, for a peer on each endpoint this side connects to
    /// (peers on its listener count too), so that an import meets every exporter it was told
    /// of before it takes one. Returns whether a lone answer must be asked again ([`SETTLE`]):
    /// with two endpoints or more, one exporter's answer may come before another's.
    pub fn wait_for_peers(&self, session: &zenoh::Session, deadline: std::time::Instant) -> bool {
        use zenoh::Wait;
        if self.router.is_some() || self.connect.is_empty() {
            return false;
        }
        let mut endpoints = self.connect.clone();
        endpoints.sort();
        endpoints.dedup();
        while std::time::Instant::now() < deadline && !echoloc_schemas::bus::terminating() {
            if session.info().peers_zid().wait().count() >= endpoints.len() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        endpoints.len() > 1
    }
}

/// The distinct answers (by `same`) to `key`, asked twice a second until somebody answers or
/// `deadline` passes (then none); with `settle`, a lone answer is asked for once more
/// ([`SETTLE`]) and the two rounds' answers taken together. `None` at SIGINT/SIGTERM.
pub fn answers<M>(
    session: &zenoh::Session,
    key: &str,
    deadline: std::time::Instant,
    settle: bool,
    parse: impl Fn(&[u8]) -> Result<M, BridgeError>,
    same: impl Fn(&M, &M) -> bool,
) -> Result<Option<Vec<M>>, BridgeError> {
    use zenoh::Wait;
    let mut found: Vec<M> = Vec::new();
    let mut settled = !settle;
    loop {
        let asked = std::time::Instant::now();
        let replies = session
            .get(key)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("asking {key}"), e))?;
        while let Ok(reply) = replies.recv() {
            match reply.result() {
                Ok(sample) => {
                    let m = parse(&sample.payload().to_bytes())?;
                    if !found.iter().any(|f| same(f, &m)) {
                        found.push(m);
                    }
                }
                Err(e) => tracing::warn!("{key}: an error reply: {:?}", e.payload().to_bytes()),
            }
        }
        match found.len() {
            0 if std::time::Instant::now() >= deadline => return Ok(Some(found)),
            0 => {}
            1 if !settled => settled = true,
            _ => return Ok(Some(found)),
        }
        if echoloc_schemas::bus::terminating() {
            return Ok(None);
        }
        // A query nobody can answer ends at once: ask again at most twice a second, not in a
        // loop that takes a core.
        let pause = if found.is_empty() {
            Duration::from_millis(500)
        } else {
            SETTLE
        };
        if let Some(rest) = pause.checked_sub(asked.elapsed()) {
            std::thread::sleep(rest);
        }
    }
}

/// A value as JSON, for Zenoh's configuration.
fn json<T: Serialize + ?Sized>(v: &T) -> String {
    serde_json::to_string(v).expect("a plain value serialises")
}

/// Which end of a robot's stream a session is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// `zenoh-bridge export`: the robot's machine.
    Export,
    /// `zenoh-bridge import`: the inference's machine.
    Import,
}

/// Zenoh's access control for a bridge of robot `robot_id`: what its peers may send it, each
/// kind of message on the keys that kind belongs on, and nothing else (anything may go out).
/// Peers are every remote session; a peer that did not authenticate never gets a session.
/// An exporter takes from its peers only what an importer or a viewer sends (subscriptions
/// of the data, questions to `@meta`, acknowledgements, an importer's token), so no peer can
/// put frames under its robot id, answer as its exporter or claim to be one; an importer
/// takes only what an exporter sends (the data, `@meta`'s answers, an exporter's token).
pub fn access_control(robot_id: &str, side: Side) -> serde_json::Value {
    let k = |rest: &str| format!("echoloc/{robot_id}/{rest}");
    let rule = |id: &str, messages: &[&str], keys: Vec<String>| {
        serde_json::json!({
            "id": id, "messages": messages, "flows": ["ingress"],
            "permission": "allow", "key_exprs": keys,
        })
    };
    // The raw stream's keys and the predictions' (each with control keys of their own).
    let data = vec![
        k("sensors"),
        k("truth"),
        k("*"),
        k("prediction/*"),
        k("accuracy/*"),
        // Everything at once (`**` matches no `@` control key).
        k("**"),
    ];
    // The figures of now, which a dashboard asks for (summary).
    let figures = vec![k("accuracy/*"), k("health")];
    let metas = vec![k("@meta"), k("@predictions")];
    let acks = vec![k("@ack/**")];
    let exporters = vec![k("@exporter/*"), k("@prediction-exporter/*")];
    let importers = vec![k("@importer/*"), k("@prediction-importer/*")];
    let tokens: Vec<String> = exporters.iter().chain(&importers).cloned().collect();
    // `**` matches no `@` chunk: the control keys are named.
    let everything: Vec<String> = std::iter::once("**".to_string())
        .chain(metas.clone())
        .chain(acks.clone())
        .chain(tokens.clone())
        .collect();
    let mut rules = vec![serde_json::json!({
        "id": "out",
        "messages": ["put", "delete", "declare_subscriber", "query", "reply",
            "declare_queryable", "liveliness_token", "liveliness_query",
            "declare_liveliness_subscriber"],
        "flows": ["egress"], "permission": "allow",
        "key_exprs": everything,
    })];
    rules.push(rule(
        "watch-tokens",
        &["declare_liveliness_subscriber", "liveliness_query"],
        tokens.clone(),
    ));
    match side {
        Side::Export => {
            rules.push(rule("subscribe-data", &["declare_subscriber"], data));
            rules.push(rule("ask-meta", &["query"], metas));
            rules.push(rule("ask-figures", &["query"], figures));
            rules.push(rule("acknowledge", &["put"], acks));
            rules.push(rule("importer-token", &["liveliness_token"], importers));
        }
        Side::Import => {
            let carried = vec![k("sensors"), k("truth"), k("prediction/*")];
            rules.push(rule("data", &["put"], carried));
            rules.push(rule("meta", &["declare_queryable", "reply"], metas));
            rules.push(rule("acknowledgements", &["declare_subscriber"], acks));
            rules.push(rule("exporter-token", &["liveliness_token"], exporters));
        }
    }
    let ids: Vec<serde_json::Value> = rules.iter().map(|r| r["id"].clone()).collect();
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": "every-peer"}],
        "policies": [{"rules": ids, "subjects": ["every-peer"]}],
    })
}

/// Settings both directions share.
#[derive(Debug, Clone)]
pub struct Common {
    /// The robot id of the keys.
    pub robot_id: String,
    /// iceoryx2 prefix of the local run.
    pub iox_prefix: Option<String>,
    /// How to reach the other side.
    pub link: Link,
    /// How long to wait for the local topic (export) or the exporter (import), and,
    /// lossless, for the other side's subscribers.
    pub connect_timeout: Duration,
    /// Lossless: how long a send may wait for a full consumer before failing.
    pub stall_timeout: Duration,
}

/// Gap counts of one carried topic, as the bridge saw them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Carriage {
    /// Messages carried.
    pub messages: u64,
    /// Sequence gaps and the messages they miss (counted where they land).
    pub gaps: u64,
    /// Messages missing in those gaps.
    pub missing: u64,
    /// Messages refused: another stream's, or undecodable.
    pub refused: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_carry_the_robot_id_and_control_keys_are_verbatim_chunks() {
        assert_eq!(key("epuck-1", Carried::Sensors), "echoloc/epuck-1/sensors");
        assert_eq!(key("epuck-1", Carried::Truth), "echoloc/epuck-1/truth");
        assert_eq!(meta_key("epuck-1"), "echoloc/epuck-1/@meta");
        assert_eq!(
            ack_key("epuck-2", Carried::Sensors),
            "echoloc/epuck-2/@ack/sensors"
        );
        for k in [
            key("a", Carried::Sensors),
            meta_key("a"),
            ack_key("a", Carried::Truth),
        ] {
            zenoh::key_expr::KeyExpr::try_from(k.clone()).unwrap_or_else(|e| panic!("{k}: {e}"));
        }
    }

    #[test]
    fn robot_ids_that_are_not_one_plain_key_chunk_are_refused() {
        for ok in ["epuck-1", "r2", "a"] {
            check_robot_id(ok).unwrap();
        }
        for bad in [
            "",
            "Epuck",
            "epuck/1",
            "*",
            "@x",
            "a b",
            "e$",
            &"x".repeat(65),
            "-help",
        ] {
            let e = check_robot_id(bad).unwrap_err().to_string();
            assert!(
                e.contains("robot-id") && e.contains("lowercase"),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn a_message_crosses_as_its_recorded_bytes_with_its_stream() {
        let f = SensorFrame::new(7, 70, &[0.5; 8], &[1.0, -1.0]);
        let bytes = payload(&f);
        assert_eq!(bytes, echoloc_schemas::recording::encode(&f));
        assert_eq!(&bytes[..4], &[0, 1, 0, 0]);
        let (back, stream) = decode::<SensorFrame>(&bytes, Some(&attachment(42))).unwrap();
        assert_eq!((back, stream), (f, 42));
        let e = decode::<SensorFrame>(&bytes, None).unwrap_err();
        assert!(e.contains("no attachment"), "{e}");
        let e = decode::<SensorFrame>(&bytes, Some(&[1, 2])).unwrap_err();
        assert!(e.contains("2 bytes"), "{e}");
        assert!(decode::<SensorFrame>(&bytes[..20], Some(&attachment(1))).is_err());
        // A truth is not a frame.
        let t = payload(&Truth::default());
        assert!(decode::<SensorFrame>(&t, Some(&attachment(1))).is_err());
    }

    fn meta() -> Meta {
        Meta {
            version: META_VERSION,
            robot_id: "epuck-1".into(),
            robot: echoloc_schemas::Robot::epuck(0.15).unwrap().to_json(),
            delivery: Delivery::Lossless,
            run_info: vec![("world".into(), "p2".into())],
            sensors: Stream {
                id: 5,
                first_seq: 0,
            },
            truth: Some(Stream {
                id: 5,
                first_seq: 0,
            }),
            schemas: Meta::our_schemas(),
            importers: vec![],
            exporter: "e1".into(),
        }
    }

    #[test]
    fn an_acknowledgement_carries_its_stream_and_importer() {
        let a = Ack {
            stream: 7,
            next: 42,
            importer: "1f2e".into(),
        };
        assert_eq!(Ack::decode(&a.encode()), Some(a));
        assert_eq!(Ack::decode(&[0; 16]), None, "no importer");
        assert_eq!(Ack::decode(&[0; 5]), None);
        let mut bad = vec![0; 16];
        bad.push(0xff);
        assert_eq!(Ack::decode(&bad), None, "an importer that is not text");
    }

    #[test]
    fn a_description_is_taken_only_with_our_version_robot_id_and_schemas() {
        let m = meta();
        let bytes = serde_json::to_vec(&m).unwrap();
        assert_eq!(Meta::parse("k", &bytes, "epuck-1").unwrap(), m);
        let refused = |m: &Meta, id: &str| {
            Meta::parse("k", &serde_json::to_vec(m).unwrap(), id)
                .unwrap_err()
                .to_string()
        };
        let e = refused(&m, "epuck-2");
        assert!(e.contains("'epuck-1', not 'epuck-2'"), "{e}");
        let mut other = m.clone();
        other.version = META_VERSION + 1;
        let e = refused(&other, "epuck-1");
        assert!(
            e.contains(&format!("meta version {}", META_VERSION + 1)),
            "{e}"
        );
        let mut other = m.clone();
        other.schemas[0].size += 4;
        let e = refused(&other, "epuck-1");
        assert!(e.contains("schemas") && e.contains("SensorFrame"), "{e}");
        let mut other = m.clone();
        other.schemas[1].definition_hash ^= 1;
        assert!(refused(&other, "epuck-1").contains("schemas"));
        let mut other = m.clone();
        other.robot = "{\"name\": \"x\"}".into();
        assert!(refused(&other, "epuck-1").contains("k"));
        let e = Meta::parse("k", b"hello", "epuck-1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not an echoloc bridge"), "{e}");
    }

    fn acl() -> serde_json::Value {
        access_control("epuck-1", Side::Export)
    }

    #[test]
    fn the_link_is_peer_to_peer_unless_a_router_is_named_and_reaches_only_what_it_names() {
        let peer = Link {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            ..Link::default()
        }
        .config(acl())
        .unwrap();
        assert_eq!(peer.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(
            peer.get_json("listen/endpoints").unwrap(),
            r#"["tcp/127.0.0.1:7447"]"#
        );
        assert_eq!(
            peer.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        assert_eq!(peer.get_json("scouting/gossip/enabled").unwrap(), "false");
        // No --listen: no listener at all, not Zenoh's default on every interface.
        let importer = Link {
            connect: vec!["tcp/127.0.0.1:7447".into()],
            ..Link::default()
        }
        .config(acl())
        .unwrap();
        assert_eq!(importer.get_json("listen/endpoints").unwrap(), "[]");
        let client = Link {
            router: Some("tcp/10.0.0.1:7447".into()),
            auth: Auth {
                credentials: Some(Credentials {
                    user: "b".into(),
                    password: "secret".into(),
                }),
                users_file: None,
            },
            ..Link::default()
        }
        .config(acl())
        .unwrap();
        assert_eq!(client.get_json("mode").unwrap(), "\"client\"");
        assert!(client
            .get_json("connect/endpoints")
            .unwrap()
            .contains("10.0.0.1:7447"));
        assert_eq!(
            client.get_json("transport/auth/usrpwd/user").unwrap(),
            "\"b\""
        );
    }

    fn refused(link: Link) -> String {
        link.check().unwrap_err().to_string()
    }

    #[test]
    fn a_link_beyond_this_machine_without_authentication_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let users = dir.path().join("users");
        std::fs::write(&users, "robot-b:pw1\ninference:pw2\n").unwrap();
        let creds = Credentials {
            user: "inference".into(),
            password: "pw2".into(),
        };
        let e = refused(Link::default());
        assert!(e.contains("reach nothing"), "{e}");
        for ep in ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.20:7447"] {
            let e = refused(Link {
                listen: vec![ep.into()],
                ..Link::default()
            });
            assert!(
                e.contains(ep) && e.contains("--auth") && e.contains("users-file"),
                "{e}"
            );
            Link {
                listen: vec![ep.into()],
                auth: Auth {
                    users_file: Some(users.clone()),
                    credentials: None,
                },
                ..Link::default()
            }
            .check()
            .unwrap();
            let e = refused(Link {
                connect: vec![ep.into()],
                ..Link::default()
            });
            assert!(e.contains("--auth") && e.contains("password-file"), "{e}");
        }
        for ep in [
            "tcp/127.0.0.1:0",
            "tcp/[::1]:7447",
            "tcp/localhost:7447",
            "tcp/127.0.0.2:1",
        ] {
            Link {
                listen: vec![ep.into()],
                connect: vec![ep.into()],
                ..Link::default()
            }
            .check()
            .unwrap_or_else(|e| panic!("{ep}: {e}"));
        }
        let e = refused(Link {
            router: Some("tcp/10.0.0.1:7447".into()),
            ..Link::default()
        });
        assert!(e.contains("10.0.0.1"), "{e}");
        let e = refused(Link {
            multicast: true,
            auth: Auth {
                credentials: Some(creds.clone()),
                users_file: None,
            },
            ..Link::default()
        });
        assert!(e.contains("multicast"), "{e}");
        for bad in [
            "nonsense",
            "udp/127.0.0.1:1",
            "tcp/127.0.0.1",
            "tcp/:7447",
            "tcp/h:99999",
        ] {
            let e = refused(Link {
                connect: vec![bad.into()],
                ..Link::default()
            });
            assert!(e.contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn bad_credentials_and_users_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let file = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let pw = file("pw", "s3cret\n");
        let c = Credentials::load("inference", &pw).unwrap();
        assert_eq!(c.password, "s3cret");
        assert!(
            !format!("{c:?}").contains("s3cret"),
            "the password is never printed"
        );
        let e = Credentials::load("inference", &file("empty", "\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty") && e.contains("password-file"), "{e}");
        let e = Credentials::load("a:b", &pw).unwrap_err().to_string();
        assert!(e.contains("'a:b'"), "{e}");
        let e = Credentials::load("x", &dir.path().join("missing"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing"), "{e}");
        for (name, text, expected) in [
            ("u1", "nopassword\n", "line 1"),
            ("u2", "a:b\n:c\n", "line 2"),
            ("u3", "\n\n", "no users"),
        ] {
            let e = Link {
                listen: vec!["tcp/0.0.0.0:1".into()],
                auth: Auth {
                    users_file: Some(file(name, text)),
                    credentials: None,
                },
                ..Link::default()
            }
            .check()
            .unwrap_err()
            .to_string();
            assert!(e.contains(name) && e.contains(expected), "{e}");
        }
    }

    #[test]
    fn an_auth_file_names_its_files_relative_to_itself_and_its_mistakes() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        write("users", "inference:pw\n");
        write("pw", "pw\n");
        let both = write(
            "both.toml",
            "user = \"inference\"\npassword-file = \"pw\"\nusers-file = \"users\"\n",
        );
        let a = Auth::load(&both).unwrap();
        assert_eq!(a.credentials.unwrap().password, "pw");
        assert_eq!(a.users_file.unwrap(), dir.path().join("users"));
        assert_eq!(
            Auth::load(&write("none.toml", "# loopback\n")).unwrap(),
            Auth::default()
        );
        for (name, text, expected) in [
            ("half.toml", "user = \"x\"\n", "go together"),
            ("typo.toml", "usr = \"x\"\n", "usr"),
            ("nousers.toml", "users-file = \"absent\"\n", "absent"),
        ] {
            let e = Auth::load(&write(name, text)).unwrap_err().to_string();
            assert!(e.contains(expected), "{name}: {e}");
        }
        let e = Auth::load(&dir.path().join("missing.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.toml") && e.contains("auth"), "{e}");
    }

    #[test]
    fn each_side_takes_from_its_peers_only_what_the_other_side_sends() {
        let rules = |side| access_control("r", side)["rules"].clone();
        let allowed = |side, message: &str, key: &str| {
            rules(side).as_array().unwrap().iter().any(|r| {
                r["flows"] == serde_json::json!(["ingress"])
                    && r["messages"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .any(|m| m == message)
                    && r["key_exprs"].as_array().unwrap().iter().any(|k| {
                        let k = zenoh::key_expr::KeyExpr::try_from(k.as_str().unwrap().to_string())
                            .unwrap();
                        k.includes(&zenoh::key_expr::KeyExpr::try_from(key.to_string()).unwrap())
                    })
            })
        };
        // The exporter: nobody puts frames or answers for the robot but itself.
        assert!(!allowed(Side::Export, "put", "echoloc/r/sensors"));
        assert!(!allowed(
            Side::Export,
            "liveliness_token",
            "echoloc/r/@exporter/x"
        ));
        assert!(!allowed(
            Side::Export,
            "declare_queryable",
            "echoloc/r/@meta"
        ));
        assert!(allowed(Side::Export, "put", "echoloc/r/@ack/sensors"));
        assert!(allowed(
            Side::Export,
            "declare_subscriber",
            "echoloc/r/sensors"
        ));
        assert!(allowed(Side::Export, "query", "echoloc/r/@meta"));
        // Another robot's keys are no business of this bridge.
        assert!(!allowed(
            Side::Export,
            "declare_subscriber",
            "echoloc/q/sensors"
        ));
        // The importer: nobody acknowledges or imports through it.
        assert!(allowed(Side::Import, "put", "echoloc/r/truth"));
        assert!(!allowed(Side::Import, "put", "echoloc/r/@ack/sensors"));
        assert!(!allowed(
            Side::Import,
            "liveliness_token",
            "echoloc/r/@importer/x"
        ));
        assert!(allowed(Side::Import, "reply", "echoloc/r/@meta"));
    }
}
