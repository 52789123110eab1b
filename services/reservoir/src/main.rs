//! `reservoir`: the inference service. Parses flags, runs, prints its counts.

use clap::Parser;
use echoloc_reservoir::service::{self, Settings};
use std::path::PathBuf;
use std::process::ExitCode;

/// Steps a trained reservoir once per downsampled frame (epuck/sensors/ds<d_t>, d_t from the
/// model) and publishes the readout scores and the winner-take-all class on
/// epuck/prediction/<task>. Reloads the model on SIGHUP or when the file changes; stops on
/// Ctrl-C or SIGTERM.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The model file (from `trainer train`).
    #[arg(long)]
    model: PathBuf,
    /// The downsampled stream to consume (default: the model's d_t; another value is refused).
    #[arg(long)]
    d_t: Option<u32>,
    /// iceoryx2 prefix of the run.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    iox_prefix: Option<String>,
    /// Seconds to wait for the input topic to appear (and, lossless, for subscribers).
    #[arg(long, default_value_t = 30.0)]
    connect_timeout_s: f64,
    /// Lossless: seconds a send may wait for a full subscriber before failing.
    #[arg(long, default_value_t = 30.0)]
    stall_timeout_s: f64,
    /// Lossless: subscribers the output needs before input is consumed.
    #[arg(long, default_value_t = 1)]
    min_subscribers: usize,
}

fn main() -> ExitCode {
    echoloc_cli::main("reservoir", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let mut s = Settings::new(a.model);
    s.d_t = a.d_t;
    s.iox_prefix = a.iox_prefix;
    s.connect_timeout = echoloc_cli::seconds("connect-timeout-s", a.connect_timeout_s)?;
    s.stall_timeout = echoloc_cli::seconds("stall-timeout-s", a.stall_timeout_s)?;
    s.min_subscribers = a.min_subscribers;
    let r = service::run(&s)?;
    println!(
        "reservoir: {} downsampled frames ({} gaps, {} missing), {} predictions, {} reloads ({} refused)",
        r.input.received, r.input.gaps, r.input.missing, r.predictions, r.reloads, r.refused_reloads
    );
    println!("reservoir: step + readout {}; publish {}", r.step, r.send);
    Ok(())
}
