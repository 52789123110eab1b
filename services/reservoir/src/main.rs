//! `reservoir`: the inference service. Parses flags, runs, prints its counts.

use clap::Parser;
use echoloc_reservoir::service::{self, Settings};
use std::path::PathBuf;
use std::process::ExitCode;

/// Steps a trained reservoir once per downsampled frame (echoloc/sensors/ds<d_t>, d_t from the
/// model) and publishes the readout scores and the winner-take-all class on
/// echoloc/prediction/<task>. Reloads the model on SIGHUP or when the file changes; stops on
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
    #[command(flatten)]
    stage: echoloc_cli::StageArgs,
}

fn main() -> ExitCode {
    echoloc_cli::main("reservoir", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    echoloc_reservoir::cpu::check_env().map_err(anyhow::Error::msg)?;
    tracing::info!("{}", echoloc_reservoir::cpu::describe());
    let mut s = Settings::new(a.model);
    s.d_t = a.d_t;
    s.connect_timeout = a.stage.connect_timeout()?;
    s.stall_timeout = a.stage.stall_timeout()?;
    s.min_subscribers = a.stage.min_subscribers;
    s.iox_prefix = a.stage.iox_prefix;
    let r = service::run(&s)?;
    println!(
        "reservoir: {} downsampled frames ({} gaps, {} missing), {} predictions, {} reloads ({} refused)",
        r.input.received, r.input.gaps, r.input.missing, r.predictions, r.reloads, r.refused_reloads
    );
    println!("reservoir: step + readout {}; publish {}", r.step, r.send);
    Ok(())
}
