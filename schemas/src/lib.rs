//! # echoloc-schemas: the wire and recording contract
//!
//! Everything two echoloc processes must agree on lives here:
//! - [`msg`]: the fixed-size `#[repr(C)]` message types ([`SensorFrame`], [`Truth`],
//!   [`Prediction`]), whose bytes are also their CDR encoding; their ROS 2 mirrors are the
//!   `.msg` files of the `echoloc_msgs` package in `schemas/echoloc_msgs/`.
//! - [`robot`]: what a robot is (its range sensors and actuators), described once and carried
//!   with its data: in the sensor topic's attributes, the recording and the model file.
//! - [`topic`]: the topic names, as typed values.
//! - [`bus`]: the one function per topic that opens its iceoryx2 services with the agreed
//!   settings, and publishers/subscribers that count sequence gaps.
//! - [`recording`]: writing and reading those messages as MCAP (`ros2` profile, `cdr`).
//! - [`source`]: the trait every frame source (simulator, hardware, replay) implements.
//! - [`health`]: the run's health as its supervisor judges it, for the run's processes.
//! - [`progress`]: each stage's progress record in shared memory (health for the supervisor,
//!   state for a restarted instance), over [`shm`].
//!
//! ```no_run
//! use echoloc_schemas::{bus, topic, SensorFrame};
//! let config = bus::config(Some("demo_"))?;
//! let node = bus::node(&config, "example")?;
//! let stream = bus::Stream::new(0);
//! let channel = topic::sensors().create(&node, bus::Delivery::Live, &[], stream)?;
//! let publisher = channel.publisher(bus::PublisherOptions::new(std::time::Duration::from_secs(10)))?;
//! publisher.send(&SensorFrame::default())?;
//! # Ok::<(), bus::BusError>(())
//! ```
#![warn(missing_docs)]

pub mod blocks;
pub mod bus;
pub mod health;
pub mod msg;
pub mod progress;
pub mod recording;
pub mod retained;
pub mod robot;
pub mod shm;
pub mod source;
pub mod stats;
pub mod topic;

pub use msg::{
    Bodies, Label, Message, Prediction, SensorFrame, Task, Truth, WheelCommand, MAX_BODIES,
    MAX_CLASSES, NONE,
};
pub use robot::{Robot, MAX_ACTUATORS, MAX_RANGES, MAX_VALUES};
pub use source::{FrameSource, SourceFrame};
pub use topic::Topic;
