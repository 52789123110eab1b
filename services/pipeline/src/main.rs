//! `pipeline` (run as `deploy/pipeline`): up, down, status, logs, retrain, monitor.

use anyhow::Context;
use clap::{Parser, Subcommand};
use echoloc_pipeline::config::Config;
use echoloc_pipeline::supervisor;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::Duration;

/// Runs an echoloc pipeline described by a config (default deploy/sim.toml): starts the
/// services in order and watches them (restarting one that dies), shows their status and logs,
/// retrains the models from the recordings and stops it all cleanly.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Repository root: configs, models and recordings are relative to it.
    #[arg(long, global = true)]
    root: Option<PathBuf>,
    /// Where the service binaries are (default <root>/target/release).
    #[arg(long, global = true)]
    bin_dir: Option<PathBuf>,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Train missing models (bootstrap), start every service, return once all run.
    Up {
        /// The pipeline config.
        config: Option<PathBuf>,
        /// Seconds to wait for all services to start.
        #[arg(long, default_value_t = 120.0)]
        timeout_s: f64,
    },
    /// Stop every service in reverse order (the recorder finishes its file) and the supervisor.
    Down {
        /// The pipeline config.
        config: Option<PathBuf>,
    },
    /// Each service's pid, uptime, restarts, CPU use and state; the topics' rates.
    Status {
        /// The pipeline config.
        config: Option<PathBuf>,
        /// Seconds to sample the topics' rates (0: skip).
        #[arg(long, default_value_t = 1.0)]
        sample_s: f64,
    },
    /// Print a service's log.
    Logs {
        /// The service's name in the config.
        service: String,
        /// The pipeline config.
        config: Option<PathBuf>,
        /// Lines from the end (0: all).
        #[arg(long, short = 'n', default_value_t = 50)]
        lines: usize,
    },
    /// Train new models from the recordings in recordings/ and make the running services load
    /// them.
    Retrain {
        /// The pipeline config.
        config: Option<PathBuf>,
        /// Random reservoirs the trainer evaluates.
        #[arg(long)]
        reservoirs: Option<u32>,
    },
    /// Show accuracy, rates, gaps and latency of the running pipeline (Ctrl-C to leave).
    Monitor {
        /// The pipeline config.
        config: Option<PathBuf>,
    },
    /// (internal) The supervisor process that `up` starts.
    #[command(hide = true)]
    Supervise {
        /// The pipeline config.
        config: PathBuf,
    },
}

fn main() -> ExitCode {
    echoloc_cli::main("pipeline", run)
}

fn root_of(a: &Args) -> anyhow::Result<PathBuf> {
    match &a.root {
        Some(r) => Ok(r.clone()),
        None => std::env::current_dir().context("current directory"),
    }
}

fn load(root: &Path, config: &Option<PathBuf>) -> anyhow::Result<Config> {
    let path = config
        .clone()
        .unwrap_or_else(|| PathBuf::from("deploy/sim.toml"));
    let path = if path.is_absolute() || path.exists() {
        path
    } else {
        root.join(path)
    };
    Ok(Config::load(&path, root)?)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let root = root_of(&a)?;
    let bin_dir = a
        .bin_dir
        .clone()
        .unwrap_or_else(|| root.join("target/release"));
    match &a.command {
        Cmd::Up { config, timeout_s } => {
            let c = load(&root, config)?;
            up(&c, &bin_dir, Duration::from_secs_f64(*timeout_s))
        }
        Cmd::Down { config } => {
            let c = load(&root, config)?;
            if supervisor::stop(&c, Duration::from_secs(120))? {
                println!("pipeline {}: stopped", c.path.display());
            } else {
                println!("pipeline {}: not running", c.path.display());
            }
            Ok(())
        }
        Cmd::Status { config, sample_s } => {
            let c = load(&root, config)?;
            status(&c, *sample_s)
        }
        Cmd::Logs {
            service,
            config,
            lines,
        } => {
            let c = load(&root, config)?;
            c.service(service)?;
            let p = c.run_dir().join("logs").join(format!("{service}.log"));
            let text = std::fs::read_to_string(&p)
                .with_context(|| format!("{}: no log (has the pipeline run?)", p.display()))?;
            let all: Vec<&str> = text.lines().collect();
            let from = if *lines == 0 {
                0
            } else {
                all.len().saturating_sub(*lines)
            };
            for l in &all[from..] {
                println!("{l}");
            }
            Ok(())
        }
        Cmd::Retrain { config, reservoirs } => {
            let c = load(&root, config)?;
            retrain(&c, &bin_dir, *reservoirs)
        }
        Cmd::Monitor { config } => {
            let c = load(&root, config)?;
            let status = Command::new(bin_dir.join("monitor"))
                .env("ECHOLOC_IOX_PREFIX", &c.prefix)
                .status()
                .context("starting the monitor")?;
            anyhow::ensure!(status.success(), "the monitor failed ({status})");
            Ok(())
        }
        Cmd::Supervise { config } => {
            let c = load(&root, &Some(config.clone()))?;
            Ok(supervisor::supervise(&c, &bin_dir)?)
        }
    }
}

/// Every check that can fail before anything starts.
fn preflight(c: &Config, bin_dir: &Path) -> anyhow::Result<()> {
    if let Some(s) = supervisor::running_supervisor(c)? {
        anyhow::bail!(
            "{} is already running (supervisor pid {}); `deploy/pipeline down` first",
            c.path.display(),
            s.supervisor_pid
        );
    }
    let taken = supervisor::services_on_prefix(&c.prefix)?;
    anyhow::ensure!(
        taken.is_empty(),
        "iceoryx2 prefix '{}' is in use by another run (services: {}); stop it or change `prefix`",
        c.prefix,
        taken.join(", ")
    );
    for s in &c.services {
        let bin = bin_dir.join(&s.bin);
        anyhow::ensure!(
            bin.is_file(),
            "service '{}': {} does not exist (cargo build --release --bins)",
            s.name,
            bin.display()
        );
    }
    Ok(())
}

fn check_models(c: &Config) -> anyhow::Result<()> {
    for s in c.services.iter().filter(|s| s.model.is_some()) {
        let path = c.resolve(s.model.as_ref().expect("filtered"));
        let d_t = s
            .args
            .windows(2)
            .find(|w| w[0] == "--d-t")
            .map(|w| w[1].parse::<u32>())
            .transpose()
            .with_context(|| format!("service '{}': --d-t is not a number", s.name))?;
        let m = echoloc_reservoir::service::load_model(&path, d_t)
            .with_context(|| format!("service '{}'", s.name))?;
        let task = s.task.as_deref().unwrap_or_default();
        anyhow::ensure!(
            m.task.name() == task,
            "service '{}': {} is a {} model, the service is for {task}",
            s.name,
            path.display(),
            m.task
        );
    }
    Ok(())
}

fn run_step(what: &str, cmd: &mut Command) -> anyhow::Result<()> {
    println!("pipeline: {what}");
    let status = cmd
        .status()
        .with_context(|| format!("{what}: cannot start {cmd:?}"))?;
    anyhow::ensure!(status.success(), "{what} failed ({status})");
    Ok(())
}

/// Trains `task` on `recordings` and puts the model at `model` (atomically: running services
/// see only a complete file).
fn train(
    c: &Config,
    bin_dir: &Path,
    task: &str,
    recordings: &[PathBuf],
    model: &Path,
    reservoirs: u32,
) -> anyhow::Result<()> {
    let out = c.run_dir().join(format!("train-{task}"));
    std::fs::create_dir_all(&out).with_context(|| out.display().to_string())?;
    let mut cmd = Command::new(bin_dir.join("trainer"));
    cmd.arg("train")
        .arg("--task")
        .arg(task)
        .args(recordings)
        .arg("--out-dir")
        .arg(&out)
        .arg("--reservoirs")
        .arg(reservoirs.to_string())
        .current_dir(&c.root);
    run_step(
        &format!("training the {task} model ({reservoirs} reservoirs)"),
        &mut cmd,
    )?;
    if let Some(dir) = model.parent() {
        std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    }
    let tmp = model.with_extension("safetensors.new");
    std::fs::copy(out.join(format!("{task}.safetensors")), &tmp)
        .with_context(|| tmp.display().to_string())?;
    std::fs::rename(&tmp, model).with_context(|| model.display().to_string())?;
    println!(
        "pipeline: {} written (report: {})",
        model.display(),
        out.join(format!("{task}-report.md")).display()
    );
    Ok(())
}

fn bootstrap(c: &Config, bin_dir: &Path) -> anyhow::Result<()> {
    let missing: Vec<_> = c
        .services
        .iter()
        .filter(|s| s.model.as_ref().is_some_and(|m| !c.resolve(m).exists()))
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let Some(b) = &c.bootstrap else {
        anyhow::bail!(
            "{}: model {} is missing and the config has no [bootstrap] to train it",
            c.path.display(),
            c.resolve(missing[0].model.as_ref().expect("filtered"))
                .display()
        );
    };
    let rec = c.resolve(&b.recording);
    if !rec.exists() {
        let mut cmd = Command::new(c.root.join("deploy/record"));
        cmd.args([
            "--world",
            &b.world,
            "--frames",
            &b.frames.to_string(),
            "--seed",
            &b.seed.to_string(),
        ])
        .arg("--out")
        .arg(&rec)
        .env("ECHOLOC_BIN_DIR", bin_dir);
        run_step(
            &format!(
                "no model yet: recording a training run ({} frames of world {})",
                b.frames, b.world
            ),
            &mut cmd,
        )?;
    }
    for s in missing {
        let task = s.task.as_deref().expect("checked by the config");
        train(
            c,
            bin_dir,
            task,
            std::slice::from_ref(&rec),
            &c.resolve(s.model.as_ref().expect("filtered")),
            b.reservoirs,
        )?;
    }
    Ok(())
}

fn up(c: &Config, bin_dir: &Path, timeout: Duration) -> anyhow::Result<()> {
    preflight(c, bin_dir)?;
    bootstrap(c, bin_dir)?;
    check_models(c)?;
    let exe = std::env::current_exe().context("locating the pipeline binary")?;
    let state = supervisor::start(c, &exe, bin_dir, timeout)?;
    println!(
        "pipeline {}: {} services running (prefix {}, logs in {})",
        c.path.display(),
        state.services.len(),
        c.prefix,
        c.run_dir().join("logs").display()
    );
    for s in &state.services {
        println!(
            "  {:<22} pid {:>7}  {}",
            s.name,
            s.pid.map_or("-".into(), |p| p.to_string()),
            s.status
        );
    }
    println!("watch it: deploy/pipeline monitor   stop it: deploy/pipeline down");
    Ok(())
}

fn status(c: &Config, sample_s: f64) -> anyhow::Result<()> {
    let Some(state) = supervisor::running_supervisor(c)? else {
        println!("pipeline {}: not running", c.path.display());
        return Ok(());
    };
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0);
    println!(
        "pipeline {}: supervisor pid {}{}",
        c.path.display(),
        state.supervisor_pid,
        if state.stopping { " (stopping)" } else { "" }
    );
    println!(
        "  {:<22} {:>7} {:>10} {:>8} {:>6}  {:<10} last exit",
        "service", "pid", "uptime s", "restarts", "cpu %", "state"
    );
    for s in &state.services {
        let (pid, up, cpu) = match s.pid.filter(|p| supervisor::alive(*p)) {
            Some(p) => (
                p.to_string(),
                format!("{:.0}", now - s.started_unix),
                supervisor::cpu_percent(p).map_or("-".into(), |v| format!("{v:.1}")),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        let health = if s.status == "running" && s.pid.is_some_and(supervisor::alive) {
            "healthy"
        } else {
            s.status.as_str()
        };
        println!(
            "  {:<22} {pid:>7} {up:>10} {:>8} {cpu:>6}  {health:<10} {}",
            s.name,
            s.restarts,
            s.last_exit.as_deref().unwrap_or("-")
        );
    }
    if sample_s > 0.0 {
        let rates = echoloc_pipeline::rates(&c.prefix, Duration::from_secs_f64(sample_s))?;
        println!("  topic rates over {sample_s} s:");
        for (topic, hz) in rates {
            println!("    {topic:<30} {hz:8.1} Hz");
        }
    }
    Ok(())
}

fn retrain(c: &Config, bin_dir: &Path, reservoirs: Option<u32>) -> anyhow::Result<()> {
    let world = c.bootstrap.as_ref().map(|b| b.world.clone());
    let dir = c.root.join("recordings");
    let recordings = echoloc_pipeline::training_recordings(&dir, world.as_deref())?;
    anyhow::ensure!(
        !recordings.is_empty(),
        "{}: no finished recording with ground truth{} to train on",
        dir.display(),
        world
            .as_deref()
            .map(|w| format!(" of world {w}"))
            .unwrap_or_default()
    );
    println!(
        "pipeline: training on {} recording(s): {}",
        recordings.len(),
        recordings
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let k = reservoirs
        .or(c.bootstrap.as_ref().map(|b| b.reservoirs))
        .unwrap_or(3);
    let state = supervisor::running_supervisor(c)?;
    for s in c.services.iter().filter(|s| s.model.is_some()) {
        let task = s.task.as_deref().expect("checked by the config");
        let model = c.resolve(s.model.as_ref().expect("filtered"));
        train(c, bin_dir, task, &recordings, &model, k)?;
        // The service also notices the new file by itself; SIGHUP makes it immediate.
        if let Some(pid) = state
            .as_ref()
            .and_then(|st| st.services.iter().find(|x| x.name == s.name))
            .and_then(|x| x.pid)
        {
            // SAFETY: kill(2) on the service's pid from the supervisor's state.
            unsafe { libc::kill(pid as libc::pid_t, libc::SIGHUP) };
            println!("pipeline: {} told to load it", s.name);
        }
    }
    Ok(())
}
