//! # echoloc-reproduce: the paper's e-puck experiments and the results page
//!
//! `reproduce run` cross-validates every row of the paper's Tables 3, 5 and 6, the baselines,
//! the ablations and Fig. 5's sweep ([`experiments`]) with the trainer's one protocol
//! ([`echoloc_trainer::protocol`]); `reproduce page` writes `docs/results.md` ([`page`]) from
//! what that run measured, the ReservoirPy reference and the kidnapping run ([`kidnap`]).
//! `deploy/reproduce` runs the whole sequence. Nothing here trains differently from
//! `trainer train`: this crate only chooses the experiments and presents their results.
#![warn(missing_docs)]

pub mod experiments;
pub mod kidnap;
pub mod map;
pub mod page;
pub mod plots;
