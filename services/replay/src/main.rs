//! `replay`: parses flags, replays, prints what was published.

use clap::Parser;
use echoloc_replay::{Pace, Settings};
use echoloc_schemas::bus::Delivery;
use std::path::PathBuf;
use std::process::ExitCode;

/// Publishes an MCAP recording's /echoloc/sensors, /echoloc/truth and /echoloc/bodies back on
/// the same topics, with the recorded seq and stamps: at the recorded pace (--speed 1), faster or
/// slower (--speed F), or as fast as the subscribers take them (--unpaced, lossless).
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The recording (.mcap).
    recording: PathBuf,
    /// Speed factor over the recorded pace (2 = twice as fast).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// No pacing: publish as fast as subscribers allow (sets --delivery lossless).
    #[arg(long)]
    unpaced: bool,
    /// live (a slow subscriber loses samples) or lossless (the replay waits for it).
    #[arg(long)]
    delivery: Option<Delivery>,
    /// The bus (--min-subscribers is for echoloc/sensors).
    #[command(flatten)]
    stage: echoloc_cli::StageArgs,
    /// Lossless: subscribers echoloc/truth needs before the first message (default 1, 0 if
    /// --min-subscribers is 0).
    #[arg(long)]
    min_truth_subscribers: Option<usize>,
    /// Do not publish the recording's truth nor its moving bodies (as from a real robot).
    #[arg(long)]
    no_truth: bool,
}

fn main() -> ExitCode {
    echoloc_cli::main("replay", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let mut s = Settings::new(a.recording);
    s.pace = if a.unpaced {
        Pace::Unpaced
    } else {
        Pace::Speed(a.speed)
    };
    s.delivery = match (a.delivery, a.unpaced) {
        (Some(Delivery::Live), true) => {
            anyhow::bail!("--unpaced needs lossless delivery: a live subscriber would lose frames")
        }
        (Some(d), _) => d,
        (None, true) => Delivery::Lossless,
        (None, false) => Delivery::Live,
    };
    s.connect_timeout = a.stage.connect_timeout()?;
    s.stall_timeout = a.stage.stall_timeout()?;
    s.min_subscribers = a.stage.min_subscribers;
    s.min_truth_subscribers = a
        .min_truth_subscribers
        .unwrap_or(a.stage.min_subscribers.min(1));
    s.iox_prefix = a.stage.iox_prefix;
    s.no_truth = a.no_truth;
    let r = echoloc_replay::run(&s)?;
    echoloc_cli::say!(
        "replay: {} sensor frames and {} truth messages{} in {:.2} s{}",
        r.sensors,
        r.truth,
        if r.bodies > 0 {
            format!(" (and {} of the world's moving bodies)", r.bodies)
        } else {
            String::new()
        },
        r.seconds,
        if r.interrupted { " (interrupted)" } else { "" }
    );
    Ok(())
}
