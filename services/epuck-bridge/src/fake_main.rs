//! `fake-epuck`: a fake e-puck2 for trying the bridge without a robot (and for the tests).

use clap::Parser;
use echoloc_epuck_bridge::fake::{self, Faults};
use std::process::ExitCode;
use std::time::Duration;

/// A fake e-puck2: a TCP server speaking the Wi-Fi protocol (or a pty speaking advanced sercom)
/// byte for byte, answering every request with the next reading of a seeded synthetic sequence.
/// Prints the address to connect to, then serves until SIGINT/SIGTERM.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// TCP port on 127.0.0.1 (0: any free one).
    #[arg(long, default_value_t = 0)]
    port: u16,
    /// Serve advanced sercom on a pseudo-terminal instead of Wi-Fi.
    #[arg(long)]
    serial: bool,
    /// Seed of the synthetic readings.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The bridge's frame period in ms (the encoders integrate the speeds over it before the
    /// first answer, then over the time between answers).
    #[arg(long, default_value_t = 64.0)]
    frame_period_ms: f64,
    /// Close the connection mid-packet every N answers (0: never).
    #[arg(long, default_value_t = 0)]
    drop_every: u64,
    /// Send bytes that frame nothing before every Nth answer.
    #[arg(long, default_value_t = 0)]
    garbage_every: u64,
    /// Send an unrequested image packet before every Nth answer.
    #[arg(long, default_value_t = 0)]
    image_every: u64,
    /// Send a packet with impossible values before every Nth answer.
    #[arg(long, default_value_t = 0)]
    implausible_every: u64,
    /// Make the motor steps of every Nth answer jump by 16,000 (an encoder glitch).
    #[arg(long, default_value_t = 0)]
    step_jump_every: u64,
    /// Serial: send half of every Nth answer only.
    #[arg(long, default_value_t = 0)]
    short_every: u64,
    /// Stop answering after N answers ...
    #[arg(long, default_value_t = 0)]
    silent_after: u64,
    /// ... for this many seconds.
    #[arg(long, default_value_t = 2.0)]
    silent_for_s: f64,
}

fn main() -> ExitCode {
    echoloc_cli::main("fake-epuck", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    anyhow::ensure!(
        a.frame_period_ms.is_finite() && a.frame_period_ms > 0.0,
        "--frame-period-ms {}: expected a positive period in ms",
        a.frame_period_ms
    );
    let period = Duration::from_secs_f64(a.frame_period_ms / 1e3);
    let faults = Faults {
        drop_every: a.drop_every,
        garbage_every: a.garbage_every,
        image_every: a.image_every,
        implausible_every: a.implausible_every,
        step_jump_every: a.step_jump_every,
        short_every: a.short_every,
        silent_after: a.silent_after,
        silent_for: Duration::from_secs_f64(a.silent_for_s.max(0.0)),
    };
    let robot = if a.serial {
        fake::sercom(a.seed, period, faults)?
    } else {
        fake::wifi(a.port, a.seed, period, faults)?
    };
    println!("{}", robot.address);
    eprintln!(
        "fake-epuck: serving {} on {}",
        if a.serial { "advanced sercom" } else { "Wi-Fi" },
        robot.address
    );
    // Serve until SIGINT/SIGTERM.
    let mut signals = signal_hook::iterator::Signals::new([
        signal_hook::consts::SIGINT,
        signal_hook::consts::SIGTERM,
    ])?;
    signals.forever().next();
    let sent = robot.stop();
    eprintln!("fake-epuck: sent {} answers", sent.len());
    Ok(())
}
