//! The message types: fixed-size `#[repr(C)]` payloads whose bytes are also their CDR body.
//!
//! Every type derives [`bytemuck::Pod`], which refuses to compile a struct with padding, and
//! [`ZeroCopySend`], which lets iceoryx2 place it in shared memory. Natural alignment with no
//! padding is what makes `[00 01 00 00] ++ bytes_of(&msg)` the CDR (little-endian) encoding of the
//! matching `.msg` in `schemas/echoloc_msgs/msg/`.

use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use serde_big_array::BigArray;

pub use crate::robot::{Robot, MAX_ACTUATORS, MAX_RANGES, MAX_VALUES};

/// Capacity of [`Prediction::scores`]: the most classes a model may have.
pub const MAX_CLASSES: usize = 64;
/// `Truth::event` / `Prediction::winner` value meaning "no event" / "no class".
pub const NONE: i32 = -1;

/// A message type of the contract: its ROS 2 name and definition, and its sequence and stamp.
pub trait Message: Copy + Pod + core::fmt::Debug + ZeroCopySend + Send + 'static {
    /// ROS 2 type name, e.g. `echoloc_msgs/msg/SensorFrame` (the MCAP schema name).
    const SCHEMA_NAME: &'static str;
    /// The `.msg` definition text (the MCAP schema data, encoding `ros2msg`).
    const DEFINITION: &'static str;
    /// Sequence number of the message (see each type).
    fn seq(&self) -> u64;
    /// Stamp of the message, ns.
    fn stamp_ns(&self) -> u64;
}

use bytemuck::{Pod, Zeroable};

/// What a robot senses in one frame: its range sensors' readings, then its actuators', in the
/// order and units of its [`Robot`] description (which its topic's `robot` attribute names).
/// The counts make the layout one fixed size for every robot, as [`Prediction`] does for classes:
/// one iceoryx2 service type, one MCAP schema and one ROS 2 message serve any robot, and a new
/// robot is a description, not a new type.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend, Serialize, Deserialize)]
#[type_name("echoloc_msgs::msg::SensorFrame")]
pub struct SensorFrame {
    /// Sequence number: +1 per frame period from its publisher, first frame 0. A period without
    /// a frame (a hardware link outage) leaves a gap; the simulator never does.
    pub seq: u64,
    /// Time the frame was sensed, ns (physics time in the simulator, Unix time on hardware).
    pub stamp_ns: u64,
    /// Number of range sensor values: `value[..num_ranges]`.
    pub num_ranges: u32,
    /// Number of actuator values: `value[num_ranges..num_ranges + num_actuators]`; the rest
    /// of `value` is 0.
    pub num_actuators: u32,
    /// The readings: per range sensor in the unit its description's `reads` gives (the
    /// e-puck's IR: proximity in [0, 1], 1 = touching; SINAR: distance, m), then per actuator
    /// in its description's `unit` (the e-puck's wheels: rad/s, positive drives forward).
    #[serde(with = "BigArray")]
    pub value: [f32; MAX_VALUES],
}

impl Default for SensorFrame {
    fn default() -> Self {
        Zeroable::zeroed()
    }
}

impl SensorFrame {
    /// A frame of `ranges` then `actuators`.
    ///
    /// # Panics
    /// If there are more than [`MAX_RANGES`] ranges or [`MAX_ACTUATORS`] actuators: a source
    /// builds its frames from a validated [`Robot`], which cannot have more.
    pub fn new(seq: u64, stamp_ns: u64, ranges: &[f32], actuators: &[f32]) -> SensorFrame {
        assert!(
            ranges.len() <= MAX_RANGES && actuators.len() <= MAX_ACTUATORS,
            "{} ranges and {} actuators: a frame holds at most {MAX_RANGES} and {MAX_ACTUATORS}",
            ranges.len(),
            actuators.len()
        );
        let mut f = SensorFrame {
            seq,
            stamp_ns,
            num_ranges: ranges.len() as u32,
            num_actuators: actuators.len() as u32,
            ..Default::default()
        };
        f.value[..ranges.len()].copy_from_slice(ranges);
        f.value[ranges.len()..ranges.len() + actuators.len()].copy_from_slice(actuators);
        f
    }

    /// Values it carries (range sensors and actuators), clamped to the capacity so that a
    /// damaged count cannot index out of bounds.
    pub fn len(&self) -> usize {
        (self.num_ranges as usize + self.num_actuators as usize).min(MAX_VALUES)
    }

    /// Whether it carries no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The network input vector in wire order: range sensors, then actuators. Physical units;
    /// the model normalises.
    pub fn inputs(&self) -> &[f32] {
        &self.value[..self.len()]
    }

    /// The range sensor values.
    pub fn ranges(&self) -> &[f32] {
        &self.value[..(self.num_ranges as usize).min(self.len())]
    }

    /// The actuator values.
    pub fn actuators(&self) -> &[f32] {
        &self.value[self.ranges().len()..self.len()]
    }

    /// Whether the counts are within the capacity (a frame from a damaged file may not be).
    pub fn counts_valid(&self) -> bool {
        self.num_ranges as usize <= MAX_RANGES && self.num_actuators as usize <= MAX_ACTUATORS
    }
}

impl Message for SensorFrame {
    const SCHEMA_NAME: &'static str = "echoloc_msgs/msg/SensorFrame";
    const DEFINITION: &'static str = include_str!("../echoloc_msgs/msg/SensorFrame.msg");
    fn seq(&self) -> u64 {
        self.seq
    }
    fn stamp_ns(&self) -> u64 {
        self.stamp_ns
    }
}

/// Ground truth that only a simulator knows, for the [`SensorFrame`] with the same `seq`.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend, Serialize, Deserialize,
)]
#[type_name("echoloc_msgs::msg::Truth")]
pub struct Truth {
    /// Sequence number of the [`SensorFrame`] this truth belongs to.
    pub seq: u64,
    /// Stamp of that [`SensorFrame`], ns.
    pub stamp_ns: u64,
    /// Robot position x in the world frame, m.
    pub x: f64,
    /// Robot position y in the world frame, m.
    pub y: f64,
    /// Robot heading (yaw), rad, in (−π, π]; 0 = +x, counter-clockwise positive.
    pub heading: f64,
    /// Linear speed along the heading, m/s.
    pub linear_speed: f64,
    /// Index of the event happening now in the world's event list, or [`NONE`].
    pub event: i32,
    /// Index of the nearest labelled point in the world's point list.
    pub location: i32,
    /// Index of the room containing the robot in the world's room list, or [`NONE`].
    pub room: i32,
    /// 1 from a kidnapping (teleport) until the robot reaches the next point of its path, else 0.
    pub kidnapped: u8,
    /// Always 0; keeps the layout free of padding.
    pub reserved: [u8; 3],
}

impl Truth {
    /// The class label of `task` (events and rooms may be [`NONE`]).
    pub fn label(&self, task: Task) -> i32 {
        match task {
            Task::Events => self.event,
            Task::Locations => self.location,
            Task::Rooms => self.room,
        }
    }
}

impl Message for Truth {
    const SCHEMA_NAME: &'static str = "echoloc_msgs/msg/Truth";
    const DEFINITION: &'static str = include_str!("../echoloc_msgs/msg/Truth.msg");
    fn seq(&self) -> u64 {
        self.seq
    }
    fn stamp_ns(&self) -> u64 {
        self.stamp_ns
    }
}

/// Capacity of [`Bodies`]: the most moving bodies (obstacles, blinking obstacles and targets)
/// a world may have.
pub const MAX_BODIES: usize = 32;

/// Where the world's moving bodies are after the [`SensorFrame`] with the same `seq`: each
/// moving obstacle, blinking obstacle and target of the world (a simulator's ground truth, for
/// a viewer to draw; `echoloc/bodies`). Body `i` is the world's `i`-th moving body, in the
/// order of its metadata: its obstacles, then its blinkers, then its targets.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend, Serialize, Deserialize)]
#[type_name("echoloc_msgs::msg::Bodies")]
pub struct Bodies {
    /// Sequence number of the [`SensorFrame`] after which the bodies are here.
    pub seq: u64,
    /// Stamp of that [`SensorFrame`], ns.
    pub stamp_ns: u64,
    /// Bodies the world has; `x[count..]`, `y[count..]`, `yaw[count..]`, `present[count..]`
    /// are 0.
    pub count: u32,
    /// Centre x of each body in the world frame, m (f32: 0.1 µm at 1 m, far finer than
    /// anything a viewer draws).
    pub x: [f32; MAX_BODIES],
    /// Centre y of each body in the world frame, m.
    pub y: [f32; MAX_BODIES],
    /// Heading (yaw) of each body in the world frame, rad.
    pub yaw: [f32; MAX_BODIES],
    /// 1 where the body is in the world now, 0 while it is away (a blinker gone, a target not
    /// put out); an absent body's pose is its place in the world's MJCF.
    pub present: [u8; MAX_BODIES],
    /// Always 0; keeps the layout free of padding.
    pub reserved: [u8; 4],
}

impl Default for Bodies {
    fn default() -> Self {
        Zeroable::zeroed()
    }
}

impl Message for Bodies {
    const SCHEMA_NAME: &'static str = "echoloc_msgs/msg/Bodies";
    const DEFINITION: &'static str = include_str!("../echoloc_msgs/msg/Bodies.msg");
    fn seq(&self) -> u64 {
        self.seq
    }
    fn stamp_ns(&self) -> u64 {
        self.stamp_ns
    }
}

/// The three tasks of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Which of the world's events is happening, or none.
    Events = 0,
    /// Which labelled point the robot is nearest to.
    Locations = 1,
    /// Which room the robot is in.
    Rooms = 2,
}

impl Task {
    /// All tasks, in wire order.
    pub const ALL: [Task; 3] = [Task::Events, Task::Locations, Task::Rooms];

    /// The task's name as used in topics, configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Task::Events => "events",
            Task::Locations => "locations",
            Task::Rooms => "rooms",
        }
    }

    /// The task of a wire value ([`Prediction::task`]).
    pub fn from_wire(value: u32) -> Option<Task> {
        Task::ALL.into_iter().find(|t| *t as u32 == value)
    }
}

impl core::str::FromStr for Task {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("unknown task '{s}': expected events, locations or rooms"))
    }
}

impl core::fmt::Display for Task {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Wheel speeds for the robot to drive at: `echoloc/cmd/wheels`, which `epuck-bridge --drive
/// topic` follows.
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend, Serialize, Deserialize,
)]
#[type_name("echoloc_msgs::msg::WheelCommand")]
pub struct WheelCommand {
    /// Sequence number: +1 per command from its publisher, first command 0.
    pub seq: u64,
    /// Time the command was issued, ns (Unix time).
    pub stamp_ns: u64,
    /// Wheel angular speed to drive at, rad/s, `[left, right]`; positive drives forward;
    /// |v| <= 6.28.
    pub wheel_speed: [f32; 2],
}

impl Message for WheelCommand {
    const SCHEMA_NAME: &'static str = "echoloc_msgs/msg/WheelCommand";
    const DEFINITION: &'static str = include_str!("../echoloc_msgs/msg/WheelCommand.msg");
    fn seq(&self) -> u64 {
        self.seq
    }
    fn stamp_ns(&self) -> u64 {
        self.stamp_ns
    }
}

/// One output of a reservoir inference service.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend, Serialize, Deserialize)]
#[type_name("echoloc_msgs::msg::Prediction")]
pub struct Prediction {
    /// Sequence number: the `seq` of the downsampled block it predicts (block k covers raw
    /// frames k·d_t .. (k+1)·d_t − 1), so a gap in `seq` is a block without a prediction.
    pub seq: u64,
    /// `seq` of the last raw [`SensorFrame`] this prediction covers.
    pub frame_seq: u64,
    /// `stamp_ns` of that raw [`SensorFrame`], ns.
    pub stamp_ns: u64,
    /// Task as its wire value ([`Task`] as `u32`: 0 events, 1 locations, 2 rooms).
    pub task: u32,
    /// Number of classes of the model; `scores[num_classes..]` are 0.
    pub num_classes: u32,
    /// Winner-take-all class index, or [`NONE`] (events only: every score negative).
    pub winner: i32,
    /// Raw frames this prediction stands for (the model's downsampling factor d_t).
    pub frames_covered: u32,
    /// Online updates the readout had learned when it made this prediction (0: the model's
    /// readout as loaded; see `echoloc_reservoir::learner`). Updates are taken in block
    /// order, so this count says exactly which taught blocks it had learned: an offline replay
    /// of the same teaching reproduces each prediction.
    pub updates: u64,
    /// Readout output per class, dimensionless (+1 = class, −1 = not the class, as trained).
    #[serde(with = "BigArray")]
    pub scores: [f32; MAX_CLASSES],
}

impl Default for Prediction {
    fn default() -> Self {
        Zeroable::zeroed()
    }
}

impl Message for Prediction {
    const SCHEMA_NAME: &'static str = "echoloc_msgs/msg/Prediction";
    const DEFINITION: &'static str = include_str!("../echoloc_msgs/msg/Prediction.msg");
    fn seq(&self) -> u64 {
        self.seq
    }
    fn stamp_ns(&self) -> u64 {
        self.stamp_ns
    }
}

/// A teaching label: the class of a run of raw frames, for a reservoir service that learns
/// online (`echoloc/teach/<task>`). A person's labelling tool or another system publishes them
/// for a real robot; in simulation the ground truth teaches instead (`echoloc/truth`).
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend, Serialize, Deserialize,
)]
#[type_name("echoloc_msgs::msg::Label")]
pub struct Label {
    /// Sequence number: +1 per label from its publisher, first label 0.
    pub seq: u64,
    /// `stamp_ns` of the last raw [`SensorFrame`] it labels, ns (so that a recording keeps the
    /// labels in time with the frames).
    pub stamp_ns: u64,
    /// `seq` of the first raw [`SensorFrame`] it labels.
    pub first_frame: u64,
    /// `seq` of the last raw [`SensorFrame`] it labels (inclusive; ≥ `first_frame`). A
    /// publisher's labels cover frames in order: each starts after the last one ended.
    pub last_frame: u64,
    /// Task as its wire value ([`Task`] as `u32`: 0 events, 1 locations, 2 rooms).
    pub task: u32,
    /// Class index in the task's class list, or [`NONE`] (no event / in no room).
    pub label: i32,
}

impl Message for Label {
    const SCHEMA_NAME: &'static str = "echoloc_msgs/msg/Label";
    const DEFINITION: &'static str = include_str!("../echoloc_msgs/msg/Label.msg");
    fn seq(&self) -> u64 {
        self.seq
    }
    fn stamp_ns(&self) -> u64 {
        self.stamp_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, size_of};

    #[test]
    fn sizes_and_alignment_are_the_documented_ones() {
        assert_eq!(size_of::<SensorFrame>(), 168);
        assert_eq!(size_of::<Truth>(), 64);
        assert_eq!(size_of::<Prediction>(), 304);
        assert_eq!(size_of::<WheelCommand>(), 24);
        assert_eq!(size_of::<Label>(), 40);
        assert_eq!(size_of::<Bodies>(), 440);
        for a in [
            align_of::<Bodies>(),
            align_of::<Label>(),
            align_of::<SensorFrame>(),
            align_of::<Truth>(),
            align_of::<Prediction>(),
            align_of::<WheelCommand>(),
        ] {
            assert_eq!(a, 8);
        }
    }

    /// CDR (XCDR1, little endian) aligns each primitive to its size from the start of the body.
    /// With natural alignment and no padding that is exactly the `repr(C)` layout.
    fn assert_cdr_equal<T: Message + Serialize>(msg: &T) {
        let reference = cdr_encoding::to_vec::<T, byteorder::LittleEndian>(msg).unwrap();
        let ours = crate::recording::encode(msg);
        assert_eq!(&ours[..4], &[0, 1, 0, 0], "CDR_LE encapsulation header");
        assert_eq!(&ours[4..], &reference[..], "{}", T::SCHEMA_NAME);
    }

    #[test]
    fn bytes_equal_the_cdr_serialisation() {
        assert_cdr_equal(&SensorFrame::new(
            0x0102_0304_0506_0708,
            32_000_000,
            &[0.0, 0.125, 0.25, 0.5, 1.0, 0.01, 0.02, 0.03],
            &[-1.5, 6.25],
        ));
        assert_cdr_equal(&Truth {
            seq: 7,
            stamp_ns: 224_000_000,
            x: -0.52,
            y: 0.18,
            heading: std::f64::consts::FRAC_PI_2,
            linear_speed: 0.0125,
            event: NONE,
            location: 29,
            room: 3,
            kidnapped: 1,
            reserved: [0; 3],
        });
        let mut p = Prediction {
            seq: 3,
            frame_seq: 44,
            stamp_ns: 1_440_000_000,
            task: Task::Locations as u32,
            num_classes: 30,
            winner: 12,
            frames_covered: 10,
            updates: 0x0a0b_0c0d_0e0f_1011,
            ..Default::default()
        };
        for (i, s) in p.scores.iter_mut().enumerate().take(30) {
            *s = i as f32 * 0.1 - 1.0;
        }
        assert_cdr_equal(&p);
        assert_cdr_equal(&WheelCommand {
            seq: 9,
            stamp_ns: 1_797_000_000_000_000_000,
            wheel_speed: [1.25, -0.5],
        });
        assert_cdr_equal(&Label {
            seq: 2,
            stamp_ns: 1_797_000_000_000_000_000,
            first_frame: 1000,
            last_frame: 1499,
            task: Task::Locations as u32,
            label: NONE,
        });
        let mut b = Bodies {
            seq: 11,
            stamp_ns: 330_000_000,
            count: 3,
            ..Default::default()
        };
        for i in 0..3 {
            (b.x[i], b.y[i], b.yaw[i]) = (0.1 * i as f32 - 0.4, 0.3, 1.5);
            b.present[i] = (i != 1) as u8;
        }
        assert_cdr_equal(&b);
    }

    /// The `.msg` files are the other half of the contract: their fields, in order, must give the
    /// same byte size as the Rust type, field by field.
    fn msg_size(definition: &str) -> usize {
        let mut offset = 0;
        for line in definition.lines() {
            let line = line.split('#').next().unwrap().trim();
            if line.is_empty() {
                continue;
            }
            let ty = line.split_whitespace().next().unwrap();
            let (base, count) = match ty.split_once('[') {
                Some((b, n)) => (b, n.trim_end_matches(']').parse::<usize>().unwrap()),
                None => (ty, 1),
            };
            let size = match base {
                "uint8" | "int8" | "bool" => 1,
                "uint16" | "int16" => 2,
                "uint32" | "int32" | "float32" => 4,
                "uint64" | "int64" | "float64" => 8,
                other => panic!("unsupported field type {other}"),
            };
            assert_eq!(offset % size, 0, "field '{line}' would need CDR padding");
            offset += size * count;
        }
        offset
    }

    #[test]
    fn msg_definitions_match_the_rust_layout() {
        assert_eq!(msg_size(SensorFrame::DEFINITION), size_of::<SensorFrame>());
        assert_eq!(msg_size(Truth::DEFINITION), size_of::<Truth>());
        assert_eq!(msg_size(Prediction::DEFINITION), size_of::<Prediction>());
        assert_eq!(
            msg_size(WheelCommand::DEFINITION),
            size_of::<WheelCommand>()
        );
        assert_eq!(msg_size(Label::DEFINITION), size_of::<Label>());
        assert_eq!(msg_size(Bodies::DEFINITION), size_of::<Bodies>());
    }

    #[test]
    fn a_frame_holds_its_ranges_then_its_actuators_and_a_damaged_count_stays_in_bounds() {
        let f = SensorFrame::new(3, 48_000_000, &[0.5; 17], &[0.25]);
        assert_eq!((f.num_ranges, f.num_actuators, f.len()), (17, 1, 18));
        assert_eq!(f.ranges(), &[0.5; 17]);
        assert_eq!(f.actuators(), &[0.25]);
        assert_eq!(f.inputs().len(), 18);
        assert!(f.value[18..].iter().all(|v| *v == 0.0));
        let damaged = SensorFrame {
            num_ranges: 1000,
            num_actuators: u32::MAX,
            ..f
        };
        assert!(!damaged.counts_valid());
        assert_eq!(damaged.inputs().len(), MAX_VALUES);
        assert_eq!(damaged.ranges().len(), MAX_VALUES);
        assert!(damaged.actuators().is_empty());
    }

    #[test]
    #[should_panic(expected = "a frame holds at most")]
    fn a_frame_of_too_many_ranges_is_a_bug_not_a_truncation() {
        SensorFrame::new(0, 0, &[0.0; MAX_RANGES + 1], &[]);
    }

    #[test]
    fn task_names_round_trip() {
        for t in Task::ALL {
            assert_eq!(t.name().parse::<Task>().unwrap(), t);
            assert_eq!(Task::from_wire(t as u32), Some(t));
        }
        assert!("walls".parse::<Task>().is_err());
        assert_eq!(Task::from_wire(3), None);
    }
}
