//! `pipeline` (run as `deploy/pipeline`): up, down, status, logs, retrain, monitor.

use anyhow::Context;
use clap::{Parser, Subcommand};
use echoloc_pipeline::config::{Bin, Config};
use echoloc_pipeline::lock::{Owner, PrefixLock};
use echoloc_pipeline::supervisor::{self, Start, Stopped};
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
    /// Train missing models (bootstrap), start every service, return once all are healthy
    /// (or stop them and say which failed). Adopts the services of a supervisor that died.
    Up {
        /// The pipeline config.
        config: Option<PathBuf>,
        /// Seconds to wait for all services to start.
        #[arg(long, default_value_t = 120.0)]
        timeout_s: f64,
        /// A fleet's robot: only its runs (default: every robot's).
        #[arg(long)]
        robot: Option<String>,
    },
    /// Stop every service in reverse order (the recorder finishes its file) and the supervisor;
    /// also the services a dead supervisor left.
    Down {
        /// The pipeline config.
        config: Option<PathBuf>,
        /// A fleet's robot: only its runs (default: every robot's).
        #[arg(long)]
        robot: Option<String>,
    },
    /// Each service's pid, uptime, restarts, CPU use and health; the topics' rates. Exits 0
    /// when every service is healthy, 1 when one is not (or the supervisor died), 3 when the
    /// pipeline is not running.
    Status {
        /// The pipeline config.
        config: Option<PathBuf>,
        /// Seconds to sample the topics' rates (0: skip).
        #[arg(long, default_value_t = 1.0)]
        sample_s: f64,
        /// Print it as JSON (the state file's services with every service's progress record,
        /// and the rates).
        #[arg(long)]
        json: bool,
        /// A fleet's robot: only its runs (default: every robot's).
        #[arg(long)]
        robot: Option<String>,
    },
    /// Start a service that failed for good (a crash loop, a restart policy) again, once its
    /// cause is gone (a model file put right, disk space freed), without stopping the run.
    Restart {
        /// The service's name in the config.
        service: String,
        /// The pipeline config.
        config: Option<PathBuf>,
        /// A fleet's robot whose service it is.
        #[arg(long)]
        robot: Option<String>,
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
        /// A fleet's robot whose service it is.
        #[arg(long)]
        robot: Option<String>,
    },
    /// Train new models from the recordings in recordings/ and make the running services load
    /// them.
    Retrain {
        /// The pipeline config.
        config: Option<PathBuf>,
        /// Random reservoirs the trainer evaluates.
        #[arg(long)]
        reservoirs: Option<u32>,
        /// A fleet's robot whose inference to retrain.
        #[arg(long)]
        robot: Option<String>,
    },
    /// Show accuracy, rates, gaps and latency of the running pipeline (Ctrl-C to leave).
    Monitor {
        /// The pipeline config.
        config: Option<PathBuf>,
        /// Stop after this many seconds.
        #[arg(long)]
        duration_s: Option<f64>,
        /// Seconds between updates.
        #[arg(long)]
        interval_s: Option<f64>,
        /// Raw frames in the recent accuracy.
        #[arg(long)]
        window: Option<usize>,
        /// Write the last figures as JSON to this file when stopping.
        #[arg(long)]
        json: Option<PathBuf>,
        /// A fleet's robot to watch.
        #[arg(long)]
        robot: Option<String>,
        /// More arguments for the monitor binary (after `--`).
        #[arg(last = true)]
        rest: Vec<String>,
    },
    /// (internal) The supervisor process that `up` starts.
    #[command(hide = true)]
    Supervise {
        /// The pipeline config.
        config: PathBuf,
        /// The prefix lock `up` took, inherited.
        #[arg(long)]
        lock_fd: i32,
        /// Adopt the services a dead supervisor left running.
        #[arg(long)]
        adopt: bool,
        /// The fleet file `config` is a run template of.
        #[arg(long)]
        fleet: Option<PathBuf>,
        /// The fleet's robot the run is for (none: a run of the whole fleet).
        #[arg(long, requires = "fleet")]
        robot: Option<String>,
    },
}

fn main() -> ExitCode {
    let supervising = std::env::args().nth(1).is_some_and(|a| a == "supervise")
        || std::env::args().any(|a| a == "supervise");
    if !supervising {
        // A reader that goes away (`status | head -1`) ends this command quietly, as it ends
        // every Unix tool, instead of a panic on the broken pipe.
        // SAFETY: SIG_DFL installs no handler of ours, so nothing runs in signal context; the
        // previous disposition (Rust's SIG_IGN) is not needed.
        unsafe {
            let _ = nix::sys::signal::signal(
                nix::sys::signal::Signal::SIGPIPE,
                nix::sys::signal::SigHandler::SigDfl,
            );
        }
    }
    echoloc_cli::tool_main("pipeline", run)
}

fn root_of(a: &Args) -> anyhow::Result<PathBuf> {
    match &a.root {
        Some(r) => Ok(r.clone()),
        None => std::env::current_dir().context("current directory"),
    }
}

fn config_path(root: &Path, config: &Option<PathBuf>) -> PathBuf {
    let path = config
        .clone()
        .unwrap_or_else(|| PathBuf::from("deploy/sim.toml"));
    if path.is_absolute() || path.exists() {
        path
    } else {
        root.join(path)
    }
}

/// Every run of a config: itself, or a fleet's runs (only `robot`'s, if given).
fn load_all(
    root: &Path,
    config: &Option<PathBuf>,
    robot: &Option<String>,
) -> anyhow::Result<Vec<Config>> {
    Ok(Config::load_all(
        &config_path(root, config),
        root,
        robot.as_deref(),
    )?)
}

/// [`load_all`], and for a whole fleet the runs its record knows that the file no longer lists
/// and that still run (a robot removed from the file while it ran).
fn load_all_recorded(
    root: &Path,
    config: &Option<PathBuf>,
    robot: &Option<String>,
) -> anyhow::Result<Vec<Config>> {
    let mut all = load_all(root, config, robot)?;
    if robot.is_none() && all.iter().any(|c| c.member.is_some()) {
        let path = config_path(root, config);
        all.extend(echoloc_pipeline::fleet::removed_runs(root, &path, &all)?);
    }
    Ok(all)
}

/// The one run a command acts on: the config, or the run of a fleet's robot that `pick`
/// chooses among the robot's runs (the first, if it chooses none).
fn load_one(
    root: &Path,
    config: &Option<PathBuf>,
    robot: &Option<String>,
    pick: impl Fn(&Config) -> bool,
) -> anyhow::Result<Config> {
    let mut all = load_all(root, config, robot)?;
    if all.len() > 1 && robot.is_none() {
        // A run of the whole fleet needs no robot.
        if let Some(i) = all
            .iter()
            .position(|c| c.member.as_ref().is_some_and(|m| m.robot.is_none()) && pick(c))
        {
            return Ok(all.swap_remove(i));
        }
        let robots: Vec<String> = all
            .iter()
            .filter_map(|c| c.member.as_ref().and_then(|m| m.robot.clone()))
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        anyhow::bail!(
            "{} is a fleet of {} runs: name a robot with --robot ({})",
            config_path(root, config).display(),
            all.len(),
            robots.join(", ")
        );
    }
    let i = all.iter().position(pick).unwrap_or(0);
    Ok(all.swap_remove(i))
}

/// The name of a run in messages: the config, and the robot of a fleet's run.
fn run_name(c: &Config) -> String {
    match &c.member {
        Some(m) if m.removed => format!(
            "{} ({}, which the fleet file no longer lists)",
            c.path.display(),
            m.robot
                .as_ref()
                .map_or("the whole fleet".into(), |r| format!("robot {r}"))
        ),
        Some(m) => match &m.robot {
            Some(r) => format!("{} (robot {r} of {})", c.path.display(), m.fleet.display()),
            None => format!(
                "{} (the whole fleet {})",
                c.path.display(),
                m.fleet.display()
            ),
        },
        None => c.path.display().to_string(),
    }
}

/// The robots the viz of a running run of the whole fleet shows (the `--robot ID=PREFIX` its
/// supervisor gave it, from its command line); `None` when none runs.
fn viz_shows(c: &Config) -> Option<Vec<(String, String)>> {
    let state = supervisor::read_state(c).ok()??;
    let pid = state
        .services
        .iter()
        .filter(|s| c.service(&s.name).is_ok_and(|x| x.bin == Bin::Viz))
        .find_map(|s| {
            s.pid
                .filter(|p| supervisor::same_process(*p, s.start_ticks))
        })?;
    // A process that has exited (a zombie too) has no command line.
    let cmdline = std::fs::read(format!("/proc/{pid}/cmdline"))
        .ok()
        .filter(|c| !c.is_empty())?;
    let args: Vec<String> = cmdline
        .split(|b| *b == 0)
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect();
    Some(
        args.windows(2)
            .filter(|w| w[0] == "--robot")
            .filter_map(|w| {
                let (id, prefix) = w[1].split_once('=')?;
                Some((id.to_string(), prefix.to_string()))
            })
            .collect(),
    )
}

/// Whether `c` is a run of the whole fleet whose running viz shows other robots than the fleet
/// file lists now (robots were added or removed since it started).
fn viz_is_stale(c: &Config) -> bool {
    match (&c.member, viz_shows(c)) {
        (Some(m), Some(shown)) if m.robot.is_none() => shown != m.robots,
        _ => false,
    }
}

/// The runs of a fleet that `up` starts anew, with why: a run with a service its supervisor
/// gave up on, and with it every running run of its robot (a robot's runs are one stream: an
/// importer refuses the stream of a restarted simulator); a run of the whole fleet whose viz
/// shows other robots than the file lists. In the fleet's order.
fn fleet_restarts(all: &[Config]) -> anyhow::Result<Vec<(usize, String)>> {
    let mut why: Vec<Option<String>> = vec![None; all.len()];
    for (i, c) in all.iter().enumerate() {
        let Some(st) = supervisor::read_state(c)? else {
            continue;
        };
        let failed: Vec<&str> = st
            .services
            .iter()
            .filter(|s| s.status == supervisor::Status::Failed)
            .map(|s| s.name.as_str())
            .collect();
        if !failed.is_empty() && st.supervisor_alive() {
            why[i] = Some(format!("its supervisor gave up on {}", failed.join(", ")));
            let robot = c.member.as_ref().and_then(|m| m.robot.as_ref());
            for (j, other) in all.iter().enumerate() {
                let same = robot.is_some()
                    && other.member.as_ref().and_then(|m| m.robot.as_ref()) == robot;
                let running = supervisor::read_state(other)?
                    .is_some_and(|s| s.supervisor_alive() || !s.live_services().is_empty());
                if j != i && same && running && why[j].is_none() {
                    why[j] = Some(format!("its robot's run {} restarts", other_name(&all[i])));
                }
            }
        } else if viz_is_stale(c) {
            // Its viz was given the robots the file listed when it started.
            why[i] = Some("its viz shows other robots than the fleet file lists now".into());
        }
    }
    Ok(why
        .into_iter()
        .enumerate()
        .filter_map(|(i, w)| w.map(|w| (i, w)))
        .collect())
}

/// A service's health as `status` shows it: the supervisor's word, unless its process has gone
/// since (or nobody supervises it).
fn health_now(s: &supervisor::ServiceState, supervised: bool) -> echoloc_pipeline::health::Health {
    use echoloc_pipeline::health::Health;
    let running = s
        .pid
        .is_some_and(|p| supervisor::same_process(p, s.start_ticks));
    if supervised {
        s.health.clone().as_seen(running)
    } else if running {
        Health::Unhealthy("unsupervised".into())
    } else {
        Health::Failed("not running, not supervised".into())
    }
}

/// A run's template, for naming one run of a robot in another's message.
fn other_name(c: &Config) -> String {
    c.path.file_name().map_or_else(
        || c.path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Ends the process with `code` after flushing what was printed.
fn exit_with(code: i32) -> ! {
    use std::io::Write;
    let _ = std::io::stdout().flush();
    std::process::exit(code)
}

fn run() -> anyhow::Result<()> {
    let a = Args::parse();
    let root = root_of(&a)?;
    let bin_dir = a
        .bin_dir
        .clone()
        .unwrap_or_else(|| root.join("target/release"));
    match &a.command {
        Cmd::Up {
            config,
            timeout_s,
            robot,
        } => {
            let all = load_all(&root, config, robot)?;
            let timeout = Duration::from_secs_f64(*timeout_s);
            // Every run starts before any is waited for: a fleet's runs wait for each other
            // (an importer for its exporter, a lossless exporter for its importer).
            let mut started = Vec::new();
            let mut failed = None;
            let fleet = all.iter().any(|c| c.member.is_some());
            // A fleet's `up` fills in what is not running (a run whose supervisor died is
            // adopted), starts anew the runs that need it, and leaves the others.
            let mut kept = Vec::new();
            if fleet {
                // The fleet's record first: whatever happens next, `status` and `down` find
                // every run this `up` may start.
                let path = config_path(&root, config);
                let others = if robot.is_none() {
                    echoloc_pipeline::fleet::removed_runs(&root, &path, &all)?
                } else {
                    Vec::new()
                };
                for c in others {
                    println!(
                        "pipeline {}: still running; `down {}` stops it",
                        run_name(&c),
                        path.display()
                    );
                }
                echoloc_pipeline::fleet::record_started(&root, &path, &all)?;
            }
            if fleet {
                match fleet_restarts(&all) {
                    Ok(restarts) => {
                        for (i, why) in restarts.iter().rev() {
                            let c = &all[*i];
                            println!("pipeline {}: {why}: restarting it", run_name(c));
                            if let Err(e) = supervisor::stop(c, &bin_dir, Duration::from_secs(120))
                            {
                                failed = Some(
                                    anyhow::Error::from(e)
                                        .context(format!("pipeline {}", run_name(c))),
                                );
                                break;
                            }
                        }
                    }
                    Err(e) => failed = Some(e),
                }
            }
            for c in all.iter().filter(|_| failed.is_none()) {
                if fleet {
                    match supervisor::read_state(c) {
                        Ok(Some(st)) if st.supervisor_alive() => {
                            println!(
                                "pipeline {}: already running (supervisor pid {})",
                                run_name(c),
                                st.supervisor_pid
                            );
                            kept.push(c);
                            continue;
                        }
                        Ok(_) => {}
                        Err(e) => {
                            failed = Some(
                                anyhow::Error::from(e).context(format!("pipeline {}", run_name(c))),
                            );
                            break;
                        }
                    }
                }
                match up_start(c, &bin_dir, timeout) {
                    Ok(s) => started.push((c, s)),
                    Err(e) => {
                        failed = Some(e.context(format!("pipeline {}", run_name(c))));
                        break;
                    }
                }
            }
            let mut up = Vec::new();
            for (c, s) in started {
                if failed.is_some() {
                    up.push(c);
                    continue;
                }
                match up_finish(c, s) {
                    Ok(()) => up.push(c),
                    Err(e) => failed = Some(e.context(format!("pipeline {}", run_name(c)))),
                }
            }
            if let Some(e) = failed {
                // A fleet comes up whole or not at all: the other runs this `up` started stop.
                if fleet {
                    for c in up.iter().rev() {
                        let _ = supervisor::stop(c, &bin_dir, Duration::from_secs(120));
                        println!("pipeline {}: stopped", run_name(c));
                    }
                }
                return Err(e);
            }
            if fleet {
                // The runs it left running are judged as `status` judges them: the fleet is up
                // when every run is healthy (one another command is starting is not yet).
                let mut unhealthy = Vec::new();
                for c in kept {
                    if !matches!(status_json(c, 0.0), Ok((_, 0))) {
                        unhealthy.push(run_name(c));
                    }
                }
                anyhow::ensure!(
                    unhealthy.is_empty(),
                    "fleet {}: these runs were running and are not healthy: {} (`deploy/pipeline status {}` says why)",
                    config_path(&root, config).display(),
                    unhealthy.join("; "),
                    config_path(&root, config).display()
                );
                println!(
                    "fleet {}: {} runs up",
                    config_path(&root, config).display(),
                    all.len()
                );
            }
            Ok(())
        }
        Cmd::Down { config, robot } => {
            // Every run is stopped, whatever one of them leaves behind; the failures come
            // together at the end.
            let mut failed = Vec::new();
            let all = load_all_recorded(&root, config, robot)?;
            for c in all.iter().rev() {
                let bootstrap = echoloc_pipeline::bootstrap::current(c);
                match echoloc_pipeline::bootstrap::stop(c, Duration::from_secs(120)) {
                    Ok(true) => {
                        let step = bootstrap.map(|b| b.step).unwrap_or_default();
                        println!("pipeline {}: stopped its bootstrap ({step})", run_name(c));
                        continue;
                    }
                    Ok(false) => {}
                    Err(e) => {
                        failed.push(format!("pipeline {}: {e}", run_name(c)));
                        continue;
                    }
                }
                match supervisor::stop(c, &bin_dir, Duration::from_secs(120)) {
                    Ok(Stopped::Supervised) => println!("pipeline {}: stopped", run_name(c)),
                    Ok(Stopped::Orphans(n)) => println!(
                        "pipeline {}: stopped {n} services its dead supervisor had left running",
                        run_name(c)
                    ),
                    Ok(Stopped::NotRunning) => {
                        println!("pipeline {}: not running", run_name(c))
                    }
                    Err(e) => failed.push(format!("pipeline {}: {e}", run_name(c))),
                }
            }
            if all.iter().any(|c| c.member.is_some()) {
                echoloc_pipeline::fleet::record_stopped(&root, &config_path(&root, config), &all)?;
            }
            anyhow::ensure!(failed.is_empty(), "{}", failed.join("\n"));
            Ok(())
        }
        Cmd::Status {
            config,
            sample_s,
            json,
            robot,
        } => {
            let all = load_all_recorded(&root, config, robot)?;
            let mut codes = Vec::new();
            if *json {
                let mut outs = Vec::new();
                for c in &all {
                    let (out, code) = status_json(c, *sample_s)?;
                    outs.push(out);
                    codes.push(removed_code(c, code));
                }
                let out = if all.len() == 1 && all[0].member.is_none() {
                    outs.swap_remove(0)
                } else {
                    serde_json::json!({
                        "fleet": config_path(&root, config),
                        "runs": outs,
                        "exit": fleet_code(&codes),
                    })
                };
                println!("{}", serde_json::to_string_pretty(&out)?);
            } else {
                for c in &all {
                    codes.push(removed_code(c, status(c, *sample_s)?));
                }
            }
            let code = fleet_code(&codes);
            if code != 0 {
                exit_with(code);
            }
            Ok(())
        }
        Cmd::Logs {
            service,
            config,
            lines,
            robot,
        } => {
            let all = load_all(&root, config, robot)?;
            if all.len() > 1 && !all.iter().any(|c| c.service(service).is_ok()) {
                let names: Vec<&str> = all
                    .iter()
                    .flat_map(|c| c.services.iter().map(|s| s.name.as_str()))
                    .collect::<std::collections::BTreeSet<_>>()
                    .into_iter()
                    .collect();
                anyhow::bail!(
                    "no service '{service}' in {} (services: {})",
                    config_path(&root, config).display(),
                    names.join(", ")
                );
            }
            let c = load_one(&root, config, robot, |c| c.service(service).is_ok())?;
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
        Cmd::Restart {
            service,
            config,
            robot,
        } => {
            let c = load_one(&root, config, robot, |c| c.service(service).is_ok())?;
            c.service(service)?;
            let pid = supervisor::restart(&c, service, Duration::from_secs(30))?;
            println!(
                "pipeline {}: {service} started again (pid {pid}); `status{}` says how it does",
                run_name(&c),
                c.cli_name()
            );
            Ok(())
        }
        Cmd::Retrain {
            config,
            reservoirs,
            robot,
        } => {
            let c = load_one(&root, config, robot, Config::has_inference)?;
            retrain(&c, &bin_dir, *reservoirs)
        }
        Cmd::Monitor {
            config,
            duration_s,
            interval_s,
            window,
            json,
            robot,
            rest,
        } => {
            // A robot's inference run: where its predictions are.
            let c = load_one(&root, config, robot, Config::has_inference)?;
            let flags = MonitorFlags {
                duration_s: *duration_s,
                interval_s: *interval_s,
                window: *window,
                json: json.clone(),
                rest: rest.clone(),
            };
            monitor(&c, &bin_dir, &flags)
        }
        Cmd::Supervise {
            config,
            lock_fd,
            adopt,
            fleet,
            robot,
        } => {
            let c = match fleet {
                // The template's run for the robot (or for the whole fleet).
                Some(f) => Config::load_all(f, &root, robot.as_deref())?
                    .into_iter()
                    .find(|c| {
                        c.path == *config
                            && c.member.as_ref().and_then(|m| m.robot.as_ref()) == robot.as_ref()
                    })
                    .with_context(|| {
                        format!("{}: not a run of fleet {}", config.display(), f.display())
                    })?,
                None => Config::load(config, &root)?,
            };
            // SAFETY: `up` passes the descriptor of the lock it took and nothing else owns it
            // in this process.
            let lock = unsafe { PrefixLock::from_inherited(*lock_fd, &c.prefix())? };
            let start = if *adopt {
                let old = supervisor::read_state(&c)?.context("nothing to adopt: no state file")?;
                Start::Adopt(old)
            } else {
                Start::Fresh
            };
            Ok(supervisor::supervise(&c, &bin_dir, lock, start)?)
        }
    }
}

/// A fleet's exit code from its runs': 0 when all are healthy, 3 when none runs, else 1.
/// A run the fleet file no longer lists and that runs is not the fleet as its file says,
/// however healthy it is: 1 at best.
fn removed_code(c: &Config, code: i32) -> i32 {
    if c.member.as_ref().is_some_and(|m| m.removed) && code == 0 {
        1
    } else {
        code
    }
}

fn fleet_code(codes: &[i32]) -> i32 {
    if codes.iter().all(|&c| c == 0) {
        0
    } else if codes.iter().all(|&c| c == 3) {
        3
    } else {
        1
    }
}

/// Every check that can fail before anything starts: the binaries exist, and a Zenoh bridge's
/// authentication (`--auth`) is there (it is made on one machine and copied to the other, so
/// a fresh clone has none).
fn preflight(c: &Config, bin_dir: &Path) -> anyhow::Result<()> {
    for s in &c.services {
        let bin = bin_dir.join(s.bin.file_name());
        anyhow::ensure!(
            bin.is_file(),
            "service '{}': {} does not exist (cargo build --release --bins)",
            s.name,
            bin.display()
        );
        if let Some(auth) = s.arg("--auth") {
            let path = c.resolve(Path::new(auth));
            anyhow::ensure!(
                path.is_file(),
                "service '{}': --auth {}: no such file: `deploy/zenoh-auth {}` makes the \
                 pair of a link (exporter.toml, importer.toml), and the folder goes to the \
                 other machine too",
                s.name,
                path.display(),
                Path::new(auth)
                    .parent()
                    .map_or(".".into(), |d| d.display().to_string())
            );
        }
    }
    Ok(())
}

/// What a source of the config streams, as far as its arguments say.
struct Source {
    /// The service.
    service: String,
    /// Where its robot comes from ("world p2", "recording R", "an e-puck2").
    what: String,
    /// Its robot's whole description, or only its name when a `--config` file may change the
    /// rest (an e-puck's IR range).
    robot: Result<echoloc_schemas::Robot, String>,
}

impl Source {
    /// Why a model for `model` cannot take this source's frames, if it cannot.
    fn mismatch(&self, model: &echoloc_schemas::Robot) -> Option<String> {
        match &self.robot {
            Ok(r) => model
                .difference(r)
                .map(|d| format!("{} ({d})", r.summary())),
            Err(name) => (*name != model.name).then(|| name.clone()),
        }
    }
}

/// The robot each source of the config streams, as far as the config's arguments say
/// (`epuck-sim --world W`: W's robot, with `--sensor-range` or W's range; `replay R`: R's robot;
/// the bridge: the e-puck with its `--sensor-range`). A source it cannot tell (a world only in a
/// `--config` file, a world or recording that does not open) is left to refuse itself, by name,
/// when it starts; the stream's description is compared again when it arrives. This catches
/// the mistake before anything starts.
fn source_robots(c: &Config) -> Vec<Source> {
    use echoloc_pipeline::config::Bin;
    let mut out = Vec::new();
    for s in &c.services {
        let range = s.arg("--sensor-range").map(str::parse::<f64>);
        match s.bin {
            Bin::EpuckSim => {
                // A world given in a --config file is the simulator's to check; unreadable
                // worlds are the simulator's to refuse, by name, when it starts.
                if s.has("--config") && s.arg("--world").is_none() {
                    continue;
                }
                let world = s.arg("--world").unwrap_or(echoloc_world::DEFAULT_WORLD);
                let dir = s
                    .arg("--worlds-dir")
                    .map_or_else(echoloc_world::default_worlds_dir, |d| {
                        c.resolve(Path::new(d))
                    });
                let loaded = echoloc_world::resolve(world, &dir)
                    .and_then(|p| echoloc_world::World::load(c.resolve(&p)));
                let Ok(w) = loaded else { continue };
                let range = match range {
                    // A range the config file may set is not known here: the name is.
                    None if s.has("--config") => Err(w.robot.name().to_string()),
                    None => Ok(w.sensor_range),
                    Some(Ok(r)) => Ok(r),
                    // A range that is not a number is the simulator's to refuse, by name.
                    Some(Err(_)) => continue,
                };
                let robot = match range.map(|r| w.robot.description(r)) {
                    Ok(Ok(d)) => Ok(d),
                    // Likewise a range out of bounds.
                    Ok(Err(_)) => continue,
                    Err(name) => Err(name),
                };
                out.push(Source {
                    service: s.name.clone(),
                    what: format!("world {}", w.name),
                    robot,
                });
            }
            Bin::Replay => {
                let path = s.args.iter().find(|a| a.ends_with(".mcap"));
                let robot = path.and_then(|p| {
                    echoloc_schemas::recording::Recording::open(c.resolve(Path::new(p)))
                        .ok()?
                        .robot()
                        .ok()
                });
                if let (Some(p), Some(r)) = (path, robot) {
                    out.push(Source {
                        service: s.name.clone(),
                        what: format!("recording {p}"),
                        robot: Ok(r),
                    });
                }
            }
            Bin::EpuckBridge => {
                let range = match range {
                    None => echoloc_schemas::robot::EPUCK_DEFAULT_RANGE_M,
                    Some(Ok(r)) => r,
                    Some(Err(_)) => continue,
                };
                let Ok(robot) = echoloc_schemas::Robot::epuck(range) else {
                    continue;
                };
                out.push(Source {
                    service: s.name.clone(),
                    what: "an e-puck2".into(),
                    robot: Ok(robot),
                });
            }
            _ => {}
        }
    }
    out
}

fn check_models(c: &Config) -> anyhow::Result<()> {
    let sources = source_robots(c);
    for (s, r) in c.services.iter().filter_map(|s| Some((s, s.reservoir()?))) {
        let path = c.resolve(r.model);
        let d_t = s
            .arg("--d-t")
            .map(str::parse::<u32>)
            .transpose()
            .with_context(|| format!("service '{}': --d-t is not a number", s.name))?;
        let m = echoloc_reservoir::service::load_model(&path, d_t, None)
            .with_context(|| format!("service '{}'", s.name))?;
        let task = r.task;
        anyhow::ensure!(
            m.task == task,
            "service '{}': {} is a {} model, the service is for {task}",
            s.name,
            path.display(),
            m.task
        );
        if let Some((source, robot)) = sources
            .iter()
            .find_map(|src| Some((src, src.mismatch(&m.robot)?)))
        {
            anyhow::bail!(
                "service '{}': {} is a model for robot {}, but service '{}' streams {} of robot \
                 {robot}: train a model on that robot's recordings, or give this service one",
                s.name,
                path.display(),
                m.robot.summary(),
                source.service,
                source.what,
            );
        }
    }
    Ok(())
}

/// A run `up` has started and not yet seen healthy.
struct Started {
    starting: supervisor::Starting,
    adopted: usize,
    t0: std::time::Instant,
}

/// Everything of `up` but the wait: the prefix's lock, the checks, the bootstrap, the
/// supervisor.
fn up_start(c: &Config, bin_dir: &Path, timeout: Duration) -> anyhow::Result<Started> {
    let t0 = std::time::Instant::now();
    // The lock first: nothing is checked or started by two `up`s at once.
    let owner = Owner {
        run_dir: c.run_dir(),
        config: c.path.clone(),
        pid: std::process::id(),
    };
    let Some(lock) = PrefixLock::try_acquire(&c.prefix(), &owner)? else {
        return Err(supervisor::conflict(c).into());
    };
    let old = supervisor::read_state(c)?;
    let adopt = old.as_ref().filter(|s| !s.live_services().is_empty());
    let iox = c.iox_prefix();
    if adopt.is_none() {
        let live = supervisor::live_after_observers(c)?;
        anyhow::ensure!(
            live.is_empty(),
            "prefix '{}' is used by live processes ({}) that are not this run's{}; stop them, or give this config another `prefix`",
            c.prefix(),
            supervisor::holders(c, &live),
            echoloc_pipeline::lock::owner(&c.prefix())
                .filter(|o| o.pid != std::process::id())
                .map(|o| format!(" (its last owner was the run in {}, pid {})", o.run_dir.display(), o.pid))
                .unwrap_or_default()
        );
        // What a crashed run left (no process alive uses it): a fresh run starts clean.
        supervisor::remove_prefix_files(&iox);
        if old.is_some() {
            let _ = std::fs::remove_file(supervisor::state_path(c));
        }
    }
    preflight(c, bin_dir)?;
    if adopt.is_none() {
        echoloc_pipeline::bootstrap::run(c, bin_dir)?;
    }
    check_models(c)?;
    echoloc_pipeline::graph::Graph::of(c)?;
    let exe = std::env::current_exe().context("locating the pipeline binary")?;
    let adopted = adopt.map_or(0, |s| s.live_services().len());
    let starting = supervisor::spawn_supervisor(c, &exe, bin_dir, timeout, lock, adopt.is_some())?;
    Ok(Started {
        starting,
        adopted,
        t0,
    })
}

/// The rest of `up`: waits until the run is healthy, and says so.
fn up_finish(c: &Config, started: Started) -> anyhow::Result<()> {
    let Started {
        starting,
        adopted,
        t0,
    } = started;
    let state = starting.wait(c)?;
    println!(
        "pipeline {}: {} healthy in {:.1} s{} (prefix {}, logs in {})",
        run_name(c),
        match state.services.len() {
            1 => "1 service".to_string(),
            n => format!("{n} services"),
        },
        t0.elapsed().as_secs_f64(),
        if adopted > 0 {
            format!(", {adopted} adopted from a supervisor that had died")
        } else {
            String::new()
        },
        c.prefix(),
        c.run_dir().join("logs").display()
    );
    for s in &state.services {
        println!(
            "  {:<22} pid {:>7}  {}",
            s.name,
            s.pid.map_or("-".into(), |p| p.to_string()),
            s.health.name()
        );
    }
    let name = c.cli_name();
    let whole_fleet = c.member.as_ref().is_some_and(|m| m.robot.is_none());
    let viz = c.services.iter().find(|s| s.bin == Bin::Viz).map(|s| {
        format!(
            "in Foxglove: ws://{}:{}",
            s.arg("--host").unwrap_or("127.0.0.1"),
            s.arg("--port").unwrap_or("8765")
        )
    });
    let watch = match (whole_fleet, viz) {
        // A monitor watches one robot: a run of the whole fleet is watched in its viz.
        (true, Some(v)) => v,
        (true, None) => "deploy/pipeline monitor{name} --robot ID".replace("{name}", &name),
        (false, _) => format!("deploy/pipeline monitor{name}"),
    };
    println!("watch it: {watch}   stop it: deploy/pipeline down{name}");
    Ok(())
}

/// [`status`] as JSON, same exit codes.
/// The flags `pipeline monitor` passes on to the monitor.
struct MonitorFlags {
    duration_s: Option<f64>,
    interval_s: Option<f64>,
    window: Option<usize>,
    json: Option<PathBuf>,
    rest: Vec<String>,
}

/// Whether anything of run `c` is alive, as `status` tells it: its supervisor or services, a
/// bootstrap (`Some` of it), or processes on its prefix.
fn run_alive(c: &Config) -> anyhow::Result<(bool, Option<echoloc_pipeline::bootstrap::Record>)> {
    if let Some(s) = supervisor::read_state(c)? {
        return Ok((s.supervisor_alive() || !s.live_services().is_empty(), None));
    }
    if let Some(b) = echoloc_pipeline::bootstrap::current(c) {
        return Ok((true, Some(b)));
    }
    Ok((!supervisor::live_nodes(&c.iox_prefix())?.is_empty(), None))
}

/// `pipeline monitor`: the monitor on run `c`'s prefix. A run that is down has nothing to
/// monitor: said, exit 3 (as `status` says it); one being bootstrapped is monitored from when
/// its frames come.
fn monitor(c: &Config, bin_dir: &Path, flags: &MonitorFlags) -> anyhow::Result<()> {
    match run_alive(c)? {
        (false, _) => {
            eprintln!(
                "pipeline: {}: not running, so there is nothing to monitor (`up{}` starts it)",
                run_name(c),
                c.cli_name()
            );
            exit_with(3);
        }
        (true, Some(b)) => eprintln!(
            "pipeline: {}: starting: `up` (pid {}) bootstraps it ({}); the monitor waits for its \
             frames",
            run_name(c),
            b.up_pid,
            b.step
        ),
        (true, None) => {}
    }
    let mut cmd = Command::new(bin_dir.join("monitor"));
    cmd.env("ECHOLOC_IOX_PREFIX", c.iox_prefix());
    if let Some(d) = flags.duration_s {
        cmd.arg("--duration-s").arg(d.to_string());
    }
    if let Some(i) = flags.interval_s {
        cmd.arg("--interval-s").arg(i.to_string());
    }
    if let Some(w) = flags.window {
        cmd.arg("--window").arg(w.to_string());
    }
    if let Some(j) = &flags.json {
        cmd.arg("--json").arg(j);
    }
    if let Some(r) = c.member.as_ref().and_then(|m| m.robot.as_ref()) {
        cmd.arg("--robot-id").arg(r);
    }
    cmd.args(&flags.rest);
    let status = cmd.status().context("starting the monitor")?;
    anyhow::ensure!(status.success(), "the monitor failed ({status})");
    Ok(())
}

fn status_json(c: &Config, sample_s: f64) -> anyhow::Result<(serde_json::Value, i32)> {
    let state = supervisor::read_state(c)?;
    let cfg = echoloc_schemas::bus::config(Some(&c.iox_prefix()))?;
    let records: serde_json::Map<String, serde_json::Value> = c
        .services
        .iter()
        .filter_map(|s| {
            let snap = echoloc_schemas::progress::Reader::open(&cfg, &s.name)
                .ok()
                .flatten()?
                .snapshot()?;
            Some((s.name.clone(), serde_json::to_value(snap).ok()?))
        })
        .collect();
    let rates = if sample_s > 0.0 {
        echoloc_pipeline::rates(c, Duration::from_secs_f64(sample_s))?
    } else {
        vec![]
    };
    let supervised = state.as_ref().is_some_and(|s| s.supervisor_alive());
    let responding = supervisor::responding(c);
    let live = state.as_ref().map_or(0, |s| s.live_services().len());
    let bootstrap = echoloc_pipeline::bootstrap::current(c);
    let code = match &state {
        None if bootstrap.is_some() => 1,
        None if records.is_empty() => 3,
        Some(s) if !supervised && live == 0 => 3,
        Some(s)
            if supervised
                && responding.is_ok()
                && supervisor::state_write_error(c).is_none()
                && s.services.iter().all(|x| health_now(x, supervised).is_ok()) =>
        {
            0
        }
        _ => 1,
    };
    // Each service's health now, as the text shows it (the state file's is the supervisor's
    // last word).
    let health: serde_json::Map<String, serde_json::Value> = state
        .iter()
        .flat_map(|s| &s.services)
        .map(|x| {
            let h = health_now(x, supervised);
            (
                x.name.clone(),
                serde_json::json!({"health": h.name(), "reason": h.reason()}),
            )
        })
        .collect();
    let out = serde_json::json!({
        "config": c.path,
        "robot": c.member.as_ref().and_then(|m| m.robot.as_ref()),
        "prefix": c.prefix(),
        "supervised": supervised,
        "supervisor_not_responding": responding.as_ref().err(),
        // Why the supervisor cannot write the state shown (a full disk), if it cannot.
        "state_write_error": supervisor::state_write_error(c),
        // A run of the whole fleet: the robots its viz shows (null: no viz runs), and those the
        // fleet file lists.
        "viz_shows": c.member.as_ref().filter(|m| m.robot.is_none()).map(|_| viz_shows(c)),
        "fleet_robots": c.member.as_ref().filter(|m| m.robot.is_none()).map(|m| &m.robots),
        // The state file's health is the supervisor's last word: now's only while it is
        // alive and responding.
        "health_as_of": match &state {
            None => None,
            Some(_) if supervised && responding.is_ok() => Some("now"),
            Some(_) => Some("the supervisor's last word (it is dead or not responding)"),
        },
        "health_now": health,
        // `up` is recording or training before the run starts (no state yet).
        "bootstrap": bootstrap,
        "state": state,
        "progress": records,
        "rates": rates,
        "exit": code,
    });
    Ok((out, code))
}

/// Prints the status; returns the exit code (0 all healthy, 1 not, 3 not running).
fn status(c: &Config, sample_s: f64) -> anyhow::Result<i32> {
    let state = supervisor::read_state(c)?;
    let iox = c.iox_prefix();
    let Some(state) = state else {
        if let Some(b) = echoloc_pipeline::bootstrap::current(c) {
            println!(
                "pipeline {}: starting: `up` (pid {}) bootstraps it: {} ({}, for {} s); `down{}` \
                 stops it",
                run_name(c),
                b.up_pid,
                b.step,
                b.child.map_or("starting".into(), |p| format!("pid {p}")),
                echoloc_pipeline::bootstrap::unix_now().saturating_sub(b.since_unix),
                c.cli_name()
            );
            return Ok(1);
        }
        let live = supervisor::live_nodes(&iox)?;
        if !live.is_empty() {
            println!(
                "pipeline {}: no supervisor, but live processes ({}) use its prefix '{}'",
                run_name(c),
                supervisor::holders(c, &live),
                c.prefix()
            );
            return Ok(1);
        }
        println!("pipeline {}: not running", run_name(c));
        return Ok(3);
    };
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0);
    let supervised = state.supervisor_alive();
    let live = state.live_services();
    if !supervised && live.is_empty() {
        println!(
            "pipeline {}: not running (its supervisor, pid {}, ended without stopping it; `up` starts it anew)",
            run_name(c),
            state.supervisor_pid
        );
        return Ok(3);
    }
    if supervised {
        println!(
            "pipeline {}: supervisor pid {}{} (prefix {})",
            run_name(c),
            state.supervisor_pid,
            if state.stopping { ", stopping" } else { "" },
            c.prefix()
        );
    } else {
        println!(
            "pipeline {}: the supervisor (pid {}) is dead; {} of its services still run unsupervised: `deploy/pipeline up{}` adopts them, `down{}` stops them",
            run_name(c),
            state.supervisor_pid,
            live.len(),
            c.cli_name(),
            c.cli_name()
        );
    }
    println!(
        "  {:<22} {:>7} {:>9} {:>8} {:>6}  {:<10} last exit",
        "service", "pid", "uptime s", "restarts", "cpu %", "health"
    );
    let responding = supervisor::responding(c);
    let state_error = supervisor::state_write_error(c).filter(|_| supervised);
    if let Some(e) = &state_error {
        println!(
            "  the supervisor cannot write the run's state ({e}); it supervises on, and keeps \
             the state below in shared memory"
        );
    } else if let (true, Err(why)) = (supervised, &responding) {
        println!("  {why}: the health below is its last word, not now's");
    }
    let mut all_ok = supervised && responding.is_ok() && state_error.is_none();
    for s in &state.services {
        let running = s
            .pid
            .filter(|p| supervisor::same_process(*p, s.start_ticks));
        let (pid, up, cpu) = match running {
            Some(p) => (
                p.to_string(),
                format!("{:.0}", now - s.started_unix),
                supervisor::cpu_percent(p).map_or("-".into(), |v| format!("{v:.1}")),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        let health = health_now(s, supervised);
        all_ok &= health.is_ok();
        println!(
            "  {:<22} {pid:>7} {up:>9} {:>8} {cpu:>6}  {:<10} {}",
            s.name,
            s.restarts,
            health.name(),
            s.last_exit.as_deref().unwrap_or("-")
        );
        if let Some(r) = health.reason() {
            println!("  {:<22} {r}", "");
        }
        for line in echoloc_pipeline::record_lines(c, &s.name) {
            println!("  {:<22} {line}", "");
        }
    }
    print_links(c, now);
    if let Some(m) = c.member.as_ref().filter(|m| m.robot.is_none()) {
        if c.services.iter().any(|s| s.bin == Bin::Viz) {
            let list = |robots: &[(String, String)]| -> String {
                robots
                    .iter()
                    .map(|(id, p)| format!("{id} (prefix {})", p.trim_end_matches('_')))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            match viz_shows(c) {
                Some(shown) if shown == m.robots => {
                    println!("  viz shows every robot: {}", list(&shown))
                }
                Some(shown) => println!(
                    "  viz shows {}; the fleet file lists {}: `up{}` restarts it with them",
                    list(&shown),
                    list(&m.robots),
                    c.cli_name()
                ),
                None => println!("  viz is not running (it is to show {})", list(&m.robots)),
            }
        }
    }
    if sample_s > 0.0 {
        let rates = echoloc_pipeline::rates(c, Duration::from_secs_f64(sample_s))?;
        println!("  topic rates over {sample_s} s (messages sent; last seq):");
        for r in rates {
            println!(
                "    {:<30} {:8.1} Hz  {:>9}  ({})",
                r.topic,
                r.hz,
                r.last_seq.map_or("-".into(), |s| s.to_string()),
                r.service
            );
        }
    }
    Ok(if all_ok { 0 } else { 1 })
}

/// The Zenoh bridges' side of the status: per robot and key, what crossed and the gaps
/// counted where it landed (the importer's), or what was put (the exporter's).
fn print_links(c: &Config, now_s: f64) {
    use echoloc_pipeline::config::Bin;
    use echoloc_schemas::progress::{Direction, Reader};
    let Ok(cfg) = echoloc_schemas::bus::config(Some(&c.iox_prefix())) else {
        return;
    };
    let bridges: Vec<_> = c
        .services
        .iter()
        .filter(|s| matches!(s.bin, Bin::ZenohImport | Bin::ZenohExport))
        .collect();
    if bridges.is_empty() {
        return;
    }
    println!("  across Zenoh (counted since the bridge's stream began):");
    for s in bridges {
        let robot = s.arg("--robot-id").unwrap_or("?");
        let snap = Reader::open(&cfg, &s.name)
            .ok()
            .flatten()
            .and_then(|r| r.snapshot());
        let Some(snap) = snap else {
            println!("    {:<22} robot {robot}: no progress record yet", s.name);
            continue;
        };
        let ago = |p: &echoloc_schemas::progress::PortSnapshot| {
            if p.count == 0 {
                "nothing yet".to_string()
            } else {
                format!(
                    "last {:.1} s ago",
                    (now_s - p.last_unix_ns as f64 * 1e-9).max(0.0)
                )
            }
        };
        for p in &snap.ports {
            match (s.bin, p.direction) {
                // The importer's link ports are the Zenoh keys it takes.
                (Bin::ZenohImport, Direction::Input) => println!(
                    "    {:<22} robot {robot}: {} received on {}, {} gaps ({} missing), {}",
                    s.name,
                    p.count,
                    p.topic,
                    p.gaps,
                    p.missing,
                    ago(p)
                ),
                (Bin::ZenohExport, Direction::Input) => println!(
                    "    {:<22} robot {robot}: {} of {} put on echoloc/{robot}/{}, {} gaps ({} \
                     missing) on the local topic, {}",
                    s.name,
                    p.count,
                    p.topic,
                    p.topic.rsplit('/').next().unwrap_or(""),
                    p.gaps,
                    p.missing,
                    ago(p)
                ),
                _ => {}
            }
        }
    }
}

fn retrain(c: &Config, bin_dir: &Path, reservoirs: Option<u32>) -> anyhow::Result<()> {
    let world = c.bootstrap.as_ref().map(|b| b.world.clone());
    let dir = c.root.join("recordings");
    // The robot the served models are for (the first that loads): recordings of another robot
    // are not training data for them.
    let robot = c
        .services
        .iter()
        .filter_map(|s| s.reservoir())
        .find_map(|r| echoloc_reservoir::model::Model::load(&c.resolve(r.model)).ok())
        .map(|m| m.robot);
    let recordings = echoloc_pipeline::training_recordings(&dir, world.as_deref(), robot.as_ref())?;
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
    let state = supervisor::read_state(c)?.filter(|s| s.supervisor_alive());
    for (s, r) in c.services.iter().filter_map(|s| Some((s, s.reservoir()?))) {
        let model = c.resolve(r.model);
        echoloc_pipeline::bootstrap::train(c, bin_dir, r.task, &recordings, &model, k)?;
        // The service also notices the new file by itself; SIGHUP makes it immediate.
        if let Some(pid) = state
            .as_ref()
            .and_then(|st| st.services.iter().find(|x| x.name == s.name))
            .filter(|x| {
                x.pid
                    .is_some_and(|p| supervisor::same_process(p, x.start_ticks))
            })
            .and_then(|x| x.pid)
        {
            supervisor::signal(pid, nix::sys::signal::Signal::SIGHUP);
            println!("pipeline: {} told to load it", s.name);
        }
    }
    Ok(())
}
