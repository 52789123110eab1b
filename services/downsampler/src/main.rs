//! `downsampler`: parses flags, runs the service, prints its counts.

use clap::Parser;
use echoloc_downsampler::service::{self, Settings};
use std::process::ExitCode;

/// Block-averages the raw `echoloc/sensors` stream: one frame per d_t raw frames on
/// `echoloc/sensors/ds<d_t>` (every value the mean over the block in its raw unit, the robot's
/// layout kept; seq = block index, block k = raw seq k·d_t .. (k+1)·d_t − 1). Stops on Ctrl-C or
/// SIGTERM.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Raw frames per block (the model's d_t; paper: events 15, locations 10, rooms 20).
    #[arg(long)]
    d_t: u32,
    #[command(flatten)]
    stage: echoloc_cli::StageArgs,
}

fn main() -> ExitCode {
    echoloc_cli::main("downsampler", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let mut s = Settings::new(a.d_t);
    s.connect_timeout = a.stage.connect_timeout()?;
    s.stall_timeout = a.stage.stall_timeout()?;
    s.min_subscribers = a.stage.min_subscribers;
    s.iox_prefix = a.stage.iox_prefix;
    let r = service::run(&s)?;
    echoloc_cli::say!(
        "downsampler ds{}: {} raw frames ({} gaps, {} missing), {} blocks published, {} dropped ({} raw frames)",
        a.d_t, r.input.received, r.input.gaps, r.input.missing, r.blocks, r.dropped.blocks, r.dropped.frames
    );
    Ok(())
}
