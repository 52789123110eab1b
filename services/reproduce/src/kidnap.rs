//! The kidnapping analysis (the paper's Fig. 11): in a recording of a live run with the robot
//! teleported now and then (`epuck-sim --kidnap FRAME:POINT`), how long the locations service's
//! predictions take to be right again, in raw frames and in labelled points passed.

use echoloc_schemas::recording::Recording;
use echoloc_schemas::{topic, Task};
use echoloc_trainer::TrainError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Consecutive right predictions that count as having recovered.
pub const RECOVERED_AFTER: usize = 3;

/// One kidnapping and what followed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Kidnapping {
    /// Raw frame (seq) of the first frame sensed at the new place.
    pub frame: u64,
    /// The location label just before it (class index).
    pub from: i32,
    /// The location label at it.
    pub to: i32,
    /// Share of the predictions right over the `window` raw frames before it.
    pub right_before: f64,
    /// Raw frames from the kidnapping to the first of [`RECOVERED_AFTER`] consecutive right
    /// predictions (counted at the last raw frame each covers); None: not within the window.
    pub recovered_after_frames: Option<u64>,
    /// Labelled points the robot reached (label changes) from the kidnapping to that prediction.
    pub points_passed: Option<usize>,
    /// Share of the predictions right over the `window` raw frames after it.
    pub right_after: f64,
}

/// The analysis of one recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KidnapReport {
    /// The recording.
    pub recording: String,
    /// Its `run` metadata (world, seed, kidnap spec, …).
    pub run: std::collections::BTreeMap<String, String>,
    /// Raw frames in the recording.
    pub frames: usize,
    /// `seq` of its first frame (index 0 of `truth` and `predicted`).
    pub first_seq: u64,
    /// Location predictions in it.
    pub predictions: usize,
    /// Raw frames looked at on each side of a kidnapping.
    pub window: u64,
    /// Share of all predictions right.
    pub right_overall: f64,
    /// Every kidnapping, in order.
    pub kidnappings: Vec<Kidnapping>,
    /// Per raw frame: the true location, for the plot.
    #[serde(skip)]
    pub truth: Vec<i32>,
    /// Per raw frame: the prediction covering it (−2: none yet), for the plot.
    #[serde(skip)]
    pub predicted: Vec<i32>,
}

/// Analyses `recording`: its `echoloc/truth` and `echoloc/prediction/locations`, `window` raw
/// frames on each side of every kidnapping.
pub fn analyse(recording: &Path, window: u64) -> Result<KidnapReport, TrainError> {
    let rec = Recording::open(recording)?;
    let truth = rec.read(&topic::truth())?;
    let preds = rec.read(&topic::prediction(Task::Locations))?;
    let bad = |message: String| TrainError::Data {
        path: recording.to_path_buf(),
        message,
    };
    if truth.is_empty() || preds.is_empty() {
        return Err(bad(format!(
            "needs /echoloc/truth and /echoloc/prediction/locations; it has {} truth and {} \
             location predictions",
            truth.len(),
            preds.len()
        )));
    }
    // Truth by seq (a gap leaves −1: not scored). The seqs come from a file: they must grow
    // (a simulator restarted without its predecessor's stream starts again at 0), and the frames
    // they span must be mostly there (a wild seq would make the index absurdly long).
    if let Some(i) = (1..truth.len()).find(|&i| truth[i].seq <= truth[i - 1].seq) {
        return Err(bad(format!(
            "echoloc/truth seq goes from {} back to {} at message {i}: two streams in one recording (a simulator that restarted from scratch); analyse a recording of one run",
            truth[i - 1].seq,
            truth[i].seq
        )));
    }
    let first = truth[0].seq;
    let span = truth[truth.len() - 1].seq - first + 1;
    if span > 2 * truth.len() as u64 {
        return Err(bad(format!(
            "echoloc/truth has {} messages spread over seqs {first}..={} ({span} frames): more than half of them missing, nothing to analyse",
            truth.len(),
            first + span - 1
        )));
    }
    let n = span as usize;
    let mut label = vec![-1i32; n];
    let mut kidnapped = vec![false; n];
    for t in &truth {
        let i = (t.seq - first) as usize;
        label[i] = t.label(Task::Locations);
        kidnapped[i] = t.kidnapped != 0;
    }
    let mut predicted = vec![-2i32; n];
    // (raw index of the last frame it covers, whether it was right) per prediction
    let mut scored = Vec::with_capacity(preds.len());
    for p in &preds {
        // The raw frames it covers, as indices from `first` (a prediction of frames before the
        // truth starts, or after it ends, or with impossible fields, is not scored).
        let Some(covered) = p.raw_frames() else {
            continue;
        };
        let Some(end) = p
            .frame_seq
            .checked_sub(first)
            .map(|e| e as usize)
            .filter(|e| *e < n)
        else {
            continue;
        };
        let start = covered.start().saturating_sub(first) as usize;
        predicted[start..=end].fill(p.winner);
        scored.push((end as u64, p.winner == label[end]));
    }
    let share = |lo: u64, hi: u64| {
        let v: Vec<bool> = scored
            .iter()
            .filter(|(e, _)| *e >= lo && *e < hi)
            .map(|(_, r)| *r)
            .collect();
        v.iter().filter(|r| **r).count() as f64 / v.len().max(1) as f64
    };
    let mut kidnappings = Vec::new();
    for i in 1..n {
        let starts = kidnapped[i] && !kidnapped[i - 1];
        if !starts {
            continue;
        }
        let k = i as u64;
        let after: Vec<&(u64, bool)> = scored
            .iter()
            .filter(|(e, _)| *e >= k && *e < k + window)
            .collect();
        let recovered = after
            .windows(RECOVERED_AFTER)
            .find(|w| w.iter().all(|(_, r)| *r))
            .map(|w| w[0].0);
        let points_passed = recovered.map(|r| {
            (i..=r as usize)
                .filter(|j| *j > i && label[*j] != label[*j - 1])
                .count()
        });
        kidnappings.push(Kidnapping {
            frame: first + k,
            from: label[i - 1],
            to: label[i],
            right_before: share(k.saturating_sub(window), k),
            recovered_after_frames: recovered.map(|r| r - k),
            points_passed,
            right_after: share(k, k + window),
        });
    }
    if kidnappings.is_empty() {
        return Err(bad(
            "no kidnapping in it (no frame with truth.kidnapped set): record with \
             epuck-sim --kidnap FRAME:POINT"
                .into(),
        ));
    }
    let run = rec.run_info()?;
    Ok(KidnapReport {
        recording: recording.display().to_string(),
        run,
        frames: truth.len(),
        first_seq: first,
        predictions: scored.len(),
        window,
        right_overall: share(0, n as u64),
        kidnappings,
        truth: label,
        predicted,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use echoloc_schemas::recording::RecordingOptions;
    use echoloc_schemas::{Prediction, Truth};

    /// A recording of `n` frames at location seq/100 (a new point every 100 frames), kidnapped
    /// at frame 500 to location 20, with d_t = 10 predictions that are right except for the
    /// frames in `wrong`.
    fn recording(dir: &Path, n: u64, wrong: std::ops::Range<u64>) -> std::path::PathBuf {
        let path = dir.join("k.mcap");
        let mut w = RecordingOptions::new().create(&path).unwrap();
        let tc = w.channel(&topic::truth()).unwrap();
        let pc = w.channel(&topic::prediction(Task::Locations)).unwrap();
        let loc = |s: u64| {
            if s < 500 {
                (s / 100) as i32
            } else {
                20 + ((s - 500) / 100) as i32
            }
        };
        for s in 0..n {
            let t = Truth {
                seq: s,
                stamp_ns: (s + 1) * 64_000_000,
                location: loc(s),
                kidnapped: (500..600).contains(&s) as u8,
                ..Default::default()
            };
            w.write(tc, &t).unwrap();
            if s % 10 == 9 {
                let p = Prediction {
                    seq: s / 10,
                    frame_seq: s,
                    task: Task::Locations as u32,
                    num_classes: 30,
                    frames_covered: 10,
                    winner: if wrong.contains(&s) { 3 } else { loc(s) },
                    ..Default::default()
                };
                w.write(pc, &p).unwrap();
            }
        }
        w.finish().unwrap();
        path
    }

    #[test]
    fn recovery_is_the_first_of_three_right_predictions_after_the_kidnapping() {
        let dir = tempfile::tempdir().unwrap();
        // Every prediction covering frames 500..750 is wrong, every later one right.
        let path = recording(dir.path(), 1500, 500..750);
        let r = analyse(&path, 400).unwrap();
        assert_eq!(r.kidnappings.len(), 1);
        let k = &r.kidnappings[0];
        assert_eq!((k.frame, k.from, k.to), (500, 4, 20));
        assert_eq!(k.right_before, 1.0);
        // The first right prediction covers frames 750..=759: 259 frames after the kidnapping.
        assert_eq!(k.recovered_after_frames, Some(259));
        // Labels changed at 600 and 700 between the kidnapping and frame 759.
        assert_eq!(k.points_passed, Some(2));
        assert_eq!(k.right_after, 15.0 / 40.0);
        assert_eq!(r.predicted[755], 22);
        assert_eq!(r.predicted[505], 3);
    }

    #[test]
    fn no_recovery_within_the_window_is_reported_as_such() {
        let dir = tempfile::tempdir().unwrap();
        let path = recording(dir.path(), 1500, 500..1500);
        let k = &analyse(&path, 400).unwrap().kidnappings[0];
        assert_eq!((k.recovered_after_frames, k.points_passed), (None, None));
        assert_eq!(k.right_after, 0.0);
    }

    /// Truth seqs from a file: one that goes back (two streams) or spans far more frames than
    /// it holds is refused with what it is, not indexed (before: a wrapped subtraction, then an
    /// abort on a huge allocation).
    #[test]
    fn truth_seqs_that_go_back_or_leap_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        for (seqs, expect) in [
            (vec![0u64, 1, 2, 0, 1], "back to 0 at message 3"),
            (vec![5, 6, 6], "back to 6 at message 2"),
            (vec![0, 1, u64::MAX / 2], "more than half of them missing"),
        ] {
            let path = dir.path().join("bad.mcap");
            let mut w = RecordingOptions::new().create(&path).unwrap();
            let tc = w.channel(&topic::truth()).unwrap();
            let pc = w.channel(&topic::prediction(Task::Locations)).unwrap();
            for s in &seqs {
                w.write(
                    tc,
                    &Truth {
                        seq: *s,
                        ..Default::default()
                    },
                )
                .unwrap();
            }
            w.write(pc, &Prediction::default()).unwrap();
            w.finish().unwrap();
            let e = analyse(&path, 400).unwrap_err().to_string();
            assert!(
                e.contains(expect) && e.contains("bad.mcap"),
                "{seqs:?}: {e}"
            );
        }
    }

    #[test]
    fn a_recording_without_predictions_or_kidnappings_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.mcap");
        let mut w = RecordingOptions::new().create(&path).unwrap();
        let tc = w.channel(&topic::truth()).unwrap();
        w.write(tc, &Truth::default()).unwrap();
        w.finish().unwrap();
        let e = analyse(&path, 100).unwrap_err().to_string();
        assert!(
            e.contains("t.mcap") && e.contains("prediction/locations"),
            "{e}"
        );
    }
}
