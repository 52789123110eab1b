//! `epuck-bridge`: parses flags, starts logging, runs the bridge.

use clap::Parser;
use echoloc_epuck_bridge::bridge::{self, Drive, Settings};
use echoloc_epuck_bridge::calibration::Calibration;
use echoloc_epuck_bridge::explorer::Explorer;
use echoloc_epuck_bridge::link::LinkSpec;
use std::path::PathBuf;
use std::process::ExitCode;

/// Publishes a real e-puck2's IR proximity and wheel speeds on `echoloc/sensors`, with the
/// simulator's semantics (proximity in [0, 1] through the robot's calibration onto the
/// simulator's IR curve; wheel speeds in rad/s from the encoders), one frame per period. A lost
/// link is reopened; the frames it missed are a gap in `seq`, never made up.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The e-puck2's Wi-Fi address, HOST or HOST:PORT (its TCP server listens on port 1000).
    #[arg(long, conflicts_with = "serial", required_unless_present = "serial")]
    wifi: Option<String>,
    /// A serial port or Bluetooth RFCOMM device (advanced sercom protocol), e.g. /dev/rfcomm0.
    #[arg(long)]
    serial: Option<PathBuf>,
    /// Baud rate of --serial.
    #[arg(long, default_value_t = 115200)]
    baud: u32,
    /// This robot's IR calibration (TOML: raw values per sensor at known distances); default:
    /// Webots' calibrated e-puck curve for every sensor.
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// IR range in m of the simulator curve the models were trained on (p2: 0.15, p1: 0.05).
    #[arg(long, default_value_t = echoloc_schemas::robot::EPUCK_DEFAULT_RANGE_M)]
    sensor_range: f64,
    /// Time between frames in ms: the models' frame period (the simulator's default is 64).
    #[arg(long, default_value_t = 64.0)]
    frame_period_ms: f64,
    /// `explore` (built-in obstacle avoidance), `stop` (wheels still; push the robot by hand) or
    /// `topic` (follow echoloc/cmd/wheels, rad/s; stop when the latest is older than
    /// --command-timeout-s).
    #[arg(long, default_value = "explore")]
    drive: String,
    /// `--drive topic`: seconds after which the latest command no longer counts (wheels stop).
    #[arg(long, default_value_t = 0.5)]
    command_timeout_s: f64,
    /// Explorer cruise speed, m/s (the paper: 0.03).
    #[arg(long, default_value_t = 0.03)]
    cruise_m_s: f64,
    /// Frame slots to run (default: until Ctrl-C).
    #[arg(long)]
    frames: Option<u64>,
    /// iceoryx2 prefix isolating this run's services.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    iox_prefix: Option<String>,
    /// Subscribers echoloc/sensors must have before the first exchange (e.g. the recorder).
    #[arg(long, default_value_t = 0)]
    min_subscribers: usize,
    /// Seconds to wait for them.
    #[arg(long, default_value_t = 30.0)]
    subscriber_timeout_s: f64,
    /// Seconds one connection attempt may take.
    #[arg(long, default_value_t = 2.0)]
    connect_timeout_s: f64,
    /// Seconds without an answer after which the link is reopened.
    #[arg(long, default_value_t = 1.0)]
    silence_s: f64,
}

fn main() -> ExitCode {
    echoloc_cli::main("epuck-bridge", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let link = match (&a.wifi, &a.serial) {
        (Some(w), None) => LinkSpec::Wifi(if w.contains(':') {
            w.clone()
        } else {
            format!("{w}:1000")
        }),
        (None, Some(p)) => LinkSpec::Serial(p.clone(), a.baud),
        _ => anyhow::bail!("give one of --wifi HOST[:PORT] or --serial DEVICE"),
    };
    if !(a.sensor_range > 0.0 && a.sensor_range <= 1.0) {
        anyhow::bail!(
            "--sensor-range {}: expected a range in m, in (0, 1]",
            a.sensor_range
        );
    }
    if !(a.frame_period_ms >= 1.0 && a.frame_period_ms <= 10_000.0) {
        anyhow::bail!(
            "--frame-period-ms {}: expected 1..=10000 ms",
            a.frame_period_ms
        );
    }
    if !(a.cruise_m_s > 0.0 && a.cruise_m_s <= 0.129) {
        anyhow::bail!(
            "--cruise-m-s {}: expected (0, 0.129] m/s (the e-puck's top speed)",
            a.cruise_m_s
        );
    }
    let calibration = match &a.calibration {
        Some(p) => Calibration::load(p, a.sensor_range)?,
        None => Calibration::webots(a.sensor_range),
    };
    let drive = match a.drive.as_str() {
        "explore" => Drive::Explore(Explorer {
            cruise: a.cruise_m_s / 0.0205, // wheel radius 20.5 mm
            ..Explorer::default()
        }),
        "stop" => Drive::Stop,
        "topic" => Drive::Topic {
            stale_after: echoloc_cli::seconds("command-timeout-s", a.command_timeout_s)?,
        },
        other => anyhow::bail!("--drive {other}: expected explore, stop or topic"),
    };
    let settings = Settings {
        link,
        period: std::time::Duration::from_secs_f64(a.frame_period_ms / 1e3),
        frames: a.frames,
        calibration,
        drive,
        iox_prefix: a.iox_prefix,
        connect_timeout: echoloc_cli::seconds("connect-timeout-s", a.connect_timeout_s)?,
        silence: echoloc_cli::seconds("silence-s", a.silence_s)?,
        min_subscribers: a.min_subscribers,
        subscriber_timeout: echoloc_cli::seconds("subscriber-timeout-s", a.subscriber_timeout_s)?,
    };
    let report = bridge::run(&settings)?;
    echoloc_cli::say!("epuck-bridge done: {report}");
    Ok(())
}
