//! `trainer`: parses flags, loads the config, starts logging, trains or evaluates.

use clap::{Parser, Subcommand};
use echoloc_trainer::{RawConfig, ReadoutKind, Settings};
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
    /// Recordings (.mcap) with /epuck/sensors and /epuck/truth.
    #[arg(required = true)]
    recordings: Vec<PathBuf>,
    /// `events`, `locations` or `rooms`.
    #[arg(long)]
    task: Option<String>,
    /// TOML config with the same keys as these flags (kebab-case); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where the model and the report go.
    #[arg(long, default_value = "models")]
    out_dir: PathBuf,
    /// Raw frames per reservoir step (default: events 15, locations 10, rooms 20).
    #[arg(long)]
    d_t: Option<u32>,
    /// Leak rate per pool, comma-separated, each in (0, 1] (default: events 0.8, else 0.05,0.8,1).
    #[arg(long, value_delimiter = ',')]
    leak_rates: Option<Vec<f64>>,
    /// Reservoir neurons (default 800).
    #[arg(long)]
    neurons: Option<usize>,
    /// W_in scaling s of {-s, 0, +s} (default: events 0.2, else 0.9).
    #[arg(long)]
    input_scaling: Option<f64>,
    /// Fraction of non-zero W_res entries (default 1: dense).
    #[arg(long)]
    connectivity: Option<f64>,
    /// Storage of W_res (default auto: int8 up to 16,384 neurons, f32 beyond).
    #[arg(long, value_enum)]
    precision: Option<echoloc_reservoir::esn::Precision>,
    /// Folds (default: events 8, locations 7, rooms 5).
    #[arg(long)]
    folds: Option<usize>,
    /// Random reservoirs (default 30).
    #[arg(long)]
    reservoirs: Option<usize>,
    /// Ridge λ grid, comma-separated (default 1e-5,…,1e4).
    #[arg(long, value_delimiter = ',')]
    lambdas: Option<Vec<f64>>,
    /// Plain least squares instead of ridge.
    #[arg(long)]
    least_squares: bool,
    /// Target labelling: `fisher` (eq. 5), `plain` (±1), or `validated`: the better of the two on
    /// each validation fold, chosen with λ (default).
    #[arg(long)]
    labels: Option<echoloc_trainer::Labels>,
    /// Seed of the first reservoir (default 1).
    #[arg(long)]
    seed: Option<u64>,
    /// World naming the classes (default: the recording's).
    #[arg(long)]
    world: Option<String>,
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
    let file = match &a.config {
        Some(p) => RawConfig::load(p)?,
        None => RawConfig::default(),
    };
    let flags = RawConfig {
        task: a.task,
        d_t: a.d_t,
        leak_rates: a.leak_rates,
        neurons: a.neurons,
        input_scaling: a.input_scaling,
        connectivity: a.connectivity,
        precision: a.precision,
        folds: a.folds,
        reservoirs: a.reservoirs,
        lambdas: a.lambdas,
        readout: a.least_squares.then_some(ReadoutKind::LeastSquares),
        labels: a.labels,
        seed: a.seed,
        world: a.world,
        ..Default::default()
    };
    let settings = Settings::from_raw(file.overridden_by(flags))?;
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
