//! `reservoir`: the inference service. Parses flags, runs, prints its counts.

use clap::Parser;
use echoloc_reservoir::learner::Start;
use echoloc_reservoir::rls::RlsSettings;
use echoloc_reservoir::service::{self, LearnSettings, Settings, Teacher};
use std::path::PathBuf;
use std::process::ExitCode;

/// Steps a trained reservoir once per downsampled frame (echoloc/sensors/ds<d_t>, d_t from the
/// model) and publishes the readout scores and the winner-take-all class on
/// echoloc/prediction/<task>. Reloads the model on SIGHUP or when the file changes; stops on
/// Ctrl-C or SIGTERM.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The model file (from `trainer train`).
    #[arg(long)]
    model: PathBuf,
    /// The downsampled stream to consume (default: the model's d_t; another value is refused).
    #[arg(long)]
    d_t: Option<u32>,
    /// Learn the readout online, taught by the ground truth (`truth`, echoloc/truth) or by
    /// labels (`labels`, echoloc/teach/<task>); each block is predicted, then learned.
    #[arg(long, value_name = "TEACHER")]
    learn_from: Option<Teacher>,
    /// Learning: start from the model's readout (`model`) or from nothing (`scratch`; the model
    /// gives the reservoir and the normalisation).
    #[arg(long, default_value = "model", requires = "learn_from")]
    learn_start: Start,
    /// Learning: the forgetting factor in (0, 1] (1: never forget; 0.9999: a memory of about
    /// 10,000 blocks).
    #[arg(long, default_value_t = 1.0, requires = "learn_from")]
    forgetting: f64,
    /// Learning: the regulariser δ (default: the model's ridge λ).
    #[arg(long, requires = "learn_from")]
    delta: Option<f64>,
    /// Learning: how often to write a snapshot (0: only on SIGUSR1 and at exit).
    #[arg(long, default_value_t = 60.0, requires = "learn_from")]
    snapshot_every_s: f64,
    /// Learning: the model file the learned readout (and the learner's state) is written to,
    /// on SIGUSR1, periodically and at exit; if it exists, learning continues from it.
    #[arg(long, requires = "learn_from", required_if_eq_any = [("learn_from", "truth"), ("learn_from", "labels")])]
    snapshot: Option<PathBuf>,
    #[command(flatten)]
    stage: echoloc_cli::StageArgs,
}

fn main() -> ExitCode {
    // First: a SIGHUP or SIGUSR1 from here on waits for its handler (`catch_signals`).
    service::hold_signals();
    echoloc_cli::main("reservoir", run)
}

fn run() -> anyhow::Result<()> {
    // Before anything that takes time: a SIGHUP or SIGUSR1 during start-up is a request.
    service::catch_signals()?;
    let a = Args::parse();
    echoloc_reservoir::cpu::check_env().map_err(anyhow::Error::msg)?;
    tracing::info!("{}", echoloc_reservoir::cpu::describe());
    let mut s = Settings::new(a.model);
    s.d_t = a.d_t;
    s.connect_timeout = a.stage.connect_timeout()?;
    s.stall_timeout = a.stage.stall_timeout()?;
    s.min_subscribers = a.stage.min_subscribers;
    s.iox_prefix = a.stage.iox_prefix;
    if let (Some(teacher), Some(snapshot)) = (a.learn_from, a.snapshot) {
        s.learn = Some(LearnSettings {
            start: a.learn_start,
            teacher,
            rls: RlsSettings {
                forgetting: a.forgetting,
                ..RlsSettings::default()
            },
            delta: a.delta,
            snapshot,
            snapshot_every: match a.snapshot_every_s {
                0.0 => None,
                s => Some(
                    std::time::Duration::try_from_secs_f64(s)
                        .ok()
                        .filter(|d| *d >= std::time::Duration::from_millis(10))
                        .ok_or_else(|| {
                            anyhow::anyhow!(
                                "--snapshot-every-s {s}: expected 0 (never) or seconds from 0.01 to a finite value"
                            )
                        })?,
                ),
            },
        });
    }
    let r = service::run(&s)?;
    echoloc_cli::say!(
        "reservoir: {} downsampled frames ({} gaps, {} missing), {} predictions, {} reloads ({} refused)",
        r.input.received, r.input.gaps, r.input.missing, r.predictions, r.reloads, r.refused_reloads
    );
    echoloc_cli::say!("reservoir: step + readout {}; publish {}", r.step, r.send);
    if s.learn.is_some() {
        let l = r.learned;
        echoloc_cli::say!(
            "reservoir: learned {} blocks ({} right before learning them{}), {} predicted blocks never learned, {} late, {} partly labelled, {} queue full; {} teaching messages ({} gaps, {} missing), {} + {} refused; update {}; {} snapshots, {} failed",
            l.taught,
            l.right,
            l.accuracy().map_or(String::new(), |a| format!(", {:.1} %", 100.0 * a)),
            l.unlearned,
            l.late,
            l.partial,
            l.queue_full,
            r.teaching.received,
            r.teaching.gaps,
            r.teaching.missing,
            r.refused_teaching,
            l.refused_labels,
            r.update,
            r.snapshots,
            r.failed_snapshots
        );
        if r.failed_snapshots > 0 {
            anyhow::bail!(
                "{} snapshots of the learned readout could not be written (see the log)",
                r.failed_snapshots
            );
        }
    }
    Ok(())
}
