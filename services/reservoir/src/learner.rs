//! A reservoir that learns its readout while it predicts: the inference service's
//! `--learn` mode and the trainer's offline replay (`trainer learn`) both run this.
//!
//! Each downsampled block is predicted first, with the readout as it is, and its reservoir
//! state is held; a teaching label for raw frames later completes the block's label (the
//! [`majority`] of its d_t raw labels, as the trainer labels blocks), and the block is learned
//! ([`Rls::update`]). "Predict, then learn" makes every prediction a test on a block the
//! readout had not learned: the learner's own accuracy ([`LearnCounts::right`]) is honest
//! without any ground truth.
//!
//! Order makes it reproducible: labels cover frames in order, so blocks are learned in block
//! order, and a prediction's [`Prediction::updates`](echoloc_schemas::Prediction::updates)
//! says how many it had learned. An offline replay that learns the same labelled blocks up to
//! each prediction's count ([`Learner::apply`] with a limit) reproduces every prediction bit for
//! bit, however late the labels came live, as long as none came too late to be held
//! ([`LearnCounts::late`]).
//!
//! What it refuses, changing nothing and counting it ([`TeachError`]): a label for frames
//! before ones already labelled, an empty or too long range, a class beyond what the readout
//! may hold.

use crate::esn::State;
use crate::model::{Model, ModelError};
use crate::readout::winner;
use crate::rls::{Rls, RlsSettings, RlsState};
use crate::ReservoirError;
use echoloc_schemas::blocks::majority;
use safetensors::tensor::Dtype;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};

/// Predicted blocks whose states are held for their labels: a label completing a block this
/// many blocks or more behind the newest prediction comes too late and is counted, not learned.
pub const HELD_BLOCKS: usize = 256;
/// Labelled blocks that may wait for their block's prediction (labels may run ahead of the
/// downsampled stream, as the simulator's truth does): beyond it they are counted, not learned.
pub const QUEUED_BLOCKS: usize = 4096;

/// How a learner starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// From the model's trained readout (its classes known, its weights the prior).
    Model,
    /// From nothing: no class known; the model gives only its reservoir and normalisation.
    Scratch,
}

impl Start {
    /// Its name in flags and provenance.
    pub fn name(self) -> &'static str {
        match self {
            Start::Model => "model",
            Start::Scratch => "scratch",
        }
    }
}

impl std::str::FromStr for Start {
    type Err = String;
    fn from_str(s: &str) -> Result<Start, String> {
        match s {
            "model" => Ok(Start::Model),
            "scratch" => Ok(Start::Scratch),
            _ => Err(format!("'{s}': expected 'model' or 'scratch'")),
        }
    }
}

/// A teaching label that was refused (nothing changed).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TeachError {
    /// It labels frames before (or overlapping) ones already labelled.
    #[error("label for frames {first}..={last}: frames up to {labelled} are already labelled (labels must cover frames in order)")]
    OutOfOrder {
        /// Its first frame.
        first: u64,
        /// Its last frame.
        last: u64,
        /// The last frame labelled before it.
        labelled: u64,
    },
    /// Its range is empty or longer than a learner can queue.
    #[error("label for frames {first}..={last}: expected first <= last and at most {max} frames")]
    Range {
        /// Its first frame.
        first: u64,
        /// Its last frame.
        last: u64,
        /// The most frames one label may cover.
        max: u64,
    },
    /// It names a class the readout cannot hold.
    #[error("label {label}: expected -1 (none) or a class from 0 to {} ({max} classes{why})", .max - 1)]
    Class {
        /// The label.
        label: i32,
        /// The classes the readout may hold.
        max: usize,
        /// Why that many.
        why: &'static str,
    },
}

/// What a learner did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LearnCounts {
    /// Blocks learned (the readout's updates).
    pub taught: u64,
    /// Of those, the blocks whose prediction, made before learning them, was right.
    pub right: u64,
    /// Labelled blocks whose prediction was no longer held ([`HELD_BLOCKS`]) or never made
    /// (a gap in the downsampled stream): not learned.
    pub late: u64,
    /// Labelled blocks that found the queue full ([`QUEUED_BLOCKS`]): not learned.
    pub queue_full: u64,
    /// Blocks only partly labelled (a label started or ended inside them): not learned.
    pub partial: u64,
    /// Labels refused ([`TeachError`]).
    pub refused_labels: u64,
    /// Labelled blocks whose update the readout refused (a non-finite state).
    pub refused_updates: u64,
    /// Predicted blocks that were never learned: no whole label came for them while their
    /// state was held (the teaching lost messages, had not begun, or covered them in part).
    pub unlearned: u64,
}

impl LearnCounts {
    /// The share of learned blocks predicted right before they were learned.
    pub fn accuracy(&self) -> Option<f64> {
        (self.taught > 0).then(|| self.right as f64 / self.taught as f64)
    }
}

/// The labels of raw frames turned into labels of whole blocks.
#[derive(Debug, Clone)]
struct BlockLabels {
    d_t: u64,
    /// The last frame labelled.
    labelled: Option<u64>,
    /// The block being filled; its frames' labels from its first frame on; whether a frame
    /// of it went unlabelled (it cannot be completed).
    block: Option<u64>,
    labels: Vec<i32>,
    broken: bool,
}

impl BlockLabels {
    fn new(d_t: u32) -> BlockLabels {
        BlockLabels {
            d_t: d_t as u64,
            labelled: None,
            block: None,
            labels: Vec::with_capacity(d_t as usize),
            broken: false,
        }
    }

    /// Labels frames `first..=last` with `label`; `emit` gets each block it completes, and
    /// `partial` counts each block left behind with only some of its frames labelled.
    fn push(
        &mut self,
        first: u64,
        last: u64,
        label: i32,
        partial: &mut u64,
        mut emit: impl FnMut(u64, i32),
    ) {
        let d = self.d_t;
        let mut f = first;
        loop {
            let b = f / d;
            let start = b * d;
            if self.block != Some(b) {
                if self.block.is_some() {
                    *partial += 1;
                }
                self.block = Some(b);
                self.labels.clear();
                self.broken = f != start;
            } else if start + self.labels.len() as u64 != f {
                self.broken = true;
            }
            let end = (start + d - 1).min(last);
            if !self.broken {
                self.labels
                    .extend(std::iter::repeat_n(label, (end - f + 1) as usize));
                if self.labels.len() as u64 == d {
                    emit(b, majority(&self.labels));
                    self.block = None;
                }
            }
            if end == last {
                break;
            }
            f = end + 1;
        }
        self.labelled = Some(last);
    }
}

/// A snapshot that cannot be written or continued from.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// The model file itself.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Its online state does not fit, or there is nothing to write.
    #[error("{}: {message}", path.display())]
    Bad {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// The tensors of a snapshot's online state (beside the model's own).
const STATE_S: &str = "online.s";
const STATE_R: &str = "online.r";
const STATE_W: &str = "online.w";

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The online state a snapshot holds, `None` for a model file without one (a trained model).
pub fn snapshot_state(path: &Path, model: &Model) -> Result<Option<RlsState>, SnapshotError> {
    let bad = |message: String| SnapshotError::Bad {
        path: path.to_path_buf(),
        message,
    };
    let Some(updates) = model.provenance.get("online_updates") else {
        return Ok(None);
    };
    let tensor = |name: &str| -> Result<Vec<f64>, SnapshotError> {
        match crate::model::extra_tensor(path, name)? {
            Some((Dtype::F64, _, b)) => Ok(b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect()),
            Some((d, _, _)) => Err(bad(format!("tensor '{name}' is {d:?}, expected F64"))),
            None => Err(bad(format!(
                "it says it learned online but has no tensor '{name}'"
            ))),
        }
    };
    let number = |key: &str| -> Result<f64, SnapshotError> {
        model
            .provenance
            .get(key)
            .and_then(|v| v.parse::<f64>().ok())
            .ok_or_else(|| bad(format!("metadata '{key}' is missing or not a number")))
    };
    let updates: u64 = updates
        .parse()
        .map_err(|_| bad(format!("online_updates '{updates}' is not a count")))?;
    let classes = number("online_classes")? as usize;
    Ok(Some(RlsState {
        s: tensor(STATE_S)?,
        r: tensor(STATE_R)?,
        w: tensor(STATE_W)?,
        classes,
        updates,
        delta: number("online_delta")?,
        delta_bias: number("online_delta_bias")?,
    }))
}

/// The δ a learner on `model` takes unless told: the model's ridge λ (which δ equals with no
/// forgetting), or 1 for a model without one.
pub fn default_delta(model: &Model) -> f64 {
    model
        .provenance
        .get("lambda")
        .and_then(|l| l.parse::<f64>().ok())
        .filter(|l| *l > 0.0)
        .unwrap_or(1.0)
}

/// A reservoir predicting with a readout it learns online.
pub struct Learner {
    model: Model,
    start: Start,
    state: State,
    u: Vec<f32>,
    rls: Rls,
    scores: Vec<f32>,
    labels: BlockLabels,
    /// Labelled blocks in block order, waiting to be learned.
    queue: VecDeque<(u64, i32)>,
    /// The held states, HELD_BLOCKS × n, slot = block % HELD_BLOCKS.
    held: Vec<f32>,
    /// The block each slot holds, and its prediction's winner (`None`: no class).
    held_block: Vec<Option<(u64, Option<usize>)>>,
    /// Whether the block a slot holds was learned.
    held_learned: Vec<bool>,
    last_predicted: Option<u64>,
    max_classes: usize,
    why: &'static str,
    counts: LearnCounts,
}

impl Learner {
    /// A learner on `model`'s reservoir and normalisation, starting as `start` says.
    ///
    /// The classes it may hold: a model of a known world ([`Model::provenance`] `world`) holds
    /// that world's places, no more; any other at most a prediction's 64 scores.
    pub fn new(
        model: Model,
        start: Start,
        settings: RlsSettings,
    ) -> Result<Learner, ReservoirError> {
        let n = model.reservoir.neurons();
        let (max_classes, why) = if model.provenance.contains_key("world") {
            (model.class_names.len(), ": the places of the model's world")
        } else {
            (echoloc_schemas::MAX_CLASSES, ": a prediction's scores")
        };
        let settings = RlsSettings {
            max_classes: max_classes.min(settings.max_classes),
            ..settings
        };
        let rls = match start {
            Start::Model => Rls::from_readout(&model.readout, settings)?,
            Start::Scratch => Rls::new(n, settings)?,
        };
        Ok(Learner {
            state: model.reservoir.new_state(),
            u: vec![0.0; model.reservoir.inputs()],
            scores: vec![0.0; settings.max_classes],
            labels: BlockLabels::new(model.d_t),
            queue: VecDeque::with_capacity(QUEUED_BLOCKS),
            held: vec![0.0; HELD_BLOCKS * n],
            held_block: vec![None; HELD_BLOCKS],
            held_learned: vec![false; HELD_BLOCKS],
            last_predicted: None,
            max_classes: settings.max_classes,
            why,
            counts: LearnCounts::default(),
            start,
            rls,
            model,
        })
    }

    /// A learner that continues `state` (a snapshot's, [`snapshot_state`]) on `model`: the same
    /// bits as the learner that wrote it, given the same reservoir state and stream (δ is the
    /// state's; `settings` gives the forgetting factor).
    pub fn continuing(
        model: Model,
        state: &RlsState,
        settings: RlsSettings,
    ) -> Result<Learner, ReservoirError> {
        let n = model.reservoir.neurons();
        // How the learning began, as the snapshot says (it began once, however often resumed).
        let began = model
            .provenance
            .get("online_start")
            .and_then(|s| s.parse::<Start>().ok())
            .unwrap_or(Start::Model);
        let mut l = Learner::new(model, Start::Model, settings)?;
        l.start = began;
        l.rls = Rls::from_state(
            n,
            RlsSettings {
                max_classes: l.max_classes,
                ..settings
            },
            state,
        )?;
        Ok(l)
    }

    /// The model it runs (its readout is the one it started from, not the learned one).
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// How it started.
    pub fn start(&self) -> Start {
        self.start
    }

    /// δ, the regulariser it learns with.
    pub fn delta(&self) -> f64 {
        self.rls.settings().delta
    }

    /// The learner the model file at `path` (loaded as `model`) starts: with `Start::Model`,
    /// a snapshot's own learning state when it holds one (continued exactly), else the model's
    /// readout as the prior; with `Start::Scratch`, nothing learned.
    pub fn open(
        path: &Path,
        model: Model,
        start: Start,
        settings: RlsSettings,
    ) -> Result<Learner, SnapshotError> {
        let bad = |e: ReservoirError| SnapshotError::Bad {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        if start == Start::Model {
            if let Some(state) = snapshot_state(path, &model)? {
                return Learner::continuing(model, &state, settings).map_err(bad);
            }
        }
        Learner::new(model, start, settings).map_err(bad)
    }

    /// The readout's updates so far.
    pub fn updates(&self) -> u64 {
        self.rls.updates()
    }

    /// Classes known so far.
    pub fn classes(&self) -> usize {
        self.rls.classes()
    }

    /// What it did so far. `unlearned` includes the blocks still held without a label (their
    /// label may yet come).
    pub fn counts(&self) -> LearnCounts {
        let waiting = self
            .held_block
            .iter()
            .zip(&self.held_learned)
            .filter(|(b, l)| b.is_some() && !**l)
            .count() as u64;
        LearnCounts {
            unlearned: self.counts.unlearned + waiting,
            ..self.counts
        }
    }

    /// Predicts block `block` from its input (physical units): the scores of the classes known
    /// so far and the winner. Holds the state for the block's label. Blocks come in increasing
    /// order. Allocates nothing.
    ///
    /// # Panics
    /// If `input` is not the model's robot's length (callers check frames first).
    pub fn predict(&mut self, block: u64, input: &[f32]) -> (&[f32], Option<usize>) {
        assert_eq!(
            input.len(),
            self.u.len(),
            "an input of {} values",
            input.len()
        );
        self.model.normalizer.apply(input, &mut self.u);
        let x = self.model.reservoir.step(&mut self.state, &self.u);
        let classes = self.rls.classes();
        self.rls.scores(x, &mut self.scores);
        let win = winner(&self.scores[..classes], self.model.allow_none);
        let n = x.len();
        let slot = (block % HELD_BLOCKS as u64) as usize;
        if self.held_block[slot].is_some() && !self.held_learned[slot] {
            self.counts.unlearned += 1;
        }
        self.held[slot * n..(slot + 1) * n].copy_from_slice(x);
        self.held_block[slot] = Some((block, win));
        self.held_learned[slot] = false;
        self.last_predicted = Some(block);
        (&self.scores[..classes], win)
    }

    /// The winner the readout learned so far gives state `x` (a reservoir state of this
    /// model's reservoir), with its scores in `out` (at least [`Learner::classes`] long): for
    /// scoring the readout on held-out data without disturbing the stream. Allocates nothing.
    pub fn classify(&self, x: &[f32], out: &mut [f32]) -> Option<usize> {
        let classes = self.rls.classes();
        self.rls.scores(x, out);
        winner(&out[..classes], self.model.allow_none)
    }

    /// Takes a label of raw frames `first..=last` (in frame order). The blocks it completes
    /// are queued; [`Learner::apply`] learns them.
    pub fn teach(&mut self, first: u64, last: u64, label: i32) -> Result<(), TeachError> {
        let max = (QUEUED_BLOCKS as u64) * self.labels.d_t;
        let refuse = |c: &mut LearnCounts, e: TeachError| {
            c.refused_labels += 1;
            Err(e)
        };
        if last < first || last - first >= max {
            return refuse(&mut self.counts, TeachError::Range { first, last, max });
        }
        if let Some(labelled) = self.labels.labelled.filter(|l| first <= *l) {
            return refuse(
                &mut self.counts,
                TeachError::OutOfOrder {
                    first,
                    last,
                    labelled,
                },
            );
        }
        if label < -1 || label >= self.max_classes as i32 {
            return refuse(
                &mut self.counts,
                TeachError::Class {
                    label,
                    max: self.max_classes,
                    why: self.why,
                },
            );
        }
        let (queue, counts) = (&mut self.queue, &mut self.counts);
        self.labels
            .push(first, last, label, &mut counts.partial, |b, l| {
                if queue.len() < QUEUED_BLOCKS {
                    queue.push_back((b, l));
                } else {
                    counts.queue_full += 1;
                }
            });
        Ok(())
    }

    /// Learns the queued blocks that have been predicted, in block order, while the updates
    /// stay below `limit` (`None`: all of them). Returns how many it learned. Allocates
    /// nothing.
    pub fn apply(&mut self, limit: Option<u64>) -> usize {
        let n = self.model.reservoir.neurons();
        let mut learned = 0;
        while let Some(&(b, label)) = self.queue.front() {
            if self.last_predicted.is_none_or(|p| b > p)
                || limit.is_some_and(|l| self.rls.updates() >= l)
            {
                break;
            }
            self.queue.pop_front();
            let slot = (b % HELD_BLOCKS as u64) as usize;
            let Some((_, win)) = self.held_block[slot].filter(|(held, _)| *held == b) else {
                self.counts.late += 1;
                continue;
            };
            match self.rls.update(&self.held[slot * n..(slot + 1) * n], label) {
                Ok(()) => {
                    self.held_learned[slot] = true;
                    self.counts.taught += 1;
                    if win.map_or(-1, |w| w as i32) == label {
                        self.counts.right += 1;
                    }
                    learned += 1;
                }
                Err(e) => {
                    self.counts.refused_updates += 1;
                    tracing::warn!(block = b, "not learned: {e}");
                }
            }
        }
        learned
    }

    /// The model with the readout learned so far, for a model file: every class of the model's
    /// list (an unnamed one with the weights its first label would give), then the classes
    /// learned beyond it (named `class-<k>`). An error before any class is known.
    pub fn snapshot(&self) -> Result<Model, ReservoirError> {
        let classes = self.rls.classes().max(self.model.class_names.len());
        let mut model = self.model.clone();
        model.readout = self.rls.readout_of(classes)?;
        for k in model.class_names.len()..classes {
            model.class_names.push(format!("class-{k}"));
        }
        let s = self.rls.settings();
        let p = &mut model.provenance;
        p.insert("online_start".into(), self.start.name().into());
        p.insert("online_updates".into(), self.rls.updates().to_string());
        p.insert("online_forgetting".into(), s.forgetting.to_string());
        p.insert("online_delta".into(), s.delta.to_string());
        p.insert("online_delta_bias".into(), s.delta_bias.to_string());
        p.insert("online_classes".into(), self.rls.classes().to_string());
        Ok(model)
    }

    /// Writes [`Learner::snapshot`] to `path` with the learner's whole state, so that a learner
    /// started from the file ([`Learner::continuing`]) goes on exactly where this one is.
    /// Atomic: the file appears only once complete.
    pub fn save_snapshot(&self, path: &Path) -> Result<(), SnapshotError> {
        let model = self.snapshot().map_err(|e| SnapshotError::Bad {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let st = self.rls.state();
        let n1 = self.rls.neurons() + 1;
        model.save_with(
            path,
            vec![
                (STATE_S.into(), Dtype::F64, vec![n1, n1], f64_bytes(&st.s)),
                (STATE_R.into(), Dtype::F64, vec![n1], f64_bytes(&st.r)),
                (
                    STATE_W.into(),
                    Dtype::F64,
                    vec![st.classes, n1],
                    f64_bytes(&st.w),
                ),
            ],
        )?;
        Ok(())
    }

    /// Starts another stream (another recording, whose `seq` starts again): x = 0, and what
    /// waited for this stream's blocks is dropped, counted as late. What was learned stays.
    pub fn restart_stream(&mut self) {
        self.state.reset();
        self.counts = self.counts();
        self.counts.late += self.queue.len() as u64;
        self.queue.clear();
        self.held_block.fill(None);
        self.held_learned.fill(false);
        self.last_predicted = None;
        self.labels = BlockLabels::new(self.model.d_t);
    }

    /// The reservoir state x(t) and band-pass stage y(t) (empty without one), to save.
    pub fn state(&self) -> (&[f32], &[f32]) {
        (self.state.x(), self.state.y())
    }

    /// Continues from a saved state; false (changing nothing) if it is not this reservoir's size.
    pub fn restore(&mut self, x: &[f32], y: &[f32]) -> bool {
        self.state.set(x, y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::esn::{Reservoir, ReservoirConfig};
    use crate::model::Normalizer;
    use crate::readout::Readout;
    use echoloc_schemas::{Robot, Task};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A 60-neuron locations model of `classes` places (d_t 2), readout all zero.
    fn model(classes: usize, world: bool) -> Model {
        let reservoir = Reservoir::build(&ReservoirConfig {
            neurons: 60,
            inputs: 10,
            leak_rates: vec![0.5],
            ..Default::default()
        })
        .unwrap();
        let mut provenance = std::collections::HashMap::new();
        if world {
            provenance.insert("world".to_string(), "synthetic".to_string());
        }
        Model {
            task: Task::Locations,
            d_t: 2,
            class_names: (0..classes).map(|c| format!("p{c}")).collect(),
            allow_none: false,
            reservoir,
            readout: Readout::from_weights(60, classes, vec![0.0; classes * 61]).unwrap(),
            normalizer: Normalizer {
                mean: vec![0.0; 10],
                std: vec![1.0; 10],
            },
            robot: Robot::epuck(0.15).unwrap(),
            provenance,
        }
    }

    /// A robot passing places: each block's input is its place's pattern plus noise, each place
    /// held for 6 blocks, the places in `order` again and again.
    fn stream(order: &[i32], blocks: usize, seed: u64) -> Vec<(Vec<f32>, i32)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let patterns: Vec<Vec<f32>> = (0..8)
            .map(|c| {
                (0..10)
                    .map(|j| if (j + c) % 4 == 0 { 1.0 } else { 0.0 })
                    .collect()
            })
            .collect();
        (0..blocks)
            .map(|b| {
                let c = order[(b / 6) % order.len()];
                let u = patterns[c as usize]
                    .iter()
                    .map(|v| v + 0.2 * rng.random_range(-1.0f32..1.0))
                    .collect();
                (u, c)
            })
            .collect()
    }

    /// Predicts `data` block by block, each block's label given `lag` blocks later; returns
    /// each prediction's scores, winner and update count.
    fn live(
        l: &mut Learner,
        data: &[(Vec<f32>, i32)],
        first_block: u64,
        lag: &dyn Fn(usize) -> usize,
    ) -> Vec<(Vec<f32>, Option<usize>, u64)> {
        let d = l.model().d_t as u64;
        let mut out = Vec::new();
        let mut taught = 0;
        for (k, (u, _)) in data.iter().enumerate() {
            let b = first_block + k as u64;
            let updates = l.updates();
            let (s, w) = l.predict(b, u);
            out.push((s.to_vec(), w, updates));
            while taught < data.len() && taught + lag(taught) <= k {
                let bt = first_block + taught as u64;
                l.teach(bt * d, bt * d + d - 1, data[taught].1).unwrap();
                taught += 1;
            }
            l.apply(None);
        }
        out
    }

    #[test]
    fn a_replay_of_the_same_teaching_gives_every_live_prediction_bit_for_bit() {
        let data = stream(&[0, 1, 2, 3], 400, 1);
        let mut a = Learner::new(model(4, true), Start::Scratch, RlsSettings::default()).unwrap();
        // Labels arriving 0 to 9 blocks after their block, varying.
        let got = live(&mut a, &data, 0, &|k| (k * 7) % 10);
        assert_eq!(a.counts().taught, a.updates());
        assert!(a.updates() > 380, "{:?}", a.counts());
        let mut b = Learner::new(model(4, true), Start::Scratch, RlsSettings::default()).unwrap();
        for (k, (u, label)) in data.iter().enumerate() {
            // Every label known at once: the count alone says what to have learned.
            b.teach(2 * k as u64, 2 * k as u64 + 1, *label).unwrap();
            b.apply(Some(got[k].2));
            assert_eq!(b.updates(), got[k].2, "block {k}");
            let (s, w) = b.predict(k as u64, u);
            assert_eq!(w, got[k].1, "block {k}");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(s), bits(&got[k].0), "block {k}");
        }
        // The same bits at every SIMD level (deploy/test runs this test again at each level
        // with ECHOLOC_SIMD): the reservoir's paths agree, the readout's sums are plain loops.
        let mut bytes = Vec::new();
        for (s, w, u) in &got {
            bytes.extend(s.iter().flat_map(|x| x.to_le_bytes()));
            bytes.extend(w.map_or(-1, |w| w as i64).to_le_bytes());
            bytes.extend(u.to_le_bytes());
        }
        assert_eq!(
            echoloc_schemas::shm::fnv1a(&bytes),
            GOLDEN,
            "at SIMD level {}",
            crate::cpu::Simd::in_force()
        );
    }

    /// [`a_replay_of_the_same_teaching_gives_every_live_prediction_bit_for_bit`]'s predictions,
    /// hashed (first computed at level avx2).
    const GOLDEN: u64 = 6_763_148_877_474_910_811;

    #[test]
    fn a_place_taught_later_is_learned_and_the_old_places_stay() {
        let mut l = Learner::new(model(4, true), Start::Scratch, RlsSettings::default()).unwrap();
        let accuracy =
            |p: &[(Vec<f32>, Option<usize>, u64)], data: &[(Vec<f32>, i32)], c: Option<i32>| {
                let hits: Vec<bool> = p
                    .iter()
                    .zip(data)
                    .filter(|(_, (_, l))| c.is_none_or(|c| c == *l))
                    .map(|((_, w, _), (_, l))| w.map(|w| w as i32) == Some(*l))
                    .collect();
                hits.iter().filter(|h| **h).count() as f64 / hits.len() as f64
            };
        // Places 0, 1, 2 only: place 3 is unknown.
        let old = stream(&[0, 1, 2], 300, 2);
        live(&mut l, &old, 0, &|_| 0);
        assert_eq!(l.classes(), 3);
        // Then place 3 appears among them.
        let new = stream(&[0, 3, 1, 3, 2, 3], 600, 3);
        let p = live(&mut l, &new, 1000, &|_| 0);
        assert_eq!(l.classes(), 4, "the first label naming place 3 added it");
        // Its first block (block 6 of the new stream) was predicted among 3 classes only.
        assert_eq!(new[6].1, 3);
        assert_eq!((p[6].0.len(), p[5].0.len()), (3, 3));
        assert_eq!(
            p[7].0.len(),
            4,
            "known from the block after its first label"
        );
        let last = &p[300..];
        let new_late = accuracy(last, &new[300..], Some(3));
        assert!(new_late > 0.9, "place 3 learned: {new_late}");
        for c in 0..3 {
            let old_late = accuracy(last, &new[300..], Some(c));
            assert!(old_late > 0.9, "place {c} kept: {old_late}");
        }
    }

    #[test]
    fn a_learner_continued_from_its_snapshot_goes_on_bit_for_bit() {
        let data = stream(&[0, 1, 2, 3], 300, 4);
        let (first, second) = data.split_at(150);
        let mut a = Learner::new(model(4, true), Start::Scratch, RlsSettings::default()).unwrap();
        live(&mut a, first, 0, &|_| 0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("snap.safetensors");
        a.save_snapshot(&path).unwrap();
        let snap = Model::load(&path).unwrap();
        let state = snapshot_state(&path, &snap)
            .unwrap()
            .expect("a snapshot has a state");
        assert_eq!((state.updates, state.classes), (150, 4));
        // A model file that is a snapshot, opened as a model to start from, goes on with it.
        let opened = Learner::open(&path, snap.clone(), Start::Model, RlsSettings::default());
        assert_eq!(opened.unwrap().updates(), 150);
        let fresh = Learner::open(&path, snap.clone(), Start::Scratch, RlsSettings::default());
        assert_eq!(fresh.unwrap().updates(), 0);
        let mut b = Learner::continuing(snap, &state, RlsSettings::default()).unwrap();
        assert_eq!(b.start(), Start::Scratch, "how the learning began is kept");
        assert!(
            {
                let (x, y) = a.state();
                b.restore(x, y)
            },
            "the reservoir state, as the service's checkpoint keeps it"
        );
        let ga = live(&mut a, second, 150, &|_| 0);
        let gb = live(&mut b, second, 150, &|_| 0);
        assert_eq!(ga, gb);
        // A trained model's file has no state; one whose state was cut is refused.
        let trained = dir.path().join("trained.safetensors");
        model(4, true).save(&trained).unwrap();
        assert!(snapshot_state(&trained, &Model::load(&trained).unwrap())
            .unwrap()
            .is_none());
        let cut = Model::load(&path).unwrap();
        cut.save(&trained).unwrap();
        let e = snapshot_state(&trained, &cut).unwrap_err().to_string();
        assert!(e.contains("no tensor 'online.s'"), "{e}");
    }

    #[test]
    fn bad_labels_are_refused_and_change_nothing() {
        let mut l = Learner::new(model(4, true), Start::Scratch, RlsSettings::default()).unwrap();
        let u = [0.5f32; 10];
        l.predict(0, &u);
        l.teach(0, 1, 2).unwrap();
        assert_eq!(l.apply(None), 1);
        let e = l.teach(1, 3, 1).unwrap_err();
        assert!(
            matches!(e, TeachError::OutOfOrder { labelled: 1, .. }),
            "{e}"
        );
        let e = l.teach(5, 4, 1).unwrap_err().to_string();
        assert!(e.contains("first <= last"), "{e}");
        let e = l.teach(2, 3, 4).unwrap_err().to_string();
        assert!(
            e.contains("label 4") && e.contains("0 to 3") && e.contains("world"),
            "{e}"
        );
        let e = l.teach(2, 3, -2).unwrap_err().to_string();
        assert!(e.contains("label -2"), "{e}");
        let e = l
            .teach(2, 2 + 2 * QUEUED_BLOCKS as u64, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("at most"), "{e}");
        assert_eq!(l.counts().refused_labels, 5);
        assert_eq!((l.updates(), l.classes()), (1, 3));
        // A model of no known world may learn up to a prediction's 64 classes.
        let mut free =
            Learner::new(model(4, false), Start::Scratch, RlsSettings::default()).unwrap();
        free.predict(0, &u);
        free.teach(0, 1, 63).unwrap();
        assert_eq!(free.apply(None), 1);
        assert_eq!(free.classes(), 64);
        assert!(free.teach(2, 3, 64).is_err());
        let snap = free.snapshot().unwrap();
        assert_eq!(snap.class_names.len(), 64);
        assert_eq!(snap.class_names[63], "class-63");
        assert_eq!(snap.provenance["online_updates"], "1");
    }

    #[test]
    fn late_labels_and_labels_of_unpredicted_blocks_are_counted_not_learned() {
        let mut l = Learner::new(model(4, true), Start::Scratch, RlsSettings::default()).unwrap();
        let u = [0.5f32; 10];
        for b in 0..(HELD_BLOCKS as u64 + 10) {
            if b != 5 {
                l.predict(b, &u);
            }
        }
        // Block 0..9 are no longer held; block 5 was never predicted; 10 and 11 are held.
        l.teach(0, 23, 1).unwrap();
        assert_eq!(l.apply(None), 2);
        assert_eq!(l.counts().late, 10);
        // A snapshot changes nothing: the same scores after it.
        let before = l.predict(HELD_BLOCKS as u64 + 10, &u).0.to_vec();
        let m = l.snapshot().unwrap();
        assert_eq!(m.class_names.len(), 4, "every class of the model's world");
        let mut again =
            Learner::new(model(4, true), Start::Scratch, RlsSettings::default()).unwrap();
        again.predict(10, &u);
        again.predict(11, &u);
        again.teach(20, 23, 1).unwrap();
        again.apply(None);
        assert_eq!(again.updates(), l.updates());
        assert_eq!(before.len(), 2);
    }

    fn blocks(d_t: u64, labels: &[(u64, u64, i32)]) -> (Vec<(u64, i32)>, u64) {
        let mut b = BlockLabels::new(d_t as u32);
        let (mut out, mut partial) = (Vec::new(), 0);
        for (first, last, l) in labels {
            b.push(*first, *last, *l, &mut partial, |k, l| out.push((k, l)));
        }
        (out, partial)
    }

    #[test]
    fn frame_labels_make_block_labels_by_majority_and_partial_blocks_are_counted() {
        // One label per frame, as the truth teaches: blocks of 3, majority of each.
        let per_frame: Vec<_> = [1, 1, 2, 2, 2, 1, 0, 3, 3]
            .iter()
            .enumerate()
            .map(|(f, l)| (f as u64, f as u64, *l))
            .collect();
        assert_eq!(blocks(3, &per_frame).0, vec![(0, 1), (1, 2), (2, 3)]);
        // Ranges across blocks; a tie goes to the latest label, as the trainer's majority.
        let (out, partial) = blocks(4, &[(0, 5, 7), (6, 13, 8)]);
        assert_eq!(out, vec![(0, 7), (1, 8), (2, 8)]);
        assert_eq!(partial, 0);
        // Starting inside a block, a gap inside one, and a block left unfinished.
        let (out, partial) = blocks(4, &[(2, 9, 1), (11, 16, 2), (18, 18, 3)]);
        assert_eq!(out, vec![(1, 1), (3, 2)]);
        assert_eq!(
            partial, 2,
            "block 0 (from frame 2) and block 2 (8, 9, then a gap)"
        );
    }
}
