//! `recorder`: parses flags, starts logging, records, prints what was written.

use clap::Parser;
use echoloc_recorder::{Selection, Settings};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Records echoloc topics from iceoryx2 into an MCAP file (profile ros2, CDR messages, zstd
/// chunks, message indexes) that Foxglove, the mcap tools and rosbags read. Stops on Ctrl-C or
/// SIGTERM and finishes the file.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The recording's first segment (default: recordings/<unix time>.mcap). An existing file
    /// is never overwritten: the next free segment <stem>.<n>.mcap is written instead.
    #[arg(long)]
    out: Option<PathBuf>,
    /// A topic to record, e.g. echoloc/sensors (repeatable; default: every echoloc/ topic,
    /// including ones that appear later).
    #[arg(long = "topic")]
    topics: Vec<String>,
    /// iceoryx2 prefix of the run to record.
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    iox_prefix: Option<String>,
    /// Seconds between flushes of the current chunk to disk (what a crash can lose).
    #[arg(long, default_value_t = 1.0)]
    flush_interval_s: f64,
    /// Uncompressed MCAP chunk size in bytes.
    #[arg(long, default_value_t = 1 << 20)]
    chunk_size: u64,
    /// The world to embed (name of a built-in world or path to its metadata .toml): its files
    /// as attachments, its scene on /world/scene. Default: the world the stream names (the
    /// simulator's); needed for a robot (the bridge), whose stream names none.
    #[arg(long)]
    world: Option<String>,
    /// Only write what a recorder that died left in its journal (a new segment, if anything)
    /// and exit; the supervisor runs this before it removes a run's shared memory.
    #[arg(long)]
    recover_only: bool,
    /// Also write the report (messages and gaps per topic) as JSON to this file.
    #[arg(long)]
    report: Option<PathBuf>,
}

fn main() -> ExitCode {
    echoloc_cli::main("recorder", run)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    anyhow::ensure!(
        a.flush_interval_s.is_finite() && a.flush_interval_s > 0.0,
        "--flush-interval-s {}: expected a positive number of seconds",
        a.flush_interval_s
    );
    let mut settings = Settings::new(
        a.out
            .unwrap_or_else(|| echoloc_recorder::default_path(std::path::Path::new("recordings"))),
    );
    settings.topics = if a.topics.is_empty() {
        Selection::All
    } else {
        Selection::Only(a.topics)
    };
    settings.iox_prefix = a.iox_prefix;
    settings.flush_interval = Duration::from_secs_f64(a.flush_interval_s);
    settings.chunk_size = a.chunk_size;
    settings.world = a.world;
    settings.recover_only = a.recover_only;
    let report = echoloc_recorder::run(&settings)?;
    // The report goes to the log, which may be on the disk that filled: losing it is not an
    // error of the recording (and must not be a panic).
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if settings.recover_only && report.path.as_os_str().is_empty() {
        let _ = writeln!(out, "recover only: nothing left in the journal");
        return Ok(());
    }
    let _ = writeln!(
        out,
        "wrote {} (segment {}, {} bytes, {} messages{})",
        report.path.display(),
        report.segment,
        report.bytes,
        report.messages,
        if report.resumed {
            format!(
                "; resumed a recorder that did not end cleanly, {} messages from its journal",
                report.recovered
            )
        } else {
            String::new()
        }
    );
    for (topic, t) in &report.topics {
        let _ = writeln!(
            out,
            "  {topic}: {} messages, {} gaps ({} missing), {} duplicates dropped",
            t.messages, t.gaps, t.missing, t.duplicates
        );
    }
    if let Some(p) = a.report {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(&p, json).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
    }
    Ok(())
}
