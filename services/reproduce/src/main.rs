//! `reproduce`: parses flags, then runs the paper's experiments or writes the results page.

use clap::{Parser, Subcommand};
use echoloc_reproduce::{experiments, kidnap, page, plots};
use std::path::PathBuf;
use std::process::ExitCode;

/// Reproduces the paper's e-puck results with the trainer's protocol (deploy/reproduce runs
/// these steps in order).
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Cross-validate every row of Tables 3, 5, 6, the baselines, the ablations and Fig. 5's
    /// sweep; write experiments.json, the figures, the main models and the reference exports.
    Run {
        /// `quick` (3 reservoirs, a small sweep) or `full` (30 reservoirs, the whole sweep).
        #[arg(long, default_value = "full")]
        mode: echoloc_reproduce::experiments::Mode,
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
        /// Optional recording of the SINAR robot in world e1 (its events row).
        #[arg(long)]
        sinar_e1: Option<PathBuf>,
        /// Optional recording of the SINAR robot in world e2 (its locations rows).
        #[arg(long)]
        sinar_e2: Option<PathBuf>,
        /// Optional recording of the SINAR robot in world e2-moving.
        #[arg(long)]
        sinar_e2_moving: Option<PathBuf>,
        /// Optional recording of the SINAR robot in world e3.
        #[arg(long)]
        sinar_e3: Option<PathBuf>,
        /// A held-out p1 recording (another seed; repeatable): the events rows over runs.
        #[arg(long)]
        events_run: Vec<PathBuf>,
        /// A held-out p2 recording (repeatable): the locations and rooms rows over runs.
        #[arg(long)]
        localisation_run: Vec<PathBuf>,
        /// deploy/develop's choices (docs/results/development.json): each main row is also run
        /// over the held-out recordings with the setting chosen on the development recordings.
        #[arg(long)]
        development: Option<PathBuf>,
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
        /// Recording of the SINAR robot's kidnapping run in e2.
        #[arg(long)]
        sinar_kidnap: Option<PathBuf>,
        /// Raw frames looked at on each side of one of its kidnappings (10 ms frames).
        #[arg(long, default_value_t = 3000)]
        sinar_kidnap_window: u64,
        /// The command the page says made it.
        #[arg(long, default_value = "deploy/reproduce")]
        command: String,
        /// Software versions to state, NAME=VERSION (repeatable).
        #[arg(long)]
        software: Vec<String>,
        /// Wall time of the whole run, s.
        #[arg(long)]
        total_seconds: Option<f64>,
        /// Wall time of one step of the run, NAME=SECONDS (repeatable, in order).
        #[arg(long)]
        step: Vec<String>,
        /// Fail unless the main rows are far above chance and memory beats no memory.
        #[arg(long)]
        check: bool,
    },
}

fn main() -> ExitCode {
    echoloc_cli::main("reproduce", run)
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    echoloc_reservoir::cpu::check_env().map_err(anyhow::Error::msg)?;
    match args.command {
        Command::Run {
            mode,
            events,
            localisation,
            events_32ms,
            localisation_32ms,
            localisation_long,
            sinar_e1,
            sinar_e2,
            sinar_e2_moving,
            sinar_e3,
            events_run,
            localisation_run,
            development,
            out,
        } => {
            let development = match &development {
                Some(p) => {
                    let d = experiments::load_choices(p)?;
                    let chosen: Vec<&str> = d.choices.iter().map(|c| c.row.as_str()).collect();
                    let missing: Vec<String> = experiments::over_runs_rows(&[])
                        .into_iter()
                        .map(|r| r.id)
                        .filter(|id| !chosen.contains(&id.as_str()))
                        .collect();
                    if !missing.is_empty() {
                        eprintln!(
                            "reproduce: note: {} chose nothing for {}: no -beyond row for it",
                            p.display(),
                            missing.join(", ")
                        );
                    }
                    d
                }
                None => experiments::Development::default(),
            };
            let plan = experiments::Plan::of(mode);
            let data = experiments::Datasets {
                events,
                localisation,
                events_32ms,
                localisation_32ms,
                localisation_long,
                sinar: experiments::SinarDatasets {
                    e1: sinar_e1,
                    e2: sinar_e2,
                    e2_moving: sinar_e2_moving,
                    e3: sinar_e3,
                },
                runs: experiments::TestRuns {
                    events: events_run,
                    localisation: localisation_run,
                    choices: development.choices,
                    development_seeds: development.seeds,
                },
            };
            faer::set_global_parallelism(faer::Par::Seq);
            let total = experiments::experiments(&plan, &data).len() as u64;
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
            let rep = experiments::run(&plan, &data, &out, &done)?;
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
        Command::Page {
            dir,
            out,
            figures_dir,
            reference,
            kidnap: kidnap_rec,
            kidnap_window,
            sinar_kidnap,
            sinar_kidnap_window,
            command,
            software,
            total_seconds,
            step,
            check,
        } => {
            let rep = experiments::load(&dir)?;
            let reference = reference.map(|p| page::Reference::load(&p)).transpose()?;
            let (kid, names) = match kidnap_rec {
                Some(p) => {
                    let (k, n) = kidnap_run(&p, kidnap_window, &dir, "kidnap", 300)?;
                    (Some(k), n)
                }
                None => (None, Vec::new()),
            };
            let sinar_kid = sinar_kidnap
                .map(|p| kidnap_run(&p, sinar_kidnap_window, &dir, "sinar-kidnap", 500))
                .transpose()?;
            let software: std::collections::BTreeMap<String, String> = software
                .iter()
                .map(|s| {
                    s.split_once('=')
                        .map(|(k, v)| (k.to_string(), v.to_string()))
                        .ok_or_else(|| anyhow::anyhow!("--software {s}: expected NAME=VERSION"))
                })
                .collect::<anyhow::Result<_>>()?;
            let steps: Vec<(String, f64)> = step
                .iter()
                .map(|s| {
                    s.rsplit_once('=')
                        .and_then(|(k, v)| Some((k.to_string(), v.parse::<f64>().ok()?)))
                        .filter(|(_, v)| v.is_finite() && *v >= 0.0)
                        .ok_or_else(|| {
                            anyhow::anyhow!("--step {s}: expected NAME=SECONDS (seconds >= 0)")
                        })
                })
                .collect::<anyhow::Result<_>>()?;
            let figures = figure_prefix(&out, figures_dir.as_deref().unwrap_or(&dir));
            let page = page::markdown(
                &rep,
                &page::PageInputs {
                    reference: reference.as_ref(),
                    kidnap: kid.as_ref(),
                    location_names: &names,
                    sinar_kidnap: sinar_kid.as_ref().map(|(k, n)| (k, n.as_slice())),
                    command: &command,
                    software: &software,
                    total_seconds,
                    steps: &steps,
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
                page::check(&rep).map_err(|e| anyhow::anyhow!("check failed: {e}"))?;
                println!("check: every main row is far above chance, and memory helps");
            }
            Ok(())
        }
    }
}

/// Analyses a kidnapping run's recording, `window` raw frames on each side of each kidnapping,
/// and writes `<stem>.json` and its figure `<stem>ping.png` into `dir`, each panel starting
/// `before` frames ahead of its kidnapping. Returns the analysis and the names of the recorded
/// world's points.
fn kidnap_run(
    recording: &std::path::Path,
    window: u64,
    dir: &std::path::Path,
    stem: &str,
    before: usize,
) -> anyhow::Result<(kidnap::KidnapReport, Vec<String>)> {
    let k = kidnap::analyse(recording, window)?;
    let rec = echoloc_schemas::recording::Recording::open(&k.recording)?;
    let world = echoloc_world::bundle::recorded_world(&rec, None)?.world;
    let names: Vec<String> = world.points.iter().map(|p| p.name.clone()).collect();
    let panels: Vec<(usize, Option<usize>)> = k
        .kidnappings
        .iter()
        .map(|e| {
            let at = (e.frame - k.first_seq) as usize;
            (at, e.recovered_after_frames.map(|f| at + f as usize))
        })
        .collect();
    plots::kidnappings(
        &dir.join(format!("{stem}ping.png")),
        &k.truth,
        &k.predicted,
        &panels,
        before,
        window as usize,
        names.len(),
    )?;
    std::fs::write(
        dir.join(format!("{stem}.json")),
        serde_json::to_string_pretty(&k)?,
    )
    .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
    Ok((k, names))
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
