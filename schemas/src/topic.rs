//! Topic names as typed values. No service crate spells a topic string.

use crate::msg::{Bodies, Label, Message, Prediction, SensorFrame, Task, Truth, WheelCommand};
use std::marker::PhantomData;

/// Every echoloc topic's name starts with this.
pub const PREFIX: &str = "echoloc/";

/// A topic: its iceoryx2 service name and, by type, its message.
pub struct Topic<T: Message> {
    name: String,
    _message: PhantomData<fn() -> T>,
}

// By hand: derives would demand `T: Eq`/`T: Clone` although only the name is compared/cloned.
impl<T: Message> Clone for Topic<T> {
    fn clone(&self) -> Self {
        Topic::new(self.name.clone())
    }
}
impl<T: Message> PartialEq for Topic<T> {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}
impl<T: Message> Eq for Topic<T> {}
impl<T: Message> core::fmt::Debug for Topic<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Topic<{}>({})", T::SCHEMA_NAME, self.name)
    }
}

impl<T: Message> Topic<T> {
    pub(crate) fn new(name: String) -> Self {
        Topic {
            name,
            _message: PhantomData,
        }
    }

    /// The iceoryx2 service name, e.g. `echoloc/sensors`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The MCAP / ROS 2 topic, e.g. `/echoloc/sensors`.
    pub fn mcap_topic(&self) -> String {
        format!("/{}", self.name)
    }
}

/// What the robot senses: raw frames from the simulator, the hardware bridge or replay.
pub fn sensors() -> Topic<SensorFrame> {
    Topic::new(format!("{PREFIX}sensors"))
}

/// Ground truth (simulator and replay only).
pub fn truth() -> Topic<Truth> {
    Topic::new(format!("{PREFIX}truth"))
}

/// Where the world's moving bodies are, per frame (a simulator whose world has any).
pub fn bodies() -> Topic<Bodies> {
    Topic::new(format!("{PREFIX}bodies"))
}

/// Block means of `d_t` raw frames, from a downsampler.
pub fn downsampled(d_t: u32) -> Topic<SensorFrame> {
    Topic::new(format!("{PREFIX}sensors/ds{d_t}"))
}

/// Predictions of the inference service for `task`.
pub fn prediction(task: Task) -> Topic<Prediction> {
    Topic::new(format!("{PREFIX}prediction/{}", task.name()))
}

/// Teaching labels for a reservoir service of `task` that learns online.
pub fn teach(task: Task) -> Topic<Label> {
    Topic::new(format!("{PREFIX}teach/{}", task.name()))
}

/// Wheel speeds for the robot (`epuck-bridge --drive topic` follows them).
pub fn wheel_command() -> Topic<WheelCommand> {
    Topic::new(format!("{PREFIX}cmd/wheels"))
}

/// The message type a topic name carries, for consumers that discover topics at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// [`SensorFrame`]: `echoloc/sensors` and `echoloc/sensors/ds<d_t>`.
    Sensors,
    /// [`Truth`]: `echoloc/truth`.
    Truth,
    /// [`Bodies`]: `echoloc/bodies`.
    Bodies,
    /// [`Prediction`]: `echoloc/prediction/<task>`.
    Prediction,
    /// [`WheelCommand`]: `echoloc/cmd/wheels`.
    WheelCommand,
    /// [`Label`]: `echoloc/teach/<task>`.
    Label,
}

/// A topic name known to the contract, with its kind.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AnyTopic {
    /// A topic of [`SensorFrame`]s.
    Sensors(Topic<SensorFrame>),
    /// A topic of [`Truth`].
    Truth(Topic<Truth>),
    /// A topic of [`Bodies`].
    Bodies(Topic<Bodies>),
    /// A topic of [`Prediction`]s.
    Prediction(Topic<Prediction>),
    /// A topic of [`WheelCommand`]s.
    WheelCommand(Topic<WheelCommand>),
    /// A topic of [`Label`]s.
    Label(Topic<Label>),
}

impl AnyTopic {
    /// Recognises an iceoryx2 service name of the contract; `None` for anything else.
    pub fn parse(name: &str) -> Option<AnyTopic> {
        let rest = name.strip_prefix(PREFIX)?;
        match rest {
            "sensors" => Some(AnyTopic::Sensors(sensors())),
            "truth" => Some(AnyTopic::Truth(truth())),
            "bodies" => Some(AnyTopic::Bodies(bodies())),
            "cmd/wheels" => Some(AnyTopic::WheelCommand(wheel_command())),
            _ => {
                if let Some(d) = rest.strip_prefix("sensors/ds") {
                    let d_t: u32 = d.parse().ok().filter(|d| *d > 0)?;
                    (d_t.to_string() == d).then(|| AnyTopic::Sensors(downsampled(d_t)))
                } else if let Some(task) = rest.strip_prefix("teach/") {
                    Some(AnyTopic::Label(teach(task.parse::<Task>().ok()?)))
                } else {
                    let task = rest.strip_prefix("prediction/")?.parse::<Task>().ok()?;
                    Some(AnyTopic::Prediction(prediction(task)))
                }
            }
        }
    }

    /// The iceoryx2 service name.
    pub fn name(&self) -> &str {
        match self {
            AnyTopic::Sensors(t) => t.name(),
            AnyTopic::Truth(t) => t.name(),
            AnyTopic::Bodies(t) => t.name(),
            AnyTopic::Prediction(t) => t.name(),
            AnyTopic::WheelCommand(t) => t.name(),
            AnyTopic::Label(t) => t.name(),
        }
    }

    /// The message type it carries.
    pub fn kind(&self) -> Kind {
        match self {
            AnyTopic::Sensors(_) => Kind::Sensors,
            AnyTopic::Truth(_) => Kind::Truth,
            AnyTopic::Bodies(_) => Kind::Bodies,
            AnyTopic::Prediction(_) => Kind::Prediction,
            AnyTopic::WheelCommand(_) => Kind::WheelCommand,
            AnyTopic::Label(_) => Kind::Label,
        }
    }
}

/// Attribute of a downsampled topic and of a teaching topic: the id of the `echoloc/sensors`
/// stream whose frames it carries or labels (16 hex digits; the truth's stream has the same id).
/// A learning reservoir service takes labels only of the run whose frames it sees.
pub const SENSORS_STREAM: &str = "sensors_stream";

/// The [`SENSORS_STREAM`] attribute's value for stream id `id`.
pub fn sensors_stream_value(id: u64) -> String {
    format!("{id:016x}")
}

/// Attribute keys a source attaches to `echoloc/sensors`; the recorder stores them as the
/// run's MCAP metadata (with `delivery`, which the topic's service itself tells: iceoryx2 allows
/// a service 8 attributes, one of which is the stream's identity). `robot` names the robot's
/// description ([`crate::robot`]), which the recorder stores as its own record; the sensors'
/// range is in it (it was the `sensor_range_m` attribute).
pub const RUN_INFO_KEYS: &[&str] = &[
    "source",
    "world",
    "seed",
    "robot",
    "noise",
    "frame_period_ns",
    "delivery",
    "kidnap",
    "calibration",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_the_documented_ones() {
        assert_eq!(sensors().name(), "echoloc/sensors");
        assert_eq!(sensors().mcap_topic(), "/echoloc/sensors");
        assert_eq!(truth().name(), "echoloc/truth");
        assert_eq!(bodies().name(), "echoloc/bodies");
        assert_eq!(downsampled(15).name(), "echoloc/sensors/ds15");
        assert_eq!(prediction(Task::Rooms).name(), "echoloc/prediction/rooms");
        assert_eq!(wheel_command().name(), "echoloc/cmd/wheels");
        assert_eq!(teach(Task::Locations).name(), "echoloc/teach/locations");
    }

    #[test]
    fn parse_recognises_every_topic_and_nothing_else() {
        for name in [
            "echoloc/sensors",
            "echoloc/truth",
            "echoloc/bodies",
            "echoloc/sensors/ds10",
            "echoloc/prediction/events",
            "echoloc/prediction/locations",
            "echoloc/cmd/wheels",
            "echoloc/teach/rooms",
        ] {
            assert_eq!(AnyTopic::parse(name).unwrap().name(), name);
        }
        assert_eq!(
            AnyTopic::parse("echoloc/sensors/ds20").unwrap().kind(),
            Kind::Sensors
        );
        for name in [
            "robot/sensors",
            "echoloc/sensors/ds0",
            "echoloc/sensors/ds015",
            "echoloc/sensors/dsx",
            "echoloc/prediction/walls",
            "echoloc/teach/walls",
            "echoloc/other",
        ] {
            assert!(AnyTopic::parse(name).is_none(), "{name}");
        }
    }
}
