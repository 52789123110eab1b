//! `epuck-sim`: parses flags, loads the config, starts logging, runs the simulator.

use anyhow::Context;
use clap::Parser;
use echoloc_sim::{RawConfig, Settings};
use std::path::PathBuf;
use std::process::ExitCode;

/// MuJoCo simulation of the robot a world is for: the e-puck following the world's path graph
/// (p1, p2: 8 IR proximities in [0, 1], 2 wheel speeds in rad/s) or the SINAR model exploring
/// (e1, e2, e2-moving, e3: 17 distances in m, the steering in rad). Publishes `echoloc/sensors`
/// and `echoloc/truth` (pose in m and rad, speed in m/s, event / location / room labels) over
/// iceoryx2, one frame per frame period of simulated time.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// TOML config with the same keys as the flags below (kebab-case); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    #[command(flatten)]
    settings: RawConfig,
}

fn main() -> ExitCode {
    echoloc_cli::main("epuck-sim", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let settings = Settings::from_raw(RawConfig::layered(a.config.as_deref(), &a.settings)?)?;
    let stats = echoloc_sim::run(&settings).context("simulation failed")?;
    let steps_per_s = stats.physics_steps as f64 / stats.wall_s.max(1e-9);
    tracing::info!(
        frames = stats.frames,
        simulated_s = format!("{:.1}", stats.simulated_s),
        wall_s = format!("{:.2}", stats.wall_s),
        frames_per_s = format!("{:.0}", stats.frames as f64 / stats.wall_s.max(1e-9)),
        real_time_factor = format!("{:.1}", stats.real_time_factor()),
        mujoco_steps_per_s = format!("{:.0}", steps_per_s),
        late_frames = stats.late_frames,
        interrupted = stats.interrupted,
        "epuck-sim done"
    );
    Ok(())
}
