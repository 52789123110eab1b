//! The map the reservoir holds: the paper's section 6 (after Antonelo et al. 2007a) runs a
//! trained localisation system *backwards*, locations in and expected sensor readings out, and
//! drives it through the locations to read out the map the reservoir implicitly stores.
//!
//! Here the backwards system is a reservoir of the forward one's settings and draws (its
//! `seed`), fed each block's location code (one input per point, 1 at the point and 0
//! elsewhere), with a ridge readout from its state to the block's range sensors (physical
//! units). It is trained on the true locations of every fold but the last (λ chosen on the
//! fold before it), then driven through the last fold by what the forward system believed: the
//! cross-validated predictions of the row's first reservoir, whose readout never saw that fold.
//! So the expected sensing at a point comes from the two reservoirs and the forward system's
//! own belief, and is set against what the robot measured at the same blocks.

use echoloc_reservoir::esn::{Reservoir, ReservoirConfig};
use echoloc_reservoir::readout::{design, RidgeSystem};
use echoloc_trainer::protocol::{fold_bounds, reservoir_config, Prepared, ReservoirResult};
use echoloc_trainer::{Settings, TrainError};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use serde::{Deserialize, Serialize};

/// The ridge λ grid of the backwards readout (chosen on the validation fold).
pub const LAMBDAS: [f64; 9] = [1e-4, 1e-3, 1e-2, 1e-1, 1.0, 1e1, 1e2, 1e3, 1e4];

/// What the backwards system expects at one point, and what was measured there.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PointSensing {
    /// The point's name.
    pub name: String,
    /// Blocks of the last fold truly at this point (0: the point is not in it, and the means are
    /// empty).
    pub blocks: usize,
    /// Mean expected reading per range sensor over those blocks, driven by the forward system's
    /// belief (the sensor's own units: proximity in [0, 1], or m).
    pub expected: Vec<f64>,
    /// The same, driven by the true locations.
    pub expected_from_truth: Vec<f64>,
    /// Mean measured reading per range sensor over those blocks.
    pub measured: Vec<f64>,
}

/// The map a localisation row's reservoir holds, and how well it matches the world.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HeldMap {
    /// The range sensors, in order.
    pub sensors: Vec<String>,
    /// Blocks the backwards readout was fitted on (every fold but the last).
    pub train_blocks: usize,
    /// Blocks of the last fold, where it is measured.
    pub test_blocks: usize,
    /// The λ chosen on the validation fold.
    pub lambda: f64,
    /// Share of the last fold's blocks where the forward system's belief was right.
    pub belief_right: f64,
    /// R² of each block's sensing on the last fold, driven by the belief: 1 − SSE / the error of
    /// the training blocks' mean sensing (0: no better than not knowing where it is).
    pub r2_blocks: f64,
    /// The same, driven by the true locations.
    pub r2_blocks_from_truth: f64,
    /// R² of the per-point mean sensing (expected against measured, over points × sensors, the
    /// reference again the training blocks' mean).
    pub r2_points: f64,
    /// Per point, in class order.
    pub points: Vec<PointSensing>,
}

/// The one-hot location code of a block (all 0 for "none").
fn code(label: i32, classes: usize) -> Vec<f32> {
    (0..classes)
        .map(|c| if label == c as i32 { 1.0 } else { 0.0 })
        .collect()
}

/// The ridge solution W ((n+1) × outputs) of X W ≈ Y, the bias (last column of X) unpenalised:
/// the readout's own ridge system, with the sensors as targets.
fn ridge(x: MatRef<'_, f64>, y: MatRef<'_, f64>, lambda: f64) -> Result<Mat<f64>, String> {
    let n1 = x.ncols();
    let mut xtx = Mat::<f64>::zeros(n1, n1);
    matmul(
        xtx.as_mut(),
        Accum::Replace,
        x.transpose(),
        x,
        1.0,
        Par::Seq,
    );
    let mut xty = Mat::<f64>::zeros(n1, y.ncols());
    matmul(
        xty.as_mut(),
        Accum::Replace,
        x.transpose(),
        y,
        1.0,
        Par::Seq,
    );
    let system = RidgeSystem::of_xtx(&xtx, lambda).map_err(|e| e.to_string())?;
    Ok(system.solve(xty.as_ref()))
}

fn product(x: MatRef<'_, f64>, w: &Mat<f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(x.nrows(), w.ncols());
    matmul(out.as_mut(), Accum::Replace, x, w.as_ref(), 1.0, Par::Seq);
    out
}

/// 1 − Σ(pred − actual)² / Σ(actual − reference)², over every entry.
fn r2(pred: &[Vec<f64>], actual: &[Vec<f64>], reference: &[f64]) -> f64 {
    let (mut sse, mut sst) = (0.0, 0.0);
    for (p, a) in pred.iter().zip(actual) {
        for ((p, a), r) in p.iter().zip(a).zip(reference) {
            sse += (p - a).powi(2);
            sst += (a - r).powi(2);
        }
    }
    if sst > 0.0 {
        1.0 - sse / sst
    } else {
        0.0
    }
}

fn mean_rows(rows: &[&Vec<f64>], width: usize) -> Vec<f64> {
    let mut m = vec![0.0; width];
    if rows.is_empty() {
        return Vec::new();
    }
    for r in rows {
        for (m, v) in m.iter_mut().zip(r.iter()) {
            *m += v;
        }
    }
    m.iter_mut().for_each(|v| *v /= rows.len() as f64);
    m
}

/// The map held by a localisation row: `prepared` its data, `cv` its first reservoir's
/// cross-validation (whose `predictions` are the belief), `names` the points.
pub fn held_map(
    settings: &Settings,
    prepared: &Prepared,
    cv: &ReservoirResult,
    names: &[String],
) -> Result<HeldMap, TrainError> {
    let classes = prepared.classes;
    let n = prepared.block_labels.len();
    let d_t = prepared.d_t as usize;
    let ranges = prepared.robot.ranges.len();
    let folds = settings.folds;
    if folds < 3 {
        return Err(TrainError::Config {
            field: "folds".into(),
            message: format!(
                "{folds}: the map needs at least 3 (train, validation and the last fold)"
            ),
        });
    }
    if cv.predictions.len() != n * d_t {
        return Err(TrainError::Config {
            field: "predictions".into(),
            message: format!(
                "{} predicted frames for {n} blocks of {d_t}: the map needs the cross-validated \
                 predictions of every block",
                cv.predictions.len()
            ),
        });
    }
    // Each block's range sensors in physical units, and where each recording starts.
    let norm = &prepared.normalizer;
    let sensing: Vec<Vec<f64>> = prepared
        .inputs
        .iter()
        .flatten()
        .map(|u| {
            (0..ranges)
                .map(|i| (u[i] * norm.std[i] + norm.mean[i]) as f64)
                .collect()
        })
        .collect();
    let mut starts = Vec::new();
    let mut at = 0;
    for rec in &prepared.inputs {
        starts.push(at);
        at += rec.len();
    }
    let belief: Vec<i32> = (0..n).map(|b| cv.predictions[b * d_t]).collect();
    let truth = &prepared.block_labels;

    let bounds = fold_bounds(n, folds);
    let (val_start, test_start) = (bounds[folds - 2], bounds[folds - 1]);
    let backwards = Reservoir::build(&ReservoirConfig {
        inputs: classes,
        ..reservoir_config(settings, prepared, settings.seed)
    })?;
    let neurons = backwards.neurons();
    // Driven by the truth throughout, and by the belief from the last fold on (the same state
    // up to there).
    let run = |from_belief: bool| {
        let mut state = backwards.new_state();
        let mut out = Vec::with_capacity(n * neurons);
        for b in 0..n {
            if starts.contains(&b) {
                state.reset();
            }
            let label = if from_belief && b >= test_start {
                belief[b]
            } else {
                truth[b]
            };
            out.extend_from_slice(backwards.step(&mut state, &code(label, classes)));
        }
        out
    };
    let by_truth = run(false);
    let by_belief = run(true);
    let y = Mat::from_fn(n, ranges, |t, i| sensing[t][i]);
    let rows = |states: &[f32], r: std::ops::Range<usize>| {
        design(&states[r.start * neurons..r.end * neurons], neurons)
    };
    let numerics = |m: String| TrainError::Config {
        field: "map".into(),
        message: m,
    };
    // λ on the validation fold, fitted on the folds before it.
    let fit_x = rows(&by_truth, 0..val_start);
    let val_x = rows(&by_truth, val_start..test_start);
    let mut best: Option<(f64, f64)> = None;
    for &lambda in &LAMBDAS {
        let Ok(w) = ridge(fit_x.as_ref(), y.subrows(0, val_start), lambda) else {
            continue;
        };
        let p = product(val_x.as_ref(), &w);
        let sse: f64 = (0..p.nrows())
            .flat_map(|t| (0..ranges).map(move |i| (t, i)))
            .map(|(t, i)| (p[(t, i)] - y[(val_start + t, i)]).powi(2))
            .sum();
        if best.is_none_or(|(_, s)| sse < s) {
            best = Some((lambda, sse));
        }
    }
    let (lambda, _) =
        best.ok_or_else(|| numerics("no λ of the grid gives a backwards readout".into()))?;
    let w = ridge(
        rows(&by_truth, 0..test_start).as_ref(),
        y.subrows(0, test_start),
        lambda,
    )
    .map_err(numerics)?;
    let to_rows = |m: Mat<f64>| -> Vec<Vec<f64>> {
        (0..m.nrows())
            .map(|t| (0..m.ncols()).map(|i| m[(t, i)]).collect())
            .collect()
    };
    let expected = to_rows(product(rows(&by_belief, test_start..n).as_ref(), &w));
    let from_truth = to_rows(product(rows(&by_truth, test_start..n).as_ref(), &w));
    let measured = &sensing[test_start..];
    let train_rows: Vec<&Vec<f64>> = sensing[..test_start].iter().collect();
    let reference = mean_rows(&train_rows, ranges);

    let mut points = Vec::with_capacity(classes);
    let (mut point_expected, mut point_measured) = (Vec::new(), Vec::new());
    for (c, name) in names.iter().enumerate().take(classes) {
        let at: Vec<usize> = (0..n - test_start)
            .filter(|t| truth[test_start + t] == c as i32)
            .collect();
        let pick = |v: &[Vec<f64>]| -> Vec<f64> {
            mean_rows(&at.iter().map(|t| &v[*t]).collect::<Vec<_>>(), ranges)
        };
        let p = PointSensing {
            name: name.clone(),
            blocks: at.len(),
            expected: pick(&expected),
            expected_from_truth: pick(&from_truth),
            measured: pick(measured),
        };
        if p.blocks > 0 {
            point_expected.push(p.expected.clone());
            point_measured.push(p.measured.clone());
        }
        points.push(p);
    }
    let right = (test_start..n).filter(|b| belief[*b] == truth[*b]).count();
    Ok(HeldMap {
        sensors: prepared
            .robot
            .ranges
            .iter()
            .map(|r| r.name.clone())
            .collect(),
        train_blocks: test_start,
        test_blocks: n - test_start,
        lambda,
        belief_right: right as f64 / (n - test_start).max(1) as f64,
        r2_blocks: r2(&expected, measured, &reference),
        r2_blocks_from_truth: r2(&from_truth, measured, &reference),
        r2_points: r2(&point_expected, &point_measured, &reference),
        points,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use echoloc_reservoir::model::Normalizer;
    use echoloc_schemas::Task;
    use echoloc_trainer::{protocol, RawConfig};

    const CLASSES: usize = 6;

    /// A walk through 6 points, 8 blocks at each, each point with its own sensing (plus a little
    /// noise); 2 raw frames per block.
    fn walk(blocks: usize) -> (Settings, Prepared) {
        let robot = echoloc_schemas::Robot::epuck(0.15).unwrap();
        let ranges = robot.ranges.len();
        let labels: Vec<i32> = (0..blocks).map(|b| ((b / 8) % CLASSES) as i32).collect();
        let mut seed = 12345u64;
        let mut noise = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.04
        };
        let physical: Vec<Vec<f32>> = labels
            .iter()
            .map(|&c| {
                (0..robot.num_values())
                    .map(|i| {
                        if i < ranges {
                            ((c as usize * 7 + i * 3) % 11) as f32 / 10.0 + noise()
                        } else {
                            0.5
                        }
                    })
                    .collect()
            })
            .collect();
        let normalizer = Normalizer::fit(&physical);
        let inputs = physical
            .iter()
            .map(|u| {
                let mut out = vec![0.0; u.len()];
                normalizer.apply(u, &mut out);
                out
            })
            .collect();
        let settings = Settings::from_raw(RawConfig {
            task: Some(Task::Locations),
            neurons: Some(60),
            reservoirs: Some(1),
            d_t: Some(2),
            ..RawConfig::default()
        })
        .unwrap();
        let prepared = Prepared {
            inputs: vec![inputs],
            raw_labels: labels.iter().flat_map(|l| [*l, *l]).collect(),
            positions: vec![(0.0, 0.0); 2 * blocks],
            block_labels: labels,
            dropped_frames: 0,
            normalizer,
            d_t: 2,
            classes: CLASSES,
            robot,
        };
        (settings, prepared)
    }

    fn names() -> Vec<String> {
        (1..=CLASSES).map(|c| c.to_string()).collect()
    }

    #[test]
    fn driven_by_a_right_belief_the_backwards_system_expects_what_each_point_measures() {
        let (settings, prepared) = walk(2100);
        let cv = protocol::evaluate_reservoir(&settings, &prepared, 1).unwrap();
        let map = held_map(&settings, &prepared, &cv, &names()).unwrap();
        assert_eq!(map.train_blocks + map.test_blocks, 2100);
        assert_eq!(map.sensors.len(), 8);
        assert!(map.belief_right > 0.9, "{map:?}");
        assert!(map.r2_blocks_from_truth > 0.9, "{map:?}");
        assert!(map.r2_points > 0.9, "{map:?}");
        for p in &map.points {
            assert!(p.blocks > 0, "{p:?}");
            for (e, m) in p.expected_from_truth.iter().zip(&p.measured) {
                assert!((e - m).abs() < 0.1, "point {}: {e} against {m}", p.name);
            }
        }
        // The same computation gives the same map.
        assert_eq!(held_map(&settings, &prepared, &cv, &names()).unwrap(), map);
    }

    #[test]
    fn a_wrong_belief_draws_another_points_map() {
        let (settings, prepared) = walk(2100);
        let mut cv = protocol::evaluate_reservoir(&settings, &prepared, 1).unwrap();
        let right = held_map(&settings, &prepared, &cv, &names()).unwrap();
        // Believe always one point further on than the truth.
        cv.predictions = prepared
            .raw_labels
            .iter()
            .map(|l| (l + 1) % CLASSES as i32)
            .collect();
        let wrong = held_map(&settings, &prepared, &cv, &names()).unwrap();
        assert_eq!(wrong.belief_right, 0.0);
        assert!(wrong.r2_points < right.r2_points - 0.5, "{wrong:?}");
        assert!(wrong.r2_blocks < right.r2_blocks - 0.5, "{wrong:?}");
        // Driven by the truth, nothing changed: the belief enters only on the last fold.
        assert_eq!(wrong.r2_blocks_from_truth, right.r2_blocks_from_truth);
        assert_eq!(wrong.lambda, right.lambda);
    }

    #[test]
    fn predictions_that_do_not_cover_every_block_or_too_few_folds_are_refused() {
        let (mut settings, prepared) = walk(2100);
        let mut cv = protocol::evaluate_reservoir(&settings, &prepared, 1).unwrap();
        cv.predictions.pop();
        let e = held_map(&settings, &prepared, &cv, &names()).unwrap_err();
        assert!(
            e.to_string()
                .contains("4199 predicted frames for 2100 blocks"),
            "{e}"
        );
        cv.predictions.push(0);
        settings.folds = 2;
        let e = held_map(&settings, &prepared, &cv, &names()).unwrap_err();
        assert!(e.to_string().contains("at least 3"), "{e}");
    }
}
