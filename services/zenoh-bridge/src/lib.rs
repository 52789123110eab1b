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
//!   importer that sees two ends with an error: two robots exported under one id would mix.
//! - `echoloc/<robot id>/@importer/<session id>`: each importer's liveliness token, declared
//!   once its subscribers are. A lossless exporter takes nothing before one is there: another
//!   subscriber of the keys (a viewer, the Python client) must not start the stream without
//!   the importer, whose acknowledgements the exporter waits for.
//! - `echoloc/<robot id>/@ack/<topic>`: the importer's cumulative acknowledgement (the
//!   stream's id, then the last `seq` it published on B, + 1; 16 bytes). Lossless, the exporter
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

use echoloc_schemas::bus::{Delivery, Stream};
use echoloc_schemas::{Message, SensorFrame, Truth};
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

/// The topics a bridge carries: a robot's raw stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Carried {
    /// `echoloc/sensors`.
    Sensors,
    /// `echoloc/truth`.
    Truth,
}

impl Carried {
    /// The topic's name after `echoloc/`, which is also its key's last chunk.
    pub fn name(self) -> &'static str {
        match self {
            Carried::Sensors => "sensors",
            Carried::Truth => "truth",
        }
    }

    /// The local iceoryx2 topic's name.
    pub fn topic(self) -> String {
        match self {
            Carried::Sensors => echoloc_schemas::topic::sensors().name().to_string(),
            Carried::Truth => echoloc_schemas::topic::truth().name().to_string(),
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

/// Version of [`Meta`]'s layout; an importer refuses another.
pub const META_VERSION: u32 = 2;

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

/// How a bridge reaches the others: Zenoh's mode and endpoints.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Link {
    /// Endpoints to listen on (`tcp/0.0.0.0:7447`); none: Zenoh's default for the mode.
    pub listen: Vec<String>,
    /// Endpoints to connect to (a peer's, or a router's).
    pub connect: Vec<String>,
    /// A `zenohd` router to go through (client mode); `None`: peer to peer.
    pub router: Option<String>,
    /// Multicast scouting (finding peers on the LAN without endpoints); on by default in peer
    /// mode.
    pub multicast: bool,
}

impl Link {
    /// The Zenoh configuration.
    pub fn config(&self) -> Result<zenoh::Config, BridgeError> {
        let mut c = zenoh::Config::default();
        let set = |c: &mut zenoh::Config, key: &str, value: String| {
            c.insert_json5(key, &value)
                .map_err(|e| BridgeError::zenoh(format!("config {key} = {value}"), e))
        };
        let list =
            |eps: &[String]| serde_json::to_string(eps).expect("a list of strings serialises");
        let mut connect = self.connect.clone();
        match &self.router {
            Some(router) => {
                set(&mut c, "mode", "\"client\"".into())?;
                connect.push(router.clone());
            }
            None => set(&mut c, "mode", "\"peer\"".into())?,
        }
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast.to_string(),
        )?;
        if !self.listen.is_empty() {
            set(&mut c, "listen/endpoints", list(&self.listen))?;
        }
        if !connect.is_empty() {
            set(&mut c, "connect/endpoints", list(&connect))?;
        }
        Ok(c)
    }

    /// Opens a session.
    pub fn open(&self) -> Result<zenoh::Session, BridgeError> {
        use zenoh::Wait;
        zenoh::open(self.config()?)
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("opening a session ({self:?})"), e))
    }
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
        }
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

    #[test]
    fn the_link_is_peer_to_peer_unless_a_router_is_named() {
        let peer = Link {
            listen: vec!["tcp/127.0.0.1:7447".into()],
            ..Link::default()
        }
        .config()
        .unwrap();
        assert_eq!(peer.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(
            peer.get_json("listen/endpoints").unwrap(),
            r#"["tcp/127.0.0.1:7447"]"#
        );
        let client = Link {
            router: Some("tcp/10.0.0.1:7447".into()),
            ..Link::default()
        }
        .config()
        .unwrap();
        assert_eq!(client.get_json("mode").unwrap(), "\"client\"");
        assert!(client
            .get_json("connect/endpoints")
            .unwrap()
            .contains("10.0.0.1:7447"));
        let e = Link {
            connect: vec!["nonsense".into()],
            ..Link::default()
        }
        .config();
        assert!(e.is_err(), "an endpoint without a protocol is refused");
    }
}
