//! The one source trait: the simulator, the hardware bridge and replay all produce frames
//! through it, so nothing downstream knows which one runs.

use crate::msg::{SensorFrame, Truth};

/// One step of a source: what the robot sensed and, where known, the ground truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourceFrame {
    /// The sensor frame.
    pub sensors: SensorFrame,
    /// Ground truth, from a simulator or a recording that has it.
    pub truth: Option<Truth>,
}

/// A producer of frames. Time is the source's own (physics time, recorded time, robot time).
pub trait FrameSource {
    /// The error type of the source.
    type Error: std::error::Error + Send + Sync + 'static;

    /// Prepares the source (connects, loads, resets). Called once before [`FrameSource::next`].
    fn start(&mut self) -> Result<(), Self::Error>;

    /// The next frame, or `None` when the source has no more.
    fn next(&mut self) -> Result<Option<SourceFrame>, Self::Error>;

    /// Releases what the source holds. Called once at the end, also after an error.
    fn stop(&mut self) -> Result<(), Self::Error>;
}
