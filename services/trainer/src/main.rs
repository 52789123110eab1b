//! `trainer`: parses flags, loads the config, starts logging, trains or evaluates.

use clap::{Parser, Subcommand};
use echoloc_trainer::{RawConfig, Settings};
use std::path::PathBuf;
use std::process::ExitCode;

/// Trains and evaluates reservoir models on MCAP recordings, with the paper's protocol:
/// inputs downsampled by d_t, N random reservoirs, k contiguous folds, ridge λ chosen on a
/// validation fold, performance = fraction of raw frames classified right.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Cross-validate on recordings, then write the model and the report.
    Train(Box<TrainArgs>),
    /// Score a saved model on a recording (through the streaming predictor).
    Eval {
        /// The model file (.safetensors).
        model: PathBuf,
        /// The recording (.mcap) with sensors and truth.
        recording: PathBuf,
        /// Also write the result as JSON here.
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// Learn a readout online over recordings (the inference service's learner), each block
    /// predicted before it is learned: accuracy over time, or (`--follow`) the replay of a live
    /// learning run, whose predictions must come out bit for bit.
    Learn(Box<LearnArgs>),
}

#[derive(clap::Args, Debug)]
struct LearnArgs {
    /// The model file: its reservoir and normalisation, and with `--start model` its readout.
    #[arg(long)]
    model: PathBuf,
    /// Recordings (.mcap), learned from and scored in order.
    #[arg(required = true)]
    recordings: Vec<PathBuf>,
    /// Start from the model's readout (`model`) or from nothing (`scratch`).
    #[arg(long, default_value = "model")]
    start: echoloc_reservoir::learner::Start,
    /// The forgetting factor in (0, 1].
    #[arg(long, default_value_t = 1.0)]
    forgetting: f64,
    /// The regulariser δ (default: the model's ridge λ, as the service takes it).
    #[arg(long)]
    delta: Option<f64>,
    /// What teaches: the recorded ground truth (`truth`) or the recorded teaching labels
    /// (`labels`).
    #[arg(long, default_value = "truth")]
    teacher: String,
    /// A recording to learn from first, not scored (repeatable).
    #[arg(long)]
    pretrain: Vec<PathBuf>,
    /// In the pretraining recordings, do not teach the frames in this room (index): a readout
    /// that never saw its points.
    #[arg(long)]
    pretrain_skip_room: Option<i32>,
    /// Replay a live learning run: learn up to each recorded prediction's update count and
    /// require the same prediction.
    #[arg(long)]
    follow: bool,
    /// Raw frames per point of the accuracy curve.
    #[arg(long, default_value_t = 4000)]
    window: usize,
    /// Also write the result as JSON here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Write the learned readout here at the end, as a model file (`trainer eval` scores it).
    #[arg(long)]
    snapshot: Option<PathBuf>,
    /// A held-out recording, never learned from: each point of the curve also scores the
    /// readout as learned by then on it.
    #[arg(long)]
    held_out: Option<PathBuf>,
    /// Draw the curves (PNG) here.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// The plot's title.
    #[arg(long, default_value = "online learning")]
    title: String,
    /// A model trained offline (`trainer train`) on the same data: its accuracy on the
    /// held-out recording is printed and drawn as a line beside the curves.
    #[arg(long, requires = "held_out")]
    reference: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
struct TrainArgs {
    /// Recordings (.mcap) with /echoloc/sensors and /echoloc/truth.
    #[arg(required = true)]
    recordings: Vec<PathBuf>,
    /// TOML config with the keys of the settings flags below (kebab-case, from `task` on; not
    /// `out-dir`); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where the model and the report go.
    #[arg(long, default_value = "models")]
    out_dir: PathBuf,
    #[command(flatten)]
    settings: RawConfig,
}

fn main() -> ExitCode {
    echoloc_cli::main("trainer", run)
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    echoloc_reservoir::cpu::check_env().map_err(anyhow::Error::msg)?;
    match args.command {
        Command::Train(a) => train(*a),
        Command::Eval {
            model,
            recording,
            report,
        } => {
            let out = echoloc_trainer::eval(&model, &recording)?;
            println!(
                "{}: {:.1} % of {} raw frames right",
                recording.display(),
                100.0 * out.performance,
                out.frames
            );
            for (name, p) in &out.classes {
                if let Some(p) = p {
                    println!("  {name}: {:.1} %", 100.0 * p);
                }
            }
            if let Some(path) = report {
                std::fs::write(&path, serde_json::to_string_pretty(&out)?)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            }
            Ok(())
        }
        Command::Learn(a) => learn(*a),
    }
}

fn learn(a: LearnArgs) -> anyhow::Result<()> {
    use echoloc_trainer::online::{self, Teaching};
    let teaching = match a.teacher.as_str() {
        "truth" => Teaching::Truth,
        "labels" => Teaching::Labels,
        other => anyhow::bail!("--teacher '{other}': expected 'truth' or 'labels'"),
    };
    if a.window == 0 {
        anyhow::bail!("--window 0: expected at least 1 raw frame");
    }
    let settings = online::LearnSettings {
        start: a.start,
        rls: echoloc_reservoir::rls::RlsSettings {
            forgetting: a.forgetting,
            ..Default::default()
        },
        delta: a.delta,
        teaching,
        pretrain: a.pretrain,
        pretrain_skip_room: a.pretrain_skip_room,
        follow: a.follow,
        window: a.window,
        snapshot: a.snapshot.clone(),
        held_out: a.held_out.clone(),
    };
    let recordings: Vec<Vec<PathBuf>> = a.recordings.iter().map(|r| vec![r.clone()]).collect();
    let out = online::learn(&a.model, &recordings, &settings)?;
    let c = out.counts;
    println!(
        "learned online: {:.1} % of {} raw frames right, each predicted before it was learned; {} blocks learned ({} late, {} partly labelled), {} classes, delta {}",
        100.0 * out.performance,
        out.frames,
        c.taught,
        c.late,
        c.partial,
        out.classes,
        out.delta
    );
    println!(
        "time per block: predict p50 {:.1} us (max {:.1}); learn p50 {:.1} us (max {:.1})",
        out.predict_us.0, out.predict_us.1, out.update_us.0, out.update_us.1
    );
    let pct = |v: Option<f64>, what: &str| {
        v.map_or(String::new(), |r| format!("  {what} {:5.1} %", 100.0 * r))
    };
    if let Some(p) = &out.held_out_at_start {
        println!(
            "  {:>8} frames  {:>6} updates     –   {}{}",
            0,
            p.updates,
            pct(p.held_out_accuracy, "held out"),
            pct(p.held_out_skipped_room_accuracy, "held out, skipped room")
        );
    }
    for p in &out.curve {
        println!(
            "  {:>8} frames  {:>6} updates  {:5.1} %{}{}{}",
            p.frames,
            p.updates,
            100.0 * p.accuracy,
            pct(p.skipped_room_accuracy, "skipped room"),
            pct(p.held_out_accuracy, "held out"),
            pct(p.held_out_skipped_room_accuracy, "held out, skipped room"),
        );
    }
    if let Some(path) = &a.report {
        std::fs::write(path, serde_json::to_string_pretty(&out)?)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    }
    if let Some(path) = &a.snapshot {
        println!("wrote {}", path.display());
    }
    let reference = match (&a.reference, &a.held_out) {
        (Some(m), Some(h)) => {
            let v = echoloc_trainer::eval(m, h)?.performance;
            println!(
                "the offline model {} on the held-out recording: {:.1} %",
                m.display(),
                100.0 * v
            );
            Some(v)
        }
        _ => None,
    };
    if let Some(path) = &a.plot {
        let pts = |f: &dyn Fn(&online::CurvePoint) -> Option<f64>| -> Vec<(f64, f64)> {
            out.held_out_at_start
                .iter()
                .chain(&out.curve)
                .filter_map(|p| f(p).map(|v| (p.frames as f64, 100.0 * v)))
                .collect()
        };
        let mut series = vec![(
            "each block predicted before it is learned",
            out.curve
                .iter()
                .map(|p| (p.frames as f64, 100.0 * p.accuracy))
                .collect(),
        )];
        let held = pts(&|p| p.held_out_accuracy);
        if !held.is_empty() {
            series.push(("held-out recording, readout as learned so far", held));
        }
        let room = pts(&|p| p.held_out_skipped_room_accuracy);
        if !room.is_empty() {
            series.push(("held-out recording, in the room not pretrained", room));
        }
        if let Some(v) = reference {
            let end = out.curve.last().map_or(1.0, |p| p.frames as f64);
            series.push((
                "held-out recording, the offline ridge model",
                vec![(0.0, 100.0 * v), (end, 100.0 * v)],
            ));
        }
        echoloc_trainer::plots::learning_curves(path, &a.title, &series)?;
        println!("wrote {}", path.display());
    }
    if let Some(f) = &out.followed {
        println!(
            "followed the live run: {} of {} predictions equal ({} blocks not predicted live)",
            f.equal, f.compared, f.unpredicted
        );
        if f.equal != f.compared {
            anyhow::bail!(
                "the replay differs from the live run: {}. The replay teaches what the recording \
                 holds; a live learner that lost teaching messages (its report counts them as \
                 teaching gaps, and its blocks never learned) learned other blocks from there on",
                f.first_difference.as_deref().unwrap_or("?")
            );
        }
        if let Some(k) = f.restart_at {
            anyhow::bail!(
                "the live learner restarted at block {k} (its count of updates went back: it went \
                 on from a snapshot); the {} predictions before it are equal, the {} from it on \
                 are not followed (a replay cannot know which blocks a restarted learner missed)",
                f.compared,
                f.not_followed
            );
        }
    }
    Ok(())
}

fn train(a: TrainArgs) -> anyhow::Result<()> {
    let mut raw = RawConfig::layered(a.config.as_deref(), &a.settings)?;
    // Unasked, the defaults are the paper's for the robot of the first recording.
    if raw.robot.is_none() {
        if let Some(first) = a.recordings.first() {
            if let Ok(robot) =
                echoloc_schemas::recording::Recording::open(first).and_then(|r| r.robot())
            {
                raw.robot = Some(echoloc_trainer::default_robot_column(&robot).into());
            }
        }
    }
    let settings = Settings::from_raw(raw)?;
    // Reservoirs run in parallel, one per core; the linear algebra inside each stays sequential.
    faer::set_global_parallelism(faer::Par::Seq);
    let bar = indicatif::ProgressBar::new(settings.reservoirs as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} trainer [{elapsed_precise}] {wide_bar} {pos}/{len} reservoirs (eta {eta})",
        )
        .expect("valid template"),
    );
    let tick = || bar.inc(1);
    let out = echoloc_trainer::train(&settings, &a.recordings, &a.out_dir, &tick)?;
    bar.finish_and_clear();
    let r = &out.report;
    println!(
        "{}: train {:.1} ± {:.1} %, test {:.1} ± {:.1} % over {} reservoirs ({} folds; chance {:.1} %) in {:.1} s",
        settings.task,
        100.0 * r.train.mean,
        100.0 * r.train.std,
        100.0 * r.test.mean,
        100.0 * r.test.std,
        settings.reservoirs,
        settings.folds,
        100.0 * r.majority_baseline,
        r.protocol_seconds
    );
    println!("wrote {}", out.model.display());
    println!("wrote {}", out.report_md.display());
    println!("wrote {}", out.report_json.display());
    for p in &out.plots {
        println!("wrote {}", p.display());
    }
    Ok(())
}
