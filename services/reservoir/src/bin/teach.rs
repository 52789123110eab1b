//! `teach`: labels what the robot senses now, for a learning `reservoir`. Parses flags, runs,
//! prints what it labelled.

use clap::Parser;
use echoloc_reservoir::teach::{self, TeachSettings};
use std::process::ExitCode;

/// Labels the frames the robot senses from now on with one class on echoloc/teach/<task>, for a
/// reservoir service learning from labels (`reservoir --learn-from labels`): put the robot at a
/// place, run `teach --task locations --label 5`, and stop it (Ctrl-C, or --frames N) when the
/// robot leaves.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The task: events, locations or rooms.
    #[arg(long)]
    task: echoloc_schemas::Task,
    /// The class: its index in the task's class list (the world's points, rooms or events), or
    /// `none` (-1).
    #[arg(long, allow_hyphen_values = true)]
    label: String,
    /// Label this many frames, then stop (default: until Ctrl-C or SIGTERM).
    #[arg(long)]
    frames: Option<u64>,
    /// Frames per label message.
    #[arg(long, default_value_t = 10)]
    every: u64,
    /// iceoryx2 prefix of the run.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    iox_prefix: Option<String>,
    /// Seconds to wait for the robot's sensor topic.
    #[arg(long, default_value_t = 30.0)]
    connect_timeout_s: f64,
}

fn main() -> ExitCode {
    echoloc_cli::main("teach", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let label = match a.label.as_str() {
        "none" | "-1" => -1,
        s => s.parse::<i32>().map_err(|_| {
            anyhow::anyhow!("--label '{s}': expected a class index (0, 1, ...) or 'none'")
        })?,
    };
    if !(a.connect_timeout_s.is_finite() && a.connect_timeout_s > 0.0) {
        anyhow::bail!(
            "--connect-timeout-s {}: expected seconds > 0",
            a.connect_timeout_s
        );
    }
    let r = teach::run(&TeachSettings {
        task: a.task,
        label,
        frames: a.frames,
        every: a.every,
        iox_prefix: a.iox_prefix,
        connect_timeout: std::time::Duration::from_secs_f64(a.connect_timeout_s),
    })?;
    match r.range {
        Some((first, last)) => println!(
            "teach: labelled {} frames ({first}..={last}) as {label} in {} labels",
            r.frames, r.labels
        ),
        None => println!("teach: labelled no frame"),
    }
    Ok(())
}
