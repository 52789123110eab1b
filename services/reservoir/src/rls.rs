//! Online readout learning: recursive least squares (RLS) with a forgetting factor, for a
//! readout that learns while it predicts. One labelled state at a time, no
//! allocation per update, a class added the first time a label names it.
//!
//! What it computes. After updates with states x₁ … x_T (each with the bias 1 appended) and
//! labels, with forgetting factor f (f = 1: never forget) and initial P₀ = diag(1/δ, …,
//! 1/δ, 1/δ_bias), the weights of class c are the minimiser of
//!
//! Σₜ f^(T−t) (w·xₜ − yₜ,c)² + f^T (δ‖w‖² + δ_bias·w_bias²)
//!
//! with yₜ,c = +1 where the label is c and −1 elsewhere (the trainer's ±1 targets, without
//! Fisher labelling, which needs the class counts of the whole run). With f = 1 that is ridge
//! regression with λ = δ (the bias penalised by δ_bias, which ridge leaves at 0): the test
//! `with_no_forgetting_it_is_ridge` checks it against a direct solve to 1e-9.
//!
//! The update keeps P, the inverse of the weighted X'X plus the regulariser, as a square root
//! S with P = S Sᵀ (Potter's algorithm): φ = Sᵀx, π = Sφ = P x, γ = f + |φ|²;
//! wᶜ += (yᶜ − wᶜ·x) π/γ; S ← (S − β π φᵀ)/√f with β = 1/(γ + √(fγ)).
//!
//! Numerical safety:
//! - P = S Sᵀ is symmetric positive semi-definite whatever rounding does to S, and γ ≥ f > 0:
//!   the conventional update P ← (P − ππᵀ/γ)/f loses that over long runs with forgetting
//!   (measured: γ < 0 within 6,000 updates of an 8-neuron stream at f = 0.99).
//! - Wind-up: in directions the stream does not excite, dividing by f every step would grow P
//!   without bound. P is divided by f only while its trace (‖S‖²) stays at most P₀'s, and is
//!   otherwise scaled back to that trace: a scalar scaling. With f = 1 this never acts (the
//!   trace only falls).
//! - An update whose state is not finite, or whose gain is not, is refused and changes
//!   nothing: the readout in use is the last good one.
//!
//! A new class: the first label naming class c adds it, with the weights its −1 targets over
//! every past state give, w = −P r, where r is the forgotten sum of the past states (kept as
//! the stream goes). From zero weights, and while the wind-up bound has not acted (always with
//! f = 1), that is exactly what learning it from the start would have given.
//!
//! Every product is a plain loop in a fixed order: the same bits on every CPU.

use crate::readout::Readout;
use crate::ReservoirError;

/// The smallest δ (the ridge λ) an online readout takes.
pub const MIN_DELTA: f64 = 1e-9;
/// The smallest δ of the bias.
pub const MIN_DELTA_BIAS: f64 = 1e-12;
/// The largest δ.
pub const MAX_DELTA: f64 = 1e9;

/// Settings of an online readout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RlsSettings {
    /// Forgetting factor f in (0, 1]: a state's weight falls by f per update (1: remember
    /// everything; 0.9999 forgets with a time constant of 10,000 updates).
    pub forgetting: f64,
    /// Regulariser δ of the weights (the ridge λ), > 0: P₀'s weight diagonal is 1/δ.
    pub delta: f64,
    /// Regulariser of the bias, > 0 (small: ridge does not penalise the bias).
    pub delta_bias: f64,
    /// The most classes it may learn (the prediction message holds at most
    /// [`echoloc_schemas::MAX_CLASSES`] scores).
    pub max_classes: usize,
}

impl Default for RlsSettings {
    fn default() -> Self {
        RlsSettings {
            forgetting: 1.0,
            delta: 1.0,
            delta_bias: 1e-6,
            max_classes: echoloc_schemas::MAX_CLASSES,
        }
    }
}

impl RlsSettings {
    fn validate(&self) -> Result<(), ReservoirError> {
        let bad = |field: &str, message: String| {
            Err(ReservoirError::Config {
                field: field.into(),
                message,
            })
        };
        if !(self.forgetting > 0.0 && self.forgetting <= 1.0) {
            return bad(
                "forgetting",
                format!("{}: expected a value in (0, 1]", self.forgetting),
            );
        }
        // P₀ = 1/δ: a δ far below these makes P, and so the weights, overflow (measured: inf
        // scores from δ = 1e-300, a useless readout from 1e-20).
        if !(self.delta.is_finite() && (MIN_DELTA..=MAX_DELTA).contains(&self.delta)) {
            return bad(
                "delta",
                format!(
                    "{}: expected a value from {MIN_DELTA:e} to {MAX_DELTA:e}",
                    self.delta
                ),
            );
        }
        if !(self.delta_bias.is_finite() && (MIN_DELTA_BIAS..=MAX_DELTA).contains(&self.delta_bias))
        {
            return bad(
                "delta-bias",
                format!(
                    "{}: expected a value from {MIN_DELTA_BIAS:e} to {MAX_DELTA:e}",
                    self.delta_bias
                ),
            );
        }
        if self.max_classes == 0 || self.max_classes > echoloc_schemas::MAX_CLASSES {
            return bad(
                "max-classes",
                format!(
                    "{}: expected 1 to {} (the prediction's scores)",
                    self.max_classes,
                    echoloc_schemas::MAX_CLASSES
                ),
            );
        }
        Ok(())
    }
}

/// Why an update was refused (nothing changed).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UpdateError {
    /// The label names a class beyond what the readout may hold.
    #[error("label {label}: the readout holds at most {max} classes (0 to {})", .max - 1)]
    TooManyClasses {
        /// The label.
        label: i32,
        /// The most classes.
        max: usize,
    },
    /// The state has another length than the readout reads.
    #[error("a state of {got} values; the readout reads {want}")]
    Shape {
        /// Its length.
        got: usize,
        /// The readout's.
        want: usize,
    },
    /// The state holds a NaN or an infinity, or the update's gain is not finite and positive.
    #[error("not a usable update: {0}")]
    Numerics(String),
}

/// Everything an online readout has learned, to continue it exactly elsewhere (a snapshot's
/// `online.*` tensors).
#[derive(Debug, Clone, PartialEq)]
pub struct RlsState {
    /// S, (n+1) × (n+1), row-major: P = S Sᵀ.
    pub s: Vec<f64>,
    /// The forgotten sum of the states so far, n+1.
    pub r: Vec<f64>,
    /// The weights of the classes learned, classes × (n+1), bias last.
    pub w: Vec<f64>,
    /// Classes learned.
    pub classes: usize,
    /// Updates taken.
    pub updates: u64,
    /// The δ and δ_bias P started from (they set the wind-up bound).
    pub delta: f64,
    /// See `delta`.
    pub delta_bias: f64,
}

/// A readout learned one labelled state at a time.
#[derive(Debug, Clone)]
pub struct Rls {
    /// Neurons read (the bias is one more).
    n: usize,
    settings: RlsSettings,
    /// Classes learned so far.
    classes: usize,
    /// S, (n+1) × (n+1), row-major: P = S Sᵀ (Potter's square root).
    s: Vec<f64>,
    /// P₀'s trace: the wind-up bound.
    trace0: f64,
    /// max_classes × (n+1), row-major, bias last; rows beyond `classes` are 0.
    w: Vec<f64>,
    /// The forgotten sum of every state so far, with its bias (for a new class's weights).
    r: Vec<f64>,
    /// Buffers: the state with its bias, Sᵀx, and P x.
    x: Vec<f64>,
    phi: Vec<f64>,
    px: Vec<f64>,
    updates: u64,
}

impl Rls {
    /// An online readout of `n` neurons that knows no class yet.
    pub fn new(n: usize, settings: RlsSettings) -> Result<Rls, ReservoirError> {
        settings.validate()?;
        if n == 0 {
            return Err(ReservoirError::Shape {
                what: "online readout neurons".into(),
                got: 0,
                want: 1,
            });
        }
        let n1 = n + 1;
        let mut s = vec![0.0; n1 * n1];
        for i in 0..n {
            s[i * n1 + i] = (1.0 / settings.delta).sqrt();
        }
        s[n * n1 + n] = (1.0 / settings.delta_bias).sqrt();
        let trace0 = n as f64 / settings.delta + 1.0 / settings.delta_bias;
        Ok(Rls {
            n,
            settings,
            classes: 0,
            s,
            trace0,
            w: vec![0.0; settings.max_classes * n1],
            r: vec![0.0; n1],
            x: vec![0.0; n1],
            phi: vec![0.0; n1],
            px: vec![0.0; n1],
            updates: 0,
        })
    }

    /// An online readout that starts from a trained one's weights (P₀ as [`Rls::new`]: how far
    /// the first updates move them is set by δ).
    pub fn from_readout(readout: &Readout, settings: RlsSettings) -> Result<Rls, ReservoirError> {
        let mut rls = Rls::new(readout.neurons(), settings)?;
        if readout.classes() > settings.max_classes {
            return Err(ReservoirError::Shape {
                what: "online readout classes".into(),
                got: readout.classes(),
                want: settings.max_classes,
            });
        }
        for (dst, src) in rls.w.iter_mut().zip(readout.weights()) {
            *dst = *src as f64;
        }
        rls.classes = readout.classes();
        Ok(rls)
    }

    /// What it has learned, to continue elsewhere ([`Rls::from_state`]).
    pub fn state(&self) -> RlsState {
        let n1 = self.n + 1;
        RlsState {
            s: self.s.clone(),
            r: self.r.clone(),
            w: self.w[..self.classes * n1].to_vec(),
            classes: self.classes,
            updates: self.updates,
            delta: self.settings.delta,
            delta_bias: self.settings.delta_bias,
        }
    }

    /// Continues a readout of `n` neurons from `state`: the same bits as if it had never
    /// stopped. `settings` gives the forgetting factor and the most classes; δ and δ_bias are
    /// the state's (P holds them).
    pub fn from_state(
        n: usize,
        settings: RlsSettings,
        state: &RlsState,
    ) -> Result<Rls, ReservoirError> {
        let settings = RlsSettings {
            delta: state.delta,
            delta_bias: state.delta_bias,
            ..settings
        };
        let mut rls = Rls::new(n, settings)?;
        let n1 = n + 1;
        let shape = |what: &str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(ReservoirError::Shape {
                    what: format!("online state {what}"),
                    got,
                    want,
                })
            }
        };
        shape("S", state.s.len(), n1 * n1)?;
        shape("r", state.r.len(), n1)?;
        shape("weights", state.w.len(), state.classes * n1)?;
        if state.classes > settings.max_classes {
            return Err(ReservoirError::Shape {
                what: "online state classes".into(),
                got: state.classes,
                want: settings.max_classes,
            });
        }
        if [&state.s, &state.r, &state.w]
            .iter()
            .any(|v| v.iter().any(|x| !x.is_finite()))
        {
            return Err(ReservoirError::Numerics(
                "the online state holds a NaN or an infinity".into(),
            ));
        }
        rls.s.copy_from_slice(&state.s);
        rls.r.copy_from_slice(&state.r);
        rls.w[..state.w.len()].copy_from_slice(&state.w);
        rls.classes = state.classes;
        rls.updates = state.updates;
        Ok(rls)
    }

    /// Neurons read.
    pub fn neurons(&self) -> usize {
        self.n
    }

    /// Classes learned so far.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// Updates taken.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Learns that `state` (n values) is of class `label` (a negative label: of none, so every
    /// class's target is −1). A label beyond the classes known adds the classes up to it.
    /// Allocates nothing. On an error nothing changed.
    pub fn update(&mut self, state: &[f32], label: i32) -> Result<(), UpdateError> {
        let (n, n1) = (self.n, self.n + 1);
        if state.len() != n {
            return Err(UpdateError::Shape {
                got: state.len(),
                want: n,
            });
        }
        let max = self.settings.max_classes;
        if label >= 0 && label as usize >= max {
            return Err(UpdateError::TooManyClasses { label, max });
        }
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            return Err(UpdateError::Numerics(format!(
                "state value {i} is {}",
                state[i]
            )));
        }
        for (d, s) in self.x.iter_mut().zip(state) {
            *d = *s as f64;
        }
        self.x[n] = 1.0;
        let f = self.settings.forgetting;
        // A class seen for the first time: its weights from its −1 targets so far, −P r.
        if label >= 0 && label as usize >= self.classes {
            t_times(&self.s, n1, &self.r, &mut self.phi);
            for c in self.classes..=label as usize {
                let wc = &mut self.w[c * n1..(c + 1) * n1];
                for (wi, row) in wc.iter_mut().zip(self.s.chunks_exact(n1)) {
                    *wi = -dot(row, &self.phi);
                }
            }
            self.classes = label as usize + 1;
        }
        // φ = Sᵀx, π = Sφ = P x, γ = f + |φ|² (≥ f > 0 whatever rounding did to S).
        t_times(&self.s, n1, &self.x, &mut self.phi);
        for (pi, row) in self.px.iter_mut().zip(self.s.chunks_exact(n1)) {
            *pi = dot(row, &self.phi);
        }
        let gamma = f + dot(&self.phi, &self.phi);
        if !gamma.is_finite() {
            return Err(UpdateError::Numerics(format!(
                "the gain's denominator x'Px + f is {gamma}"
            )));
        }
        // The weights: wᶜ += (yᶜ − wᶜ·x) π/γ.
        let inv_gamma = 1.0 / gamma;
        for c in 0..self.classes {
            let w = &mut self.w[c * n1..(c + 1) * n1];
            let score = dot(w, &self.x);
            let target = if label == c as i32 { 1.0 } else { -1.0 };
            let e = (target - score) * inv_gamma;
            for (wi, pi) in w.iter_mut().zip(&self.px) {
                *wi += e * pi;
            }
        }
        // Potter's square-root step: S ← (S − β π φᵀ) with β = 1/(γ + √(fγ)) makes
        // S Sᵀ = P − π πᵀ/γ; then P is divided by f, within the wind-up bound.
        let beta = 1.0 / (gamma + (f * gamma).sqrt());
        let mut trace = 0.0;
        for (row, pi) in self.s.chunks_exact_mut(n1).zip(&self.px) {
            let a = beta * pi;
            for (sij, phj) in row.iter_mut().zip(&self.phi) {
                *sij -= a * phj;
                trace += *sij * *sij;
            }
        }
        let grow = if trace / f <= self.trace0 {
            1.0 / f
        } else {
            (self.trace0 / trace).max(1.0)
        };
        if grow != 1.0 {
            let g = grow.sqrt();
            for v in self.s.iter_mut() {
                *v *= g;
            }
        }
        for (ri, xi) in self.r.iter_mut().zip(&self.x) {
            *ri = f * *ri + xi;
        }
        self.updates += 1;
        Ok(())
    }

    /// The readout it has learned, as the inference service and the model file hold one; an
    /// error before it has learned any class.
    pub fn readout(&self) -> Result<Readout, ReservoirError> {
        if self.classes == 0 {
            return Err(ReservoirError::Numerics(
                "the online readout has learned no class yet".into(),
            ));
        }
        self.readout_of(self.classes)
    }

    /// The readout with `classes` classes (at least the ones learned, at most the most it may
    /// hold): a class no label has named yet gets the weights its first label would give it,
    /// −P r (every state so far not of it). Changes nothing: a snapshot does not alter learning.
    pub fn readout_of(&self, classes: usize) -> Result<Readout, ReservoirError> {
        if classes < self.classes.max(1) || classes > self.settings.max_classes {
            return Err(ReservoirError::Shape {
                what: "online readout snapshot classes".into(),
                got: classes,
                want: self.classes.max(1),
            });
        }
        let n1 = self.n + 1;
        let mut w: Vec<f32> = self.w[..self.classes * n1]
            .iter()
            .map(|v| *v as f32)
            .collect();
        if classes > self.classes {
            let mut phi = vec![0.0; n1];
            t_times(&self.s, n1, &self.r, &mut phi);
            let unnamed: Vec<f32> = self
                .s
                .chunks_exact(n1)
                .map(|row| -dot(row, &phi) as f32)
                .collect();
            for _ in self.classes..classes {
                w.extend_from_slice(&unnamed);
            }
        }
        if let Some(i) = w.iter().position(|v| !v.is_finite()) {
            return Err(ReservoirError::Numerics(format!(
                "weight {i} of the online readout is {} (overflowed): not a usable readout",
                w[i]
            )));
        }
        Readout::from_weights(self.n, classes, w)
    }

    /// The scores of state `x` (n values) for the classes learned so far, into
    /// `out[..classes]`: wᶜ·[x; 1] in f64, in index order (the same bits on every CPU).
    /// Allocates nothing.
    ///
    /// # Panics
    /// If `x` is not n long or `out` shorter than the classes.
    pub fn scores(&self, x: &[f32], out: &mut [f32]) {
        let n1 = self.n + 1;
        assert_eq!(
            x.len(),
            self.n,
            "a state of {} for {} neurons",
            x.len(),
            self.n
        );
        for (o, w) in out[..self.classes].iter_mut().zip(self.w.chunks_exact(n1)) {
            let mut s = 0.0;
            for (wi, xi) in w.iter().zip(x) {
                s += wi * *xi as f64;
            }
            *o = (s + w[self.n]) as f32;
        }
    }

    /// Its settings.
    pub fn settings(&self) -> &RlsSettings {
        &self.settings
    }

    /// The weights of class `c` (n+1, bias last), in f64.
    pub fn weights(&self, c: usize) -> &[f64] {
        let n1 = self.n + 1;
        &self.w[c * n1..(c + 1) * n1]
    }
}

/// out = Sᵀv for row-major S (n1 × n1): the rows added in order, each scaled by its vᵢ.
fn t_times(s: &[f64], n1: usize, v: &[f64], out: &mut [f64]) {
    out.fill(0.0);
    for (row, vi) in s.chunks_exact(n1).zip(v) {
        for (o, sij) in out.iter_mut().zip(row) {
            *o += vi * sij;
        }
    }
}

/// Σ aᵢbᵢ in index order (no reassociation: the same bits on every CPU).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for (x, y) in a.iter().zip(b) {
        s += x * y;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::linalg::solvers::Solve;
    use faer::{Mat, Side};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A stationary stream: states of `n` values around a centre per class, labels cycling
    /// through `classes` in runs (as a robot passes points).
    fn stream(n: usize, classes: usize, len: usize, seed: u64) -> Vec<(Vec<f32>, i32)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let centres: Vec<Vec<f32>> = (0..classes)
            .map(|_| (0..n).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        (0..len)
            .map(|t| {
                let c = (t / 7) % classes;
                let x = centres[c]
                    .iter()
                    .map(|v| v + 0.3 * rng.random_range(-1.0f32..1.0))
                    .collect();
                (x, c as i32)
            })
            .collect()
    }

    /// The regularised least-squares weights of class c over the whole stream, solved directly.
    fn direct(data: &[(Vec<f32>, i32)], n: usize, c: i32, s: &RlsSettings) -> Vec<f64> {
        let n1 = n + 1;
        let mut a = Mat::<f64>::zeros(n1, n1);
        let mut b = Mat::<f64>::zeros(n1, 1);
        for (x, l) in data {
            let xa: Vec<f64> = x.iter().map(|v| *v as f64).chain([1.0]).collect();
            let y = if *l == c { 1.0 } else { -1.0 };
            for (i, xi) in xa.iter().enumerate() {
                b[(i, 0)] += xi * y;
                for (j, xj) in xa.iter().enumerate() {
                    a[(i, j)] += xi * xj;
                }
            }
        }
        for i in 0..n {
            a[(i, i)] += s.delta;
        }
        a[(n, n)] += s.delta_bias;
        let sol = a.llt(Side::Lower).unwrap().solve(&b);
        (0..n1).map(|i| sol[(i, 0)]).collect()
    }

    #[test]
    fn with_no_forgetting_it_is_ridge() {
        let (n, classes) = (12, 4);
        let data = stream(n, classes, 600, 1);
        let s = RlsSettings {
            delta: 0.5,
            delta_bias: 1e-3,
            ..RlsSettings::default()
        };
        let mut rls = Rls::new(n, s).unwrap();
        for (x, l) in &data {
            rls.update(x, *l).unwrap();
        }
        assert_eq!(rls.classes(), classes);
        for c in 0..classes {
            let want = direct(&data, n, c as i32, &s);
            let got = rls.weights(c);
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-9 * scale, "class {c}: {g} against {w}");
            }
        }
    }

    #[test]
    fn on_a_stationary_stream_it_reaches_the_trainers_ridge_readout() {
        // The trainer's ridge (no Fisher labels, the bias not penalised) against the online
        // readout with a bias regulariser of 1e-6: the same weights to 1e-4 of the largest.
        let (n, classes) = (16, 5);
        let data = stream(n, classes, 2000, 6);
        let states: Vec<f32> = data.iter().flat_map(|(x, _)| x.iter().copied()).collect();
        let labels: Vec<i32> = data.iter().map(|(_, l)| *l).collect();
        let x = crate::readout::design(&states, n);
        let gram = crate::readout::Gram::of(x.as_ref(), &labels, classes, faer::Par::Seq);
        let ridge = Readout::ridge(&gram, 0.5, false).unwrap();
        let s = RlsSettings {
            delta: 0.5,
            delta_bias: 1e-6,
            ..RlsSettings::default()
        };
        let mut rls = Rls::new(n, s).unwrap();
        for (x, l) in &data {
            rls.update(x, *l).unwrap();
        }
        let online = rls.readout().unwrap();
        let scale = ridge.weights().iter().fold(0.0f32, |m, v| m.max(v.abs()));
        for (k, (g, w)) in online.weights().iter().zip(ridge.weights()).enumerate() {
            assert!((g - w).abs() <= 1e-4 * scale, "weight {k}: {g} against {w}");
        }
    }

    #[test]
    fn a_class_first_seen_late_gets_the_weights_learning_it_from_the_start_gives() {
        // Class 3 appears only after 300 states: its row is made then from its −1 targets so
        // far, and ends where the direct solve over the whole stream is.
        let (n, classes) = (10, 4);
        let mut data = stream(n, 3, 300, 2);
        data.extend(stream(n, classes, 300, 3));
        let s = RlsSettings {
            delta_bias: 1e-3,
            ..RlsSettings::default()
        };
        let mut rls = Rls::new(n, s).unwrap();
        for (k, (x, l)) in data.iter().enumerate() {
            rls.update(x, *l).unwrap();
            if k == 299 {
                assert_eq!(rls.classes(), 3);
            }
        }
        assert_eq!(rls.classes(), 4);
        let want = direct(&data, n, 3, &s);
        let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (g, w) in rls.weights(3).iter().zip(&want) {
            assert!((g - w).abs() <= 1e-9 * scale, "{g} against {w}");
        }
        // And it predicts the new class where it is true, the old ones where they are.
        let readout = rls.readout().unwrap();
        let mut scores = vec![0.0f32; 4];
        let mut right = 0;
        let tail = &data[300..];
        for (x, l) in tail {
            readout.apply(x, &mut scores);
            right += usize::from(crate::readout::winner(&scores, false) == Some(*l as usize));
        }
        assert!(right * 10 >= tail.len() * 9, "{right} of {}", tail.len());
    }

    #[test]
    fn forgetting_follows_a_stream_that_changes_and_p_stays_bounded_and_positive() {
        // The classes' looks are redrawn halfway: with forgetting the readout follows them.
        let n = 8;
        let mut data = stream(n, 3, 3000, 4);
        data.extend(stream(n, 3, 3000, 5));
        let s = RlsSettings {
            forgetting: 0.99,
            ..RlsSettings::default()
        };
        let mut rls = Rls::new(n, s).unwrap();
        for (x, l) in &data {
            rls.update(x, *l).unwrap();
        }
        let trace: f64 = rls.s.iter().map(|v| v * v).sum();
        assert!(
            trace <= rls.trace0 * (1.0 + 1e-12),
            "{trace} > {}",
            rls.trace0
        );
        let readout = rls.readout().unwrap();
        let mut scores = vec![0.0f32; 3];
        let tail = &data[5000..];
        let right = tail
            .iter()
            .filter(|(x, l)| {
                readout.apply(x, &mut scores);
                crate::readout::winner(&scores, false) == Some(*l as usize)
            })
            .count();
        assert!(right * 10 >= tail.len() * 9, "{right} of {}", tail.len());
    }

    #[test]
    fn bad_updates_change_nothing_and_say_why() {
        let mut rls = Rls::new(3, RlsSettings::default()).unwrap();
        rls.update(&[0.1, 0.2, 0.3], 0).unwrap();
        let before = (rls.w.clone(), rls.s.clone(), rls.r.clone(), rls.classes);
        let e = rls.update(&[0.1, 0.2], 0).unwrap_err();
        assert_eq!(e, UpdateError::Shape { got: 2, want: 3 });
        let e = rls.update(&[0.1, 0.2, 0.3], 64).unwrap_err();
        assert_eq!(
            e.to_string(),
            "label 64: the readout holds at most 64 classes (0 to 63)"
        );
        let e = rls.update(&[0.1, f32::NAN, 0.3], 1).unwrap_err();
        assert!(e.to_string().contains("state value 1 is NaN"), "{e}");
        assert_eq!(
            before,
            (rls.w.clone(), rls.s.clone(), rls.r.clone(), rls.classes)
        );
        assert_eq!(rls.updates(), 1);
        for bad in [0.0, 1.5, f64::NAN] {
            let s = RlsSettings {
                forgetting: bad,
                ..RlsSettings::default()
            };
            let e = Rls::new(3, s).unwrap_err().to_string();
            assert!(e.contains("forgetting") && e.contains("(0, 1]"), "{e}");
        }
        // A δ whose P₀ = 1/δ would overflow the weights (inf scores from 1e-300).
        for bad in [0.0, -1.0, 1e-300, 1e-10, 1e10, f64::NAN, f64::INFINITY] {
            let s = RlsSettings {
                delta: bad,
                ..RlsSettings::default()
            };
            let e = Rls::new(3, s).unwrap_err().to_string();
            assert!(e.contains("delta") && e.contains("from 1e-9 to 1e9"), "{e}");
        }
        assert!(Rls::new(
            3,
            RlsSettings {
                delta: 1e-9,
                ..RlsSettings::default()
            }
        )
        .is_ok());
    }

    #[test]
    fn it_starts_from_a_trained_readout() {
        let w: Vec<f32> = (0..2 * 4).map(|i| i as f32 * 0.1).collect();
        let trained = Readout::from_weights(3, 2, w.clone()).unwrap();
        let rls = Rls::from_readout(&trained, RlsSettings::default()).unwrap();
        assert_eq!(rls.classes(), 2);
        assert_eq!(rls.readout().unwrap(), trained);
    }
}
