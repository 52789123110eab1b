//! The reservoir (paper eq. 3): x(t+1) = tanh((1−α)x(t) + α(W_res x(t) + W_in u(t) + W_bias)),
//! x(0) = 0, with α per neuron (pools of leak rates).
//!
//! Band-pass neurons (after Wyffels, Schrauwen and Stroobandt 2008, which the paper's section 6
//! names for robots whose speed varies) add a second low-pass stage of rate β < α to a pool:
//! y(t+1) = (1−β)y(t) + βx(t+1), and the neuron's output z = x − y is what W_res feeds back and
//! the readout reads. The leaky stage passes what is slower than about α, the subtraction
//! removes what is slower than about β, so each pool holds its own band of timescales. A pool
//! with β = 0 keeps leaky neurons, and a reservoir whose rates are all 0 is built without the
//! stage: the reservoir of eq. 3, bit for bit. (With any band-pass neuron, an int8 W_res
//! multiplies every output in 2⁻¹³ units instead of 2⁻¹⁴: see `int8_operand_of`.)

use crate::cpu::Simd;
use crate::ReservoirError;
use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// How to build a reservoir. `Default` holds the paper's values for localisation (Table 4).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReservoirConfig {
    /// Neurons, n_r.
    pub neurons: usize,
    /// Inputs, n_i.
    pub inputs: usize,
    /// Leak rate of each pool, in (0, 1]; neurons are split into equal contiguous pools.
    pub leak_rates: Vec<f64>,
    /// Rate β of each pool's second low-pass stage, in [0, α) of the pool, one per pool; empty
    /// (the default, the paper) = none. A pool with β > 0 is of band-pass neurons (module doc).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub band_rates: Vec<f64>,
    /// Target spectral radius of W_res (its exact largest |eigenvalue|).
    pub spectral_radius: f64,
    /// s of W_in ∈ {−s, 0, +s} with probabilities 0.15 / 0.7 / 0.15.
    pub input_scaling: f64,
    /// s of the bias weights, drawn like W_in (0 disables the bias).
    pub bias_scaling: f64,
    /// Fraction of W_res entries that are non-zero; 1 = dense (the paper).
    pub connectivity: f64,
    /// Seed of every random draw.
    pub seed: u64,
    /// Storage of W_res: int8 weights times one f32 scale (a quarter of the memory traffic of
    /// f32 per step; the spectral radius is exact for the stored matrix), or plain f32. `auto`
    /// (the default) is int8.
    #[serde(default)]
    pub precision: Precision,
}

/// Storage of W_res (`auto`, `int8`, `f32` in configs and on the command line).
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    /// [`Precision::Int8`] for up to [`crate::int8::MAX_COLUMNS`] neurons, [`Precision::F32`]
    /// beyond.
    #[default]
    Auto,
    /// int8 weights times an f32 scale; the state enters the product in 14-bit fixed point and
    /// products and sums are exact integers (see [`crate::int8`]).
    Int8,
    /// f32 weights.
    F32,
}

impl Default for ReservoirConfig {
    fn default() -> Self {
        ReservoirConfig {
            neurons: 800,
            // The e-puck's 8 proximities and 2 wheel speeds; the trainer sets its robot's.
            inputs: 10,
            leak_rates: vec![0.05, 0.8, 1.0],
            band_rates: Vec::new(),
            spectral_radius: 0.9,
            input_scaling: 0.9,
            bias_scaling: 0.9,
            connectivity: 1.0,
            seed: 1,
            precision: Precision::Auto,
        }
    }
}

impl ReservoirConfig {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), ReservoirError> {
        let bad = |field: &str, message: String| {
            Err(ReservoirError::Config {
                field: field.into(),
                message,
            })
        };
        if self.neurons == 0 || self.neurons > 20_000 {
            return bad("neurons", format!("{}: expected 1..=20000", self.neurons));
        }
        if self.inputs == 0 {
            return bad("inputs", "0: expected at least one input".into());
        }
        if self.leak_rates.is_empty() || self.leak_rates.len() > self.neurons {
            return bad(
                "leak-rates",
                format!(
                    "{} pools for {} neurons",
                    self.leak_rates.len(),
                    self.neurons
                ),
            );
        }
        for a in &self.leak_rates {
            // Checked as stored (f32): a rate that rounds to 0 is no leak rate.
            if !(a.is_finite() && *a > 0.0 && *a <= 1.0 && (*a as f32) > 0.0) {
                return bad("leak-rates", format!("{a}: a leak rate must be in (0, 1]"));
            }
        }
        if !self.band_rates.is_empty() && self.band_rates.len() != self.leak_rates.len() {
            return bad(
                "band-rates",
                format!(
                    "{} rates for {} pools: expected one per pool (0 for a pool of leaky neurons)",
                    self.band_rates.len(),
                    self.leak_rates.len()
                ),
            );
        }
        for (b, a) in self.band_rates.iter().zip(&self.leak_rates) {
            // Checked as stored (f32), as the model file holds them and its loader checks them:
            // 0.99999999999 is 1 in f32, and 1e-46 is 0.
            let stored = *b as f32;
            if !(b.is_finite() && *b >= 0.0 && stored < *a as f32 && (*b == 0.0 || stored > 0.0)) {
                return bad(
                    "band-rates",
                    format!(
                        "{b} for a pool of leak rate {a}: a band-pass stage's rate must be 0 or \
                         in [1e-38, the pool's leak rate) once stored as f32 (the model's \
                         precision)"
                    ),
                );
            }
        }
        if !(self.spectral_radius.is_finite() && self.spectral_radius > 0.0) {
            return bad(
                "spectral-radius",
                format!("{}: expected > 0", self.spectral_radius),
            );
        }
        for (field, v) in [
            ("input-scaling", self.input_scaling),
            ("bias-scaling", self.bias_scaling),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, format!("{v}: expected a finite value >= 0"));
            }
        }
        if !(self.connectivity > 0.0 && self.connectivity <= 1.0) {
            return bad(
                "connectivity",
                format!("{}: expected (0, 1]", self.connectivity),
            );
        }
        if self.precision == Precision::Int8 && self.neurons > crate::int8::MAX_COLUMNS {
            return bad(
                "precision",
                format!(
                    "int8 holds at most {} neurons, not {}; use f32",
                    crate::int8::MAX_COLUMNS,
                    self.neurons
                ),
            );
        }
        Ok(())
    }

    /// The storage [`Reservoir::build`] uses: `auto` resolved.
    pub fn storage(&self) -> Precision {
        match self.precision {
            Precision::Auto if self.neurons <= crate::int8::MAX_COLUMNS => Precision::Int8,
            Precision::Auto => Precision::F32,
            p => p,
        }
    }
}

/// W_res: dense row-major, or compressed sparse rows.
#[derive(Debug, Clone, PartialEq)]
pub enum Weights {
    /// n × n, row-major.
    Dense(Vec<f32>),
    /// n × n integers in −127..=127, row-major; the weights are `scale · value`.
    DenseInt8 {
        /// The weights' integers.
        values: Vec<i8>,
        /// The common factor.
        scale: f32,
    },
    /// Compressed sparse rows of integers in −127..=127; the weights are `scale · value`.
    SparseInt8 {
        /// Start of each row in `cols`/`values`; n + 1 entries.
        row_ptr: Vec<u32>,
        /// Column of each non-zero (increasing within a row).
        cols: Vec<u32>,
        /// The non-zeros' integers.
        values: Vec<i8>,
        /// The common factor.
        scale: f32,
    },
    /// Compressed sparse rows.
    Sparse {
        /// Start of each row in `cols`/`values`; n + 1 entries.
        row_ptr: Vec<u32>,
        /// Column of each non-zero.
        cols: Vec<u32>,
        /// Value of each non-zero.
        values: Vec<f32>,
    },
}

/// A built reservoir: fixed random weights and per-neuron leak rates.
#[derive(Debug, Clone, PartialEq)]
pub struct Reservoir {
    n: usize,
    n_in: usize,
    w: Weights,
    /// n × n_in, row-major.
    w_in: Vec<f32>,
    /// The same, n_in × n (column j of W_in contiguous), for the vectorised update.
    w_in_t: Vec<f32>,
    bias: Vec<f32>,
    leak: Vec<f32>,
    /// Rate of each neuron's second low-pass stage; empty when no neuron has one.
    band: Vec<f32>,
    /// An int8 W_res laid out for the product.
    packed_int8: Option<crate::int8::Matrix>,
    /// A sparse int8 W_res laid out for the product.
    packed_sparse_int8: Option<crate::int8::SparseMatrix>,
}

fn pack_int8(n: usize, w: &Weights) -> Option<crate::int8::Matrix> {
    match w {
        Weights::DenseInt8 { values, .. } => Some(crate::int8::Matrix::new(n, values)),
        _ => None,
    }
}

fn pack_sparse_int8(n: usize, w: &Weights) -> Option<crate::int8::SparseMatrix> {
    match w {
        Weights::SparseInt8 {
            row_ptr,
            cols,
            values,
            ..
        } => Some(crate::int8::SparseMatrix::new(n, row_ptr, cols, values)),
        _ => None,
    }
}

/// The non-zeros of a row-major n × n matrix as compressed sparse rows, each stored as
/// `store(value)`.
fn compress<T>(n: usize, w: &[f64], store: impl Fn(f64) -> T) -> (Vec<u32>, Vec<u32>, Vec<T>) {
    let (mut row_ptr, mut cols, mut values) = (vec![0u32], vec![], vec![]);
    for i in 0..n {
        for j in 0..n {
            let v = w[i * n + j];
            if v != 0.0 {
                cols.push(j as u32);
                values.push(store(v));
            }
        }
        row_ptr.push(cols.len() as u32);
    }
    (row_ptr, cols, values)
}

/// Compressed sparse rows back to a row-major n × n matrix; `value(k)` is non-zero k.
fn expand(n: usize, row_ptr: &[u32], cols: &[u32], value: impl Fn(usize) -> f64) -> Vec<f64> {
    let mut m = vec![0.0; n * n];
    for i in 0..n {
        for k in row_ptr[i] as usize..row_ptr[i + 1] as usize {
            m[i * n + cols[k] as usize] = value(k);
        }
    }
    m
}

/// Checks stored int8 weights: a finite scale, every value in −127..=127, at most
/// [`crate::int8::MAX_COLUMNS`] columns.
fn check_int8(n: usize, values: &[i8], scale: f32) -> Result<(), ReservoirError> {
    if !scale.is_finite() {
        return Err(ReservoirError::Numerics("W_res scale is not finite".into()));
    }
    if n > crate::int8::MAX_COLUMNS {
        return Err(ReservoirError::Numerics(format!(
            "int8 W_res of {n} neurons: at most {} are exact",
            crate::int8::MAX_COLUMNS
        )));
    }
    if let Some(k) = values.iter().position(|v| *v < -crate::int8::MAX_WEIGHT) {
        return Err(ReservoirError::Numerics(format!(
            "W_res value {k}: int8 {} is outside -127..=127",
            values[k]
        )));
    }
    Ok(())
}

/// Checks compressed sparse rows: n + 1 row starts, increasing, ending at `nnz`; columns in
/// range and increasing within each row.
fn check_sparse(n: usize, row_ptr: &[u32], cols: &[u32], nnz: usize) -> Result<(), ReservoirError> {
    if row_ptr.len() != n + 1 {
        return Err(ReservoirError::Shape {
            what: "W_res row_ptr".into(),
            got: row_ptr.len(),
            want: n + 1,
        });
    }
    if cols.len() != nnz {
        return Err(ReservoirError::Shape {
            what: "W_res cols".into(),
            got: cols.len(),
            want: nnz,
        });
    }
    let ok = row_ptr[0] == 0
        && row_ptr.windows(2).all(|p| p[0] <= p[1])
        && *row_ptr.last().unwrap() as usize == nnz
        && (0..n).all(|i| {
            let r = &cols[row_ptr[i] as usize..row_ptr[i + 1] as usize];
            r.iter().all(|c| (*c as usize) < n) && r.windows(2).all(|c| c[0] < c[1])
        });
    if ok {
        Ok(())
    } else {
        Err(ReservoirError::Numerics(
            "W_res: inconsistent sparse structure".into(),
        ))
    }
}

fn transpose(w_in: &[f32], n: usize, n_in: usize) -> Vec<f32> {
    let mut t = vec![0.0; w_in.len()];
    for i in 0..n {
        for j in 0..n_in {
            t[j * n + i] = w_in[i * n_in + j];
        }
    }
    t
}

/// Draws from {−s, 0, +s} with probabilities 0.15 / 0.7 / 0.15.
fn ternary(rng: &mut ChaCha8Rng, s: f64) -> f32 {
    let u: f64 = rng.random();
    if u < 0.15 {
        -s as f32
    } else if u < 0.30 {
        s as f32
    } else {
        0.0
    }
}

/// Leak rate of each neuron: `rates` over equal contiguous pools (the first pools take the
/// remainder).
pub fn pool_leak_rates(n: usize, rates: &[f64]) -> Vec<f32> {
    let p = rates.len();
    let mut out = Vec::with_capacity(n);
    for (k, a) in rates.iter().enumerate() {
        let size = n / p + usize::from(k < n % p);
        out.extend(std::iter::repeat_n(*a as f32, size));
    }
    out
}

/// The largest |eigenvalue| of a square row-major matrix (all eigenvalues, not a bound).
pub fn spectral_radius(n: usize, row_major: &[f64]) -> Result<f64, ReservoirError> {
    let m = Mat::<f64>::from_fn(n, n, |i, j| row_major[i * n + j]);
    let ev = m
        .eigenvalues()
        .map_err(|e| ReservoirError::Numerics(format!("eigenvalues of W_res: {e:?}")))?;
    Ok(ev.iter().map(|c| c.re.hypot(c.im)).fold(0.0, f64::max))
}

/// What W_res's draws depend on, and nothing else: every row of a reproduction builds the same
/// 30 reservoirs per size and varies other settings (leak rates, inputs, d_t, scalings).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct Draws {
    neurons: usize,
    seed: u64,
    /// `connectivity.to_bits()`.
    connectivity: u64,
    int8: bool,
}

impl Draws {
    /// The spectral radius of these draws `w`, computed once per process (the full
    /// eigendecomposition costs 0.4 s at 800 neurons, most of a reservoir's build): the same
    /// bits as computing it again.
    fn spectral_radius(self, w: &[f64]) -> Result<f64, ReservoirError> {
        use std::collections::HashMap;
        use std::sync::{Mutex, OnceLock};
        static KNOWN: OnceLock<Mutex<HashMap<Draws, f64>>> = OnceLock::new();
        let known = KNOWN.get_or_init(Default::default);
        let cached = known
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&self)
            .copied();
        if let Some(rho) = cached {
            return Ok(rho);
        }
        // Not under the lock: two threads may compute the same draws once each, never wait.
        let rho = spectral_radius(self.neurons, w)?;
        known
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(self, rho);
        Ok(rho)
    }
}

impl Reservoir {
    /// Builds the reservoir of `cfg`: W_res ~ N(0, 1) (masked by `connectivity`), rescaled to the
    /// exact spectral radius; W_in and the bias ternary. Same config and seed, same reservoir.
    pub fn build(cfg: &ReservoirConfig) -> Result<Reservoir, ReservoirError> {
        cfg.validate()?;
        let n = cfg.neurons;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut w = vec![0.0f64; n * n];
        let sparse = cfg.connectivity < 1.0;
        for v in w.iter_mut() {
            if sparse && rng.random::<f64>() >= cfg.connectivity {
                continue;
            }
            *v = rng.sample(StandardNormal);
        }
        let storage = cfg.storage();
        let int8 = storage == Precision::Int8;
        if int8 {
            // The draws as integers, the largest magnitude at 127 (likewise, what is stored).
            let top = w.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let unit = if top > 0.0 { 127.0 / top } else { 1.0 };
            for v in w.iter_mut() {
                *v = (*v * unit).round_ties_even();
            }
        }
        let draws = Draws {
            neurons: n,
            seed: cfg.seed,
            connectivity: cfg.connectivity.to_bits(),
            int8,
        };
        let rho = draws.spectral_radius(&w)?;
        if rho.is_nan() || rho <= 1e-12 {
            return Err(ReservoirError::Numerics(format!(
                "W_res has spectral radius {rho}: too sparse to rescale (raise connectivity)"
            )));
        }
        let scale = cfg.spectral_radius / rho;
        let weights = if int8 && sparse {
            let (row_ptr, cols, values) = compress(n, &w, |v| v as i8);
            Weights::SparseInt8 {
                row_ptr,
                cols,
                values,
                scale: scale as f32,
            }
        } else if int8 {
            Weights::DenseInt8 {
                values: w.iter().map(|v| *v as i8).collect(),
                scale: scale as f32,
            }
        } else if sparse {
            let (row_ptr, cols, values) = compress(n, &w, |v| (v * scale) as f32);
            Weights::Sparse {
                row_ptr,
                cols,
                values,
            }
        } else {
            Weights::Dense(w.iter().map(|v| (v * scale) as f32).collect())
        };
        let w_in: Vec<f32> = (0..n * cfg.inputs)
            .map(|_| ternary(&mut rng, cfg.input_scaling))
            .collect();
        let bias = (0..n)
            .map(|_| ternary(&mut rng, cfg.bias_scaling))
            .collect();
        Ok(Reservoir {
            n,
            n_in: cfg.inputs,
            packed_int8: pack_int8(n, &weights),
            packed_sparse_int8: pack_sparse_int8(n, &weights),
            w: weights,
            w_in_t: transpose(&w_in, n, cfg.inputs),
            w_in,
            bias,
            leak: pool_leak_rates(n, &cfg.leak_rates),
            band: if cfg.band_rates.iter().all(|b| *b == 0.0) {
                Vec::new()
            } else {
                pool_leak_rates(n, &cfg.band_rates)
            },
        })
    }

    /// The same reservoir with band-pass neurons: `band` holds each neuron's second-stage rate
    /// (`[]` or all 0: none), each in [0, its leak rate). A loaded model's, or a hand-made test
    /// case's.
    pub fn with_band_pass(mut self, band: Vec<f32>) -> Result<Reservoir, ReservoirError> {
        if !band.is_empty() && band.len() != self.n {
            return Err(ReservoirError::Shape {
                what: "band-pass rates".into(),
                got: band.len(),
                want: self.n,
            });
        }
        if let Some(i) = (0..band.len()).find(|i| !(band[*i] >= 0.0 && band[*i] < self.leak[*i])) {
            return Err(ReservoirError::Config {
                field: "band".into(),
                message: format!(
                    "neuron {i}: band-pass rate {} is not in [0, its leak rate {})",
                    band[i], self.leak[i]
                ),
            });
        }
        self.band = if band.iter().all(|b| *b == 0.0) {
            Vec::new()
        } else {
            band
        };
        Ok(self)
    }

    /// A reservoir from explicit weights (a loaded model, or a hand-made test case).
    pub fn from_parts(
        w: Weights,
        w_in: Vec<f32>,
        bias: Vec<f32>,
        leak: Vec<f32>,
    ) -> Result<Reservoir, ReservoirError> {
        let n = leak.len();
        let bad = |what: &str, got: usize, want: usize| {
            Err(ReservoirError::Shape {
                what: what.to_string(),
                got,
                want,
            })
        };
        if n == 0 {
            return bad("leak rates", 0, 1);
        }
        if bias.len() != n {
            return bad("bias", bias.len(), n);
        }
        if w_in.is_empty() || !w_in.len().is_multiple_of(n) {
            // Not a whole number of rows: the nearest size W_in could have.
            return bad("W_in", w_in.len(), n * w_in.len().div_ceil(n).max(1));
        }
        match &w {
            Weights::Dense(v) if v.len() != n * n => return bad("W_res", v.len(), n * n),
            Weights::DenseInt8 { values, scale } => {
                if values.len() != n * n {
                    return bad("W_res", values.len(), n * n);
                }
                check_int8(n, values, *scale)?;
            }
            Weights::Sparse {
                row_ptr,
                cols,
                values,
            } => check_sparse(n, row_ptr, cols, values.len())?,
            Weights::SparseInt8 {
                row_ptr,
                cols,
                values,
                scale,
            } => {
                check_sparse(n, row_ptr, cols, values.len())?;
                check_int8(n, values, *scale)?;
            }
            _ => {}
        }
        if leak.iter().any(|a| !(*a > 0.0 && *a <= 1.0)) {
            return Err(ReservoirError::Config {
                field: "leak".into(),
                message: "a leak rate outside (0, 1]".into(),
            });
        }
        Ok(Reservoir {
            n,
            n_in: w_in.len() / n,
            packed_int8: pack_int8(n, &w),
            packed_sparse_int8: pack_sparse_int8(n, &w),
            w,
            w_in_t: transpose(&w_in, n, w_in.len() / n),
            w_in,
            bias,
            leak,
            band: Vec::new(),
        })
    }

    /// Neurons.
    pub fn neurons(&self) -> usize {
        self.n
    }

    /// Inputs.
    pub fn inputs(&self) -> usize {
        self.n_in
    }

    /// W_res.
    pub fn weights(&self) -> &Weights {
        &self.w
    }

    /// W_res as the f64 row-major matrix the update multiplies by (scale applied, sparse
    /// entries expanded), for analysis.
    pub fn effective_weights(&self) -> Vec<f64> {
        let n = self.n;
        match &self.w {
            Weights::Dense(w) => w.iter().map(|v| *v as f64).collect(),
            Weights::DenseInt8 { values, scale } => {
                values.iter().map(|v| (*scale as f64) * *v as f64).collect()
            }
            Weights::Sparse {
                row_ptr,
                cols,
                values,
            } => expand(n, row_ptr, cols, |k| values[k] as f64),
            Weights::SparseInt8 {
                row_ptr,
                cols,
                values,
                scale,
            } => expand(n, row_ptr, cols, |k| *scale as f64 * values[k] as f64),
        }
    }

    /// W_in, n × n_in row-major.
    pub fn input_weights(&self) -> &[f32] {
        &self.w_in
    }

    /// The bias weights.
    pub fn bias(&self) -> &[f32] {
        &self.bias
    }

    /// Leak rate per neuron.
    pub fn leak_rates(&self) -> &[f32] {
        &self.leak
    }

    /// Rate of each neuron's second low-pass stage (empty: leaky neurons only).
    pub fn band_rates(&self) -> &[f32] {
        &self.band
    }

    /// A zero state with its scratch space, ready for [`Reservoir::step`].
    pub fn new_state(&self) -> State {
        let band = if self.band.is_empty() { 0 } else { self.n };
        let int8 = matches!(
            self.w,
            Weights::DenseInt8 { .. } | Weights::SparseInt8 { .. }
        );
        State {
            x: vec![0.0; self.n],
            next: vec![0.0; self.n],
            low: vec![0.0; band],
            out: vec![0.0; band],
            halved: vec![0.0; if int8 { band } else { 0 }],
            forward: false,
            int8_operand: match self.w {
                Weights::DenseInt8 { .. } => crate::int8::Operand::new(self.n),
                _ => crate::int8::Operand::new(0),
            },
            sparse_int8_operand: match self.w {
                Weights::SparseInt8 { .. } => crate::int8::SparseOperand::new(self.n),
                _ => crate::int8::SparseOperand::new(0),
            },
        }
    }

    /// One update with input `u` (already normalised); the neurons' outputs (x, or x − y with
    /// band-pass neurons). Allocates nothing.
    pub fn step<'s>(&self, state: &'s mut State, u: &[f32]) -> &'s [f32] {
        self.step_on(Simd::in_force(), state, u)
    }

    /// [`Reservoir::step`] at a chosen SIMD level; every level gives the same bits.
    pub(crate) fn step_on<'s>(&self, level: Simd, state: &'s mut State, u: &[f32]) -> &'s [f32] {
        assert_eq!(u.len(), self.n_in, "input size");
        assert!(level.available(), "SIMD {level} is not available here");
        #[cfg(target_arch = "x86_64")]
        {
            if level >= Simd::Avx2 {
                // SAFETY: every level from AVX2 up has AVX2 and FMA (available: checked above).
                unsafe { self.update_avx2(level, state, u) };
                return state.output();
            }
        }
        self.update(
            level,
            state,
            u,
            crate::kernel::dot_portable,
            crate::kernel::sparse_dot_portable,
        );
        state.output()
    }

    /// The update compiled for AVX2+FMA: `mul_add` becomes one instruction instead of a libm
    /// call, and the element-wise phases vectorise; the results are the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn update_avx2(&self, level: Simd, state: &mut State, u: &[f32]) {
        // SAFETY (both closures): this function only runs on CPUs with AVX2 and FMA, AVX-512F
        // too from level avx512 up; the sparse structure was checked when the reservoir was made.
        self.update(
            level,
            state,
            u,
            |a, b| unsafe { crate::kernel::dot_avx2(a, b) },
            |v, c, x| unsafe {
                if level >= Simd::Avx512 {
                    crate::kernel::sparse_dot_avx512(v, c, x)
                } else {
                    crate::kernel::sparse_dot_avx2(v, c, x)
                }
            },
        )
    }

    /// x ← tanh((1−α)x + α(W z + b + W_in u)) with z the outputs (x, or x − y), in phases: the
    /// recurrent products row by row, then bias, inputs and the leaky tanh element-wise over all
    /// neurons, then any band-pass stage.
    #[inline(always)]
    fn update(
        &self,
        level: Simd,
        state: &mut State,
        u: &[f32],
        dot: impl Fn(&[f32], &[f32]) -> f32,
        sparse_dot: impl Fn(&[f32], &[u32], &[f32]) -> f32,
    ) {
        let State {
            x,
            next,
            low,
            out,
            halved,
            forward,
            int8_operand,
            sparse_int8_operand,
        } = state;
        let n = self.n;
        let band = !self.band.is_empty();
        // What W_res multiplies: the neurons' outputs.
        let z: &[f32] = if band { out } else { x };
        // A dense 800-neuron f32 W_res (2.4 MiB) does not fit a 2 MiB L2 cache. Walking the rows
        // forward and backward on alternate steps starts each step on the rows the previous one
        // left in cache. Rows are independent, so the order does not change the result.
        *forward = !*forward;
        match &self.w {
            Weights::Dense(w) => {
                for k in 0..n {
                    let i = if *forward { k } else { n - 1 - k };
                    next[i] = dot(&w[i * n..(i + 1) * n], z);
                }
            }
            Weights::DenseInt8 { scale, .. } => {
                let packed = self
                    .packed_int8
                    .as_ref()
                    .expect("int8 weights are packed when made");
                let (z, scale) = int8_operand_of(z, halved, *scale, band);
                packed.matvec(level, z, scale, int8_operand, next, *forward);
            }
            Weights::Sparse {
                row_ptr,
                cols,
                values,
            } => {
                for i in 0..n {
                    let (a, b) = (row_ptr[i] as usize, row_ptr[i + 1] as usize);
                    next[i] = sparse_dot(&values[a..b], &cols[a..b], z);
                }
            }
            Weights::SparseInt8 { scale, .. } => {
                let packed = self.packed_sparse_int8.as_ref().expect("packed when made");
                let (z, scale) = int8_operand_of(z, halved, *scale, band);
                packed.matvec(level, z, scale, sparse_int8_operand, next);
            }
        }
        for (d, b) in next.iter_mut().zip(&self.bias) {
            *d += *b;
        }
        for (j, uj) in u.iter().enumerate() {
            for (d, w) in next.iter_mut().zip(&self.w_in_t[j * n..(j + 1) * n]) {
                *d = w.mul_add(*uj, *d);
            }
        }
        for ((d, xi), a) in next.iter_mut().zip(x.iter()).zip(&self.leak) {
            *d = crate::kernel::tanh((1.0 - a) * xi + a * *d);
        }
        std::mem::swap(x, next);
        if band {
            for (((z, y), xi), b) in out
                .iter_mut()
                .zip(low.iter_mut())
                .zip(x.iter())
                .zip(&self.band)
            {
                *y = (1.0 - b) * *y + b * xi;
                *z = xi - *y;
            }
        }
    }

    /// Runs the whole sequence from x(0) = 0: row t of the result is the state after input t.
    /// The same computation as streaming [`Reservoir::step`], so the same bits.
    pub fn run(&self, inputs: &[Vec<f32>]) -> Vec<f32> {
        let mut state = self.new_state();
        let mut out = Vec::with_capacity(inputs.len() * self.n);
        for u in inputs {
            out.extend_from_slice(self.step(&mut state, u));
        }
        out
    }
}

/// The operand and scale of an int8 product by the outputs `z`. A band-pass output x − y lies in
/// (−2, 2), beyond the fixed point's [−1, 1] ([`crate::int8`]), so it enters halved with the
/// scale doubled: both exact (powers of two), so the product is that of z in 2⁻¹³ units.
#[inline(always)]
fn int8_operand_of<'a>(
    z: &'a [f32],
    halved: &'a mut [f32],
    scale: f32,
    band: bool,
) -> (&'a [f32], f32) {
    if !band {
        return (z, scale);
    }
    for (h, v) in halved.iter_mut().zip(z) {
        *h = v * 0.5;
    }
    (halved, scale * 2.0)
}

/// A reservoir's state and the scratch space of its next update.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    x: Vec<f32>,
    next: Vec<f32>,
    /// The band-pass stage y and the outputs x − y (empty without band-pass neurons).
    low: Vec<f32>,
    out: Vec<f32>,
    /// x − y halved, the int8 product's operand.
    halved: Vec<f32>,
    forward: bool,
    // x in fixed point and the rows' sums, for an int8 W_res (dense or sparse).
    int8_operand: crate::int8::Operand,
    sparse_int8_operand: crate::int8::SparseOperand,
}

impl State {
    /// The leaky stage x(t).
    pub fn x(&self) -> &[f32] {
        &self.x
    }

    /// The band-pass stage y(t) (empty without band-pass neurons).
    pub fn y(&self) -> &[f32] {
        &self.low
    }

    /// The neurons' outputs: x(t), or x(t) − y(t) with band-pass neurons.
    pub fn output(&self) -> &[f32] {
        if self.low.is_empty() {
            &self.x
        } else {
            &self.out
        }
    }

    /// Back to x = y = 0.
    pub fn reset(&mut self) {
        self.x.fill(0.0);
        self.low.fill(0.0);
        self.out.fill(0.0);
    }

    /// Sets x(t) and y(t) (saved from [`State::x`] and [`State::y`] of the same reservoir);
    /// false, changing nothing, if a length is not the reservoir's. x and y are all the state
    /// there is: the outputs and operands are derived from them.
    pub fn set(&mut self, x: &[f32], y: &[f32]) -> bool {
        if x.len() != self.x.len() || y.len() != self.low.len() {
            return false;
        }
        self.x.copy_from_slice(x);
        self.low.copy_from_slice(y);
        for ((z, x), y) in self.out.iter_mut().zip(x).zip(y) {
            *z = x - y;
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(seed: u64) -> ReservoirConfig {
        ReservoirConfig {
            neurons: 200,
            inputs: 10,
            seed,
            ..Default::default()
        }
    }

    #[test]
    fn the_update_matches_a_hand_computed_case() {
        // 3 neurons, 2 inputs, 2 pools [0.5, 1.0] over 3 neurons: the first pool takes the
        // remainder → neuron leak rates [0.5, 0.5, 1.0].
        let leak = pool_leak_rates(3, &[0.5, 1.0]);
        assert_eq!(leak, vec![0.5, 0.5, 1.0]);
        let w = vec![0.1, -0.2, 0.0, 0.3, 0.0, 0.5, -0.4, 0.2, 0.1];
        let w_in = vec![1.0, 0.0, 0.0, -1.0, 0.5, 0.5];
        let bias = vec![0.0, 0.1, -0.1];
        let r = Reservoir::from_parts(
            Weights::Dense(w.clone()),
            w_in.clone(),
            bias.clone(),
            leak.clone(),
        )
        .unwrap();
        let mut s = r.new_state();
        let u0 = [1.0f32, 2.0];
        let u1 = [-1.0f32, 0.5];
        // t = 1 from x = 0: x_i = tanh(a_i * (W_in u + b)_i)
        let x1: Vec<f64> = vec![
            (0.5f64 * (1.0)).tanh(),
            (0.5f64 * (-2.0 + 0.1)).tanh(),
            (1.0f64 * (0.5 + 1.0 - 0.1)).tanh(),
        ];
        let got = r.step(&mut s, &u0).to_vec();
        for i in 0..3 {
            assert!(
                (got[i] as f64 - x1[i]).abs() < 1e-6,
                "{i}: {} vs {}",
                got[i],
                x1[i]
            );
        }
        // t = 2: x_i = tanh((1 - a_i) x_i + a_i (W x + W_in u + b)_i)
        let mut x2 = [0.0f64; 3];
        for i in 0..3 {
            let wx: f64 = (0..3).map(|j| w[i * 3 + j] as f64 * x1[j]).sum();
            let wu: f64 = (0..2).map(|j| w_in[i * 2 + j] as f64 * u1[j] as f64).sum();
            let a = leak[i] as f64;
            x2[i] = ((1.0 - a) * x1[i] + a * (wx + wu + bias[i] as f64)).tanh();
        }
        let got = r.step(&mut s, &u1).to_vec();
        for i in 0..3 {
            assert!(
                (got[i] as f64 - x2[i]).abs() < 1e-6,
                "{i}: {} vs {}",
                got[i],
                x2[i]
            );
        }
    }

    #[test]
    fn spectral_radius_is_exact_and_input_weights_have_the_right_frequencies() {
        let cfg = ReservoirConfig {
            neurons: 300,
            ..small(3)
        };
        let r = Reservoir::build(&cfg).unwrap();
        let Weights::DenseInt8 { values, .. } = r.weights() else {
            panic!("the default dense storage is int8")
        };
        assert_eq!(values.iter().map(|v| v.unsigned_abs()).max(), Some(127));
        let rho = spectral_radius(300, &r.effective_weights()).unwrap();
        assert!((rho - 0.9).abs() < 1e-6, "int8: {rho}");
        let f = Reservoir::build(&ReservoirConfig {
            precision: Precision::F32,
            ..cfg.clone()
        })
        .unwrap();
        let Weights::Dense(w) = f.weights() else {
            panic!("dense expected")
        };
        let w64: Vec<f64> = w.iter().map(|v| *v as f64).collect();
        let rho = spectral_radius(300, &w64).unwrap();
        assert!((rho - 0.9).abs() < 1e-6, "{rho}");
        let s = cfg.input_scaling as f32;
        let n = r.input_weights().len() as f64;
        let share = |v: f32| r.input_weights().iter().filter(|x| **x == v).count() as f64 / n;
        assert!((share(s) - 0.15).abs() < 0.02, "{}", share(s));
        assert!((share(-s) - 0.15).abs() < 0.02);
        assert!((share(0.0) - 0.70).abs() < 0.02);
        assert_eq!(share(s) + share(-s) + share(0.0), 1.0);
    }

    #[test]
    fn the_remembered_radius_is_that_of_the_draws_it_was_computed_for() {
        // Configs that share W_res's draws build the same W_res; any key field changed
        // (neurons, seed, connectivity, storage) is computed afresh and rescaled exactly.
        let base = ReservoirConfig {
            neurons: 120,
            ..small(11)
        };
        let first = Reservoir::build(&base).unwrap();
        let other_settings = Reservoir::build(&ReservoirConfig {
            leak_rates: vec![0.3, 1.0],
            inputs: base.inputs + 3,
            input_scaling: 0.1,
            ..base.clone()
        })
        .unwrap();
        assert_eq!(first.weights(), other_settings.weights());
        for cfg in [
            ReservoirConfig {
                neurons: 121,
                ..base.clone()
            },
            ReservoirConfig {
                seed: 12,
                ..base.clone()
            },
            ReservoirConfig {
                connectivity: 0.5,
                ..base.clone()
            },
            ReservoirConfig {
                precision: Precision::F32,
                ..base.clone()
            },
        ] {
            let r = Reservoir::build(&cfg).unwrap();
            let rho = spectral_radius(cfg.neurons, &r.effective_weights()).unwrap();
            assert!((rho - 0.9).abs() < 1e-6, "{cfg:?}: {rho}");
        }
    }

    #[test]
    fn sparse_reservoirs_have_the_connectivity_and_radius() {
        let cfg = ReservoirConfig {
            connectivity: 0.1,
            precision: Precision::F32,
            ..small(4)
        };
        let r = Reservoir::build(&cfg).unwrap();
        let Weights::Sparse {
            row_ptr,
            cols,
            values,
        } = r.weights()
        else {
            panic!()
        };
        let density = values.len() as f64 / (200.0 * 200.0);
        assert!((density - 0.1).abs() < 0.01, "{density}");
        let mut dense = vec![0.0f64; 200 * 200];
        for i in 0..200 {
            for k in row_ptr[i] as usize..row_ptr[i + 1] as usize {
                dense[i * 200 + cols[k] as usize] = values[k] as f64;
            }
        }
        assert!((spectral_radius(200, &dense).unwrap() - 0.9).abs() < 1e-6);
        // int8 (the default): the radius is exact for the stored matrix too.
        let q = Reservoir::build(&ReservoirConfig {
            precision: Precision::Auto,
            ..cfg.clone()
        })
        .unwrap();
        let Weights::SparseInt8 { values, .. } = q.weights() else {
            panic!("sparse int8 expected")
        };
        assert!((values.len() as f64 / (200.0 * 200.0) - 0.1).abs() < 0.01);
        assert!((spectral_radius(200, &q.effective_weights()).unwrap() - 0.9).abs() < 1e-6);
    }

    #[test]
    fn same_seed_same_reservoir_other_seed_other() {
        let a = Reservoir::build(&small(5)).unwrap();
        assert_eq!(a, Reservoir::build(&small(5)).unwrap());
        assert_ne!(a, Reservoir::build(&small(6)).unwrap());
    }

    #[test]
    fn streaming_and_batch_states_are_identical() {
        for connectivity in [1.0, 0.2] {
            let r = Reservoir::build(&ReservoirConfig {
                connectivity,
                ..small(7)
            })
            .unwrap();
            let inputs: Vec<Vec<f32>> = (0..300)
                .map(|t| {
                    (0..10)
                        .map(|j| ((t * 7 + j * 3) % 11) as f32 / 5.0 - 1.0)
                        .collect()
                })
                .collect();
            let batch = r.run(&inputs);
            let mut s = r.new_state();
            for (t, u) in inputs.iter().enumerate() {
                let x = r.step(&mut s, u);
                assert_eq!(x, &batch[t * 200..(t + 1) * 200], "t = {t}");
            }
            assert!(batch.iter().all(|v| v.abs() < 1.0) && batch.iter().any(|v| v.abs() > 0.1));
        }
    }

    #[test]
    fn an_int8_step_is_the_update_with_the_state_in_fixed_point() {
        // The update recomputed in f64 from the stored integers: W_res·q(x)/2¹⁴ exactly, then
        // bias, inputs and the leaky tanh. Only f32 rounding separates the two.
        let r = Reservoir::build(&small(11)).unwrap();
        let Weights::DenseInt8 { values, scale } = r.weights() else {
            panic!("int8 expected")
        };
        let n = r.neurons();
        let mut s = r.new_state();
        let mut x = vec![0.0f64; n];
        for t in 0..40 {
            let u: Vec<f32> = (0..10)
                .map(|j| ((t * 3 + j) % 7) as f32 / 3.0 - 1.0)
                .collect();
            let got = r.step(&mut s, &u).to_vec();
            let q: Vec<i64> = x
                .iter()
                .map(|v| crate::int8::quantize_state(*v as f32) as i64)
                .collect();
            for i in 0..n {
                let a: i64 = (0..n).map(|j| values[i * n + j] as i64 * q[j]).sum();
                let mut pre = a as f64 * *scale as f64 / 16384.0 + r.bias()[i] as f64;
                for (j, uj) in u.iter().enumerate() {
                    pre += r.input_weights()[i * 10 + j] as f64 * *uj as f64;
                }
                let alpha = r.leak_rates()[i] as f64;
                let want = ((1.0 - alpha) * x[i] + alpha * pre).tanh();
                assert!((got[i] as f64 - want).abs() < 2e-6, "t {t} i {i}");
            }
            x = got.iter().map(|v| *v as f64).collect();
        }
    }

    #[test]
    fn the_simd_paths_and_the_portable_path_give_the_same_bits() {
        let inputs: Vec<Vec<f32>> = (0..60)
            .map(|t| {
                (0..10)
                    .map(|j| ((t * 5 + j * 7) % 13) as f32 / 6.0 - 1.0)
                    .collect()
            })
            .collect();
        for (connectivity, precision, n) in [
            (1.0, Precision::Int8, 203),
            (1.0, Precision::F32, 200),
            (0.1, Precision::F32, 200),
            (0.1, Precision::Int8, 203),
        ] {
            let cfg = ReservoirConfig {
                neurons: n,
                connectivity,
                precision,
                ..small(9)
            };
            let r = Reservoir::build(&cfg).unwrap();
            let mut portable = r.new_state();
            let mut others: Vec<(Simd, State)> = Simd::each_available()
                .filter(|l| *l != Simd::Portable)
                .map(|l| (l, r.new_state()))
                .collect();
            for u in &inputs {
                let want = r.step_on(Simd::Portable, &mut portable, u).to_vec();
                for (path, state) in others.iter_mut() {
                    let got = r.step_on(*path, state, u);
                    assert_eq!(got, &want[..], "{path:?} {precision:?} {connectivity}");
                }
            }
        }
    }

    fn band_pass(seed: u64, n: usize, precision: Precision, connectivity: f64) -> ReservoirConfig {
        ReservoirConfig {
            neurons: n,
            leak_rates: vec![0.3, 1.0, 0.8],
            // A slow second stage under a fast first one: x − y swings beyond ±1.
            band_rates: vec![0.05, 0.01, 0.0],
            precision,
            connectivity,
            input_scaling: 2.0,
            ..small(seed)
        }
    }

    fn swinging_inputs(steps: usize) -> Vec<Vec<f32>> {
        (0..steps)
            .map(|t| {
                let sign = if (t / 25) % 2 == 0 { 1.0 } else { -1.0 };
                (0..10)
                    .map(|j| sign * (1.0 + ((t * 3 + j) % 5) as f32 / 5.0))
                    .collect()
            })
            .collect()
    }

    #[test]
    fn a_band_pass_step_matches_a_hand_computed_case() {
        // 3 neurons, f32: x ← tanh((1−α)x + α(W z + W_in u + b)), y ← (1−β)y + βx, z = x − y.
        let w = vec![0.1, -0.2, 0.0, 0.3, 0.0, 0.5, -0.4, 0.2, 0.1];
        let w_in = vec![1.0, 0.0, 0.0, -1.0, 0.5, 0.5];
        let bias = vec![0.0, 0.1, -0.1];
        let leak = vec![0.5f32, 0.5, 1.0];
        let band = vec![0.1f32, 0.0, 0.25];
        let r = Reservoir::from_parts(
            Weights::Dense(w.clone()),
            w_in.clone(),
            bias.clone(),
            leak.clone(),
        )
        .unwrap()
        .with_band_pass(band.clone())
        .unwrap();
        let mut s = r.new_state();
        let (mut x, mut y, mut z) = ([0.0f64; 3], [0.0f64; 3], [0.0f64; 3]);
        for u in [[1.0f32, 2.0], [-1.0, 0.5], [0.3, -2.0], [2.0, 2.0]] {
            let got = r.step(&mut s, &u).to_vec();
            let mut nx = [0.0f64; 3];
            for i in 0..3 {
                let wz: f64 = (0..3).map(|j| w[i * 3 + j] as f64 * z[j]).sum();
                let wu: f64 = (0..2).map(|j| w_in[i * 2 + j] as f64 * u[j] as f64).sum();
                let a = leak[i] as f64;
                nx[i] = ((1.0 - a) * x[i] + a * (wz + wu + bias[i] as f64)).tanh();
            }
            x = nx;
            for i in 0..3 {
                let b = band[i] as f64;
                y[i] = (1.0 - b) * y[i] + b * x[i];
                z[i] = x[i] - y[i];
                assert!(
                    (got[i] as f64 - z[i]).abs() < 1e-6,
                    "{i}: {} vs {}",
                    got[i],
                    z[i]
                );
            }
            assert_eq!(s.x().len(), 3);
            assert_eq!(s.output(), &got[..]);
        }
        // Neuron 1 has β = 0: its output is its leaky state.
        assert_eq!(s.output()[1], s.x()[1]);
    }

    #[test]
    fn band_rates_of_zero_are_the_leaky_reservoir_bit_for_bit() {
        for precision in [Precision::Int8, Precision::F32] {
            let plain = ReservoirConfig {
                leak_rates: vec![0.3, 1.0],
                precision,
                ..small(21)
            };
            let a = Reservoir::build(&plain).unwrap();
            let b = Reservoir::build(&ReservoirConfig {
                band_rates: vec![0.0, 0.0],
                ..plain.clone()
            })
            .unwrap();
            assert_eq!(a.weights(), b.weights(), "the band adds no draws");
            assert!(b.band_rates().is_empty());
            let inputs = swinging_inputs(120);
            assert!(a.run(&inputs) == b.run(&inputs), "{precision:?}");
        }
    }

    #[test]
    fn an_int8_band_pass_step_is_the_update_with_the_outputs_in_fixed_point() {
        // W_res·z with z = x − y in 2⁻¹³ units (z/2 in the 2⁻¹⁴ fixed point, the scale doubled),
        // recomputed in f64 from the stored integers; the outputs swing beyond ±1, where a
        // plain quantisation would clamp.
        let r = Reservoir::build(&band_pass(13, 200, Precision::Int8, 1.0)).unwrap();
        let Weights::DenseInt8 { values, scale } = r.weights() else {
            panic!("int8 expected")
        };
        let (n, band) = (r.neurons(), r.band_rates().to_vec());
        let mut s = r.new_state();
        let (mut x, mut y, mut z) = (vec![0.0f64; n], vec![0.0f64; n], vec![0.0f64; n]);
        let mut beyond_one = 0;
        for (t, u) in swinging_inputs(150).iter().enumerate() {
            let got = r.step(&mut s, u).to_vec();
            let q: Vec<i64> = z
                .iter()
                .map(|v| crate::int8::quantize_state((*v * 0.5) as f32) as i64)
                .collect();
            for i in 0..n {
                let a: i64 = (0..n).map(|j| values[i * n + j] as i64 * q[j]).sum();
                let mut pre = a as f64 * (2.0 * *scale as f64) / 16384.0 + r.bias()[i] as f64;
                for (j, uj) in u.iter().enumerate() {
                    pre += r.input_weights()[i * 10 + j] as f64 * *uj as f64;
                }
                let alpha = r.leak_rates()[i] as f64;
                x[i] = ((1.0 - alpha) * x[i] + alpha * pre).tanh();
                y[i] = (1.0 - band[i] as f64) * y[i] + band[i] as f64 * x[i];
                let want = x[i] - y[i];
                assert!(
                    (got[i] as f64 - want).abs() < 2e-5,
                    "t {t} i {i}: {} {want}",
                    got[i]
                );
            }
            beyond_one += got.iter().filter(|v| v.abs() > 1.0).count();
            // The next step starts from the reservoir's own f32 values.
            x = s.x().iter().map(|v| *v as f64).collect();
            y = s.y().iter().map(|v| *v as f64).collect();
            z = got.iter().map(|v| *v as f64).collect();
        }
        assert!(
            beyond_one > 100,
            "the outputs stayed within ±1 ({beyond_one})"
        );
    }

    #[test]
    fn band_pass_reservoirs_give_the_same_bits_on_every_simd_path_and_resume_exactly() {
        let inputs = swinging_inputs(80);
        for (connectivity, precision, n) in [
            (1.0, Precision::Int8, 203),
            (1.0, Precision::F32, 200),
            (0.1, Precision::F32, 200),
            (0.1, Precision::Int8, 203),
        ] {
            let r = Reservoir::build(&band_pass(9, n, precision, connectivity)).unwrap();
            let mut portable = r.new_state();
            let mut others: Vec<(Simd, State)> = Simd::each_available()
                .filter(|l| *l != Simd::Portable)
                .map(|l| (l, r.new_state()))
                .collect();
            let mut saved = None;
            for (t, u) in inputs.iter().enumerate() {
                let want = r.step_on(Simd::Portable, &mut portable, u).to_vec();
                for (path, state) in others.iter_mut() {
                    let got = r.step_on(*path, state, u);
                    assert_eq!(got, &want[..], "{path:?} {precision:?} {connectivity}");
                }
                if t == 40 {
                    saved = Some((portable.x().to_vec(), portable.y().to_vec()));
                }
            }
            // A state saved at step 40 and set into a fresh one continues with the same bits.
            let (x, y) = saved.unwrap();
            let mut resumed = r.new_state();
            assert!(!resumed.set(&x, &[]), "a band-pass state needs its y");
            assert!(resumed.set(&x, &y));
            let batch = r.run(&inputs);
            for (t, u) in inputs.iter().enumerate().skip(41) {
                assert_eq!(r.step(&mut resumed, u), &batch[t * n..(t + 1) * n], "t {t}");
            }
        }
    }

    #[test]
    fn bad_configs_name_the_field() {
        let check = |cfg: ReservoirConfig, field: &str| {
            let e = Reservoir::build(&cfg).unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        };
        check(
            ReservoirConfig {
                neurons: 16_385,
                precision: Precision::Int8,
                ..small(1)
            },
            "precision",
        );
        check(
            ReservoirConfig {
                leak_rates: vec![0.5, 1.5],
                ..small(1)
            },
            "leak-rates",
        );
        check(
            ReservoirConfig {
                leak_rates: vec![0.0],
                ..small(1)
            },
            "leak-rates",
        );
        check(
            ReservoirConfig {
                leak_rates: vec![],
                ..small(1)
            },
            "leak-rates",
        );
        check(
            ReservoirConfig {
                neurons: 0,
                ..small(1)
            },
            "neurons",
        );
        check(
            ReservoirConfig {
                leak_rates: vec![0.5, 1.0],
                band_rates: vec![0.1],
                ..small(1)
            },
            "band-rates: 1 rates for 2 pools",
        );
        check(
            ReservoirConfig {
                leak_rates: vec![0.5, 1.0],
                band_rates: vec![0.5, 0.1],
                ..small(1)
            },
            "band-rates: 0.5 for a pool of leak rate 0.5",
        );
        check(
            ReservoirConfig {
                leak_rates: vec![0.5],
                band_rates: vec![-0.1],
                ..small(1)
            },
            "band-rates",
        );
        // As stored in f32: a rate that rounds up to its pool's leak rate, or down to 0.
        for band in [0.99999999999, 1e-46] {
            check(
                ReservoirConfig {
                    leak_rates: vec![1.0],
                    band_rates: vec![band],
                    ..small(1)
                },
                &format!("band-rates: {band} for a pool of leak rate 1"),
            );
        }
        check(
            ReservoirConfig {
                leak_rates: vec![1e-46],
                ..small(1)
            },
            "leak-rates: 0.00000",
        );
        check(
            ReservoirConfig {
                connectivity: 0.0,
                ..small(1)
            },
            "connectivity",
        );
        check(
            ReservoirConfig {
                spectral_radius: f64::NAN,
                ..small(1)
            },
            "spectral-radius",
        );
        check(
            ReservoirConfig {
                input_scaling: -1.0,
                ..small(1)
            },
            "input-scaling",
        );
    }
}
