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
    }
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
