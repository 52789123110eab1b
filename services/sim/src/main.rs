//! `epuck-sim`: parses flags, loads the config, starts logging, runs the simulator.

use anyhow::Context;
use clap::Parser;
use echoloc_sim::{RawConfig, Settings};
use std::path::PathBuf;
use std::process::ExitCode;

/// MuJoCo simulation of an e-puck following a world's path graph. Publishes `epuck/sensors`
/// (8 IR proximities in [0, 1], 2 wheel speeds in rad/s) and `epuck/truth` (pose in m and rad,
/// speed in m/s, event / location / room labels) over iceoryx2, one frame per frame period of
/// simulated time.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// TOML config with the same keys as these flags (kebab-case); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// World: `p1` (events), `p2` (localisation) or a path to a world's metadata .toml.
    #[arg(long)]
    world: Option<String>,
    /// Folder of the built-in worlds.
    #[arg(long)]
    worlds_dir: Option<PathBuf>,
    /// Frames to simulate (default: until Ctrl-C).
    #[arg(long)]
    frames: Option<u64>,
    /// Seed of the path choices and the sensor noise: same seed, same stream, bit for bit.
    #[arg(long)]
    seed: Option<u64>,
    /// IR range in m (default: the world's; the paper uses 0.05 for events, 0.15 for localisation).
    #[arg(long)]
    sensor_range: Option<f64>,
    /// IR noise: relative standard deviation (default 0.3, the paper's 30 %) or `calibrated`.
    #[arg(long)]
    noise: Option<String>,
    /// Time between frames in ms of simulated time (default 64, the step of Webots' e-puck
    /// controllers); a multiple of the 2 ms physics step.
    #[arg(long)]
    frame_period_ms: Option<f64>,
    /// `live` (paced by the wall clock; slow subscribers lose old samples) or `lossless`
    /// (as fast as the slowest subscriber allows).
    #[arg(long)]
    delivery: Option<String>,
    /// Kidnap the robot: at frame FRAME teleport it to the point named POINT (repeatable).
    #[arg(long, value_name = "FRAME:POINT")]
    kidnap: Vec<String>,
    /// iceoryx2 prefix isolating this run's services from other runs.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    iox_prefix: Option<String>,
    /// Lossless: subscribers epuck/sensors must have before the first frame (default 1).
    #[arg(long)]
    min_subscribers: Option<usize>,
    /// Lossless: subscribers epuck/truth must have before the first frame (default 1).
    #[arg(long)]
    min_truth_subscribers: Option<usize>,
    /// Lossless: seconds to wait for them (default 30).
    #[arg(long)]
    connect_timeout_s: Option<f64>,
    /// Lossless: seconds a send may wait on a full subscriber before giving up (default 30).
    #[arg(long)]
    stall_timeout_s: Option<f64>,
    /// Simulate without publishing (benchmarks the physics alone).
    #[arg(long)]
    no_bus: bool,
}

fn main() -> ExitCode {
    echoloc_cli::main("epuck-sim", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let file = match &a.config {
        Some(p) => RawConfig::load(p)?,
        None => RawConfig::default(),
    };
    let flags = RawConfig {
        world: a.world,
        worlds_dir: a.worlds_dir,
        frames: a.frames,
        seed: a.seed,
        sensor_range: a.sensor_range,
        noise: a.noise,
        frame_period_ms: a.frame_period_ms,
        delivery: a.delivery,
        kidnap: a.kidnap,
        iox_prefix: a.iox_prefix,
        min_subscribers: a.min_subscribers,
        min_truth_subscribers: a.min_truth_subscribers,
        connect_timeout_s: a.connect_timeout_s,
        stall_timeout_s: a.stall_timeout_s,
        no_bus: a.no_bus.then_some(true),
    };
    let settings = Settings::from_raw(file.overridden_by(flags))?;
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
