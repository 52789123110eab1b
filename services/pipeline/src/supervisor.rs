//! The supervisor and the commands that talk to it through `<run_dir>/state.json`.

use crate::config::{Config, Restart};
use crate::PipelineError;
use echoloc_schemas::bus;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

/// What one service is doing.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ServiceState {
    /// Its name.
    pub name: String,
    /// Its process, while it runs.
    pub pid: Option<u32>,
    /// starting, running, restarting, finished, failed or stopped.
    pub status: String,
    /// When the current process started, Unix seconds.
    pub started_unix: f64,
    /// Restarts so far.
    pub restarts: u32,
    /// How the last process ended, if one did.
    pub last_exit: Option<String>,
}

/// The supervisor's state file.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct State {
    /// The supervisor's pid.
    pub supervisor_pid: u32,
    /// The config it runs.
    pub config: PathBuf,
    /// The iceoryx2 prefix.
    pub prefix: String,
    /// All services started (once).
    pub ready: bool,
    /// Stopping.
    pub stopping: bool,
    /// Per service, in start order.
    pub services: Vec<ServiceState>,
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PipelineError + '_ {
    move |source| PipelineError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Where the state file of a config is.
pub fn state_path(c: &Config) -> PathBuf {
    c.run_dir().join("state.json")
}

/// Reads the state file, if there is one.
pub fn read_state(c: &Config) -> Result<Option<State>, PipelineError> {
    let p = state_path(c);
    match std::fs::read_to_string(&p) {
        Ok(t) => serde_json::from_str(&t)
            .map(Some)
            .map_err(|e| PipelineError::Run(format!("{}: {e}", p.display()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&p)(e)),
    }
}

fn write_state(c: &Config, s: &State) -> Result<(), PipelineError> {
    let p = state_path(c);
    let tmp = p.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(s).expect("state serialises");
    std::fs::write(&tmp, text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &p).map_err(io(&p))
}

/// Whether a process is alive (and not a zombie).
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat
            .rsplit(')')
            .next()
            .and_then(|rest| rest.split_whitespace().next())
            .is_some_and(|state| state != "Z" && state != "X"),
        Err(_) => false,
    }
}

fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: kill(2) with a pid we started; a stale pid at worst gets ESRCH.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

fn exit_text(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown".into(),
    }
}

struct Running {
    child: Option<Child>,
    started: Instant,
    backoff: Duration,
    restart_at: Option<Instant>,
}

fn spawn(c: &Config, i: usize, bin_dir: &Path, time: u64) -> Result<Child, PipelineError> {
    let s = &c.services[i];
    let (bin, args) = c.command(s, bin_dir, time);
    let logs = c.run_dir().join("logs");
    std::fs::create_dir_all(&logs).map_err(io(&logs))?;
    let log_path = logs.join(format!("{}.log", s.name));
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(io(&log_path))?;
    let err = log.try_clone().map_err(io(&log_path))?;
    Command::new(&bin)
        .args(&args)
        .current_dir(&c.root)
        .env("ECHOLOC_IOX_PREFIX", &c.prefix)
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .spawn()
        .map_err(|e| {
            PipelineError::Run(format!("cannot start {} ({}): {e}", s.name, bin.display()))
        })
}

/// Runs the pipeline until SIGINT/SIGTERM: the supervisor process that `up` detaches.
pub fn supervise(c: &Config, bin_dir: &Path) -> Result<(), PipelineError> {
    let cfg = bus::config(Some(&c.prefix)).map_err(|e| PipelineError::Run(e.to_string()))?;
    let node = bus::node(&cfg, "pipeline").map_err(|e| PipelineError::Run(e.to_string()))?;
    let time = unix_now() as u64;
    let mut state = State {
        supervisor_pid: std::process::id(),
        config: c.path.clone(),
        prefix: c.prefix.clone(),
        ready: false,
        stopping: false,
        services: c
            .services
            .iter()
            .map(|s| ServiceState {
                name: s.name.clone(),
                pid: None,
                status: "starting".into(),
                started_unix: 0.0,
                restarts: 0,
                last_exit: None,
            })
            .collect(),
    };
    let mut running: Vec<Running> = Vec::new();
    let mut failure = None;
    for i in 0..c.services.len() {
        match spawn(c, i, bin_dir, time) {
            Ok(child) => {
                state.services[i].pid = Some(child.id());
                state.services[i].status = "running".into();
                state.services[i].started_unix = unix_now();
                tracing::info!(service = c.services[i].name, pid = child.id(), "started");
                running.push(Running {
                    child: Some(child),
                    started: Instant::now(),
                    backoff: Duration::from_millis(500),
                    restart_at: None,
                });
            }
            Err(e) => {
                failure = Some(e);
                break;
            }
        }
        write_state(c, &state)?;
        // Give it a moment to open its services before the next one looks for them.
        std::thread::sleep(Duration::from_millis(150));
    }
    if failure.is_none() {
        state.ready = true;
        write_state(c, &state)?;
        tracing::info!("all {} services started", c.services.len());
        while node.wait(Duration::from_millis(100)).is_ok() {
            let mut changed = false;
            for (i, r) in running.iter_mut().enumerate() {
                let s = &c.services[i];
                let st = &mut state.services[i];
                if let Some(child) = &mut r.child {
                    if let Ok(Some(status)) = child.try_wait() {
                        let how = exit_text(status);
                        let again = match s.restart {
                            Restart::Always => true,
                            Restart::OnFailure => !status.success(),
                            Restart::Never => false,
                        };
                        r.child = None;
                        st.pid = None;
                        st.last_exit = Some(how.clone());
                        // Its shared memory (ports, nodes) stays behind after a crash.
                        let cleaned = node.try_cleanup_dead_nodes();
                        if r.started.elapsed() > Duration::from_secs(30) {
                            r.backoff = Duration::from_millis(500);
                        }
                        if again {
                            st.status = "restarting".into();
                            r.restart_at = Some(Instant::now() + r.backoff);
                            tracing::warn!(
                                service = s.name,
                                exit = how,
                                dead_nodes_cleaned = cleaned.cleanups,
                                "exited; restarting in {:?}",
                                r.backoff
                            );
                            r.backoff = (r.backoff * 2).min(Duration::from_secs(10));
                        } else {
                            st.status = if status.success() {
                                "finished"
                            } else {
                                "failed"
                            }
                            .into();
                            tracing::info!(service = s.name, exit = how, "exited; not restarted");
                        }
                        changed = true;
                    }
                }
                if r.restart_at.is_some_and(|t| Instant::now() >= t) {
                    r.restart_at = None;
                    match spawn(c, i, bin_dir, time) {
                        Ok(child) => {
                            st.pid = Some(child.id());
                            st.status = "running".into();
                            st.started_unix = unix_now();
                            st.restarts += 1;
                            tracing::info!(service = s.name, pid = child.id(), "restarted");
                            r.child = Some(child);
                            r.started = Instant::now();
                        }
                        Err(e) => {
                            tracing::error!(service = s.name, "cannot restart: {e}");
                            r.restart_at = Some(Instant::now() + r.backoff);
                        }
                    }
                    changed = true;
                }
            }
            if changed {
                write_state(c, &state)?;
            }
        }
    }
    // Stop in reverse order: upstream first, so each drains into the next; the recorder last.
    state.stopping = true;
    write_state(c, &state)?;
    for i in (0..running.len()).rev() {
        let r = &mut running[i];
        let st = &mut state.services[i];
        if let Some(mut child) = r.child.take() {
            signal(child.id(), libc::SIGTERM);
            let deadline = Instant::now() + Duration::from_secs(10);
            let status = loop {
                if let Ok(Some(s)) = child.try_wait() {
                    break Some(s);
                }
                if Instant::now() >= deadline {
                    tracing::warn!(
                        service = c.services[i].name,
                        "no exit 10 s after SIGTERM: SIGKILL"
                    );
                    let _ = child.kill();
                    break child.wait().ok();
                }
                std::thread::sleep(Duration::from_millis(20));
            };
            st.last_exit = status.map(exit_text);
            tracing::info!(service = c.services[i].name, exit = st.last_exit, "stopped");
        }
        st.pid = None;
        st.status = "stopped".into();
        write_state(c, &state)?;
    }
    node.try_cleanup_dead_nodes();
    drop(node);
    remove_prefix_leftovers(&c.prefix);
    let _ = std::fs::remove_file(state_path(c));
    match failure {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// iceoryx2 keeps a small per-prefix management segment in /dev/shm after the last node of the
/// prefix is gone; the pipeline's prefix is its own, so it removes it once everything stopped.
fn remove_prefix_leftovers(prefix: &str) {
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Names of the services under the config's prefix that exist now.
pub fn services_on_prefix(prefix: &str) -> Result<Vec<String>, PipelineError> {
    use iceoryx2::prelude::*;
    let cfg = bus::config(Some(prefix)).map_err(|e| PipelineError::Run(e.to_string()))?;
    let mut names = Vec::new();
    ipc::Service::list(&cfg, |s| {
        names.push(s.static_details.name().to_string());
        CallbackProgression::Continue
    })
    .map_err(|e| PipelineError::Run(format!("listing iceoryx2 services: {e:?}")))?;
    names.sort();
    names.dedup();
    Ok(names)
}

/// The running supervisor of a config, if any (a stale state file is removed).
pub fn running_supervisor(c: &Config) -> Result<Option<State>, PipelineError> {
    match read_state(c)? {
        Some(s) if alive(s.supervisor_pid) => Ok(Some(s)),
        Some(_) => {
            let _ = std::fs::remove_file(state_path(c));
            Ok(None)
        }
        None => Ok(None),
    }
}

/// Starts the detached supervisor and waits (at most `timeout`) until every service started.
pub fn start(
    c: &Config,
    exe: &Path,
    bin_dir: &Path,
    timeout: Duration,
) -> Result<State, PipelineError> {
    use std::os::unix::process::CommandExt;
    let run_dir = c.run_dir();
    std::fs::create_dir_all(&run_dir).map_err(io(&run_dir))?;
    let log_path = run_dir.join("supervisor.log");
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(io(&log_path))?;
    let err = log.try_clone().map_err(io(&log_path))?;
    let mut cmd = Command::new(exe);
    cmd.arg("supervise")
        .arg(&c.path)
        .arg("--root")
        .arg(&c.root)
        .arg("--bin-dir")
        .arg(bin_dir)
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err);
    // SAFETY: setsid is async-signal-safe; it detaches the supervisor from our terminal's
    // session so that it outlives this command and a Ctrl-C here.
    unsafe {
        cmd.pre_exec(|| {
            libc::setsid();
            Ok(())
        });
    }
    let mut child = cmd
        .spawn()
        .map_err(|e| PipelineError::Run(format!("cannot start the supervisor: {e}")))?;
    let deadline = Instant::now() + timeout;
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return Err(PipelineError::Run(format!(
                "the supervisor exited ({}) before the services ran; see {}",
                exit_text(status),
                log_path.display()
            )));
        }
        if let Some(s) = read_state(c)? {
            if s.ready && s.supervisor_pid == child.id() {
                return Ok(s);
            }
        }
        if Instant::now() >= deadline {
            signal(child.id(), libc::SIGTERM);
            return Err(PipelineError::Run(format!(
                "the services did not all start within {timeout:?}; stopped them (see {})",
                log_path.display()
            )));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Asks the supervisor to stop and waits (at most `timeout`) until it has.
pub fn stop(c: &Config, timeout: Duration) -> Result<bool, PipelineError> {
    let Some(s) = running_supervisor(c)? else {
        return Ok(false);
    };
    signal(s.supervisor_pid, libc::SIGTERM);
    let deadline = Instant::now() + timeout;
    while alive(s.supervisor_pid) {
        if Instant::now() >= deadline {
            return Err(PipelineError::Run(format!(
                "the supervisor (pid {}) did not stop within {timeout:?}; see {}",
                s.supervisor_pid,
                c.run_dir().join("supervisor.log").display()
            )));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(true)
}

/// CPU use of a process over its life so far, in % of one core.
pub fn cpu_percent(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    // Fields after the command: state is 3 → index 0; utime 14 → 11, stime 15 → 12, starttime 22 → 19.
    let ticks = |k: usize| rest.get(k)?.parse::<f64>().ok();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let uptime: f64 = std::fs::read_to_string("/proc/uptime")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    let age = uptime - ticks(19)? / hz;
    let used = ticks(11)? + ticks(12)?;
    (age > 0.0).then(|| used / hz / age * 100.0)
}
