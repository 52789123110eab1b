//! `viz`: the running pipeline, live, in Foxglove.

use clap::Parser;
use echoloc_viz::Settings;
use std::process::ExitCode;

/// Serves the run to Foxglove over its WebSocket protocol: the sensor, truth and prediction
/// topics, the world's map, the robot, and the predictions on the map (green right, red wrong,
/// blue unjudged), and each task's accuracy as it goes. In Foxglove: Open connection → Foxglove WebSocket → ws://127.0.0.1:8765;
/// deploy/foxglove-layout.json is the layout. Stops on Ctrl-C / SIGTERM or after --duration-s.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// iceoryx2 prefix of the run.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    iox_prefix: Option<String>,
    /// Address to listen on (127.0.0.1: this machine only; 0.0.0.0: every interface).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port to listen on (8765: Foxglove's default; 0: any free one).
    #[arg(long, default_value_t = 8765)]
    port: u16,
    /// The world to draw when the stream names none (a real robot): name or metadata path.
    #[arg(long)]
    world: Option<String>,
    /// Seconds between resending the static map (for clients that connect later).
    #[arg(long, default_value_t = 2.0)]
    scene_every_s: f64,
    /// Stop after this many seconds.
    #[arg(long)]
    duration_s: Option<f64>,
    /// A fleet's robot to show, as ID=IOX_PREFIX (its run's iceoryx2 prefix; repeat for each
    /// robot): its topics go under /ID/…, its map in frame ID, the maps side by side (/tf).
    /// `deploy/pipeline` passes these to a viz in a fleet's `once` run. Without it: the run on
    /// --iox-prefix, under the recordings' topic names.
    #[arg(long = "robot", value_name = "ID=IOX_PREFIX")]
    robots: Vec<echoloc_viz::FleetRobot>,
    /// Raw frames in the recent accuracy (/echoloc/accuracy/<task>).
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    window: u64,
}

fn main() -> ExitCode {
    echoloc_cli::main("viz", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let settings = Settings {
        iox_prefix: a.iox_prefix,
        host: a.host,
        port: a.port,
        world: a.world,
        scene_every: echoloc_cli::seconds("scene-every-s", a.scene_every_s)?,
        duration: a
            .duration_s
            .map(|d| echoloc_cli::seconds("duration-s", d))
            .transpose()?,
        window: a.window as usize,
        robots: a.robots,
    };
    let report = echoloc_viz::run(&settings, |port| {
        // One line on stdout for whoever started it (tests, scripts) to find the port.
        echoloc_cli::say!("viz: listening on ws://{}:{port}", settings.host);
    })?;
    echoloc_cli::say!(
        "viz: relayed {} bus messages, {} maps, {} prediction highlights; at most {} clients",
        report.relayed,
        report.scenes,
        report.highlights,
        report.max_clients
    );
    Ok(())
}
