//! # echoloc-cli: the frame of every echoloc binary
//!
//! Logging to stderr with `tracing` (level from `RUST_LOG`, default `info`; colours only on a
//! terminal), and the mapping of the run's result to the exit code: an error is printed with its
//! cause chain as `NAME: error: …` and exits 1, so the deploy scripts and tests see the failure.
//!
//! ```no_run
//! fn main() -> std::process::ExitCode {
//!     echoloc_cli::main("example", || Ok(()))
//! }
//! ```
#![warn(missing_docs)]

use std::io::IsTerminal;
use std::process::ExitCode;

/// Starts logging, runs `run`, and turns its result into the process's exit code.
pub fn main(name: &str, run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .init();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A `--<flag>` given in seconds as a duration: finite and positive, else an error naming the
/// flag.
pub fn seconds(flag: &str, v: f64) -> anyhow::Result<std::time::Duration> {
    anyhow::ensure!(
        v.is_finite() && v > 0.0,
        "--{flag} {v}: expected a positive number of seconds"
    );
    Ok(std::time::Duration::from_secs_f64(v))
}
