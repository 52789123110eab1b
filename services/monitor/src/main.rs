//! `monitor`: shows a running pipeline's figures on the terminal.

use clap::Parser;
use echoloc_monitor::{render, Settings};
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Shows, while a pipeline runs: sensor and prediction rates, gaps, each task's accuracy against
/// the truth (recent raw frames and overall) and the end-to-end latency from a sensor frame to
/// the prediction covering it. Stops on Ctrl-C / SIGTERM or after --duration-s.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// iceoryx2 prefix of the run.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    iox_prefix: Option<String>,
    /// Seconds between updates.
    #[arg(long, default_value_t = 1.0)]
    interval_s: f64,
    /// Raw frames in the recent accuracy.
    #[arg(long, default_value_t = 1000)]
    window: usize,
    /// Stop after this many seconds.
    #[arg(long)]
    duration_s: Option<f64>,
    /// Write the last figures as JSON to this file when stopping.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The robot's id in its fleet, shown with its description (`pipeline monitor --robot`
    /// passes it).
    #[arg(long)]
    robot_id: Option<String>,
}

fn main() -> ExitCode {
    echoloc_cli::main("monitor", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    anyhow::ensure!(
        a.interval_s.is_finite() && a.interval_s > 0.0,
        "--interval-s {}: expected a positive number of seconds",
        a.interval_s
    );
    let duration = a
        .duration_s
        .map(|d| {
            anyhow::ensure!(
                d.is_finite() && d > 0.0,
                "--duration-s {d}: expected a positive number of seconds"
            );
            Ok(Duration::from_secs_f64(d))
        })
        .transpose()?;
    let settings = Settings {
        iox_prefix: a.iox_prefix,
        interval: Duration::from_secs_f64(a.interval_s),
        window: a.window,
        duration,
        robot_id: a.robot_id,
    };
    let tty = std::io::stdout().is_terminal();
    let last = echoloc_monitor::run(&settings, |f| {
        let mut out = std::io::stdout().lock();
        if tty {
            // Redraw in place: home, clear below.
            let _ = write!(out, "\x1b[H\x1b[J");
        }
        let _ = writeln!(out, "{}", render(f));
        let _ = out.flush();
    })?;
    if let Some(p) = a.json {
        std::fs::write(&p, serde_json::to_string_pretty(&last)?)
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    Ok(())
}
