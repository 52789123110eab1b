//! The paper's evaluation protocol.
//!
//! Per random reservoir: the inputs are downsampled by d_t (the downsampler's own code) and
//! normalised, the reservoir runs once over each recording from x = 0, the states are split
//! into k contiguous folds; for each test fold, λ (and, if asked, Fisher or plain labels) is
//! chosen on a validation fold (the next one) by training on the remaining k − 2, the readout is
//! refitted on all k − 1 training folds, and
//! its winner-take-all predictions, upsampled to raw frames, are scored against every raw
//! frame's label. Repeated over N reservoirs; mean and std of train and test performance.

use crate::data::Segment;
use crate::{Features, ReadoutKind, Settings, TrainError};
use echoloc_downsampler::{block_ranges, downsample, majority};
use echoloc_reservoir::esn::{Reservoir, ReservoirConfig};
use echoloc_reservoir::model::{Model, Normalizer};
use echoloc_reservoir::readout::{
    design, fisher, targets, winner, Gram, LeastSquaresSystem, Readout, RidgeSystem,
};
use faer::Par;
use rayon::prelude::*;
use std::collections::HashMap;

/// The downsampled, normalised inputs and the labels of the data, ready for any reservoir.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Per recording: the normalised block-mean inputs.
    pub inputs: Vec<Vec<Vec<f32>>>,
    /// Block labels (majority of each block), all recordings concatenated.
    pub block_labels: Vec<i32>,
    /// Raw labels, d_t per block, in block order (what predictions are scored against).
    pub raw_labels: Vec<i32>,
    /// Robot position (x, y in m) of each scored raw frame, for the occupancy plot.
    pub positions: Vec<(f32, f32)>,
    /// Raw frames in no complete block (before the first, after the last, or in a block a
    /// gap cut short): not scored.
    pub dropped_frames: usize,
    /// The normalisation fitted on all inputs.
    pub normalizer: Normalizer,
    /// Raw frames per block.
    pub d_t: u32,
    /// Number of classes.
    pub classes: usize,
    /// The robot the inputs are from (their number and names).
    pub robot: echoloc_schemas::Robot,
}

/// Test blocks each fold needs at the least: below it a fold's accuracy moves in steps of more
/// than 5 points and its spread over folds says nothing (a crash-cut file of 192 frames gave
/// 19 blocks for 7 folds, and a model whose "chance" was 87.8 %).
pub const MIN_BLOCKS_PER_FOLD: usize = 20;

/// Prepares segments for `settings` (downsampling, normalisation, labels).
pub fn prepare(
    segments: &[Segment],
    settings: &Settings,
    classes: usize,
) -> Result<Prepared, TrainError> {
    let d_t = settings.d_t;
    let robot = crate::data::robot_of(segments)?;
    let mut raw_inputs = Vec::new();
    let (mut all_blocks, mut raw_labels, mut dropped) = (Vec::new(), Vec::new(), 0);
    let mut positions = Vec::new();
    for s in segments {
        let blocks = downsample(&s.frames, d_t).map_err(|e| TrainError::Config {
            field: "d-t".into(),
            message: e.to_string(),
        })?;
        let labels = s.labels(settings.task);
        if let Some(bad) = labels.iter().find(|l| **l >= classes as i32 || **l < -1) {
            return Err(TrainError::Data {
                path: s.path.clone(),
                message: format!(
                    "{} label {bad} is outside the world's {classes} classes",
                    settings.task
                ),
            });
        }
        // Blocks align to seq and skip gaps: each block's raw frames are its own d_t frames.
        let ranges = block_ranges(&s.frames, &blocks);
        dropped += labels.len() - blocks.len() * d_t as usize;
        for r in ranges {
            raw_labels.extend_from_slice(&labels[r.clone()]);
            positions.extend(s.truth[r.clone()].iter().map(|t| (t.x as f32, t.y as f32)));
            all_blocks.push(majority(&labels[r]));
        }
        raw_inputs.push(
            blocks
                .iter()
                .map(|b| b.frame.inputs().to_vec())
                .collect::<Vec<_>>(),
        );
    }
    let min_blocks = MIN_BLOCKS_PER_FOLD * settings.folds;
    if all_blocks.len() < min_blocks {
        return Err(TrainError::TooShort {
            blocks: all_blocks.len(),
            d_t,
            needed: min_blocks,
            folds: settings.folds,
        });
    }
    let everything: Vec<Vec<f32>> = raw_inputs.iter().flatten().cloned().collect();
    let normalizer = Normalizer::fit(&everything);
    let inputs = raw_inputs
        .into_iter()
        .map(|seg| {
            seg.into_iter()
                .map(|u| {
                    let mut out = vec![0.0; u.len()];
                    normalizer.apply(&u, &mut out);
                    if settings.proximity_only {
                        out[robot.ranges.len()..].fill(0.0);
                    }
                    out
                })
                .collect()
        })
        .collect();
    Ok(Prepared {
        inputs,
        block_labels: all_blocks,
        raw_labels,
        positions,
        dropped_frames: dropped,
        normalizer,
        d_t,
        classes,
        robot,
    })
}

/// The contiguous folds of `n` blocks: fold f is `bounds[f]..bounds[f + 1]`.
pub fn fold_bounds(n: usize, k: usize) -> Vec<usize> {
    (0..=k).map(|f| f * n / k).collect()
}

/// Counts of raw-frame outcomes: a confusion matrix with "none" as the last row/column.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Confusion {
    /// counts[true][predicted], classes + 1 (none) square.
    pub counts: Vec<Vec<u64>>,
}

impl Confusion {
    /// All zero, for `classes` classes and "none".
    pub fn new(classes: usize) -> Confusion {
        Confusion {
            counts: vec![vec![0; classes + 1]; classes + 1],
        }
    }

    fn index(&self, label: i32) -> usize {
        if label < 0 {
            self.counts.len() - 1
        } else {
            label as usize
        }
    }

    /// Counts `n` frames of class `truth` predicted as `predicted` (−1: none).
    pub fn add(&mut self, truth: i32, predicted: i32, n: u64) {
        let (t, p) = (self.index(truth), self.index(predicted));
        self.counts[t][p] += n;
    }

    /// Adds `other`'s counts.
    pub fn merge(&mut self, other: &Confusion) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }

    /// Fraction of frames on the diagonal.
    pub fn accuracy(&self) -> f64 {
        let total: u64 = self.counts.iter().flatten().sum();
        let right: u64 = (0..self.counts.len()).map(|i| self.counts[i][i]).sum();
        right as f64 / total.max(1) as f64
    }

    /// Per true class (none last): fraction of its frames predicted right, or None if absent.
    pub fn per_class(&self) -> Vec<Option<f64>> {
        self.counts
            .iter()
            .enumerate()
            .map(|(i, row)| {
                let total: u64 = row.iter().sum();
                (total > 0).then(|| row[i] as f64 / total as f64)
            })
            .collect()
    }
}

/// The outcome of one test fold.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FoldResult {
    /// λ chosen on the validation fold (None for least squares).
    pub lambda: Option<f64>,
    /// Whether Fisher labels were chosen (fixed, or on the validation fold).
    pub fisher: bool,
    /// Validation performance of that λ.
    pub validation: Option<f64>,
    /// Performance on the training folds.
    pub train: f64,
    /// Performance on the test fold.
    pub test: f64,
}

/// The outcome of one random reservoir.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReservoirResult {
    /// Its seed.
    pub seed: u64,
    /// Per fold.
    pub folds: Vec<FoldResult>,
    /// Raw-frame performance on the training folds, pooled over folds.
    pub train: f64,
    /// Raw-frame performance on the test folds (every frame tested once).
    pub test: f64,
    /// Test-fold confusion.
    pub confusion: Confusion,
    /// The readout a model of this reservoir trained on all data gets; `None` if no candidate
    /// was solvable on every fold. Each fold still chose its own, so the scores stand (a row of
    /// `reproduce run` that makes no model keeps them), but no final model can be made:
    /// [`ReservoirResult::final_readout`] is the error `trainer train` stops with.
    pub readout: Option<ChosenReadout>,
    /// The test-fold prediction of every scored raw frame (−1: none), for the plots.
    #[serde(skip)]
    pub predictions: Vec<i32>,
    /// Where its time went.
    pub seconds: Phases,
}

/// Where one reservoir's cross-validation spent its time (s on its thread).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Phases {
    /// Building W_res, W_in and the bias (the spectral radius: once per draws per process).
    pub build: f64,
    /// Running the reservoir over the recording (or gathering the inputs).
    pub run: f64,
    /// The design matrix and the folds' Gram statistics.
    pub gram: f64,
    /// Every fold's fits (one factorisation per λ) and their validation and test scores.
    pub fits: f64,
}

impl Phases {
    /// The sum of `all`.
    pub fn total(all: impl IntoIterator<Item = Phases>) -> Phases {
        all.into_iter().fold(Phases::default(), |a, b| Phases {
            build: a.build + b.build,
            run: a.run + b.run,
            gram: a.gram + b.gram,
            fits: a.fits + b.fits,
        })
    }
}

/// The λ and labelling of a final model, chosen on the validation folds' scores pooled over all
/// folds: the candidate with the most validation frames right, each fold's validation fold
/// scored by a readout trained on the k − 2 others. (Choosing by the folds' votes instead could
/// pick a λ only one fold chose, when the folds split over labellings.) Ties go to the later
/// candidate, as on each fold: the larger λ, plain labels over Fisher ones.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ChosenReadout {
    /// Ridge λ (None for least squares).
    pub lambda: Option<f64>,
    /// Fisher labels (eq. 5) or plain ±1.
    pub fisher: bool,
    /// Its pooled validation accuracy over raw frames (None: a single candidate, not chosen).
    pub validation: Option<f64>,
    /// How it was chosen, in words: what the model file records.
    pub how: String,
}

impl ChosenReadout {
    /// The best of `candidates` by their pooled validation confusions (`None`: not solvable
    /// on some fold, so not eligible), over `folds` folds.
    fn choose(
        candidates: &[(bool, Option<f64>)],
        pooled: &[Option<Confusion>],
        folds: usize,
    ) -> Option<ChosenReadout> {
        if let [(fisher, lambda)] = candidates {
            return Some(ChosenReadout {
                lambda: *lambda,
                fisher: *fisher,
                validation: None,
                how: "fixed by the settings (one candidate)".into(),
            });
        }
        let mut best: Option<(usize, f64)> = None;
        for (i, c) in pooled.iter().enumerate() {
            let Some(c) = c else { continue };
            let acc = c.accuracy();
            if best.is_none_or(|(_, b)| acc >= b) {
                best = Some((i, acc));
            }
        }
        let (i, acc) = best?;
        let eligible = pooled.iter().filter(|c| c.is_some()).count();
        let kind = if candidates.iter().any(|c| c.1.is_some()) {
            "labelling × λ"
        } else {
            "labellings, least squares"
        };
        Some(ChosenReadout {
            lambda: candidates[i].1,
            fisher: candidates[i].0,
            validation: Some(acc),
            how: format!(
                "best pooled validation accuracy ({:.2} % of raw frames) of {eligible} candidates \
                 ({kind}) over the {folds} validation folds",
                100.0 * acc
            ),
        })
    }
}

/// What one reservoir's states are, and what they cost.
struct Run {
    states: Vec<f32>,
    n: usize,
    /// Building the reservoir (zero for the inputs).
    built: std::time::Duration,
    /// Running it over the recording (or gathering the inputs).
    ran: std::time::Duration,
}

/// What the readout of `settings` sees: the states of reservoir `seed`, or the inputs.
fn features(settings: &Settings, prepared: &Prepared, seed: u64) -> Result<Run, TrainError> {
    let clock = std::time::Instant::now();
    Ok(match settings.features {
        Features::Reservoir => {
            let reservoir = Reservoir::build(&reservoir_config(settings, prepared, seed))?;
            Run {
                built: clock.elapsed(),
                ..run_reservoir(&reservoir, prepared)
            }
        }
        Features::Inputs => Run {
            states: prepared
                .inputs
                .iter()
                .flatten()
                .flatten()
                .copied()
                .collect(),
            n: prepared.robot.num_values(),
            built: std::time::Duration::ZERO,
            ran: clock.elapsed(),
        },
    })
}

fn run_reservoir(reservoir: &Reservoir, prepared: &Prepared) -> Run {
    let clock = std::time::Instant::now();
    let n = reservoir.neurons();
    let mut states = Vec::with_capacity(prepared.block_labels.len() * n);
    for seg in &prepared.inputs {
        states.extend(reservoir.run(seg)); // each recording starts from x = 0
    }
    Run {
        states,
        n,
        built: std::time::Duration::ZERO,
        ran: clock.elapsed(),
    }
}

/// Scores a readout on `blocks` at raw-frame level into `confusion`; with `predictions`, also
/// stores each raw frame's (upsampled) prediction there.
fn score(
    readout: &Readout,
    run: &Run,
    prepared: &Prepared,
    blocks: impl Iterator<Item = usize>,
    allow_none: bool,
    confusion: &mut Confusion,
    mut predictions: Option<&mut [i32]>,
) {
    let mut scores = vec![0.0f32; readout.classes()];
    for b in blocks {
        readout.apply(&run.states[b * run.n..(b + 1) * run.n], &mut scores);
        let p = winner(&scores, allow_none).map_or(-1, |c| c as i32);
        // Upsampled: the block's prediction stands for each of its d_t raw frames.
        let raw = echoloc_schemas::blocks::raw_positions(b, prepared.d_t);
        for &t in &prepared.raw_labels[raw.clone()] {
            confusion.add(t, p, 1);
        }
        if let Some(out) = predictions.as_deref_mut() {
            out[raw].fill(p);
        }
    }
}

/// The factored system of one fit (`rows`, one λ), shared by every labelling: the ridge
/// system of `gram`, or the least-squares QR of the rows themselves.
enum System {
    Ridge(RidgeSystem),
    LeastSquares {
        qr: LeastSquaresSystem,
        labels: Vec<i32>,
    },
}

impl System {
    /// Factors the system of `settings`' readout on `rows` (whose statistics `gram` holds).
    fn factor(
        settings: &Settings,
        gram: &Gram,
        lambda: f64,
        rows: &[usize],
        x: &faer::Mat<f64>,
        labels: &[i32],
    ) -> Result<System, TrainError> {
        Ok(match settings.readout {
            ReadoutKind::Ridge => System::Ridge(RidgeSystem::factor(gram, lambda)?),
            ReadoutKind::LeastSquares => {
                let sub = faer::Mat::from_fn(rows.len(), x.ncols(), |i, j| x[(rows[i], j)]);
                System::LeastSquares {
                    qr: LeastSquaresSystem::factor(sub.as_ref())?,
                    labels: rows.iter().map(|r| labels[*r]).collect(),
                }
            }
        })
    }

    /// The readout for ±1 targets, Fisher-labelled if `fisher_on`.
    fn readout(&self, gram: &Gram, fisher_on: bool, classes: usize) -> Readout {
        match self {
            System::Ridge(system) => system.readout(gram, fisher_on),
            System::LeastSquares { qr, labels } => {
                let mut y = targets(labels, classes);
                if fisher_on {
                    fisher(&mut y);
                }
                qr.readout(y.as_ref())
            }
        }
    }
}

/// Fits the readout of `settings` on `rows` (whose statistics `gram` holds).
#[allow(clippy::too_many_arguments)]
fn fit(
    settings: &Settings,
    gram: &Gram,
    lambda: f64,
    fisher_on: bool,
    rows: &[usize],
    x: &faer::Mat<f64>,
    labels: &[i32],
    classes: usize,
) -> Result<Readout, TrainError> {
    Ok(System::factor(settings, gram, lambda, rows, x, labels)?.readout(gram, fisher_on, classes))
}

/// Cross-validates one reservoir (seed `seed`).
pub fn evaluate_reservoir(
    settings: &Settings,
    prepared: &Prepared,
    seed: u64,
) -> Result<ReservoirResult, TrainError> {
    let run = features(settings, prepared, seed)?;
    let mut seconds = Phases {
        build: run.built.as_secs_f64(),
        run: run.ran.as_secs_f64(),
        ..Phases::default()
    };
    let clock = std::time::Instant::now();
    let x = design(&run.states, run.n);
    let labels = &prepared.block_labels;
    let classes = prepared.classes;
    let k = settings.folds;
    let bounds = fold_bounds(labels.len(), k);
    let grams: Vec<Gram> = (0..k)
        .map(|f| {
            let (a, b) = (bounds[f], bounds[f + 1]);
            Gram::of(x.subrows(a, b - a), &labels[a..b], classes, Par::Seq)
        })
        .collect();
    let mut total = grams[0].clone();
    for g in &grams[1..] {
        total = total.combine(g, 1.0);
    }
    let allow_none = settings.task == echoloc_schemas::Task::Events;
    let range = |f: usize| bounds[f]..bounds[f + 1];
    let outside = |skip: &[usize]| -> Vec<usize> {
        (0..labels.len())
            .filter(|b| !skip.iter().any(|f| range(*f).contains(b)))
            .collect()
    };

    seconds.gram = clock.elapsed().as_secs_f64();
    let clock = std::time::Instant::now();
    let mut folds = Vec::with_capacity(k);
    let mut predictions = vec![-1i32; prepared.raw_labels.len()];
    let mut test_confusion = Confusion::new(classes);
    let mut train_confusion = Confusion::new(classes);
    let mut pooled: Vec<Option<Confusion>> = Vec::new();
    // The candidates: every labelling asked for, each with every λ of the grid (ridge) or
    // none (least squares). A single candidate needs no validation.
    let lambdas: Vec<Option<f64>> = match settings.readout {
        ReadoutKind::Ridge => settings.lambdas.iter().map(|l| Some(*l)).collect(),
        ReadoutKind::LeastSquares => vec![None],
    };
    let candidates: Vec<(bool, Option<f64>)> = settings
        .labels
        .candidates()
        .iter()
        .flat_map(|fi| lambdas.iter().map(move |l| (*fi, *l)))
        .collect();
    pooled.resize(candidates.len(), Some(Confusion::new(classes)));
    for f in 0..k {
        let train_gram = total.combine(&grams[f], -1.0);
        let v = (f + 1) % k;
        let inner = train_gram.combine(&grams[v], -1.0);
        // Ridge fits from the Gram statistics alone; only least squares needs the rows.
        let inner_rows = match settings.readout {
            ReadoutKind::Ridge => Vec::new(),
            ReadoutKind::LeastSquares => outside(&[f, v]),
        };
        let (fisher_on, lambda, validation) = if candidates.len() == 1 {
            (candidates[0].0, candidates[0].1, None)
        } else {
            // Each λ's system is factored once and solved for every labelling; the choice then
            // goes through the candidates in their order, so ties go as before.
            let mut accuracy: Vec<Option<f64>> = vec![None; candidates.len()];
            // candidates[f·L + l] is labelling f with λ l (L λ in the grid).
            let by_lambda = |li: usize| (li..candidates.len()).step_by(lambdas.len());
            for (li, &lambda) in lambdas.iter().enumerate() {
                let Ok(system) = System::factor(
                    settings,
                    &inner,
                    lambda.unwrap_or(0.0),
                    &inner_rows,
                    &x,
                    labels,
                ) else {
                    // Not solvable with this λ: skipped here, and not eligible for the final
                    // model (its pooled score would miss this fold).
                    by_lambda(li).for_each(|ci| pooled[ci] = None);
                    continue;
                };
                for ci in by_lambda(li) {
                    let r = system.readout(&inner, candidates[ci].0, classes);
                    let mut c = Confusion::new(classes);
                    score(&r, &run, prepared, range(v), allow_none, &mut c, None);
                    accuracy[ci] = Some(c.accuracy());
                    if let Some(p) = pooled[ci].as_mut() {
                        p.merge(&c);
                    }
                }
            }
            let mut best: Option<(bool, Option<f64>, f64)> = None;
            for (&(fi, lambda), acc) in candidates.iter().zip(&accuracy) {
                let Some(acc) = *acc else { continue };
                // ties go to the later candidate: the larger λ (the grid ascends)
                if best.is_none_or(|(_, _, b)| acc >= b) {
                    best = Some((fi, lambda, acc));
                }
            }
            let (fi, l, a) = best.ok_or_else(|| {
                TrainError::Numerics(match settings.readout {
                    ReadoutKind::Ridge => format!(
                        "fold {f}: no labelling and λ of {:?} gave a solvable ridge system",
                        settings.lambdas
                    ),
                    ReadoutKind::LeastSquares => format!(
                        "fold {f}: no labelling gave a solvable least-squares system: it is \
                         fitted on {} blocks for {} readout weights per class, and least \
                         squares needs at least as many blocks as weights, and independent \
                         ones (record more frames, or train with --readout ridge)",
                        inner_rows.len(),
                        x.ncols()
                    ),
                })
            })?;
            (fi, l, Some(a))
        };
        let rows = outside(&[f]);
        let readout = fit(
            settings,
            &train_gram,
            lambda.unwrap_or(0.0),
            fisher_on,
            &rows,
            &x,
            labels,
            classes,
        )?;
        let mut test = Confusion::new(classes);
        let test_rows = range(f);
        score(
            &readout,
            &run,
            prepared,
            test_rows,
            allow_none,
            &mut test,
            Some(&mut predictions),
        );
        let mut train = Confusion::new(classes);
        let every = rows.iter().copied();
        score(
            &readout, &run, prepared, every, allow_none, &mut train, None,
        );
        folds.push(FoldResult {
            lambda,
            fisher: fisher_on,
            validation,
            train: train.accuracy(),
            test: test.accuracy(),
        });
        test_confusion.merge(&test);
        train_confusion.merge(&train);
    }
    seconds.fits = clock.elapsed().as_secs_f64();
    Ok(ReservoirResult {
        seed,
        folds,
        train: train_confusion.accuracy(),
        test: test_confusion.accuracy(),
        confusion: test_confusion,
        readout: ChosenReadout::choose(&candidates, &pooled, k),
        predictions,
        seconds,
    })
}

impl ReservoirResult {
    /// The readout of the final model, or an error if no candidate was solvable on every fold.
    pub fn final_readout(&self) -> Result<&ChosenReadout, TrainError> {
        let ridge = self.folds.iter().any(|f| f.lambda.is_some());
        self.readout.as_ref().ok_or_else(|| {
            TrainError::Numerics(format!(
                "reservoir seed {}: no candidate readout was solvable on every fold, so none can \
                 be chosen for the final model (each fold's own choice scored it); {}",
                self.seed,
                if ridge {
                    "add larger λ values to the grid"
                } else {
                    "the least-squares system is rank-deficient on some fold: use --readout ridge"
                }
            ))
        })
    }
}

/// The reservoir configuration of reservoir `seed` under `settings`, fed the inputs of
/// `prepared`'s robot.
pub fn reservoir_config(settings: &Settings, prepared: &Prepared, seed: u64) -> ReservoirConfig {
    ReservoirConfig {
        seed,
        inputs: prepared.robot.num_values(),
        ..settings.reservoir.clone()
    }
}

/// Cross-validates `settings.reservoirs` reservoirs (seeds `seed`, `seed + 1`, …) on both cores.
pub fn evaluate(
    settings: &Settings,
    prepared: &Prepared,
    on_done: &(dyn Fn() + Sync),
) -> Result<Vec<ReservoirResult>, TrainError> {
    let seeds: Vec<u64> = (0..settings.reservoirs as u64)
        .map(|r| settings.seed + r)
        .collect();
    seeds
        .par_iter()
        .map(|seed| {
            let r = evaluate_reservoir(settings, prepared, *seed);
            on_done();
            r
        })
        .collect()
}

/// Trains the final model: reservoir `seed` on all data with the `chosen` λ and labelling.
pub fn final_model(
    settings: &Settings,
    prepared: &Prepared,
    seed: u64,
    chosen: &ChosenReadout,
    class_names: Vec<String>,
    provenance: HashMap<String, String>,
) -> Result<Model, TrainError> {
    if settings.features != Features::Reservoir || settings.proximity_only {
        return Err(TrainError::Config {
            field: "features".into(),
            message: "a model file holds a reservoir that sees every input: the no-reservoir \
                      baseline and the proximity-only ablation are cross-validation only"
                .into(),
        });
    }
    let reservoir = Reservoir::build(&reservoir_config(settings, prepared, seed))?;
    let run = run_reservoir(&reservoir, prepared);
    let x = design(&run.states, run.n);
    let labels = &prepared.block_labels;
    let gram = Gram::of(x.as_ref(), labels, prepared.classes, Par::Seq);
    let rows: Vec<usize> = (0..labels.len()).collect();
    let readout = fit(
        settings,
        &gram,
        chosen.lambda.unwrap_or(0.0),
        chosen.fisher,
        &rows,
        &x,
        labels,
        prepared.classes,
    )?;
    let model = Model {
        task: settings.task,
        d_t: settings.d_t,
        class_names,
        allow_none: settings.task == echoloc_schemas::Task::Events,
        reservoir,
        readout,
        normalizer: prepared.normalizer.clone(),
        robot: prepared.robot.clone(),
        provenance,
    };
    model.validate()?;
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folds_are_contiguous_disjoint_and_cover_everything() {
        for (n, k) in [(100, 8), (7, 7), (1001, 5), (40, 3)] {
            let b = fold_bounds(n, k);
            assert_eq!((b[0], b[k]), (0, n));
            for f in 0..k {
                assert!(b[f] < b[f + 1], "fold {f} of {n}/{k} is empty");
                let size = b[f + 1] - b[f];
                assert!(size == n / k || size == n / k + 1);
            }
        }
    }

    #[test]
    fn confusion_counts_accuracy_and_per_class() {
        let mut c = Confusion::new(2);
        c.add(0, 0, 3);
        c.add(0, 1, 1);
        c.add(-1, -1, 4);
        c.add(1, -1, 2);
        assert_eq!(c.accuracy(), 7.0 / 10.0);
        assert_eq!(c.per_class(), vec![Some(0.75), Some(0.0), Some(1.0)]);
    }

    #[test]
    fn the_final_readout_is_the_best_pooled_validation_score_not_the_folds_votes() {
        // Three candidates; per fold, "a" wins fold 0 narrowly and "c" fold 1 narrowly, but
        // pooled over both "b" (never a fold's winner) has the most frames right.
        let cands = [(true, Some(0.1)), (true, Some(1.0)), (false, Some(1.0))];
        let conf = |right: u64, wrong: u64| {
            let mut c = Confusion::new(2);
            c.add(0, 0, right);
            c.add(0, 1, wrong);
            c
        };
        let mut pooled = vec![Some(conf(0, 0)), Some(conf(0, 0)), Some(conf(0, 0))];
        for (fold, scores) in [
            [(60, 40), (59, 41), (10, 90)],
            [(10, 90), (59, 41), (60, 40)],
        ]
        .iter()
        .enumerate()
        {
            let _ = fold;
            for (p, (r, w)) in pooled.iter_mut().zip(scores) {
                p.as_mut().unwrap().merge(&conf(*r, *w));
            }
        }
        let c = ChosenReadout::choose(&cands, &pooled, 2).unwrap();
        assert_eq!((c.lambda, c.fisher), (Some(1.0), true));
        assert_eq!(c.validation, Some(0.59));
        assert!(
            c.how.contains("59.00 %") && c.how.contains("3 candidates"),
            "{}",
            c.how
        );
        // A candidate unsolvable on a fold is not eligible; ties go to the later one.
        pooled[1] = None;
        let c = ChosenReadout::choose(&cands, &pooled, 2).unwrap();
        assert_eq!(
            (c.lambda, c.fisher),
            (Some(1.0), false),
            "70 = 70: the later"
        );
        assert!(ChosenReadout::choose(&cands, &[None, None, None], 2).is_none());
        // One candidate: nothing to choose.
        let one = ChosenReadout::choose(&cands[..1], &pooled[..1], 2).unwrap();
        assert_eq!((one.lambda, one.validation), (Some(0.1), None));
        // Least squares: the candidates are labellings only, and the text says so.
        let ls = [(true, None), (false, None)];
        let c = ChosenReadout::choose(&ls, &pooled[..2], 2).unwrap();
        assert!(
            c.how.contains("labellings, least squares") && !c.how.contains('λ'),
            "{}",
            c.how
        );
    }

    #[test]
    fn a_result_without_a_readout_solvable_on_every_fold_keeps_its_scores_but_makes_no_model() {
        let r = ReservoirResult {
            seed: 7,
            folds: Vec::new(),
            train: 0.9,
            test: 0.8,
            confusion: Confusion::new(2),
            readout: None,
            predictions: Vec::new(),
            seconds: Phases::default(),
        };
        let e = r.final_readout().unwrap_err().to_string();
        assert!(
            e.contains("seed 7") && e.contains("every fold") && e.contains("least-squares"),
            "{e}"
        );
        let fold = FoldResult {
            lambda: Some(1.0),
            fisher: true,
            validation: None,
            train: 0.9,
            test: 0.8,
        };
        let ridge = ReservoirResult {
            folds: vec![fold],
            ..r
        };
        let e = ridge.final_readout().unwrap_err().to_string();
        assert!(e.contains("larger λ"), "{e}");
    }
}
