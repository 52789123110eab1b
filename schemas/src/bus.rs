//! The iceoryx2 side of the contract: the one place that opens a topic's services.
//!
//! Every topic is a publish-subscribe service plus a companion event service of the same name
//! (for WaitSet wake-ups without spinning). The first process that creates a service fixes its
//! settings and later ones must agree, so the settings live here and nowhere else.

use crate::msg::Message;
use crate::topic::Topic;
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeSpecifier, AttributeValue};
use iceoryx2::service::port_factory::{event as event_factory, publish_subscribe as ps_factory};
use std::time::Duration;

/// Samples a subscriber may hold unread before live mode overwrites / lossless mode blocks.
pub const SUBSCRIBER_BUFFER: usize = 256;
/// Samples a late subscriber receives from before it connected.
pub const HISTORY: usize = 16;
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
    /// In lossless mode a subscriber did not make room for the stall timeout.
    #[error(
        "a subscriber of '{topic}' consumed nothing for {timeout:?}; lossless delivery gave up ({reason})"
    )]
    Stalled {
        /// The topic's service name.
        topic: String,
        /// The stall timeout that elapsed.
        timeout: Duration,
        /// What iceoryx2 said.
        reason: String,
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
    if let Some(p) = prefix {
        config.global.prefix = FileName::new(p.as_bytes()).map_err(|e| invalid(p, e))?;
    }
    Ok(config)
}

/// The iceoryx2 node every stage runs on (inter-process service).
pub type BusNode = Node<ipc::Service>;

/// Creates this process's node. Its name shows in `iox2 node list`.
pub fn node(config: &Config, name: &str) -> Result<Node<ipc::Service>, BusError> {
    let node_name: NodeName = name.try_into().map_err(|e| invalid(name, e))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(config)
        .create::<ipc::Service>()
        .map_err(|e| BusError::Service {
            action: "create node for",
            topic: name.to_string(),
            reason: format!("{e:?}"),
        })
}

/// An opened topic: its publish-subscribe service and its companion event service.
pub struct Channel<T: Message> {
    name: String,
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
    /// attributes (e.g. the simulator's world and seed, which the recorder stores). Fails if the
    /// service exists already, e.g. another run uses the same prefix.
    pub fn create(
        &self,
        node: &Node<ipc::Service>,
        delivery: Delivery,
        attributes: &[(&str, String)],
    ) -> Result<Channel<T>, BusError> {
        let mut spec = AttributeSpecifier::new();
        for (k, v) in attributes {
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
            name: self.name().to_string(),
            pubsub,
            event: self.event_service(node)?,
        })
    }

    /// Opens the topic for publishing: creates it, or, when it outlived a publisher that died
    /// (its subscribers keep it), reopens it — a restarted stage carries on where the dead one
    /// stopped. Fails if another publisher is alive on it (another run on the same prefix) or
    /// if it exists with another delivery mode.
    pub fn publish(
        &self,
        node: &Node<ipc::Service>,
        delivery: Delivery,
        attributes: &[(&str, String)],
    ) -> Result<Channel<T>, BusError> {
        let exists = self.exists(node)?;
        if !exists {
            return self.create(node, delivery, attributes);
        }
        // A dead publisher's port still counts until its node is cleaned up.
        node.try_cleanup_dead_nodes();
        let channel = self.open(node)?;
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
            name: self.name().to_string(),
            pubsub,
            event: self.event_service(node)?,
        })
    }
}

impl<T: Message> Topic<T> {
    /// Whether the topic's publish-subscribe service exists now.
    fn exists(&self, node: &Node<ipc::Service>) -> Result<bool, BusError> {
        ipc::Service::does_exist(
            &self.service_name()?,
            node.config(),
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
            let exists = self.exists(node)?;
            if exists {
                return self.open(node);
            }
            if start.elapsed() >= timeout {
                return Err(BusError::NotCreated {
                    topic: self.name().to_string(),
                    timeout,
                });
            }
            if node.wait(Duration::from_millis(20)).is_err() {
                return Err(BusError::Interrupted);
            }
        }
    }
}

impl<T: Message> Channel<T> {
    /// The topic's service name.
    pub fn name(&self) -> &str {
        &self.name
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

    /// Subscribers currently connected.
    pub fn subscribers(&self) -> usize {
        self.pubsub.dynamic_config().number_of_subscribers()
    }

    /// Creates a publisher. In lossless mode a send waits for a full subscriber at most
    /// `stall_timeout`, then fails with [`BusError::Stalled`] instead of hanging on a dead peer.
    pub fn publisher(&self, stall_timeout: Duration) -> Result<Publisher<T>, BusError> {
        let port_err = |port: &'static str, e: String| BusError::Port {
            port,
            topic: self.name.clone(),
            reason: e,
        };
        let builder = self.pubsub.publisher_builder();
        let builder = match self.delivery() {
            Delivery::Live => builder.backpressure_strategy(BackpressureStrategy::DiscardData),
            Delivery::Lossless => builder
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(move |info| {
                    if info.elapsed_time >= stall_timeout {
                        BackpressureAction::DiscardDataAndFail
                    } else {
                        // Yield the core to the subscriber instead of spinning (2 cores).
                        std::thread::sleep(Duration::from_micros(20));
                        BackpressureAction::Retry
                    }
                }),
        };
        let port = builder
            .create()
            .map_err(|e| port_err("publisher", format!("{e:?}")))?;
        let notifier = self
            .event
            .notifier_builder()
            .create()
            .map_err(|e| port_err("notifier", format!("{e:?}")))?;
        Ok(Publisher {
            name: self.name.clone(),
            stall_timeout,
            delivery: self.delivery(),
            port,
            notifier,
        })
    }

    /// Creates a subscriber with its wake-up listener and gap counter.
    pub fn subscriber(&self) -> Result<Subscriber<T>, BusError> {
        let port_err = |port: &'static str, e: String| BusError::Port {
            port,
            topic: self.name.clone(),
            reason: e,
        };
        let port = self
            .pubsub
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .create()
            .map_err(|e| port_err("subscriber", format!("{e:?}")))?;
        let listener = self
            .event
            .listener_builder()
            .create()
            .map_err(|e| port_err("listener", format!("{e:?}")))?;
        Ok(Subscriber {
            name: self.name.clone(),
            port,
            listener,
            gaps: Default::default(),
        })
    }

    /// Waits until at least `want` subscribers are connected (lossless runs must not publish
    /// into the void). Returns [`BusError::Interrupted`] on SIGINT/SIGTERM.
    pub fn wait_for_subscribers(
        &self,
        node: &Node<ipc::Service>,
        want: usize,
        timeout: Duration,
    ) -> Result<(), BusError> {
        let start = std::time::Instant::now();
        loop {
            let have = self.subscribers();
            if have >= want {
                return Ok(());
            }
            if start.elapsed() >= timeout {
                return Err(BusError::NoSubscribers {
                    topic: self.name.clone(),
                    have,
                    want,
                    timeout,
                });
            }
            if node.wait(Duration::from_millis(5)).is_err() {
                return Err(BusError::Interrupted);
            }
        }
    }
}

/// A publisher that numbers its messages and wakes its subscribers.
pub struct Publisher<T: Message> {
    name: String,
    stall_timeout: Duration,
    delivery: Delivery,
    port: iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
}

impl<T: Message> Publisher<T> {
    /// Writes `msg` into a loaned shared-memory sample, sends it and notifies the listeners.
    pub fn send(&self, msg: &T) -> Result<(), BusError> {
        let err = |action: &'static str, name: &str, e: String| BusError::Transfer {
            action,
            topic: name.to_string(),
            reason: e,
        };
        let sample = self
            .port
            .loan_uninit()
            .map_err(|e| err("loan", &self.name, format!("{e:?}")))?;
        let sample = sample.write_payload(*msg);
        if let Err(e) = sample.send() {
            if self.delivery == Delivery::Lossless {
                // The backpressure handler gives up only after the stall timeout.
                return Err(BusError::Stalled {
                    topic: self.name.clone(),
                    timeout: self.stall_timeout,
                    reason: format!("{e:?}"),
                });
            }
            return Err(err("send", &self.name, format!("{e:?}")));
        }
        self.notifier
            .notify()
            .map_err(|e| err("notify", &self.name, format!("{e:?}")))?;
        Ok(())
    }

    /// Connects subscribers that appeared since the last send (and delivers them history).
    pub fn update_connections(&self) -> Result<(), BusError> {
        self.port
            .update_connections()
            .map_err(|e| BusError::Transfer {
                action: "update connections",
                topic: self.name.clone(),
                reason: format!("{e:?}"),
            })
    }
}

/// Counts sequence gaps on a stream: a gap is logged by the caller and reported, never silent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct GapCounter {
    /// Messages received.
    pub received: u64,
    /// Places where `seq` jumped forward by more than one.
    pub gaps: u64,
    /// Messages missing in those gaps.
    pub missing: u64,
    /// Times `seq` went backwards (a restarted publisher).
    pub restarts: u64,
    /// The last `seq` seen.
    pub last_seq: Option<u64>,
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
    /// `seq` went backwards or repeated: the publisher restarted.
    Restart,
}

impl GapCounter {
    /// Accounts for a message with sequence number `seq`.
    pub fn observe(&mut self, seq: u64) -> SeqEvent {
        self.received += 1;
        let event = match self.last_seq {
            None => SeqEvent::InOrder,
            Some(last) if seq == last.wrapping_add(1) => SeqEvent::InOrder,
            Some(last) if seq > last => {
                let missing = seq - last - 1;
                self.gaps += 1;
                self.missing += missing;
                SeqEvent::Gap { missing }
            }
            Some(_) => {
                self.restarts += 1;
                SeqEvent::Restart
            }
        };
        self.last_seq = Some(seq);
        event
    }
}

/// A subscriber with its wake-up listener and gap counter.
pub struct Subscriber<T: Message> {
    name: String,
    port: iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    // A Cell so that draining needs only `&self`: a WaitSet's guards borrow the listener.
    gaps: std::cell::Cell<GapCounter>,
}

impl<T: Message> Subscriber<T> {
    /// The topic's service name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The listener to attach to a WaitSet.
    pub fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service> {
        &self.listener
    }

    /// Gap statistics so far.
    pub fn gaps(&self) -> GapCounter {
        self.gaps.get()
    }

    /// Consumes pending wake-ups and hands every received message, with what its `seq` says
    /// about gaps, to `on_message`. Returns how many messages were received.
    pub fn drain<E>(
        &self,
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
        self.listener
            .try_wait(|_| {})
            .map_err(|e| transfer("wait", &self.name, format!("{e:?}")))?;
        let mut n = 0;
        while let Some(sample) = self
            .port
            .receive()
            .map_err(|e| transfer("receive", &self.name, format!("{e:?}")))?
        {
            let msg: T = *sample.payload();
            drop(sample);
            let mut gaps = self.gaps.get();
            let event = gaps.observe(msg.seq());
            self.gaps.set(gaps);
            on_message(&msg, event)?;
            n += 1;
        }
        Ok(n)
    }
}

/// The loop of a stage that consumes one topic: waits (no spinning) on `sub`'s listener,
/// hands each message to `on_message`, and calls `on_tick` at least every `tick` (for periodic
/// work such as reports or checking for a new model). Other signals wake it early (the tick
/// runs). On SIGINT/SIGTERM it drains what is
/// already queued, so nothing sent before the signal is lost, and returns.
pub fn consume<T: Message, E: From<BusError>>(
    sub: &Subscriber<T>,
    tick: Duration,
    mut on_message: impl FnMut(&T, SeqEvent) -> Result<(), E>,
    mut on_tick: impl FnMut() -> Result<(), E>,
) -> Result<(), E> {
    use iceoryx2::waitset::WaitSetRunResult;
    let err = |e: &dyn core::fmt::Debug| BusError::Transfer {
        action: "wait",
        topic: sub.name().to_string(),
        reason: format!("{e:?}"),
    };
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| err(&e))?;
    let _guard = waitset
        .attach_notification(sub.listener())
        .map_err(|e| err(&e))?;
    let _tick = waitset.attach_interval(tick).map_err(|e| err(&e))?;
    let mut last_tick = std::time::Instant::now();
    loop {
        let r = waitset
            .wait_and_process_once(|_| CallbackProgression::Continue)
            .map_err(|e| err(&e))?;
        sub.drain(&mut on_message)?;
        if last_tick.elapsed() >= tick || r == WaitSetRunResult::Interrupt {
            on_tick()?;
            last_tick = std::time::Instant::now();
        }
        // Only SIGINT/SIGTERM end the loop; another signal (SIGHUP: reload) merely woke it.
        if r == WaitSetRunResult::TerminationRequest {
            sub.drain(&mut on_message)?;
            return Ok(());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gap_counter_counts_gaps_and_restarts() {
        let mut g = GapCounter::default();
        assert_eq!(g.observe(5), SeqEvent::InOrder);
        assert_eq!(g.observe(6), SeqEvent::InOrder);
        assert_eq!(g.observe(9), SeqEvent::Gap { missing: 2 });
        assert_eq!(g.observe(10), SeqEvent::InOrder);
        assert_eq!(g.observe(0), SeqEvent::Restart);
        assert_eq!((g.received, g.gaps, g.missing, g.restarts), (5, 1, 2, 1));
    }

    #[test]
    fn delivery_parses() {
        assert_eq!("live".parse::<Delivery>(), Ok(Delivery::Live));
        assert_eq!("lossless".parse::<Delivery>(), Ok(Delivery::Lossless));
        assert!("fast".parse::<Delivery>().is_err());
    }
}
