//! # echoloc-cli: the frame of every echoloc binary
//!
//! Logging to stderr with `tracing` (level from `RUST_LOG`, default `info`; colours only on a
//! terminal), and the mapping of the run's result to the exit code: an error is printed with its
//! cause chain as `NAME: error: …` and exits 1, so the deploy scripts and tests see the failure;
//! a lossless send that gave up on a stalled subscriber exits [`STALLED_EXIT`], so that the
//! supervisor knows it waited on a consumer rather than failed (it restarts it at once, outside
//! the crash-loop count: the successor waits where that consumer is).
//!
//! ```no_run
//! fn main() -> std::process::ExitCode {
//!     echoloc_cli::main("example", || Ok(()))
//! }
//! ```
#![warn(missing_docs)]

pub mod layer;

use std::io::IsTerminal;
use std::process::ExitCode;

/// The exit code of a stage whose lossless delivery gave up on a stalled subscriber
/// (`EX_TEMPFAIL`).
pub const STALLED_EXIT: u8 = 75;

/// The exit code of a stage that could not write because its disk is full (`EX_IOERR`): the
/// supervisor says "disk full" and starts it again with a back-off until there is space,
/// outside the crash-loop count.
pub const DISK_FULL_EXIT: u8 = 74;

/// Whether an error, or one of its causes, is a full disk (ENOSPC, or a full quota).
pub fn is_disk_full(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>().is_some_and(|io| {
            io.kind() == std::io::ErrorKind::StorageFull
                || io.kind() == std::io::ErrorKind::QuotaExceeded
                || matches!(io.raw_os_error(), Some(errno::ENOSPC | errno::EDQUOT))
        }) || c.to_string().contains("No space left on device")
    })
}

/// The errno values of a full disk and a full quota (Linux).
mod errno {
    pub const ENOSPC: i32 = 28;
    pub const EDQUOT: i32 = 122;
}

/// What the bus's stall error says (`echoloc_schemas::bus::BusError::Stalled`; a test in
/// `tests/` holds the two together).
pub const STALLED_MARK: &str = "lossless delivery gave up";

/// `println!` for a service's report: a service's stdout is its log, which may be on a disk
/// that filled, and a report that cannot be written is lost rather than a panic.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

/// Starts logging, runs `run`, and turns its result into the process's exit code: a stage's
/// lossless send that gave up exits [`STALLED_EXIT`].
pub fn main(name: &str, run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    run_main(name, run, true)
}

/// [`main`] for a tool that is not a stage (`pipeline`): its errors may quote a stage's, whose
/// stall is not its own, so any error exits 1.
pub fn tool_main(name: &str, run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    run_main(name, run, false)
}

fn run_main(name: &str, run: impl FnOnce() -> anyhow::Result<()>, stage: bool) -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        // A log on a full disk: the line is lost, and the process goes on (tracing would
        // report the failed write with eprintln!, which panics when stderr cannot be written).
        .log_internal_errors(false)
        .init();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            use std::io::Write;
            let text = chain_text(&e);
            // Not eprintln!: a log file on a full disk must not turn the error into a panic.
            let _ = writeln!(std::io::stderr(), "{name}: error: {text}");
            if stage && text.contains(STALLED_MARK) {
                ExitCode::from(STALLED_EXIT)
            } else if stage && is_disk_full(&e) {
                ExitCode::from(DISK_FULL_EXIT)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// An error and its causes, `outer: cause: …`, leaving out a cause whose text the message
/// already carries (errors that print their source as well as return it).
pub fn chain_text(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !text.contains(&c) {
            text.push_str(": ");
            text.push_str(&c);
        }
    }
    text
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

/// The bus flags every streaming stage takes (`#[command(flatten)]` them into its `Args`).
#[derive(clap::Args, Debug, Clone)]
pub struct StageArgs {
    /// iceoryx2 prefix of the run.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    pub iox_prefix: Option<String>,
    /// Seconds to wait for what the stage connects to: its input topic and, lossless, its
    /// subscribers.
    #[arg(long, default_value_t = 30.0)]
    pub connect_timeout_s: f64,
    /// Lossless: seconds a send may wait for a full subscriber before failing.
    #[arg(long, default_value_t = 30.0)]
    pub stall_timeout_s: f64,
    /// Lossless: subscribers the (first) output topic needs before anything is sent.
    #[arg(long, default_value_t = 1)]
    pub min_subscribers: usize,
}

impl StageArgs {
    /// `--connect-timeout-s` as a duration (an error if not positive).
    pub fn connect_timeout(&self) -> anyhow::Result<std::time::Duration> {
        seconds("connect-timeout-s", self.connect_timeout_s)
    }

    /// `--stall-timeout-s` as a duration (an error if not positive).
    pub fn stall_timeout(&self) -> anyhow::Result<std::time::Duration> {
        seconds("stall-timeout-s", self.stall_timeout_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{path}: {source}")]
    struct Opening {
        path: String,
        #[source]
        source: std::io::Error,
    }

    #[test]
    fn a_cause_the_message_already_carries_is_said_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = anyhow::Error::new(Opening {
            path: "/x.mcap".into(),
            source: io,
        })
        .context("replay");
        assert_eq!(chain_text(&e), "replay: /x.mcap: no such file");
        let e = anyhow::anyhow!("inner").context("outer");
        assert_eq!(chain_text(&e), "outer: inner");
    }
}
