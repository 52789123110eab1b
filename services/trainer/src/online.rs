//! Online learning offline (`trainer learn`): the inference service's learner
//! ([`echoloc_reservoir::learner`]) run over recordings, for two things.
//!
//! - **The live run's replay** (`follow`): each block is learned up to the update count its
//!   recorded prediction carries, then predicted, and the scores must equal the recorded ones
//!   bit for bit. That is the check that a live learning service did what its code says.
//! - **Measurement**: accuracy over time (each block predicted before it is learned, scored on
//!   every raw frame, as the trainer scores), from a model's readout or from nothing, with
//!   recordings learned first without being scored (`pretrain`), optionally without the frames
//!   of one room (a readout that never saw that room's points).

use crate::data::{self, Segment};
use crate::protocol::Confusion;
use crate::TrainError;
use echoloc_reservoir::learner::{LearnCounts, Learner, Start};
use echoloc_reservoir::model::Model;
use echoloc_reservoir::rls::RlsSettings;
use echoloc_schemas::recording::read_segments;
use echoloc_schemas::{topic, Label, Prediction, Task};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// What teaches the learner in a recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Teaching {
    /// The recorded ground truth.
    Truth,
    /// The recorded `/echoloc/teach/<task>` labels.
    Labels,
}

/// Settings of a replay.
#[derive(Debug, Clone)]
pub struct LearnSettings {
    /// From the model's readout or from nothing.
    pub start: Start,
    /// The RLS settings (δ: see `delta`).
    pub rls: RlsSettings,
    /// δ; `None`: the model's λ (1 without one), as the service chooses it.
    pub delta: Option<f64>,
    /// What teaches.
    pub teaching: Teaching,
    /// Recordings learned from first, not scored.
    pub pretrain: Vec<PathBuf>,
    /// In the pretraining recordings, frames in this room (its index) are not taught.
    pub pretrain_skip_room: Option<i32>,
    /// Compare with the recordings' predictions (a live learning run's replay).
    pub follow: bool,
    /// Raw frames per point of the accuracy curve.
    pub window: usize,
    /// Write the learned readout here at the end (a model file, as the service's snapshot).
    pub snapshot: Option<PathBuf>,
    /// A held-out recording: at each point of the curve the readout as learned so far is
    /// scored on it (never learned from), from x = 0 as `trainer eval` scores a model.
    pub held_out: Option<PathBuf>,
}

/// One point of the accuracy curve.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CurvePoint {
    /// Raw frames scored up to the end of the window (all scored recordings, in order).
    pub frames: usize,
    /// The readout's updates at the end of the window.
    pub updates: u64,
    /// Share of the window's raw frames predicted right (before their block was learned).
    pub accuracy: f64,
    /// The same for the frames of the skipped room (`None`: none in the window, or no room
    /// skipped).
    pub skipped_room_accuracy: Option<f64>,
    /// The readout as learned at the end of the window, scored on the held-out recording.
    pub held_out_accuracy: Option<f64>,
    /// The same on the held-out frames in the skipped room.
    pub held_out_skipped_room_accuracy: Option<f64>,
}

/// A held-out recording's reservoir states (from x = 0) and its raw labels per block.
struct HeldOut {
    states: Vec<f32>,
    /// Per block: its raw frames' labels and rooms.
    labels: Vec<Vec<(i32, i32)>>,
}

impl HeldOut {
    fn load(path: &Path, model: &Model) -> Result<HeldOut, TrainError> {
        let seg = data::load(path)?;
        if let Some(d) = model.robot.difference(&seg.robot) {
            return Err(TrainError::Data {
                path: path.to_path_buf(),
                message: format!("its frames are from another robot than the model's ({d})"),
            });
        }
        let blocks = echoloc_downsampler::downsample(&seg.frames, model.d_t).map_err(|e| {
            TrainError::Config {
                field: "d-t".into(),
                message: e.to_string(),
            }
        })?;
        let ranges = echoloc_downsampler::block_ranges(&seg.frames, &blocks);
        let (labels, rooms) = (seg.labels(model.task), seg.labels(Task::Rooms));
        let mut predictor = model.predictor();
        let mut states = Vec::new();
        let mut per_block = Vec::new();
        for (b, r) in blocks.iter().zip(ranges) {
            predictor.step(b.frame.inputs());
            states.extend_from_slice(predictor.output());
            per_block.push(
                labels[r.clone()]
                    .iter()
                    .copied()
                    .zip(rooms[r].iter().copied())
                    .collect(),
            );
        }
        Ok(HeldOut {
            states,
            labels: per_block,
        })
    }

    /// (accuracy, accuracy in `room`) of the learner's readout now.
    fn score(&self, learner: &Learner, room: Option<i32>) -> (f64, Option<f64>) {
        let n = learner.model().reservoir.neurons();
        let mut scores = vec![0.0; echoloc_schemas::MAX_CLASSES];
        let (mut all, mut right, mut in_room, mut room_right) = (0usize, 0usize, 0usize, 0usize);
        for (x, frames) in self.states.chunks_exact(n).zip(&self.labels) {
            let w = learner.classify(x, &mut scores).map_or(-1, |c| c as i32);
            for (t, r) in frames {
                all += 1;
                right += (*t == w) as usize;
                if room == Some(*r) {
                    in_room += 1;
                    room_right += (*t == w) as usize;
                }
            }
        }
        (
            right as f64 / all.max(1) as f64,
            (in_room > 0).then(|| room_right as f64 / in_room as f64),
        )
    }
}

/// The replay's comparison with a live run's predictions.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Followed {
    /// Predictions compared.
    pub compared: u64,
    /// Of those, equal in every score's bits and the winner.
    pub equal: u64,
    /// Blocks the recording has no prediction for.
    pub unpredicted: u64,
    /// The first difference, described.
    pub first_difference: Option<String>,
    /// The block at which the live learner's count of updates went back: it restarted and
    /// went on from a snapshot, so it learned other blocks than a replay can know. Blocks from
    /// there on are not compared.
    pub restart_at: Option<u64>,
    /// Blocks not compared because of that restart.
    pub not_followed: u64,
}

/// What a replay gives.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LearnOutput {
    /// Share of the scored raw frames predicted right, each before its block was learned.
    pub performance: f64,
    /// Raw frames scored.
    pub frames: usize,
    /// Accuracy over time.
    pub curve: Vec<CurvePoint>,
    /// What the learner did (pretraining included).
    pub counts: LearnCounts,
    /// Classes known at the end.
    pub classes: usize,
    /// δ used.
    pub delta: f64,
    /// With a held-out recording: the point before the first scored recording (after any
    /// pretraining; `accuracy` is 0, nothing scored yet).
    pub held_out_at_start: Option<CurvePoint>,
    /// With `follow`: the comparison.
    pub followed: Option<Followed>,
    /// Time of one update (learning one block), µs: p50 and max.
    pub update_us: (f64, f64),
    /// Time of one prediction (reservoir step and readout), µs: p50 and max.
    pub predict_us: (f64, f64),
}

/// The labels of one recording's teaching, in frame order: (first frame, last frame, label).
fn lessons(
    seg: &Segment,
    paths: &[PathBuf],
    task: Task,
    teaching: Teaching,
    skip_room: Option<i32>,
) -> Result<Vec<(u64, u64, i32)>, TrainError> {
    Ok(match teaching {
        Teaching::Truth => seg
            .truth
            .iter()
            .filter(|t| skip_room.is_none_or(|r| t.room != r))
            .map(|t| (t.seq, t.seq, t.label(task)))
            .collect(),
        Teaching::Labels => {
            let labels: Vec<Label> = read_segments(paths, &topic::teach(task))?.messages;
            labels
                .iter()
                .filter(|l| l.task == task as u32)
                .map(|l| (l.first_frame, l.last_frame, l.label))
                .collect()
        }
    })
}

/// Runs the learner of `model_path` over `recordings` (each a list of segments) as `settings`
/// say.
pub fn learn(
    model_path: &Path,
    recordings: &[Vec<PathBuf>],
    settings: &LearnSettings,
) -> Result<LearnOutput, TrainError> {
    let model = Model::load(model_path)?;
    let task = model.task;
    let d_t = model.d_t;
    let delta = settings
        .delta
        .unwrap_or_else(|| echoloc_reservoir::learner::default_delta(&model));
    let rls = RlsSettings {
        delta,
        ..settings.rls
    };
    let classes = model.class_names.len();
    let bad_config = |field: &str, message: String| TrainError::Config {
        field: field.into(),
        message,
    };
    // A snapshot of a learning service continues where it stopped.
    let mut learner = Learner::open(model_path, model.clone(), settings.start, rls)
        .map_err(|e| bad_config("model", e.to_string()))?;
    let mut update_ns = Vec::new();
    let mut predict_ns = Vec::new();
    // Sized for any class a learner may add (a model of no known world may learn up to 64).
    let mut confusion = Confusion::new(classes.max(echoloc_schemas::MAX_CLASSES));
    let mut curve = Vec::new();
    let mut window = (0usize, 0usize, 0usize, 0usize); // frames, right, room frames, room right
    let mut followed = settings.follow.then(Followed::default);
    if settings.pretrain_skip_room.is_some() && settings.pretrain.is_empty() {
        return Err(bad_config(
            "pretrain-skip-room",
            "is for the pretraining recordings: give --pretrain".into(),
        ));
    }
    let mut skipped_frames = 0usize;
    let held_out = match &settings.held_out {
        Some(p) => Some(HeldOut::load(p, &model)?),
        None => None,
    };
    let pretrain: Vec<Vec<PathBuf>> = settings.pretrain.iter().map(|p| vec![p.clone()]).collect();
    let phases = pretrain
        .iter()
        .map(|p| (p, false))
        .chain(recordings.iter().map(|r| (r, true)));
    let mut held_out_at_start = None;
    for (paths, scored) in phases {
        if scored && held_out_at_start.is_none() {
            held_out_at_start = held_out.as_ref().map(|h| {
                let (a, r) = h.score(&learner, settings.pretrain_skip_room);
                CurvePoint {
                    frames: 0,
                    updates: learner.updates(),
                    accuracy: 0.0,
                    skipped_room_accuracy: None,
                    held_out_accuracy: Some(a),
                    held_out_skipped_room_accuracy: r,
                }
            });
        }
        let path = paths.first().cloned().unwrap_or_default();
        let seg = data::load_segments(paths)?;
        if let Some(d) = model.robot.difference(&seg.robot) {
            return Err(TrainError::Data {
                path,
                message: format!(
                    "its frames are from robot {}, but the model {} is for robot {} ({d})",
                    seg.robot.summary(),
                    model_path.display(),
                    model.robot.summary()
                ),
            });
        }
        if let Some(theirs) = echoloc_world::identity::WorldId::from_provenance(&model.provenance) {
            let ours = crate::recorded_world_id(&path, &seg.run);
            if let Err(message) = ours.check_model(&theirs) {
                return Err(TrainError::Data { path, message });
            }
        }
        let skip = if scored {
            None
        } else {
            settings.pretrain_skip_room
        };
        if let Some(room) = skip {
            skipped_frames += seg.truth.iter().filter(|t| t.room == room).count();
        }
        if let (true, Some(room)) = (scored, settings.pretrain_skip_room) {
            if skipped_frames == 0 {
                return Err(bad_config(
                    "pretrain-skip-room",
                    format!("room {room}: no frame of the pretraining recordings is in it"),
                ));
            }
        }
        let lessons = lessons(&seg, paths, task, settings.teaching, skip)?;
        let recorded: HashMap<u64, Prediction> = if scored && settings.follow {
            read_segments(paths, &topic::prediction(task))?
                .messages
                .into_iter()
                .map(|p| (p.seq, p))
                .collect()
        } else {
            HashMap::new()
        };
        if scored && settings.follow && recorded.is_empty() {
            return Err(TrainError::Data {
                path,
                message: format!(
                    "no {} in it to follow (a recording of a live learning run has them)",
                    topic::prediction(task).mcap_topic()
                ),
            });
        }
        let labels = seg.labels(task);
        let rooms = seg.labels(Task::Rooms);
        let blocks = echoloc_downsampler::downsample(&seg.frames, d_t)
            .map_err(|e| bad_config("d-t", e.to_string()))?;
        let ranges = echoloc_downsampler::block_ranges(&seg.frames, &blocks);
        learner.restart_stream();
        let mut next_lesson = 0;
        let mut last_live_updates = 0u64;
        for (b, r) in blocks.iter().zip(ranges) {
            // What teaches frames up to this block's end is known before it is predicted.
            while let Some(&(first, last, label)) = lessons.get(next_lesson) {
                if first > b.last_seq {
                    break;
                }
                next_lesson += 1;
                if let Err(e) = learner.teach(first, last, label) {
                    tracing::warn!(path = %path.display(), "label refused: {e}");
                }
            }
            let seq = b.frame.seq;
            let mut live = recorded.get(&seq);
            if let (Some(f), Some(p)) = (followed.as_mut(), live) {
                if f.restart_at.is_none() && p.updates < last_live_updates {
                    f.restart_at = Some(seq);
                }
                last_live_updates = p.updates;
                if f.restart_at.is_some() {
                    f.not_followed += 1;
                    live = None;
                }
            }
            if settings.follow && scored {
                // Learn exactly what the live learner had learned when it predicted.
                match live {
                    Some(p) => {
                        timed(&mut update_ns, || learner.apply(Some(p.updates)));
                    }
                    None => {
                        // Not recorded (or not followed): the next recorded prediction's count
                        // says how far to learn.
                        if let Some(f) = followed.as_mut().filter(|f| f.restart_at.is_none()) {
                            f.unpredicted += 1;
                        }
                    }
                }
            }
            let updates = learner.updates();
            let t0 = std::time::Instant::now();
            let (s, w) = learner.predict(seq, b.frame.inputs());
            predict_ns.push(t0.elapsed().as_nanos() as u64);
            let w = w.map_or(-1, |c| c as i32);
            if let (Some(f), Some(p)) = (followed.as_mut(), live) {
                f.compared += 1;
                let same_scores = p.num_classes as usize == s.len()
                    && s.iter()
                        .zip(&p.scores)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                if same_scores && p.winner == w && p.updates == updates {
                    f.equal += 1;
                } else if f.first_difference.is_none() {
                    f.first_difference = Some(format!(
                        "block {seq}: live {} classes, winner {}, after {} updates; replay {} classes, winner {w}, after {updates} updates{}",
                        p.num_classes,
                        p.winner,
                        p.updates,
                        s.len(),
                        if same_scores { "" } else { "; the scores differ" }
                    ));
                }
            }
            if !settings.follow || !scored {
                timed(&mut update_ns, || learner.apply(None));
            }
            if !scored {
                continue;
            }
            for (t, room) in labels[r.clone()].iter().zip(&rooms[r.clone()]) {
                confusion.add(*t, w, 1);
                window.0 += 1;
                window.1 += (*t == w) as usize;
                if settings.pretrain_skip_room == Some(*room) {
                    window.2 += 1;
                    window.3 += (*t == w) as usize;
                }
                if window.0 == settings.window {
                    let (h, hr) = held_out.as_ref().map_or((None, None), |h| {
                        let (a, r) = h.score(&learner, settings.pretrain_skip_room);
                        (Some(a), r)
                    });
                    curve.push(CurvePoint {
                        held_out_accuracy: h,
                        held_out_skipped_room_accuracy: hr,
                        frames: curve.len() * settings.window + window.0,
                        updates: learner.updates(),
                        accuracy: window.1 as f64 / window.0 as f64,
                        skipped_room_accuracy: (window.2 > 0)
                            .then(|| window.3 as f64 / window.2 as f64),
                    });
                    window = (0, 0, 0, 0);
                }
            }
        }
        // What is left of the teaching (after the last whole block) changes nothing.
    }
    if let Some(path) = &settings.snapshot {
        learner
            .save_snapshot(path)
            .map_err(|e| bad_config("snapshot", e.to_string()))?;
    }
    let frames = confusion.counts.iter().flatten().sum::<u64>() as usize;
    let p = |v: &mut Vec<u64>| {
        v.sort_unstable();
        (
            v.get(v.len() / 2).map_or(0.0, |x| *x as f64 / 1e3),
            v.last().map_or(0.0, |x| *x as f64 / 1e3),
        )
    };
    Ok(LearnOutput {
        performance: confusion.accuracy(),
        frames,
        curve,
        counts: learner.counts(),
        classes: learner.classes(),
        delta,
        held_out_at_start,
        followed,
        update_us: p(&mut update_ns),
        predict_us: p(&mut predict_ns),
    })
}

/// Runs `f` (which learns some blocks) and records its time per block learned.
fn timed(ns: &mut Vec<u64>, mut f: impl FnMut() -> usize) {
    let t0 = std::time::Instant::now();
    let n = f();
    if n > 0 {
        let per = t0.elapsed().as_nanos() as u64 / n as u64;
        ns.extend(std::iter::repeat_n(per, n));
    }
}
