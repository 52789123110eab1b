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
    /// Reproduce the paper (deploy/reproduce runs these steps in order).
    #[command(subcommand)]
    Reproduce(Reproduce),
}

#[derive(Subcommand, Debug)]
enum Reproduce {
    /// Cross-validate every row of Tables 3, 5, 6, the baselines, the ablations and Fig. 5's
    /// sweep; write experiments.json, the figures, the main models and the reference exports.
    Run {
        /// `quick` (3 reservoirs, a small sweep) or `full` (30 reservoirs, the whole sweep).
        #[arg(long, default_value = "full")]
        mode: echoloc_trainer::reproduce::Mode,
        /// Recording of world p1 (events).
        #[arg(long)]
        events: PathBuf,
        /// Recording of world p2 (locations and rooms).
        #[arg(long)]
        localisation: PathBuf,
        /// Optional p1 recording with 32 ms frames (the frame-period rows).
        #[arg(long)]
        events_32ms: Option<PathBuf>,
        /// Optional p2 recording with 32 ms frames.
        #[arg(long)]
        localisation_32ms: Option<PathBuf>,
        /// Optional p2 recording of the same run at twice the length (the "-long" rows).
        #[arg(long)]
        localisation_long: Option<PathBuf>,
        /// Output folder (experiments.json, figures, models/, reference/).
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the results page from a `run` folder, the ReservoirPy reference's JSON and the
    /// kidnapping recording.
    Page {
        /// The `run` folder.
        #[arg(long)]
        dir: PathBuf,
        /// The page to write.
        #[arg(long)]
        out: PathBuf,
        /// Where the figures are published (linked relative to the page; default: --dir).
        #[arg(long)]
        figures_dir: Option<PathBuf>,
        /// deploy/reservoirpy_reference.py's output.
        #[arg(long)]
        reference: Option<PathBuf>,
        /// Recording of the kidnapping run (truth and location predictions).
        #[arg(long)]
        kidnap: Option<PathBuf>,
        /// Raw frames looked at on each side of a kidnapping.
        #[arg(long, default_value_t = 1500)]
        kidnap_window: u64,
        /// The command the page says made it.
        #[arg(long, default_value = "deploy/reproduce")]
        command: String,
        /// Software versions to state, NAME=VERSION (repeatable).
        #[arg(long)]
        software: Vec<String>,
        /// Wall time of the whole run, s.
        #[arg(long)]
        total_seconds: Option<f64>,
        /// Fail unless the main rows are far above chance and memory beats no memory.
        #[arg(long)]
        check: bool,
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
        Command::Reproduce(r) => reproduce(r),
    }
}

fn reproduce(r: Reproduce) -> anyhow::Result<()> {
    use echoloc_trainer::{kidnap, reproduce, results_page};
    match r {
        Reproduce::Run {
            mode,
            events,
            localisation,
            events_32ms,
            localisation_32ms,
            localisation_long,
            out,
        } => {
            let plan = reproduce::Plan::of(mode);
            let data = reproduce::Datasets {
                events,
                localisation,
                events_32ms,
                localisation_32ms,
                localisation_long,
            };
            faer::set_global_parallelism(faer::Par::Seq);
            let total = reproduce::experiments(&plan, &data).len() as u64;
            let bar = indicatif::ProgressBar::new(total);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} reproduce [{elapsed_precise}] {wide_bar} {pos}/{len} experiments: {msg}",
                )
                .expect("valid template"),
            );
            let done = |_: usize, _: usize, id: &str| {
                bar.inc(1);
                bar.set_message(id.to_string());
            };
            let rep = reproduce::run(&plan, &data, &out, &done)?;
            bar.finish_and_clear();
            for e in &rep.experiments {
                println!(
                    "{:<24} train {:>5.1} ± {:.1} %  test {:>5.1} ± {:.1} %  (chance {:.1} %, {:.0} s)",
                    e.id,
                    100.0 * e.train.mean,
                    100.0 * e.train.std,
                    100.0 * e.test.mean,
                    100.0 * e.test.std,
                    100.0 * e.chance,
                    e.seconds
                );
            }
            println!(
                "wrote {} ({} experiments in {:.0} s)",
                out.join("experiments.json").display(),
                rep.experiments.len(),
                rep.seconds
            );
            Ok(())
        }
        Reproduce::Page {
            dir,
            out,
            figures_dir,
            reference,
            kidnap: kidnap_rec,
            kidnap_window,
            command,
            software,
            total_seconds,
            check,
        } => {
            let rep = reproduce::load(&dir)?;
            let reference = reference
                .map(|p| results_page::Reference::load(&p))
                .transpose()?;
            let kid = kidnap_rec
                .map(|p| kidnap::analyse(&p, kidnap_window))
                .transpose()?;
            // The location names of the world the kidnapping run was recorded in.
            let names: Vec<String> = match &kid {
                Some(k) => {
                    let rec = echoloc_schemas::recording::Recording::open(&k.recording)?;
                    let world = echoloc_world::bundle::recorded_world(&rec, None)?.world;
                    world.points.iter().map(|p| p.name.clone()).collect()
                }
                None => Vec::new(),
            };
            if let Some(k) = &kid {
                let panels: Vec<(usize, Option<usize>)> = k
                    .kidnappings
                    .iter()
                    .map(|e| {
                        let at = (e.frame - k.first_seq) as usize;
                        (at, e.recovered_after_frames.map(|f| at + f as usize))
                    })
                    .collect();
                echoloc_trainer::plots::kidnappings(
                    &dir.join("kidnapping.png"),
                    &k.truth,
                    &k.predicted,
                    &panels,
                    300,
                    kidnap_window as usize,
                    names.len(),
                )?;
                std::fs::write(dir.join("kidnap.json"), serde_json::to_string_pretty(k)?)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
            }
            let software: std::collections::BTreeMap<String, String> = software
                .iter()
                .map(|s| {
                    s.split_once('=')
                        .map(|(k, v)| (k.to_string(), v.to_string()))
                        .ok_or_else(|| anyhow::anyhow!("--software {s}: expected NAME=VERSION"))
                })
                .collect::<anyhow::Result<_>>()?;
            let figures = figure_prefix(&out, figures_dir.as_deref().unwrap_or(&dir));
            let page = results_page::markdown(
                &rep,
                &results_page::PageInputs {
                    reference: reference.as_ref(),
                    kidnap: kid.as_ref(),
                    location_names: &names,
                    command: &command,
                    software: &software,
                    total_seconds,
                    figures: &figures,
                },
            );
            if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", parent.display()))?;
            }
            std::fs::write(&out, page).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
            println!("wrote {}", out.display());
            if check {
                results_page::check(&rep).map_err(|e| anyhow::anyhow!("check failed: {e}"))?;
                println!("check: every main row is far above chance, and memory helps");
            }
            Ok(())
        }
    }
}

/// The link prefix from the page `out` to the figures in `dir`: `dir` relative to the page's
/// folder when it lies inside it, else `dir` as given.
fn figure_prefix(out: &std::path::Path, dir: &std::path::Path) -> String {
    let base = out.parent().unwrap_or(std::path::Path::new(""));
    let abs = |p: &std::path::Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let rel = abs(dir)
        .strip_prefix(abs(base))
        .map(|p| p.to_path_buf())
        .unwrap_or_else(|_| abs(dir));
    let s = rel.display().to_string();
    if s.is_empty() {
        String::new()
    } else {
        format!("{s}/")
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
