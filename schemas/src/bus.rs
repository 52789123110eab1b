//! The iceoryx2 side of the contract: the one place that opens a topic's services.
//!
//! Every topic is a publish-subscribe service plus a companion event service of the same name
//! (for WaitSet wake-ups without spinning). The first process that creates a service fixes its
//! settings and later ones must agree, so the settings live here and nowhere else.
//!
//! A topic carries one **stream**: its creator gives it an identity ([`Stream`]: a random id
//! and the `seq` of its first message) as service attributes. `seq` never goes back on a
//! stream: a restarted publisher resumes it (see [`crate::progress`]), so a consumer drops a
//! message whose `seq` it has passed as a duplicate, and counts every `seq` it never saw, from
//! the stream's first one, as missing: a missed start is a counted gap, never silent.
//!
//! What a restarted consumer missed while it was down is still in the topic's history when its
//! predecessor's queue held it: the history is as deep as a subscriber's buffer, so a consumer
//! that resumes ([`SubscribeFrom::After`]) gets everything its predecessor had not taken, and
//! drops what it had.

use crate::msg::Message;
use crate::topic::Topic;
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeSpecifier, AttributeValue};
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe as ps_factory};
use std::time::Duration;

/// Samples a resuming subscriber receives from before it connected.
pub const HISTORY: usize = 256;
/// Messages a stage may take before its record's checkpoint covers them (each stage commits
/// per message or per drain round, after counting: at most 1 behind).
pub const RESUME_SLACK: usize = 8;
/// Lossless: how many messages a publisher may send past what its slowest consumer has
/// taken, by that consumer's progress record. A consumer killed at any moment has then left
/// at most `LOSSLESS_CREDIT + RESUME_SLACK` = [`HISTORY`] messages unprocessed, all of which
/// its successor gets from the history. Backpressure at the queue alone cannot promise that:
/// a dead consumer's full queue plus the send blocked on it is one more than the history.
pub const LOSSLESS_CREDIT: usize = HISTORY - RESUME_SLACK;
/// Samples a subscriber may hold unread before live mode overwrites / lossless mode blocks:
/// the history it may be handed on connecting plus the credit. iceoryx2 0.10 drops, without an
/// error, a message sent to a full queue whose subscriber has not yet attached to that
/// publisher (a restarted publisher, before the subscriber's next receive); a queue that holds
/// history and credit never fills before its subscriber reads it.
pub const SUBSCRIBER_BUFFER: usize = HISTORY + LOSSLESS_CREDIT + RESUME_SLACK;
/// Lossless: how long a send waits for a full queue that no consumer's record accounts for
/// before it passes that subscriber over (twice the time a publisher takes to find a new
/// consumer's record).
pub const UNCOUNTED_GRACE: Duration = Duration::from_millis(500);
/// Samples a subscriber may borrow at once.
pub const MAX_BORROWED: usize = 4;
/// Publishers per topic (a restarted publisher may briefly overlap its dead predecessor).
pub const MAX_PUBLISHERS: usize = 4;
/// Subscribers per topic (recorder, downsamplers, monitor, tools).
pub const MAX_SUBSCRIBERS: usize = 16;
/// Nodes per service.
pub const MAX_NODES: usize = 32;

/// Errors of opening and using the bus.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// A name the bus cannot take (too long, bad characters).
    #[error("invalid iceoryx2 name '{name}': {reason}")]
    InvalidName {
        /// The offending name.
        name: String,
        /// What iceoryx2 said.
        reason: String,
    },
    /// A service could not be created or opened.
    #[error("cannot {action} service '{topic}': {reason}")]
    Service {
        /// "create" or "open".
        action: &'static str,
        /// The topic's service name.
        topic: String,
        /// What iceoryx2 said.
        reason: String,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("cannot create {port} on '{topic}': {reason}")]
    Port {
        /// Which kind of port.
        port: &'static str,
        /// The topic's service name.
        topic: String,
        /// What iceoryx2 said.
        reason: String,
    },
    /// Sending or receiving failed.
    #[error("{action} on '{topic}' failed: {reason}")]
    Transfer {
        /// "send", "receive" or "notify".
        action: &'static str,
        /// The topic's service name.
        topic: String,
        /// What iceoryx2 said.
        reason: String,
    },
    /// In lossless mode a subscriber did not make room (or did not subscribe) for the stall
    /// timeout.
    #[error(
        "'{topic}': lossless delivery gave up after waiting {timeout:?} for its subscribers ({reason})"
    )]
    Stalled {
        /// The topic's service name.
        topic: String,
        /// The stall timeout that elapsed.
        timeout: Duration,
        /// What iceoryx2 said.
        reason: String,
    },
    /// The topic's service belongs to another stream than the publisher's (another run, or
    /// consumers left from one).
    #[error("'{topic}' is held by {subscribers} subscriber(s) of another stream ({theirs}); this publisher's is {ours}: stop them or use another prefix")]
    StreamConflict {
        /// The topic's service name.
        topic: String,
        /// The stream the service carries (id and source).
        theirs: String,
        /// The publisher's stream.
        ours: String,
        /// Subscribers holding the service.
        subscribers: usize,
    },
    /// Waiting for subscribers timed out.
    #[error("'{topic}' had {have} of {want} subscribers after {timeout:?}")]
    NoSubscribers {
        /// The topic's service name.
        topic: String,
        /// Subscribers connected.
        have: usize,
        /// Subscribers wanted.
        want: usize,
        /// How long was waited.
        timeout: Duration,
    },
    /// A topic to consume did not appear in time (its publisher is not running).
    #[error("'{topic}' did not appear within {timeout:?}: is its publisher running (and on the same iceoryx2 prefix)?")]
    NotCreated {
        /// The topic's service name.
        topic: String,
        /// How long was waited.
        timeout: Duration,
    },
    /// The node saw SIGINT or SIGTERM.
    #[error("interrupted")]
    Interrupted,
}

fn invalid(name: &str, e: impl core::fmt::Debug) -> BusError {
    BusError::InvalidName {
        name: name.to_string(),
        reason: format!("{e:?}"),
    }
}

/// How samples are delivered on a topic. Fixed by the process that creates the service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Delivery {
    /// Real time: a slow subscriber loses its oldest samples (and counts the gap).
    Live,
    /// Dataset generation: a publisher waits for the slowest subscriber; nothing is lost.
    Lossless,
}

impl Delivery {
    /// The name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            Delivery::Live => "live",
            Delivery::Lossless => "lossless",
        }
    }
}

impl core::str::FromStr for Delivery {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "live" => Ok(Delivery::Live),
            "lossless" => Ok(Delivery::Lossless),
            _ => Err(format!(
                "unknown delivery mode '{s}': expected live or lossless"
            )),
        }
    }
}

/// The iceoryx2 configuration of a run. `prefix` isolates runs (and tests) from each other:
/// processes see each other's services only when they share it.
pub fn config(prefix: Option<&str>) -> Result<Config, BusError> {
    let mut config = Config::default();
    // Dead nodes are cleaned by the supervisor and by a publisher reopening its own topic, not
    // by every process whenever it creates or drops a node: concurrent cleanups of one dead
    // node race inside iceoryx2 (upstream issue #1578), and a lost race removes a live service.
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    if let Some(p) = prefix {
        config.global.prefix = FileName::new(p.as_bytes()).map_err(|e| invalid(p, e))?;
    }
    Ok(config)
}

/// The iceoryx2 node every stage runs on (inter-process service).
pub type BusNode = Node<ipc::Service>;

/// Creates this process's node. Its name shows in `iox2 node list`.
pub fn node(config: &Config, name: &str) -> Result<Node<ipc::Service>, BusError> {
    latch_termination();
    let node_name: NodeName = name.try_into().map_err(|e| invalid(name, e))?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(config)
        .create::<ipc::Service>()
        .map_err(|e| BusError::Service {
            action: "create node for",
            topic: name.to_string(),
            reason: format!("{e:?}"),
        })?;
    crate::shm::restrict_global_mgmt(&crate::progress::iox_prefix(config));
    Ok(node)
}

/// Attribute key of a stream's identity (see [`Stream`]): `<id, 16 hex digits>@<first seq>`
/// (one attribute: iceoryx2 allows a service only a few).
const STREAM: &str = "stream";

/// A stream's identity: which publisher run it is (a random id, kept by a publisher that
/// resumes) and the `seq` of its first message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Stream {
    /// Random, chosen when the stream began.
    pub id: u64,
    /// `seq` of the stream's first message.
    pub first_seq: u64,
}

impl Stream {
    /// A new stream whose first message has `seq` `first_seq`.
    pub fn new(first_seq: u64) -> Stream {
        Stream {
            // 0 is "no stream" in progress records.
            id: crate::shm::random_u64().max(1),
            first_seq,
        }
    }
}

impl core::fmt::Display for Stream {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "stream {:016x} (first seq {})", self.id, self.first_seq)
    }
}

/// An opened topic: its publish-subscribe service and its companion event service.
pub struct Channel<T: Message> {
    topic: Topic<T>,
    /// The node's config (its prefix: where the consumers' progress records are).
    config: Config,
    pubsub: ps_factory::PortFactory<ipc::Service, T, ()>,
    event: event_factory::PortFactory<ipc::Service>,
}

impl<T: Message> Topic<T> {
    fn service_name(&self) -> Result<ServiceName, BusError> {
        self.name().try_into().map_err(|e| invalid(self.name(), e))
    }

    fn event_service(
        &self,
        node: &Node<ipc::Service>,
    ) -> Result<event_factory::PortFactory<ipc::Service>, BusError> {
        node.service_builder(&self.service_name()?)
            .event()
            .max_notifiers(MAX_PUBLISHERS)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| BusError::Service {
                action: "open or create",
                topic: format!("{} (event)", self.name()),
                reason: format!("{e:?}"),
            })
    }

    /// Creates the topic as its publisher: fixes the delivery mode and attaches the run's
    /// attributes (e.g. the simulator's world and seed, which the recorder stores) and the
    /// stream's identity. Fails if the service exists already, e.g. another run uses the same
    /// prefix.
    pub fn create(
        &self,
        node: &Node<ipc::Service>,
        delivery: Delivery,
        attributes: &[(&str, String)],
        stream: Stream,
    ) -> Result<Channel<T>, BusError> {
        let mut spec = AttributeSpecifier::new();
        let identity = [(STREAM, format!("{:016x}@{}", stream.id, stream.first_seq))];
        for (k, v) in attributes
            .iter()
            .map(|(k, v)| (*k, v))
            .chain(identity.iter().map(|(k, v)| (*k, v)))
        {
            let key = AttributeKey::new(k.as_bytes()).map_err(|e| invalid(k, e))?;
            let value = AttributeValue::new(v.as_bytes()).map_err(|e| invalid(v, e))?;
            spec = spec.define(&key, &value).map_err(|e| invalid(k, e))?;
        }
        let pubsub = node
            .service_builder(&self.service_name()?)
            .publish_subscribe::<T>()
            .enable_safe_overflow(delivery == Delivery::Live)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(MAX_BORROWED)
            .history_size(HISTORY)
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .create_with_attributes(&spec)
            .map_err(|e| BusError::Service {
                action: "create",
                topic: self.name().to_string(),
                reason: format!("{e:?} (is another run using the same prefix?)"),
            })?;
        Ok(Channel {
            topic: self.clone(),
            config: node.config().clone(),
            pubsub,
            event: self.event_service(node)?,
        })
    }

    /// Opens the topic for publishing `stream`: creates it, or, when it outlived a publisher
    /// that died (its subscribers keep it), reopens it if it carries the same stream, so a
    /// restarted stage carries on where the dead one stopped. Fails if another publisher is
    /// alive on it (another run on the same prefix), if it exists with another delivery mode,
    /// or if it carries another stream ([`BusError::StreamConflict`]).
    pub fn publish(
        &self,
        node: &Node<ipc::Service>,
        delivery: Delivery,
        attributes: &[(&str, String)],
        stream: Stream,
    ) -> Result<Channel<T>, BusError> {
        if !self.exists(node)? {
            return self.create(node, delivery, attributes, stream);
        }
        let channel = self.open(node)?;
        // A dead publisher's port still counts until its node is cleaned up.
        channel.pubsub.try_cleanup_dead_nodes();
        let taken = |reason: String| BusError::Service {
            action: "publish on",
            topic: self.name().to_string(),
            reason,
        };
        if channel.delivery() != delivery {
            return Err(taken(format!(
                "it exists with delivery {}, not {}",
                channel.delivery().name(),
                delivery.name()
            )));
        }
        let publishers = channel.pubsub.dynamic_config().number_of_publishers();
        if publishers > 0 {
            return Err(taken(format!(
                "{publishers} other publisher(s) alive on it (is another run using the same prefix?)"
            )));
        }
        if channel.stream().map(|s| s.id) != Some(stream.id) {
            let theirs = match channel.stream() {
                Some(s) => s.to_string(),
                None => "no stream identity".into(),
            };
            let source = channel
                .attribute("source")
                .map(|s| format!(", source {s}"))
                .unwrap_or_default();
            return Err(BusError::StreamConflict {
                topic: self.name().to_string(),
                theirs: format!("{theirs}{source}"),
                ours: stream.to_string(),
                subscribers: channel.subscribers(),
            });
        }
        Ok(channel)
    }

    /// Opens the topic as a consumer, accepting the delivery mode its creator chose.
    pub fn open(&self, node: &Node<ipc::Service>) -> Result<Channel<T>, BusError> {
        let pubsub = node
            .service_builder(&self.service_name()?)
            .publish_subscribe::<T>()
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .open()
            .map_err(|e| BusError::Service {
                action: "open",
                topic: self.name().to_string(),
                reason: format!("{e:?}"),
            })?;
        Ok(Channel {
            topic: self.clone(),
            config: node.config().clone(),
            pubsub,
            event: self.event_service(node)?,
        })
    }

    /// Whether the topic's publish-subscribe service exists now.
    pub fn exists(&self, node: &Node<ipc::Service>) -> Result<bool, BusError> {
        self.exists_in(node.config())
    }

    /// Whether the topic's service exists on the bus of `config`, looked up without a node
    /// (an observer that holds no node on a bus until there is something to see).
    pub fn exists_in(&self, config: &Config) -> Result<bool, BusError> {
        ipc::Service::does_exist(
            &self.service_name()?,
            config,
            MessagingPattern::PublishSubscribe,
        )
        .map_err(|e| BusError::Service {
            action: "look for",
            topic: self.name().to_string(),
            reason: format!("{e:?}"),
        })
    }

    /// Opens the topic as a consumer once its publisher has created it: waits at most `timeout`
    /// (checking every 20 ms), [`BusError::Interrupted`] on SIGINT/SIGTERM.
    pub fn open_when_created(
        &self,
        node: &Node<ipc::Service>,
        timeout: Duration,
    ) -> Result<Channel<T>, BusError> {
        let start = std::time::Instant::now();
        loop {
            if self.exists(node)? {
                return self.open(node);
            }
            if start.elapsed() >= timeout {
                return Err(BusError::NotCreated {
                    topic: self.name().to_string(),
                    timeout,
                });
            }
            if wait_or_stop(node, Duration::from_millis(20)) {
                return Err(BusError::Interrupted);
            }
        }
    }
}

/// Where a new subscription starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubscribeFrom {
    /// A new consumer: the next message sent; everything since the stream's first `seq` that
    /// it never sees is counted missing.
    Start,
    /// A consumer resuming after `seq`: takes the topic's history too, drops what it had.
    After(u64),
    /// An observer (a monitor, `status`) that joins at any time: the next message sent, with
    /// gaps counted from the first one it sees (what went before is not its loss).
    Observe,
    /// A side input that joins a stream already flowing (a learning service's teaching
    /// labels): the topic's history (up to [`HISTORY`] messages) and then what comes, with
    /// everything since the stream's first `seq` that it never sees counted missing.
    StartWithHistory,
}

/// What a [`Publisher`] does besides sending.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PublisherOptions {
    /// Lossless: how long a send may wait for a full or missing subscriber before it fails
    /// with [`BusError::Stalled`].
    pub stall_timeout: Duration,
    /// Lossless: the subscribers the graph declares. Every send waits until that many are
    /// connected, so a consumer that restarts misses nothing (its predecessor's queue is in
    /// the history it gets). 0: never wait.
    pub min_subscribers: usize,
    /// Lossless: the service (its progress record's name) whose ring keeps the last
    /// [`HISTORY`] messages sent, for its successor to re-send ([`crate::retained`]).
    pub retain_as: Option<String>,
}

impl PublisherOptions {
    /// A stall timeout, no subscribers to wait for, nothing retained.
    pub fn new(stall_timeout: Duration) -> PublisherOptions {
        PublisherOptions {
            stall_timeout,
            min_subscribers: 0,
            retain_as: None,
        }
    }

    /// Lossless: keeps the last [`HISTORY`] messages in service `name`'s ring, and re-sends
    /// what its predecessor's ring holds before anything else (see [`crate::retained`]).
    pub fn retain_as(mut self, name: &str) -> PublisherOptions {
        self.retain_as = Some(name.to_string());
        self
    }

    /// Waits for `n` subscribers (lossless).
    pub fn min_subscribers(mut self, n: usize) -> PublisherOptions {
        self.min_subscribers = n;
        self
    }
}

impl<T: Message> Channel<T> {
    /// The topic's service name.
    pub fn name(&self) -> &str {
        self.topic.name()
    }

    /// The delivery mode the topic's creator chose.
    pub fn delivery(&self) -> Delivery {
        if self.pubsub.static_config().has_safe_overflow() {
            Delivery::Live
        } else {
            Delivery::Lossless
        }
    }

    /// The value of one of the attributes the creator attached, if any.
    pub fn attribute(&self, key: &str) -> Option<String> {
        let key = AttributeKey::new(key.as_bytes()).ok()?;
        self.pubsub
            .attributes()
            .key_value(&key, 0)
            .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned())
    }

    /// The stream the topic carries (None: created by a build without stream identities).
    pub fn stream(&self) -> Option<Stream> {
        let v = self.attribute(STREAM)?;
        let (id, first) = v.split_once('@')?;
        Some(Stream {
            id: u64::from_str_radix(id, 16).ok()?,
            first_seq: first.parse().ok()?,
        })
    }

    /// Subscribers currently connected.
    pub fn subscribers(&self) -> usize {
        self.pubsub.dynamic_config().number_of_subscribers()
    }

    /// Publishers currently connected.
    pub fn publishers(&self) -> usize {
        self.pubsub.dynamic_config().number_of_publishers()
    }

    fn same_service(&self, other: &Channel<T>) -> bool {
        use iceoryx2::service::port_factory::PortFactory as _;
        self.pubsub.unique_service_id() == other.pubsub.unique_service_id()
    }

    /// Creates the publisher (the channel goes with it). In lossless mode a send waits for a
    /// full subscriber, and for missing ones (`options.min_subscribers`), at most
    /// `options.stall_timeout`, then fails with [`BusError::Stalled`] instead of hanging on a
    /// dead peer; SIGINT/SIGTERM end the wait with [`BusError::Interrupted`].
    pub fn publisher(self, options: PublisherOptions) -> Result<Publisher<T>, BusError> {
        let port_err = |port: &'static str, e: String| BusError::Port {
            port,
            topic: self.name().to_string(),
            reason: e,
        };
        let stall_timeout = options.stall_timeout;
        // Whether the credit counts any consumer now (set by `await_credit`).
        let counted = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let builder = self.pubsub.publisher_builder();
        let builder = match self.delivery() {
            Delivery::Live => builder.backpressure_strategy(BackpressureStrategy::DiscardData),
            Delivery::Lossless => {
                // Within the credit a consumer's queue never fills (it holds at most the
                // history and the credit, see SUBSCRIBER_BUFFER): a full queue is a
                // subscriber the credit does not count, an observer (monitor, viz) or a
                // consumer whose record this publisher has not found yet (it looks every
                // 250 ms). After a grace it is passed over: its messages are dropped for it
                // alone, which it counts as a gap, and the stream goes on.
                // Only while some consumer's record counts: with none (a consumer started by
                // hand that died, its queue full), the send waits for the stall timeout and
                // fails, as a lossless run without its consumer must.
                let counts = counted.clone();
                let name = self.name().to_string();
                let passed_over = std::sync::Mutex::new(Vec::<u128>::new());
                builder
                    .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                    .set_backpressure_handler(move |info| {
                        if terminating() {
                            return BackpressureAction::DiscardDataAndFail;
                        }
                        if !counts.load(std::sync::atomic::Ordering::Relaxed) {
                            if info.elapsed_time >= stall_timeout {
                                return BackpressureAction::DiscardDataAndFail;
                            }
                            std::thread::sleep(Duration::from_micros(20));
                            return BackpressureAction::Retry;
                        }
                        let mut over = passed_over.lock().unwrap_or_else(|e| e.into_inner());
                        if over.contains(&info.receiver_port_id) {
                            return BackpressureAction::DiscardData;
                        }
                        if info.elapsed_time >= UNCOUNTED_GRACE.min(stall_timeout) {
                            tracing::warn!(
                                topic = name,
                                "a subscriber no consumer record accounts for (an observer such as the monitor or viz) has not read for {UNCOUNTED_GRACE:?} and its queue is full: it misses messages (it counts them as a gap); the stream goes on"
                            );
                            over.push(info.receiver_port_id);
                            return BackpressureAction::DiscardData;
                        }
                        // Yield the core to the subscriber instead of spinning (2 cores).
                        std::thread::sleep(Duration::from_micros(20));
                        BackpressureAction::Retry
                    })
            }
        };
        let port = builder
            .create()
            .map_err(|e| port_err("publisher", format!("{e:?}")))?;
        let notifier = self
            .event
            .notifier_builder()
            .create()
            .map_err(|e| port_err("notifier", format!("{e:?}")))?;
        let consumers = (self.delivery() == Delivery::Lossless).then(|| {
            let stream = self.stream().map_or(0, |s| s.id);
            std::cell::RefCell::new(crate::progress::Consumers::new(
                &self.config,
                self.name(),
                stream,
            ))
        });
        let (retained, unsent) = match (&options.retain_as, self.delivery()) {
            (Some(service), Delivery::Lossless) => {
                let path = crate::retained::path(&self.config, service, self.name());
                let stream = self.stream().map_or(0, |s| s.id);
                let (ring, kept) = crate::retained::Retained::open(&path, stream, HISTORY)
                    .map_err(|e| port_err("retained ring", format!("{}: {e}", path.display())))?;
                (Some(std::cell::RefCell::new(ring)), kept)
            }
            _ => (None, Vec::new()),
        };
        Ok(Publisher {
            delivery: self.delivery(),
            options,
            channel: self,
            port,
            notifier,
            consumers,
            credit_until: std::cell::Cell::new(0),
            counted,
            retained,
            unsent: std::cell::RefCell::new(unsent),
            resending: std::cell::Cell::new(false),
        })
    }

    /// Creates the subscriber (the channel goes with it), with its wake-up listener and a gap
    /// counter that starts where `from` says.
    pub fn subscriber(self, from: SubscribeFrom) -> Result<Subscriber<T>, BusError> {
        let (port, listener) = self.ports(from)?;
        let expected = match from {
            SubscribeFrom::Start | SubscribeFrom::StartWithHistory => {
                self.stream().map(|s| s.first_seq)
            }
            SubscribeFrom::After(seq) => Some(seq.saturating_add(1)),
            SubscribeFrom::Observe => None,
        };
        Ok(Subscriber {
            channel: self,
            port,
            listener,
            gaps: std::cell::Cell::new(GapCounter::expecting(expected)),
            last_message: std::cell::Cell::new(std::time::Instant::now()),
        })
    }

    #[allow(clippy::type_complexity)]
    fn ports(
        &self,
        from: SubscribeFrom,
    ) -> Result<
        (
            iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>,
            iceoryx2::port::listener::Listener<ipc::Service>,
        ),
        BusError,
    > {
        let port_err = |port: &'static str, e: String| BusError::Port {
            port,
            topic: self.name().to_string(),
            reason: e,
        };
        let history = match from {
            SubscribeFrom::Start | SubscribeFrom::Observe => 0,
            SubscribeFrom::After(_) | SubscribeFrom::StartWithHistory => HISTORY,
        };
        let port = self
            .pubsub
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .history_request(history)
            .create()
            .map_err(|e| port_err("subscriber", format!("{e:?}")))?;
        let listener = self
            .event
            .listener_builder()
            .create()
            .map_err(|e| port_err("listener", format!("{e:?}")))?;
        Ok((port, listener))
    }
}

/// Set by SIGINT/SIGTERM once [`latch_termination`] is installed.
static TERMINATION: std::sync::OnceLock<std::sync::Arc<std::sync::atomic::AtomicBool>> =
    std::sync::OnceLock::new();

/// Keeps SIGINT/SIGTERM once they arrive. iceoryx2 records only the *last* signal of any
/// kind, so a SIGCONT (or SIGTSTP, SIGURG, ...) after a SIGTERM erases it; this latch, put in
/// front of iceoryx2's handler (which signal-hook still calls first, so iceoryx2's waits see
/// the request as before), keeps it. Installed once per process, by [`node`]; if it cannot be
/// installed, [`terminating`] falls back to iceoryx2's answer alone.
pub fn latch_termination() {
    TERMINATION.get_or_init(|| {
        // iceoryx2 installs its handlers on first use of its SignalHandler: before ours, so
        // that signal-hook chains to them.
        let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
        let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            if let Err(e) = signal_hook::flag::register(sig, std::sync::Arc::clone(&flag)) {
                tracing::warn!("cannot latch signal {sig}: {e}; a later signal may hide it");
            }
        }
        flag
    });
}

/// Waits `d` on `node`; true if SIGINT or SIGTERM asked the process to stop. Any other signal
/// (SIGCONT after a SIGSTOP, SIGCHLD, SIGHUP) only cuts the wait short: it is no stop.
pub fn wait_or_stop(node: &Node<ipc::Service>, d: Duration) -> bool {
    match node.wait(d) {
        Ok(()) => terminating(),
        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest) => true,
        Err(_) => terminating(),
    }
}

/// Whether SIGINT/SIGTERM arrived: the latch's answer, or iceoryx2's (in a process whose
/// latch is not installed). Once true, always true.
pub fn terminating() -> bool {
    use std::sync::atomic::{AtomicBool, Ordering};
    // iceoryx2's answer once seen (it forgets it at the next signal of any kind).
    static SEEN: AtomicBool = AtomicBool::new(false);
    if SEEN.load(Ordering::SeqCst) || TERMINATION.get().is_some_and(|f| f.load(Ordering::SeqCst)) {
        return true;
    }
    let now = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
    if now {
        SEEN.store(true, Ordering::SeqCst);
    }
    now
}

/// A publisher that wakes its subscribers and, in lossless mode, waits for the ones the graph
/// declares.
pub struct Publisher<T: Message> {
    delivery: Delivery,
    options: PublisherOptions,
    channel: Channel<T>,
    port: iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    /// Lossless: the consumers' records, for the credit.
    consumers: Option<std::cell::RefCell<crate::progress::Consumers>>,
    /// Lossless: the first `seq` the credit does not cover yet (cached between looks).
    credit_until: std::cell::Cell<u64>,
    /// Lossless: whether the credit counted a consumer at its last look (the backpressure
    /// handler passes full queues over only then).
    counted: std::sync::Arc<std::sync::atomic::AtomicBool>,
    /// Lossless, retaining: the ring of the last messages sent.
    retained: Option<std::cell::RefCell<crate::retained::Retained<T>>>,
    /// What the predecessor's ring held, to re-send before anything else.
    unsent: std::cell::RefCell<Vec<T>>,
    /// Re-sending the predecessor's messages: a wait it passed on is not over with them.
    resending: std::cell::Cell<bool>,
}

impl<T: Message> Publisher<T> {
    /// The topic's service name.
    pub fn name(&self) -> &str {
        self.channel.name()
    }

    /// The topic.
    pub fn channel(&self) -> &Channel<T> {
        &self.channel
    }

    /// Writes `msg` into a loaned shared-memory sample, sends it and notifies the listeners
    /// (after re-sending what the predecessor retained, if that is not done yet).
    pub fn send(&self, msg: &T) -> Result<(), BusError> {
        self.resend_retained()?;
        self.send_one(msg)
    }

    /// Re-sends the messages the predecessor's ring retained (once; each consumer drops those
    /// it had as duplicates): a consumer whose successor resumes gets what it had not taken
    /// although the publisher that first sent it is gone. A stage calls it once its
    /// subscribers are there, before its first input; [`Publisher::send`] does it otherwise.
    /// Returns how many were re-sent.
    pub fn resend_retained(&self) -> Result<usize, BusError> {
        let unsent = std::mem::take(&mut *self.unsent.borrow_mut());
        if let (Some(first), Some(last)) = (unsent.first(), unsent.last()) {
            tracing::info!(
                "re-sending seq {}..={} on {}: what the predecessor sent, for consumers that had not taken it",
                first.seq(),
                last.seq(),
                self.name()
            );
        }
        self.resending.set(true);
        let sent = unsent.iter().try_for_each(|m| self.send_one(m));
        self.resending.set(false);
        sent.map(|()| unsent.len())
    }

    fn send_one(&self, msg: &T) -> Result<(), BusError> {
        let err = |action: &'static str, name: &str, e: String| BusError::Transfer {
            action,
            topic: name.to_string(),
            reason: e,
        };
        if self.delivery == Delivery::Lossless {
            if self.options.min_subscribers > 0 {
                self.await_subscribers()?;
            }
            self.await_credit(msg.seq())?;
            if let Some(ring) = &self.retained {
                ring.borrow_mut().put(msg);
            }
        }
        let sample = self
            .port
            .loan_uninit()
            .map_err(|e| err("loan", self.name(), format!("{e:?}")))?;
        let sample = sample.write_payload(*msg);
        if let Err(e) = sample.send() {
            if self.delivery == Delivery::Lossless {
                if terminating() {
                    return Err(BusError::Interrupted);
                }
                // The backpressure handler gives up only after the stall timeout. The record
                // says so, for a supervisor that cannot see this process's exit code.
                crate::progress::mark_stalled();
                return Err(BusError::Stalled {
                    topic: self.name().to_string(),
                    timeout: self.options.stall_timeout,
                    reason: format!("{e:?}"),
                });
            }
            return Err(err("send", self.name(), format!("{e:?}")));
        }
        self.notifier
            .notify()
            .map_err(|e| err("notify", self.name(), format!("{e:?}")))?;
        Ok(())
    }

    /// Lossless: waits until sending `seq` keeps every consumer within [`LOSSLESS_CREDIT`]
    /// messages of what it has taken (by its progress record), so that whatever happens to
    /// it, its successor finds all it had not processed in the history.
    fn await_credit(&self, seq: u64) -> Result<(), BusError> {
        if self.consumers.is_none() || seq < self.credit_until.get() {
            return Ok(());
        }
        let until = self.wait_on_consumers(seq, |first| {
            let until = first.map(|f| f.saturating_add(LOSSLESS_CREDIT as u64));
            until.is_none_or(|u| seq < u).then_some(until)
        }, |who| {
            format!("consumer {who} is {LOSSLESS_CREDIT} messages behind seq {seq}, by its progress record")
        })?;
        if let Some(Some(until)) = until {
            self.credit_until.set(until);
        }
        Ok(())
    }

    /// Lossless: waits until every consumer has taken `last` by its progress record (new
    /// subscribers are connected meanwhile). A finite source calls it after its last message,
    /// before it ends: the topic's history ends with the publisher, so a consumer that died
    /// with messages untaken could not get them from a source that is gone. Gives up with
    /// [`BusError::Stalled`] after the stall timeout; [`BusError::Interrupted`] on
    /// SIGINT/SIGTERM. A live topic returns at once.
    pub fn await_taken(&self, last: u64) -> Result<(), BusError> {
        self.wait_on_consumers(
            last,
            |first| first.is_none_or(|f| f > last).then_some(()),
            |who| format!("consumer {who} had not taken the last message, seq {last}"),
        )
        .map(|_| ())
    }

    /// Waits until `done` answers, given the first `seq` the slowest consumer has not taken
    /// (`None`: no consumer counts), for a publisher about to send `next`; connects new
    /// subscribers meanwhile (a consumer's successor gets the history, and can catch up, only
    /// once connected). After the stall timeout: [`BusError::Stalled`], with `why` of the
    /// slowest consumer; on SIGINT/SIGTERM: [`BusError::Interrupted`].
    fn wait_on_consumers<R>(
        &self,
        next: u64,
        mut done: impl FnMut(Option<u64>) -> Option<R>,
        why: impl Fn(&str) -> String,
    ) -> Result<Option<R>, BusError> {
        let Some(consumers) = &self.consumers else {
            return Ok(None);
        };
        let mut consumers = consumers.borrow_mut();
        let start = std::time::Instant::now();
        // Marked in the record once the wait is more than a blink.
        let held = HeldMark {
            since_unix_ns: crate::shm::unix_ns(),
            marked: std::cell::Cell::new(false),
        };
        loop {
            let first = consumers.first_untaken(next);
            self.counted
                .store(first.is_some(), std::sync::atomic::Ordering::Relaxed);
            if let Some(r) = done(first) {
                held.end(!self.resending.get());
                return Ok(Some(r));
            }
            if terminating() {
                return Err(BusError::Interrupted);
            }
            if start.elapsed() >= self.options.stall_timeout {
                crate::progress::mark_stalled();
                return Err(BusError::Stalled {
                    topic: self.name().to_string(),
                    timeout: self.options.stall_timeout,
                    reason: why(&who(consumers.slowest(next))),
                });
            }
            self.update_connections()?;
            // Yield the core to the consumer instead of spinning (2 cores); a consumer that
            // takes long (stopped, restarting) is looked at less often.
            let pause = if start.elapsed() < Duration::from_millis(2) {
                20
            } else {
                held.mark();
                500
            };
            std::thread::sleep(Duration::from_micros(pause));
        }
    }

    /// Lossless: waits until the declared subscribers are connected (a consumer that died
    /// and restarts is waited for, not published past).
    fn await_subscribers(&self) -> Result<(), BusError> {
        let want = self.options.min_subscribers;
        if self.channel.subscribers() >= want {
            return Ok(());
        }
        let start = std::time::Instant::now();
        loop {
            let have = self.channel.subscribers();
            if have >= want {
                // Connect the newcomer now, so it gets the history before this message.
                return self.update_connections();
            }
            if terminating() {
                return Err(BusError::Interrupted);
            }
            if start.elapsed() >= self.options.stall_timeout {
                crate::progress::mark_stalled();
                return Err(BusError::Stalled {
                    topic: self.name().to_string(),
                    timeout: self.options.stall_timeout,
                    reason: format!("{have} of the {want} subscribers the graph declares"),
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Waits until at least `want` subscribers are connected before the first message (a
    /// lossless run must not publish into the void), then connects them. Returns
    /// [`BusError::Interrupted`] on SIGINT/SIGTERM.
    pub fn wait_for_subscribers(
        &self,
        node: &Node<ipc::Service>,
        want: usize,
        timeout: Duration,
    ) -> Result<(), BusError> {
        let start = std::time::Instant::now();
        loop {
            let have = self.channel.subscribers();
            if have >= want {
                return self.update_connections();
            }
            if start.elapsed() >= timeout {
                if self.delivery == Delivery::Lossless {
                    // Waiting on a consumer, as a stalled send is: the supervisor restarts
                    // it to wait again, unless that consumer failed for good.
                    crate::progress::mark_stalled();
                    return Err(BusError::Stalled {
                        topic: self.name().to_string(),
                        timeout,
                        reason: format!("{have} of the {want} subscribers the graph declares"),
                    });
                }
                return Err(BusError::NoSubscribers {
                    topic: self.name().to_string(),
                    have,
                    want,
                    timeout,
                });
            }
            if wait_or_stop(node, Duration::from_millis(5)) {
                return Err(BusError::Interrupted);
            }
        }
    }

    /// Waits before the first message for the `n` subscribers the graph declares: a lossless
    /// run must not publish into the void (an error after `timeout`); a live one starts anyway
    /// after `timeout` (a consumer that connects later counts the messages it missed).
    /// `Ok(false)`: SIGINT/SIGTERM came first.
    pub fn wait_declared(
        &self,
        node: &Node<ipc::Service>,
        n: usize,
        timeout: Duration,
    ) -> Result<bool, BusError> {
        if n == 0 {
            return Ok(true);
        }
        tracing::info!("waiting for {n} subscriber(s) on {}", self.name());
        match self.wait_for_subscribers(node, n, timeout) {
            Ok(()) => Ok(true),
            Err(BusError::Interrupted) => Ok(false),
            Err(e @ BusError::NoSubscribers { .. }) if self.delivery == Delivery::Live => {
                tracing::warn!("{e}; live: starting anyway");
                Ok(true)
            }
            Err(e) => Err(e),
        }
    }

    /// Connects subscribers that appeared since the last send (and delivers them history).
    pub fn update_connections(&self) -> Result<(), BusError> {
        self.port
            .update_connections()
            .map_err(|e| BusError::Transfer {
                action: "update connections",
                topic: self.name().to_string(),
                reason: format!("{e:?}"),
            })
    }
}

/// A consumer as an error names it.
fn who(slowest: Option<crate::progress::Slowest>) -> String {
    match slowest {
        Some(crate::progress::Slowest {
            name,
            taken: Some(t),
        }) => format!("'{name}' (took seq {t})"),
        Some(s) => format!("'{}' (took nothing yet)", s.name),
        None => "?".to_string(),
    }
}

/// Counts sequence gaps on a stream: a gap is logged by the caller and reported, never silent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct GapCounter {
    /// Messages received (duplicates included).
    pub received: u64,
    /// Places where `seq` jumped forward (a missed start counts as one).
    pub gaps: u64,
    /// Messages missing in those gaps.
    pub missing: u64,
    /// Messages whose `seq` was passed already (dropped).
    pub duplicates: u64,
    /// The last `seq` accepted.
    pub last_seq: Option<u64>,
    /// The `seq` expected next (None: whatever comes first).
    pub expected: Option<u64>,
}

/// What [`GapCounter::observe`] saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqEvent {
    /// The next message, as expected (or the first one).
    InOrder,
    /// `missing` messages were skipped before this one.
    Gap {
        /// How many.
        missing: u64,
    },
    /// `seq` was passed already: a repeat, dropped.
    Duplicate,
}

impl GapCounter {
    /// A counter that expects `next` first (None: accepts any first `seq`).
    pub fn expecting(next: Option<u64>) -> GapCounter {
        GapCounter {
            expected: next,
            ..Default::default()
        }
    }

    /// Accounts for a message with sequence number `seq`.
    pub fn observe(&mut self, seq: u64) -> SeqEvent {
        self.received += 1;
        let event = match self.expected {
            None => SeqEvent::InOrder,
            Some(e) if seq == e => SeqEvent::InOrder,
            Some(e) if seq > e => {
                let missing = seq - e;
                self.gaps += 1;
                self.missing += missing;
                SeqEvent::Gap { missing }
            }
            Some(_) => {
                self.duplicates += 1;
                return SeqEvent::Duplicate;
            }
        };
        self.last_seq = Some(seq);
        self.expected = Some(seq.wrapping_add(1));
        event
    }
}

/// A subscriber with its wake-up listener and gap counter. Duplicates are dropped here.
pub struct Subscriber<T: Message> {
    channel: Channel<T>,
    port: iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    // A Cell so that draining needs only `&self`: a WaitSet's guards borrow the listener.
    gaps: std::cell::Cell<GapCounter>,
    last_message: std::cell::Cell<std::time::Instant>,
}

/// A subscription silent this long is checked for a replaced service.
pub const ORPHAN_CHECK_AFTER: Duration = Duration::from_secs(1);

impl<T: Message> Subscriber<T> {
    /// The topic's service name.
    pub fn name(&self) -> &str {
        self.channel.name()
    }

    /// The topic.
    pub fn channel(&self) -> &Channel<T> {
        &self.channel
    }

    /// The listener to attach to a WaitSet.
    pub fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service> {
        &self.listener
    }

    /// Gap statistics so far.
    pub fn gaps(&self) -> GapCounter {
        self.gaps.get()
    }

    /// Consumes pending wake-ups and hands every received message that is not a duplicate,
    /// with what its `seq` says about gaps, to `on_message`. Returns how many messages were
    /// received (duplicates included).
    pub fn drain<E>(
        &self,
        on_message: impl FnMut(&T, SeqEvent) -> Result<(), E>,
    ) -> Result<usize, E>
    where
        E: From<BusError>,
    {
        self.drain_at_most(usize::MAX, on_message)
    }

    /// [`Subscriber::drain`], taking at most `max` messages. The rest stay queued without a
    /// wake-up of their own: the caller looks at [`Subscriber::has_pending`] before it waits.
    pub fn drain_at_most<E>(
        &self,
        max: usize,
        mut on_message: impl FnMut(&T, SeqEvent) -> Result<(), E>,
    ) -> Result<usize, E>
    where
        E: From<BusError>,
    {
        let transfer = |action: &'static str, name: &str, e: String| BusError::Transfer {
            action,
            topic: name.to_string(),
            reason: e,
        };
        // Take the wake-ups, then the samples, and again until a round finds neither: the
        // last look at the wake-ups leaves the listener idle. iceoryx2 0.10 sends a wake-up only
        // when its listener's state is not "notified"; a notification that lands between
        // taking that state and emptying the socket leaves the state "notified" with the
        // socket empty, and every later notification is skipped, so a WaitSet would sleep
        // until its next interval (the 10 s stalls of lossless replays). A second look clears
        // that state.
        let mut n = 0;
        loop {
            let mut woken = 0u64;
            self.listener
                .try_wait(|_| woken += 1)
                .map_err(|e| transfer("wait", self.name(), format!("{e:?}")))?;
            let before = n;
            while n < max {
                let Some(sample) = self
                    .port
                    .receive()
                    .map_err(|e| transfer("receive", self.name(), format!("{e:?}")))?
                else {
                    break;
                };
                let msg: T = *sample.payload();
                drop(sample);
                n += 1;
                self.last_message.set(std::time::Instant::now());
                let mut gaps = self.gaps.get();
                let event = gaps.observe(msg.seq());
                self.gaps.set(gaps);
                if event != SeqEvent::Duplicate {
                    on_message(&msg, event)?;
                }
            }
            if n >= max || (n == before && woken == 0) {
                return Ok(n);
            }
        }
    }

    /// Whether messages are queued (after a [`Subscriber::drain_at_most`] that stopped early).
    pub fn has_pending(&self) -> Result<bool, BusError> {
        self.port.has_samples().map_err(|e| BusError::Transfer {
            action: "receive",
            topic: self.name().to_string(),
            reason: format!("{e:?}"),
        })
    }

    /// Reconnects a subscription whose service went away under it: when it has been silent
    /// for [`ORPHAN_CHECK_AFTER`] and the topic's name now belongs to another instance of the
    /// service (iceoryx2 removed the old one, e.g. in a cleanup race, and the restarted
    /// publisher created a new one), it subscribes to the new one, resuming after the last
    /// `seq` it took. Returns whether it did (a WaitSet must then attach the new
    /// [`Subscriber::listener`]). Cheap while messages come: it looks only when they stop.
    pub fn reconnect_if_orphaned(&mut self, node: &Node<ipc::Service>) -> Result<bool, BusError> {
        if self.last_message.get().elapsed() < ORPHAN_CHECK_AFTER
            || !self.channel.topic.exists(node)?
        {
            return Ok(false);
        }
        let current = match self.channel.topic.open(node) {
            Ok(c) => c,
            // Being created or removed right now: look again at the next tick.
            Err(_) => return Ok(false),
        };
        if current.same_service(&self.channel) {
            // Not replaced; look again only after another silent while.
            self.last_message.set(std::time::Instant::now());
            return Ok(false);
        }
        // Whatever the old service still queued comes first.
        let mut left = Vec::new();
        self.drain(|m, e| {
            left.push((*m, e));
            Ok::<(), BusError>(())
        })?;
        if !left.is_empty() {
            tracing::warn!(
                topic = self.name(),
                messages = left.len(),
                "messages left on a service that went away were dropped while reconnecting"
            );
        }
        let from = match self.gaps().last_seq {
            Some(s) => SubscribeFrom::After(s),
            None => SubscribeFrom::Start,
        };
        let (port, listener) = current.ports(from)?;
        tracing::warn!(
            topic = self.name(),
            "the topic's service was replaced under this subscriber (its publisher restarted on a new one): reconnected"
        );
        self.channel = current;
        self.port = port;
        self.listener = listener;
        self.last_message.set(std::time::Instant::now());
        Ok(true)
    }
}

/// The loop of a stage that consumes one topic: waits (no spinning) on `sub`'s listener,
/// hands each message to `on_message`, and calls `on_tick` with the gap counts at least every
/// `tick` (for periodic work such as reports or checking for a new model; the tick also reconnects a subscription
/// whose service was replaced, see [`Subscriber::reconnect_if_orphaned`]). Other signals wake
/// it early (the tick runs). On SIGINT/SIGTERM it drains what is already queued, so nothing
/// sent before the signal is lost, and returns.
pub fn consume<T: Message, E: From<BusError>>(
    node: &Node<ipc::Service>,
    sub: &mut Subscriber<T>,
    tick: Duration,
    on_message: impl FnMut(&T, SeqEvent) -> Result<(), E>,
    mut on_tick: impl FnMut(&GapCounter) -> Result<(), E>,
) -> Result<(), E> {
    consume_with_side::<T, T, E>(
        node,
        sub,
        &mut None,
        tick,
        on_message,
        |_, _| Ok(()),
        |g, _| on_tick(g).map(|()| None),
    )
}

/// [`consume`] with a side input: a second topic (a learning inference service's teaching
/// labels) whose messages go to `on_side`, before the main topic's of the same wake-up. The
/// side subscription may come later: `on_tick` is told whether there is one and may return a
/// new one (which replaces it), and the loop then waits on it too. It is drained at the end as
/// the main topic is.
pub fn consume_with_side<T: Message, S: Message, E: From<BusError>>(
    node: &Node<ipc::Service>,
    sub: &mut Subscriber<T>,
    side: &mut Option<Subscriber<S>>,
    tick: Duration,
    mut on_message: impl FnMut(&T, SeqEvent) -> Result<(), E>,
    mut on_side: impl FnMut(&S, SeqEvent) -> Result<(), E>,
    mut on_tick: impl FnMut(&GapCounter, Option<&Subscriber<S>>) -> Result<Option<Subscriber<S>>, E>,
) -> Result<(), E> {
    use iceoryx2::waitset::WaitSetRunResult;
    enum Exit<S: Message> {
        Terminate(Option<Subscriber<S>>),
        Reconnect,
        NewSide(Subscriber<S>),
    }
    let err = |name: &str, e: &dyn core::fmt::Debug| BusError::Transfer {
        action: "wait",
        topic: name.to_string(),
        reason: format!("{e:?}"),
    };
    let mut last_tick = std::time::Instant::now();
    loop {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| err(sub.name(), &e))?;
        let guard = waitset
            .attach_notification(sub.listener())
            .map_err(|e| err(sub.name(), &e))?;
        let side_guard = match side.as_ref() {
            Some(s) => Some(
                waitset
                    .attach_notification(s.listener())
                    .map_err(|e| err(s.name(), &e))?,
            ),
            None => None,
        };
        let tick_guard = waitset
            .attach_interval(tick)
            .map_err(|e| err(sub.name(), &e))?;
        let exit = loop {
            let r = waitset
                .wait_and_process_once(|_| CallbackProgression::Continue)
                .map_err(|e| err(sub.name(), &e))?;
            if let Some(s) = side.as_ref() {
                s.drain(&mut on_side)?;
            }
            sub.drain(&mut on_message)?;
            let ticked = last_tick.elapsed() >= tick;
            let mut new_side = None;
            if ticked || r == WaitSetRunResult::Interrupt {
                new_side = on_tick(&sub.gaps(), side.as_ref())?;
                last_tick = std::time::Instant::now();
            }
            // Only SIGINT/SIGTERM end the loop; another signal (SIGHUP: reload) merely woke it.
            if r == WaitSetRunResult::TerminationRequest {
                if let Some(s) = side.as_ref() {
                    s.drain(&mut on_side)?;
                }
                sub.drain(&mut on_message)?;
                break Exit::Terminate(new_side);
            }
            if let Some(s) = new_side {
                break Exit::NewSide(s);
            }
            if ticked && sub.last_message.get().elapsed() >= ORPHAN_CHECK_AFTER {
                break Exit::Reconnect;
            }
        };
        // The guards borrow the subscriptions' listeners: they go before a subscription does.
        drop(tick_guard);
        drop(side_guard);
        drop(guard);
        drop(waitset);
        match exit {
            Exit::Terminate(new_side) => {
                if let Some(s) = new_side {
                    // Opened as the signal came: what it already holds is taken too.
                    s.drain(&mut on_side)?;
                    sub.drain(&mut on_message)?;
                    *side = Some(s);
                }
                return Ok(());
            }
            Exit::NewSide(s) => *side = Some(s),
            Exit::Reconnect => {
                sub.reconnect_if_orphaned(node)?;
            }
        }
    }
}

/// A wait of a lossless publisher on its consumers, as its progress record shows it
/// ([`crate::progress::begin_held`]): marked once it lasts, cleared when it ends with room.
struct HeldMark {
    since_unix_ns: u64,
    marked: std::cell::Cell<bool>,
}

impl HeldMark {
    fn mark(&self) {
        if !self.marked.replace(true) {
            crate::progress::begin_held(self.since_unix_ns);
        }
    }

    /// The wait ended with room to publish: no longer held, nor, once a new message goes out
    /// (`fresh`), is a wait inherited from a predecessor. A wait that ends in a stall stays
    /// recorded for the successor.
    fn end(&self, fresh: bool) {
        let inherited = crate::progress::held_inherited();
        if (self.marked.get() && !inherited) || (fresh && inherited) {
            crate::progress::end_held();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gap_counter_counts_gaps_missed_starts_and_duplicates() {
        let mut g = GapCounter::expecting(Some(0));
        assert_eq!(g.observe(5), SeqEvent::Gap { missing: 5 }, "a missed start");
        assert_eq!(g.observe(6), SeqEvent::InOrder);
        assert_eq!(g.observe(9), SeqEvent::Gap { missing: 2 });
        assert_eq!(g.observe(10), SeqEvent::InOrder);
        assert_eq!(g.observe(0), SeqEvent::Duplicate);
        assert_eq!(g.observe(10), SeqEvent::Duplicate);
        assert_eq!(g.observe(11), SeqEvent::InOrder);
        assert_eq!(
            (g.received, g.gaps, g.missing, g.duplicates, g.last_seq),
            (7, 2, 7, 2, Some(11))
        );
        // Without an expectation the first message is taken as it comes.
        let mut g = GapCounter::expecting(None);
        assert_eq!(g.observe(40), SeqEvent::InOrder);
        assert_eq!(g.observe(42), SeqEvent::Gap { missing: 1 });
    }

    #[test]
    fn a_prefixs_shared_memory_is_its_users_only_once_a_node_is_made() {
        use std::os::unix::fs::PermissionsExt;
        let prefix = format!("busperm{}_", std::process::id());
        let config = config(Some(&prefix)).unwrap();
        let n = node(&config, "perm-test").unwrap();
        let mgmt: Vec<_> = std::fs::read_dir(crate::shm::SHM_DIR)
            .unwrap()
            .flatten()
            .filter(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.starts_with(&prefix) && name.ends_with(".global_mgmt")
            })
            .map(|e| e.path())
            .collect();
        assert!(
            !mgmt.is_empty(),
            "iceoryx2 made no global management segment"
        );
        for p in &mgmt {
            let mode = std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{}: {mode:o}", p.display());
        }
        drop(n);
        for p in mgmt {
            let _ = std::fs::remove_file(p);
        }
    }

    #[test]
    fn delivery_parses() {
        assert_eq!("live".parse::<Delivery>(), Ok(Delivery::Live));
        assert_eq!("lossless".parse::<Delivery>(), Ok(Delivery::Lossless));
        assert!("fast".parse::<Delivery>().is_err());
    }
}
