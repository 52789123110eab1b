//! `downsampler`: parses flags, runs the service, prints its counts.

use clap::Parser;
use echoloc_downsampler::service::{self, Settings};
use std::process::ExitCode;

/// Block-averages the raw `epuck/sensors` stream: one frame per d_t raw frames on
/// `epuck/sensors/ds<d_t>` (proximities in [0, 1], wheel speeds in rad/s, means over the block;
/// seq = block index, block k = raw seq k·d_t .. (k+1)·d_t − 1). Stops on Ctrl-C or SIGTERM.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Raw frames per block (the model's d_t; paper: events 15, locations 10, rooms 20).
    #[arg(long)]
    d_t: u32,
    /// iceoryx2 prefix of the run.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    iox_prefix: Option<String>,
    /// Seconds to wait for epuck/sensors to appear (and, lossless, for subscribers).
    #[arg(long, default_value_t = 30.0)]
    connect_timeout_s: f64,
    /// Lossless: seconds a send may wait for a full subscriber before failing.
    #[arg(long, default_value_t = 30.0)]
    stall_timeout_s: f64,
    /// Lossless: subscribers the output needs before raw frames are consumed.
    #[arg(long, default_value_t = 1)]
    min_subscribers: usize,
}

fn main() -> ExitCode {
    echoloc_cli::main("downsampler", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let mut s = Settings::new(a.d_t);
    s.iox_prefix = a.iox_prefix;
    s.connect_timeout = echoloc_cli::seconds("connect-timeout-s", a.connect_timeout_s)?;
    s.stall_timeout = echoloc_cli::seconds("stall-timeout-s", a.stall_timeout_s)?;
    s.min_subscribers = a.min_subscribers;
    let r = service::run(&s)?;
    println!(
        "downsampler ds{}: {} raw frames ({} gaps, {} missing), {} blocks published, {} dropped ({} raw frames)",
        a.d_t, r.input.received, r.input.gaps, r.input.missing, r.blocks, r.dropped.blocks, r.dropped.frames
    );
    Ok(())
}
