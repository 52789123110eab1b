//! # echoloc-epuck-bridge: a real e-puck2 in place of the simulator
//!
//! `epuck-bridge --wifi 192.168.1.42:1000` (or `--serial /dev/rfcomm0`) talks to an e-puck2 and
//! publishes `echoloc/sensors` with exactly the simulator's semantics, so the downsamplers,
//! inference services and recorder run unchanged: proximity in [0, 1] through the robot's
//! calibration onto the simulator's IR curve ([`calibration`]), wheel speeds in rad/s from the
//! wheel encoders. One exchange per frame period ([`bridge`]); an outage is a gap in `seq`, never
//! a made-up frame. It can drive the wheels with a built-in explorer ([`explorer`]).
//!
//! [`protocol`] holds both wire protocols byte for byte, [`link`] the TCP and serial links, and
//! [`fake`] a fake robot (TCP server or pty) for tests and for trying it all without a robot.
#![warn(missing_docs)]

pub mod bridge;
pub mod calibration;
pub mod explorer;
pub mod fake;
pub mod link;
pub mod protocol;
