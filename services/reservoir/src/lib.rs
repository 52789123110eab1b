//! # echoloc-reservoir: the Echo State Network of the paper
//!
//! - [`esn`]: the reservoir (eq. 3) with pools of leak rates, W_res rescaled to an exact
//!   spectral radius, ternary W_in and bias, dense or sparse; streaming [`esn::Reservoir::step`]
//!   (no allocation) and batch [`esn::Reservoir::run`], the same bits.
//! - [`readout`]: Fisher labelling (eq. 5), ridge regression over a λ grid sharing one Gram
//!   matrix, plain least squares, winner-take-all with or without "none".
//! - [`int8`] and [`kernel`]: the products W_res·x (int8, exact in integers) and the f32 dot
//!   products and tanh; [`cpu`]: which SIMD level they run at (`ECHOLOC_SIMD` caps it).
//! - [`rls`]: a readout learned online, one labelled state at a time (recursive least squares
//!   with a forgetting factor).
//! - [`learner`]: a reservoir that predicts and learns its readout online from teaching labels
//!   (the service's `--learn` mode and the trainer's offline replay).
//! - [`model`]: the model file (safetensors + JSON metadata) and the streaming [`model::Predictor`]
//!   that the trainer and the inference service share.
//! - [`service`]: the inference service (binary `reservoir`).
//! - [`teach`]: a person's labelling tool for a learning service (binary `teach`).
//!
//! ```no_run
//! use echoloc_reservoir::esn::{Reservoir, ReservoirConfig};
//! let reservoir = Reservoir::build(&ReservoirConfig::default())?; // 800 neurons, 3 pools
//! let mut state = reservoir.new_state();
//! let x = reservoir.step(&mut state, &[0.0; 10]);
//! assert_eq!(x.len(), 800);
//! # Ok::<(), echoloc_reservoir::ReservoirError>(())
//! ```
#![warn(missing_docs)]

pub mod cpu;
pub mod esn;
pub mod int8;
pub mod kernel;
mod layout;
pub mod learner;
pub mod model;
pub mod readout;
pub mod rls;
pub mod service;
pub mod teach;

/// Errors of building and training.
#[derive(Debug, thiserror::Error)]
pub enum ReservoirError {
    /// A configuration value is impossible.
    #[error("invalid {field}: {message}")]
    Config {
        /// The field (kebab-case, as in configs).
        field: String,
        /// What is wrong and what is expected.
        message: String,
    },
    /// Parts whose sizes do not fit.
    #[error("{what}: size {got}, expected {want}")]
    Shape {
        /// What.
        what: String,
        /// Size found.
        got: usize,
        /// Size expected.
        want: usize,
    },
    /// A numerical step failed.
    #[error("{0}")]
    Numerics(String),
}
