//! Training data: the sensor and truth streams of recordings, joined by `seq` and checked.

use crate::TrainError;
use echoloc_schemas::recording::Recording;
use echoloc_schemas::{topic, Robot, SensorFrame, Task, Truth};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// One recording's frames with their labels for a task, in stream order.
#[derive(Debug, Clone)]
pub struct Segment {
    /// The recording.
    pub path: PathBuf,
    /// Raw sensor frames.
    pub frames: Vec<SensorFrame>,
    /// The truth of each frame (same index).
    pub truth: Vec<Truth>,
    /// Gaps in the sensor stream's `seq` (frames lost before recording).
    pub gaps: u64,
    /// Frames missing in those gaps.
    pub missing: u64,
    /// The recording's `run` metadata (world, seed, …).
    pub run: BTreeMap<String, String>,
    /// The robot its frames are from (every frame has its layout).
    pub robot: Robot,
}

impl Segment {
    /// The class label of every frame for `task` (−1: no event / outside every room).
    pub fn labels(&self, task: Task) -> Vec<i32> {
        self.truth.iter().map(|t| t.label(task)).collect()
    }
}

/// Reads a recording's sensors and truth and joins them by `seq`. Errors name the file: a
/// missing topic, a frame whose `seq` has no truth, a NaN or infinite value.
pub fn load(path: &Path) -> Result<Segment, TrainError> {
    load_segments(&[path.to_path_buf()])
}

/// [`load`] for a recording in segments (a recorder restarted: `run.mcap`, `run.1.mcap`, …;
/// see `echoloc_schemas::recording::segments`), read as one stream.
pub fn load_segments(paths: &[PathBuf]) -> Result<Segment, TrainError> {
    use echoloc_schemas::recording::read_segments;
    let path = paths.first().ok_or_else(|| TrainError::Data {
        path: PathBuf::new(),
        message: "no recording given".into(),
    })?;
    let rec = Recording::open(path)?;
    for p in paths {
        if !Recording::open(p)?.settled()?.is_complete() {
            tracing::warn!(
                path = %p.display(),
                "recording was not finished (a crash?): using it up to its last complete chunk"
            );
        }
    }
    let (robot, frames) = echoloc_schemas::recording::read_robot_frames(paths, &topic::sensors())?;
    let frames = frames.messages;
    let truth = read_segments(paths, &topic::truth())?.messages;
    let bad = |message: String| TrainError::Data {
        path: path.to_path_buf(),
        message,
    };
    if frames.is_empty() {
        return Err(bad(format!(
            "no messages on {} (topics: {:?})",
            topic::sensors().mcap_topic(),
            rec.topics()?.keys().collect::<Vec<_>>()
        )));
    }
    if truth.is_empty() {
        return Err(bad(format!(
            "no messages on {}: training needs the ground truth of a simulated run",
            topic::truth().mcap_topic()
        )));
    }
    let by_seq: HashMap<u64, Truth> = truth.iter().map(|t| (t.seq, *t)).collect();
    let mut joined = Vec::with_capacity(frames.len());
    let (mut gaps, mut missing) = (0u64, 0u64);
    for (i, f) in frames.iter().enumerate() {
        let t = by_seq.get(&f.seq).ok_or_else(|| {
            bad(format!(
                "sensor frame seq {} (message {i} of {}) has no truth with that seq",
                f.seq,
                topic::sensors().mcap_topic()
            ))
        })?;
        if t.stamp_ns != f.stamp_ns {
            return Err(bad(format!(
                "seq {}: sensor stamp {} ns but truth stamp {} ns",
                f.seq, f.stamp_ns, t.stamp_ns
            )));
        }
        if let Some((k, v)) = f.inputs().iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(bad(format!(
                "seq {}: value[{k}] ({} of robot {}) is {v}, expected a finite value",
                f.seq,
                robot.value_names()[k],
                robot.name
            )));
        }
        if i > 0 {
            let prev = frames[i - 1].seq;
            if f.seq > prev + 1 {
                gaps += 1;
                missing += f.seq - prev - 1;
            } else if f.seq <= prev {
                return Err(bad(format!(
                    "seq goes from {prev} back to {} at message {i}: more than one run in one file?",
                    f.seq
                )));
            }
        }
        joined.push(*t);
    }
    if gaps > 0 {
        tracing::warn!(path = %path.display(), gaps, missing, "the sensor stream has gaps");
    }
    let run = rec.run_info()?;
    Ok(Segment {
        path: path.to_path_buf(),
        frames,
        truth: joined,
        gaps,
        missing,
        run,
        robot,
    })
}

/// The one robot of `segments`: every recording trained on together must come from the same
/// robot with the same sensors (a model takes one robot's frames).
pub fn robot_of(segments: &[Segment]) -> Result<Robot, TrainError> {
    let first = segments.first().ok_or_else(|| TrainError::Data {
        path: PathBuf::new(),
        message: "no recording given".into(),
    })?;
    for s in &segments[1..] {
        if let Some(d) = s.robot.difference(&first.robot) {
            return Err(TrainError::Data {
                path: s.path.clone(),
                message: format!(
                    "its frames are from robot {}, those of {} from robot {} ({d}): one model \
                     takes one robot's frames",
                    s.robot.summary(),
                    first.path.display(),
                    first.robot.summary()
                ),
            });
        }
    }
    Ok(first.robot.clone())
}
