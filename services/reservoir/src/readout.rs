//! The trained part: a linear readout y = W_out x + b (paper eq. 4), fitted by ridge regression
//! (one Gram matrix shared by every λ of a grid) or plain least squares, on Fisher-labelled
//! targets (eq. 5); and winner-take-all.

use crate::kernel::{dot, dot2};
use crate::ReservoirError;
use faer::linalg::matmul::matmul;
use faer::linalg::solvers::{Solve, SolveLstsq};
use faer::{Accum, Mat, MatRef, Par, Side};

/// ±1 targets: row t has +1 in column `labels[t]` and −1 elsewhere; a negative label ("none")
/// gives a row of −1.
pub fn targets(labels: &[i32], classes: usize) -> Mat<f64> {
    Mat::from_fn(labels.len(), classes, |t, c| {
        if labels[t] == c as i32 {
            1.0
        } else {
            -1.0
        }
    })
}

/// Fisher labelling (eq. 5): in each column, +1 becomes (n₊+n₋)/n₊ and −1 becomes −(n₊+n₋)/n₋,
/// so that the column sums to 0. A column without positives (or negatives) is left as it is.
pub fn fisher(y: &mut Mat<f64>) {
    for c in 0..y.ncols() {
        let pos = y.col(c).iter().filter(|v| **v > 0.0).count() as f64;
        let neg = y.col(c).iter().filter(|v| **v < 0.0).count() as f64;
        if pos == 0.0 || neg == 0.0 {
            continue;
        }
        let total = pos + neg;
        for v in y.col_mut(c).iter_mut() {
            *v = if *v > 0.0 { total / pos } else { -total / neg };
        }
    }
}

/// The design matrix: states (T × n, row-major f32) with a constant 1 appended (the bias).
pub fn design(states: &[f32], n: usize) -> Mat<f64> {
    let t = states.len() / n;
    let mut x = Mat::<f64>::zeros(t, n + 1);
    // Column-major from row-major in tiles of rows: element by element down a column would read
    // one state per cache line (the whole matrix is hundreds of MB at d_t 1).
    const TILE: usize = 64;
    for start in (0..t).step_by(TILE) {
        let rows = start..(start + TILE).min(t);
        for j in 0..n {
            let col = x
                .col_mut(j)
                .try_as_col_major_mut()
                .expect("a Mat's columns are contiguous")
                .as_slice_mut();
            for i in rows.clone() {
                col[i] = states[i * n + j] as f64;
            }
        }
    }
    x.col_mut(n).fill(1.0);
    x
}

/// X'X by its lower triangle (half the products of a full X'X), mirrored: the same bits as the
/// full product, whose every entry is the same dot product in the same order (a test holds it).
fn gram_matrix(x: MatRef<'_, f64>, par: Par) -> Mat<f64> {
    use faer::linalg::matmul::triangular::{matmul as triangular, BlockStructure};
    let n1 = x.ncols();
    let mut xtx = Mat::zeros(n1, n1);
    triangular(
        xtx.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Replace,
        x.transpose(),
        BlockStructure::Rectangular,
        x,
        BlockStructure::Rectangular,
        1.0,
        par,
    );
    for j in 1..n1 {
        for i in 0..j {
            xtx[(i, j)] = xtx[(j, i)];
        }
    }
    xtx
}

/// The sufficient statistics of every ridge fit on some rows: X'X, and per class X'P_c (the sum
/// of the rows whose label is c). With them the product X'Y for ±1 targets, Fisher-labelled or
/// not, follows without the rows: Y_c = a·P_c − b·(1 − P_c), and X'1 is X'X's bias column.
/// Statistics of disjoint row sets add up, so cross-validation folds share them.
#[derive(Debug, Clone)]
pub struct Gram {
    /// X'X, (n+1) × (n+1).
    pub xtx: Mat<f64>,
    /// X'P, (n+1) × classes.
    pub xtp: Mat<f64>,
    /// Rows of each class.
    pub counts: Vec<f64>,
    /// Rows summed.
    pub rows: f64,
}

impl Gram {
    /// The statistics of design rows `x` (bias column last) labelled `labels` (−1: none).
    pub fn of(x: MatRef<'_, f64>, labels: &[i32], classes: usize, par: Par) -> Gram {
        assert_eq!(x.nrows(), labels.len());
        let xtx = gram_matrix(x, par);
        let p = Mat::from_fn(labels.len(), classes, |t, c| {
            if labels[t] == c as i32 {
                1.0
            } else {
                0.0
            }
        });
        let mut xtp = Mat::zeros(x.ncols(), classes);
        matmul(
            xtp.as_mut(),
            Accum::Replace,
            x.transpose(),
            p.as_ref(),
            1.0,
            par,
        );
        let mut counts = vec![0.0; classes];
        for l in labels {
            if *l >= 0 && (*l as usize) < classes {
                counts[*l as usize] += 1.0;
            }
        }
        Gram {
            xtx,
            xtp,
            counts,
            rows: labels.len() as f64,
        }
    }

    /// The statistics of the rows of both (`sign` = −1 removes `other`'s rows).
    pub fn combine(&self, other: &Gram, sign: f64) -> Gram {
        Gram {
            xtx: &self.xtx + sign * &other.xtx,
            xtp: &self.xtp + sign * &other.xtp,
            counts: self
                .counts
                .iter()
                .zip(&other.counts)
                .map(|(a, b)| a + sign * b)
                .collect(),
            rows: self.rows + sign * other.rows,
        }
    }

    /// X'Y for the ±1 targets of these rows, Fisher-labelled (eq. 5) or not.
    pub fn xty(&self, fisher: bool) -> Mat<f64> {
        let n1 = self.xtx.nrows();
        let bias = n1 - 1;
        Mat::from_fn(n1, self.counts.len(), |i, c| {
            let pos = self.counts[c];
            let neg = self.rows - pos;
            let (a, b) = if fisher && pos > 0.0 && neg > 0.0 {
                (self.rows / pos, self.rows / neg)
            } else {
                (1.0, 1.0)
            };
            let xp = self.xtp[(i, c)];
            let x1 = self.xtx[(i, bias)];
            a * xp - b * (x1 - xp)
        })
    }
}

/// The ridge system X'X + λI of some rows, factored once (Cholesky): every labelling's fit at
/// this λ solves with the same factor, so a grid of labellings × λ costs one factorisation per λ.
pub struct RidgeSystem {
    llt: faer::linalg::solvers::Llt<f64>,
}

impl RidgeSystem {
    /// Factors X'X + λI of `gram` (the bias is not penalised).
    pub fn factor(gram: &Gram, lambda: f64) -> Result<RidgeSystem, ReservoirError> {
        RidgeSystem::of_xtx(&gram.xtx, lambda)
    }

    /// Factors X'X + λI for any X'X whose last row and column are the bias's (not penalised).
    pub fn of_xtx(xtx: &Mat<f64>, lambda: f64) -> Result<RidgeSystem, ReservoirError> {
        if !(lambda.is_finite() && lambda >= 0.0) {
            return Err(ReservoirError::Config {
                field: "lambda".into(),
                message: format!("{lambda}: expected a finite value >= 0"),
            });
        }
        let n1 = xtx.nrows();
        let mut a = xtx.clone();
        for i in 0..n1 - 1 {
            a[(i, i)] += lambda;
        }
        let llt = a.llt(Side::Lower).map_err(|e| {
            ReservoirError::Numerics(format!(
                "X'X + {lambda}·I is not positive definite ({e:?}): use a larger λ or least squares"
            ))
        })?;
        Ok(RidgeSystem { llt })
    }

    /// The weights W of (X'X + λI) W = `xty`, for any targets (a regression's, too).
    pub fn solve(&self, xty: MatRef<'_, f64>) -> Mat<f64> {
        self.llt.solve(xty)
    }

    /// The readout of `gram`'s rows with ±1 targets, Fisher-labelled if `fisher`.
    pub fn readout(&self, gram: &Gram, fisher: bool) -> Readout {
        let sol = self.llt.solve(gram.xty(fisher));
        Readout::from_solution(sol.as_ref())
    }
}

/// The QR factorisation of a design matrix X, shared by every labelling's least-squares fit.
pub struct LeastSquaresSystem {
    qr: faer::linalg::solvers::ColPivQr<f64>,
}

impl LeastSquaresSystem {
    /// Factors X (column-pivoted QR); it needs at least as many rows as columns.
    pub fn factor(x: MatRef<'_, f64>) -> Result<LeastSquaresSystem, ReservoirError> {
        if x.nrows() < x.ncols() {
            return Err(ReservoirError::Numerics(format!(
                "least squares needs at least as many samples ({}) as weights per class ({})",
                x.nrows(),
                x.ncols()
            )));
        }
        Ok(LeastSquaresSystem { qr: x.col_piv_qr() })
    }

    /// The readout minimising ‖XW − Y‖² for targets `y` (one row per row of X).
    pub fn readout(&self, y: MatRef<'_, f64>) -> Readout {
        let sol = self.qr.solve_lstsq(y);
        Readout::from_solution(sol.as_ref())
    }
}

/// A fitted readout: per class, n weights and a bias.
#[derive(Debug, Clone, PartialEq)]
pub struct Readout {
    n: usize,
    classes: usize,
    /// classes × (n + 1), row-major; the last column is the bias.
    w: Vec<f32>,
}

impl Readout {
    /// A readout from its weights (classes × (n+1), row-major, bias last).
    pub fn from_weights(n: usize, classes: usize, w: Vec<f32>) -> Result<Readout, ReservoirError> {
        if classes == 0 || w.len() != classes * (n + 1) {
            return Err(ReservoirError::Shape {
                what: "W_out".into(),
                got: w.len(),
                want: classes.max(1) * (n + 1),
            });
        }
        Ok(Readout { n, classes, w })
    }

    fn from_solution(sol: MatRef<'_, f64>) -> Readout {
        let (n1, classes) = (sol.nrows(), sol.ncols());
        let mut w = Vec::with_capacity(classes * n1);
        for c in 0..classes {
            for i in 0..n1 {
                w.push(sol[(i, c)] as f32);
            }
        }
        Readout {
            n: n1 - 1,
            classes,
            w,
        }
    }

    /// Ridge regression on the rows' ±1 targets (Fisher-labelled if `fisher`): minimises
    /// ‖XW − Y‖² + λ‖W‖² (the bias is not penalised), by Cholesky.
    pub fn ridge(gram: &Gram, lambda: f64, fisher: bool) -> Result<Readout, ReservoirError> {
        Ok(RidgeSystem::factor(gram, lambda)?.readout(gram, fisher))
    }

    /// Plain least squares: minimises ‖XW − Y‖² by a QR factorisation of X (no normal equations).
    pub fn least_squares(
        x: MatRef<'_, f64>,
        y: MatRef<'_, f64>,
    ) -> Result<Readout, ReservoirError> {
        Ok(LeastSquaresSystem::factor(x)?.readout(y))
    }

    /// Neurons it reads.
    pub fn neurons(&self) -> usize {
        self.n
    }

    /// Outputs.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The weights, classes × (n+1) row-major, bias last.
    pub fn weights(&self) -> &[f32] {
        &self.w
    }

    /// Scores for state `x` into `out` (one per class). Allocates nothing.
    pub fn apply(&self, x: &[f32], out: &mut [f32]) {
        assert_eq!(x.len(), self.n);
        let row = self.n + 1;
        // Several classes per pass share the loads of x (same bits as one at a time).
        let out = &mut out[..self.classes];
        let mut c = 0;
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::Simd::Avx512.available() {
            let n = self.n;
            let mut quads = out.chunks_exact_mut(4);
            for o in &mut quads {
                let w = |k: usize| &self.w[(c + k) * row..(c + k) * row + n];
                // SAFETY: the CPU has AVX-512F, AVX2 and FMA; every row has x's length.
                let d = unsafe { crate::kernel::dot4_avx512([w(0), w(1), w(2), w(3)], x) };
                for k in 0..4 {
                    o[k] = d[k] + self.w[(c + k) * row + n];
                }
                c += 4;
            }
        }
        let out = &mut out[c..];
        let mut pairs = out.chunks_exact_mut(2);
        for o in &mut pairs {
            let (w1, w2) = (
                &self.w[c * row..(c + 1) * row],
                &self.w[(c + 1) * row..(c + 2) * row],
            );
            let (a, b) = dot2(&w1[..self.n], &w2[..self.n], x);
            o[0] = a + w1[self.n];
            o[1] = b + w2[self.n];
            c += 2;
        }
        if let [o] = pairs.into_remainder() {
            let w = &self.w[c * row..(c + 1) * row];
            *o = dot(&w[..self.n], x) + w[self.n];
        }
    }
}

/// Winner-take-all: the highest score; with `allow_none`, `None` when every score is negative
/// (the events task: "no event"). Ties go to the lower class.
pub fn winner(scores: &[f32], allow_none: bool) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (i, s) in scores.iter().enumerate() {
        if best.is_none_or(|b| *s > scores[b]) {
            best = Some(i);
        }
    }
    match best {
        Some(b) if allow_none && scores[b] < 0.0 => None,
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic tanh-like states, as a reservoir gives.
    fn states(t: usize, n: usize) -> Vec<f32> {
        (0..t * n)
            .map(|k| (((k * 7919 + k / n * 104729) % 2003) as f64 / 1001.0 - 1.0).tanh() as f32)
            .collect()
    }

    #[test]
    fn the_design_and_the_triangular_gram_are_the_plain_ones_bit_for_bit() {
        // The shapes of a fold at d_t 1 and 50, a small one, and sizes off the kernels' blocks.
        for (t, n) in [(15000, 800), (571, 800), (37, 5), (1000, 203)] {
            let st = states(t, n);
            let plain = Mat::from_fn(
                t,
                n + 1,
                |i, j| {
                    if j == n {
                        1.0
                    } else {
                        st[i * n + j] as f64
                    }
                },
            );
            let x = design(&st, n);
            assert!(x == plain, "{t}x{n}: the design differs");
            let mut full = Mat::zeros(n + 1, n + 1);
            matmul(
                full.as_mut(),
                Accum::Replace,
                x.transpose(),
                x.as_ref(),
                1.0,
                Par::Seq,
            );
            for par in [Par::Seq, Par::rayon(2)] {
                let g = gram_matrix(x.as_ref(), par);
                let same = (0..n + 1)
                    .all(|j| (0..n + 1).all(|i| g[(i, j)].to_bits() == full[(i, j)].to_bits()));
                assert!(same, "{t}x{n} ({par:?}): X'X differs from the full product");
            }
        }
    }

    #[test]
    fn a_shared_factor_gives_each_labelling_the_readout_of_its_own_fit() {
        let (t, n) = (400, 30);
        let x = design(&states(t, n), n);
        let labels: Vec<i32> = (0..t).map(|i| ((i / 17) % 4) as i32 - 1).collect();
        let gram = Gram::of(x.as_ref(), &labels, 3, Par::Seq);
        let system = RidgeSystem::factor(&gram, 0.1).unwrap();
        let ls = LeastSquaresSystem::factor(x.as_ref()).unwrap();
        for fisher_on in [true, false] {
            let own = Readout::ridge(&gram, 0.1, fisher_on).unwrap();
            assert_eq!(system.readout(&gram, fisher_on), own);
            let mut y = targets(&labels, 3);
            if fisher_on {
                fisher(&mut y);
            }
            let own = Readout::least_squares(x.as_ref(), y.as_ref()).unwrap();
            assert_eq!(ls.readout(y.as_ref()), own);
        }
    }

    #[test]
    fn fisher_labels_make_every_column_sum_to_zero() {
        let labels = [0, 0, 1, 2, -1, 0, 1, 1, 1, -1];
        let mut y = targets(&labels, 3);
        assert_eq!(y[(4, 0)], -1.0);
        assert_eq!(y[(0, 0)], 1.0);
        fisher(&mut y);
        for c in 0..3 {
            let s: f64 = y.col(c).iter().sum();
            assert!(s.abs() < 1e-12, "class {c}: {s}");
        }
        // class 0: 3 positives of 10 → +10/3, −10/7
        assert!((y[(0, 0)] - 10.0 / 3.0).abs() < 1e-12);
        assert!((y[(2, 0)] + 10.0 / 7.0).abs() < 1e-12);
        // A class that never occurs keeps its −1s.
        let mut y = targets(&[0, 0], 2);
        fisher(&mut y);
        assert_eq!(y[(0, 1)], -1.0);
    }

    #[test]
    fn winner_take_all_with_and_without_none() {
        assert_eq!(winner(&[0.1, 0.7, -0.3], false), Some(1));
        assert_eq!(winner(&[0.1, 0.7, -0.3], true), Some(1));
        assert_eq!(winner(&[-0.1, -0.7, -0.3], true), None);
        assert_eq!(winner(&[-0.1, -0.7, -0.3], false), Some(0));
        assert_eq!(winner(&[0.5, 0.5], false), Some(0));
        assert_eq!(winner(&[], false), None);
    }

    /// 40 samples, 3 features (+ bias column), labels of 3 classes and "none".
    fn problem() -> (Mat<f64>, Vec<i32>) {
        let x = Mat::from_fn(40, 4, |i, j| {
            if j == 3 {
                1.0
            } else {
                ((i * (j + 3) * 7 % 17) as f64 / 8.0 - 1.0) + 0.01 * j as f64
            }
        });
        let labels = (0..40)
            .map(|i: i32| i * 7 % 5 - 1)
            .map(|l| l.min(2))
            .collect();
        (x, labels)
    }

    #[test]
    fn gram_targets_equal_those_of_the_explicit_fisher_labels() {
        let (x, labels) = problem();
        for fisher_on in [false, true] {
            let mut y = targets(&labels, 3);
            if fisher_on {
                fisher(&mut y);
            }
            let explicit = x.transpose() * &y;
            let via_gram = Gram::of(x.as_ref(), &labels, 3, Par::Seq).xty(fisher_on);
            assert!((&explicit - &via_gram).norm_max() < 1e-9);
        }
    }

    #[test]
    fn ridge_equals_the_closed_form() {
        let (x, labels) = problem();
        let mut y = targets(&labels, 3);
        fisher(&mut y);
        let lambda = 0.7;
        let r = Readout::ridge(&Gram::of(x.as_ref(), &labels, 3, Par::Seq), lambda, true).unwrap();
        // Closed form (X'X + λ diag(1,1,1,0))⁻¹ X'Y by Gaussian elimination, in plain f64.
        let xtx = x.transpose() * &x;
        let xty = x.transpose() * &y;
        let mut a = xtx.clone();
        for i in 0..3 {
            a[(i, i)] += lambda;
        }
        let sol = a.partial_piv_lu().solve(&xty);
        for c in 0..3 {
            for i in 0..4 {
                let got = r.weights()[c * 4 + i] as f64;
                assert!(
                    (got - sol[(i, c)]).abs() < 1e-5,
                    "{c},{i}: {got} vs {}",
                    sol[(i, c)]
                );
            }
        }
    }

    #[test]
    fn ridge_with_lambda_to_zero_is_least_squares() {
        let (x, labels) = problem();
        let y = targets(&labels, 3);
        let gram = Gram::of(x.as_ref(), &labels, 3, Par::Seq);
        let ls = Readout::least_squares(x.as_ref(), y.as_ref()).unwrap();
        let ridge = Readout::ridge(&gram, 1e-10, false).unwrap();
        for (a, b) in ls.weights().iter().zip(ridge.weights()) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        // And the least-squares residual is orthogonal to the features.
        let mut out = [0.0f32; 3];
        let mut xtr = [0.0f64; 4 * 3];
        for i in 0..40 {
            let xi: Vec<f32> = (0..3).map(|j| x[(i, j)] as f32).collect();
            ls.apply(&xi, &mut out);
            for c in 0..3 {
                let r = y[(i, c)] - out[c] as f64;
                for j in 0..4 {
                    xtr[j * 3 + c] += x[(i, j)] * r;
                }
            }
        }
        assert!(xtr.iter().all(|v| v.abs() < 1e-3), "{xtr:?}");
    }

    #[test]
    fn grams_of_parts_add_up() {
        let (x, labels) = problem();
        let all = Gram::of(x.as_ref(), &labels, 3, Par::Seq);
        let a = Gram::of(x.subrows(0, 15), &labels[..15], 3, Par::Seq);
        let b = Gram::of(x.subrows(15, 25), &labels[15..], 3, Par::Seq);
        let rest = all.combine(&a, -1.0);
        assert_eq!(rest.rows, 25.0);
        assert!((&rest.xtx - &b.xtx).norm_max() < 1e-9);
        assert!((&rest.xty(true) - &b.xty(true)).norm_max() < 1e-9);
        assert!((&a.combine(&b, 1.0).xtp - &all.xtp).norm_max() < 1e-9);
    }

    #[test]
    fn bad_lambda_is_refused() {
        let (x, labels) = problem();
        let g = Gram::of(x.as_ref(), &labels, 3, Par::Seq);
        let e = Readout::ridge(&g, -1.0, true).unwrap_err().to_string();
        assert!(e.contains("lambda"), "{e}");
        assert!(Readout::ridge(&g, f64::NAN, true).is_err());
    }
}
