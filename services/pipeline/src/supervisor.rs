//! The supervisor and the commands that talk to it through `<run_dir>/state.json`.
//!
//! The supervisor holds the prefix lock for its whole life (see [`crate::lock`]), starts the
//! services in config order, restarts one that dies (backoff 0.5 s doubling to 10 s, reset after
//! 30 s of uptime; after [`CRASH_LOOP`] failures in a row, each within [`QUICK`] of its start, it
//! gives up and marks it failed with its reason), judges every service's health from its
//! progress record each tick ([`crate::health`]) and keeps the state file current.
//!
//! If the supervisor itself dies, its services go on: the state file names them (pid and
//! process start time, so a recycled pid is never mistaken for one of them). `status` says
//! they run unsupervised and exits non-zero; `up` adopts them (a new supervisor watches them and
//! restarts them when they die); `down` stops them.

use crate::config::{Config, Restart};
use crate::graph::Graph;
use crate::health::{self, Health, Observed};
use crate::lock::{Owner, PrefixLock};
use crate::PipelineError;
use echoloc_schemas::progress::Phase;
use echoloc_schemas::{bus, progress, shm};
use nix::errno::Errno;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

/// A service that exits this soon after its start failed "right after start".
pub const QUICK: Duration = Duration::from_secs(10);
/// Failures right after start, in a row, after which a service is marked failed.
pub const CRASH_LOOP: u32 = 5;
/// How long a service has to stop after SIGTERM before it is killed.
pub const STOP_GRACE: Duration = Duration::from_secs(10);

/// What the supervisor did with a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Status {
    /// Being started.
    Starting,
    /// Its process runs.
    Running,
    /// Exited; starts again after a back-off.
    Restarting,
    /// Exited successfully and is not restarted (a finite run done).
    Finished,
    /// Exited with an error and is not restarted (policy, or a crash loop).
    Failed,
    /// Stopped by `down`.
    Stopped,
}

/// What one service is doing.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ServiceState {
    /// Its name.
    pub name: String,
    /// Its process, while it runs.
    pub pid: Option<u32>,
    /// That process's start time (clock ticks since boot, `/proc/<pid>/stat`), which tells it
    /// from a later process that got the same pid.
    pub start_ticks: Option<u64>,
    /// What the supervisor did with it.
    pub status: Status,
    /// What it is doing, judged from its progress.
    pub health: Health,
    /// When the current process started, Unix seconds.
    pub started_unix: f64,
    /// Restarts so far.
    pub restarts: u32,
    /// How the last process ended, if one did.
    pub last_exit: Option<String>,
    /// Failures in a row that came right after a start.
    pub quick_failures: u32,
}

/// The supervisor's state file.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct State {
    /// The supervisor's pid.
    pub supervisor_pid: u32,
    /// Its process start time.
    pub supervisor_start_ticks: Option<u64>,
    /// The config it runs.
    pub config: PathBuf,
    /// The run's prefix.
    pub prefix: String,
    /// `{time}` of the run (kept when a new supervisor adopts it).
    pub run_time: u64,
    /// All services started (once).
    pub ready: bool,
    /// Stopping.
    pub stopping: bool,
    /// Per service, in start order.
    pub services: Vec<ServiceState>,
}

impl State {
    /// Whether the supervisor that wrote it still runs.
    pub fn supervisor_alive(&self) -> bool {
        same_process(self.supervisor_pid, self.supervisor_start_ticks)
    }

    /// The services whose processes still run.
    pub fn live_services(&self) -> Vec<&ServiceState> {
        self.services
            .iter()
            .filter(|s| s.pid.is_some_and(|p| same_process(p, s.start_ticks)))
            .collect()
    }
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
///
/// The state of another run in the same `run_dir` (another prefix) is refused while that run
/// lives (two configs cannot share a run directory: each would take the other's services for
/// its own), and ignored once nothing of it runs.
pub fn read_state(c: &Config) -> Result<Option<State>, PipelineError> {
    // While the run directory cannot be written, the supervisor keeps its state in the run's
    // shared memory: that copy is the newer one.
    let copy = state_copy_path(c);
    let p = if copy.exists() { copy } else { state_path(c) };
    let state: State = match std::fs::read_to_string(&p) {
        Ok(t) => serde_json::from_str(&t).map_err(|e| {
            PipelineError::Run(format!(
                "{}: {e} (a state file of another version? remove it once nothing runs)",
                p.display()
            ))
        })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io(&p)(e)),
    };
    if state.prefix != c.prefix() {
        if state.supervisor_alive() || !state.live_services().is_empty() {
            return Err(PipelineError::Run(format!(
                "run directory {} is in use by another run (config {}, prefix '{}', supervisor pid {}): give {} its own run_dir",
                c.run_dir().display(),
                state.config.display(),
                state.prefix,
                state.supervisor_pid,
                c.path.display()
            )));
        }
        return Ok(None);
    }
    Ok(Some(state))
}

/// How stale a live supervisor's state may be: it writes it at least every second.
const STATE_STALE: Duration = Duration::from_secs(5);

/// Whether the supervisor keeps its state current (it writes it every second while it runs):
/// `Err` says how old it is, for a supervisor stopped (SIGSTOP) or hung.
pub fn responding(c: &Config) -> Result<(), String> {
    let copy = state_copy_path(c);
    let p = if copy.exists() { copy } else { state_path(c) };
    let age = std::fs::metadata(p)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok());
    match age {
        Some(a) if a > STATE_STALE => Err(format!(
            "the supervisor is not responding: its state was last written {:.0} s ago",
            a.as_secs_f64()
        )),
        _ => Ok(()),
    }
}

/// Where the supervisor says it cannot write its state: in the run's shared memory (tmpfs),
/// not on the run directory's disk, which may be the one that filled.
fn state_error_path(c: &Config) -> PathBuf {
    shm::path(&c.iox_prefix(), "supervisor.state-error")
}

/// The copy of the state the supervisor keeps in the run's shared memory while the run
/// directory cannot be written ([`read_state`] prefers it).
fn state_copy_path(c: &Config) -> PathBuf {
    shm::path(&c.iox_prefix(), "supervisor.state.json")
}

/// Why the run's supervisor cannot write its state in the run directory now, if it cannot
/// (`status` says so; the state it shows is the copy in shared memory).
pub fn state_write_error(c: &Config) -> Option<String> {
    std::fs::read_to_string(state_error_path(c)).ok()
}

/// Writes the state, or, when the run directory cannot be written (a full disk), keeps it in
/// the run's shared memory and says why: a supervisor whose state file cannot be written goes
/// on supervising, and `status` shows its state now and that it is not on disk. `failing` is
/// the error of the last failed write, if the last write failed.
fn keep_state(c: &Config, s: &State, failing: &mut Option<String>) {
    share_health(c, s);
    match write_state(c, s) {
        Ok(()) => {
            if failing.take().is_some() {
                tracing::info!("the state is written again");
            }
        }
        Err(e) => {
            let copy = serde_json::to_string_pretty(s).expect("state serialises");
            let _ = std::fs::write(state_copy_path(c), copy);
            let e = e.to_string();
            if failing.as_deref() != Some(e.as_str()) {
                tracing::error!(
                    "cannot write the run's state ({e}): supervising on, with the state kept in \
                     shared memory; `status` says so"
                );
                let since = unix_now();
                let _ = std::fs::write(state_error_path(c), format!("{e} (since {since:.0})"));
                *failing = Some(e);
            }
        }
    }
}

/// The services' health as the run's processes read it ([`echoloc_schemas::health`]).
pub fn run_health(s: &State) -> echoloc_schemas::health::RunHealth {
    use echoloc_schemas::health::{RunHealth, ServiceHealth, VERSION};
    RunHealth {
        version: VERSION,
        written_unix_ns: shm::unix_ns(),
        config: s.config.display().to_string(),
        stopping: s.stopping,
        services: s
            .services
            .iter()
            .map(|v| ServiceHealth {
                name: v.name.clone(),
                state: v.health.name().to_string(),
                reason: v.health.reason().map(str::to_string),
                restarts: v.restarts,
                last_exit: v.last_exit.clone(),
            })
            .collect(),
    }
}

/// Writes the run's health to its shared memory for its processes; a failure is said once,
/// and again once it is written after one (the readers see its age meanwhile).
fn share_health(c: &Config, s: &State) {
    use std::sync::atomic::{AtomicBool, Ordering};
    static FAILING: AtomicBool = AtomicBool::new(false);
    match echoloc_schemas::health::write(&c.iox_prefix(), &run_health(s)) {
        Ok(()) => {
            if FAILING.swap(false, Ordering::Relaxed) {
                tracing::info!("the run's health is shared again");
            }
        }
        Err(e) => {
            if !FAILING.swap(true, Ordering::Relaxed) {
                tracing::warn!(
                    path = %echoloc_schemas::health::path(&c.iox_prefix()).display(),
                    "cannot share the run's health with its processes: {e}"
                );
            }
        }
    }
}

/// Writes the state file; once it is written, a copy in shared memory (this supervisor's
/// or a dead predecessor's, see [`keep_state`]) is stale and goes.
fn write_state(c: &Config, s: &State) -> Result<(), PipelineError> {
    let p = state_path(c);
    let tmp = p.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(s).expect("state serialises");
    std::fs::write(&tmp, text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &p).map_err(io(&p))?;
    for stale in [state_copy_path(c), state_error_path(c)] {
        match std::fs::remove_file(stale) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                tracing::warn!("a stale copy of the state stays: {e}")
            }
            _ => {}
        }
    }
    Ok(())
}

/// The start time of process `pid` (clock ticks since boot), if it runs and is not a zombie.
pub fn start_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    // Fields after the command: state is field 3 → index 0; starttime field 22 → index 19.
    if matches!(rest.first(), Some(&"Z") | Some(&"X") | None) {
        return None;
    }
    rest.get(19)?.parse().ok()
}

/// Whether a process is alive (and not a zombie).
pub fn alive(pid: u32) -> bool {
    start_ticks(pid).is_some()
}

/// Whether `pid` is still the process that started at `ticks` (any live one, if unknown).
pub fn same_process(pid: u32, ticks: Option<u64>) -> bool {
    match (start_ticks(pid), ticks) {
        (Some(now), Some(then)) => now == then,
        (Some(_), None) => true,
        (None, _) => false,
    }
}

/// Sends `sig` to the process `pid` (callers check it is the one they started by its start
/// time). A process already gone is no error; any other failure is logged. A pid that is not
/// a single process's (0 or beyond `pid_t`: kill(2) would signal a group) is refused.
pub fn signal(pid: u32, sig: Signal) {
    let Some(target) = i32::try_from(pid).ok().filter(|p| *p > 0) else {
        tracing::warn!("not signalling pid {pid}: not a single process's id");
        return;
    };
    match kill(Pid::from_raw(target), sig) {
        Ok(()) | Err(Errno::ESRCH) => {}
        Err(e) => tracing::warn!("cannot send {sig} to pid {pid}: {e}"),
    }
}

fn exit_text(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown".into(),
    }
}

/// The line the supervisor writes to a service's log before each start of it in run `time`
/// (the run's `{time}`): what is quoted of a log is what came after it.
fn start_marker(service: &str, time: u64) -> String {
    format!("-- pipeline: {service} started (run {time}) --")
}

/// The last `n` lines of a service's log written by its latest start in run `time`; none if
/// it was not started in that run (the log holds only earlier runs' lines).
pub fn last_log_lines(c: &Config, service: &str, n: usize, time: u64) -> Vec<String> {
    let p = c.run_dir().join("logs").join(format!("{service}.log"));
    let text = std::fs::read_to_string(p).unwrap_or_default();
    let marker = start_marker(service, time);
    let lines: Vec<&str> = text.lines().collect();
    let Some(from) = lines.iter().rposition(|l| *l == marker) else {
        return Vec::new();
    };
    let ours = &lines[from + 1..];
    ours[ours.len().saturating_sub(n)..]
        .iter()
        .map(|l| l.to_string())
        .collect()
}

/// A service's process: started by this supervisor, or adopted from a dead one.
enum Proc {
    Child(Child),
    Adopted { pid: u32, ticks: Option<u64> },
    None,
}

impl Proc {
    /// How it ended, if it did.
    fn exited(&mut self) -> Option<(bool, String)> {
        match self {
            Proc::Child(c) => match c.try_wait() {
                Ok(Some(s)) => Some((s.success(), exit_text(s))),
                _ => None,
            },
            Proc::Adopted { pid, ticks } => (!same_process(*pid, *ticks))
                .then(|| (false, "exited (adopted: status unknown)".into())),
            Proc::None => None,
        }
    }

    fn pid(&self) -> Option<u32> {
        match self {
            Proc::Child(c) => Some(c.id()),
            Proc::Adopted { pid, .. } => Some(*pid),
            Proc::None => None,
        }
    }

    /// SIGTERM, then SIGKILL after `grace`; how it ended.
    fn stop(&mut self, grace: Duration) -> Option<String> {
        let pid = self.pid()?;
        signal(pid, Signal::SIGTERM);
        let deadline = Instant::now() + grace;
        let out = loop {
            if let Some((_, how)) = self.exited() {
                break Some(how);
            }
            if Instant::now() >= deadline {
                signal(pid, Signal::SIGKILL);
                break match self {
                    Proc::Child(c) => c.wait().ok().map(exit_text),
                    _ => {
                        let until = Instant::now() + Duration::from_secs(5);
                        while alive(pid) && Instant::now() < until {
                            std::thread::sleep(Duration::from_millis(20));
                        }
                        Some("killed".into())
                    }
                };
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        *self = Proc::None;
        out
    }
}

struct Running {
    proc: Proc,
    started: Instant,
    started_ns: u64,
    backoff: Duration,
    restart_at: Option<Instant>,
    record: Option<progress::Reader>,
}

fn spawn(
    c: &Config,
    graph: &Graph,
    i: usize,
    bin_dir: &Path,
    time: u64,
    resume: bool,
) -> Result<Child, PipelineError> {
    let s = &c.services[i];
    let (bin, mut args) = c.command(s, bin_dir, time);
    args.extend(graph.bus_args(c, i));
    let logs = c.run_dir().join("logs");
    std::fs::create_dir_all(&logs).map_err(io(&logs))?;
    let log_path = logs.join(format!("{}.log", s.name));
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(io(&log_path))?;
    {
        // Best effort: on a full disk the marker is lost and the service starts anyway (what
        // is quoted of its log is then nothing of this start, never an earlier run's).
        use std::io::Write;
        let _ = writeln!(log, "{}", start_marker(&s.name, time));
    }
    let err = log.try_clone().map_err(io(&log_path))?;
    let mut cmd = Command::new(&bin);
    if resume {
        cmd.env(progress::RESUME_ENV, "1");
    }
    if s.bin == crate::config::Bin::Reservoir {
        use std::os::unix::process::CommandExt;
        // SIGHUP (`pipeline retrain`) and SIGUSR1 (a snapshot) end a process that has no
        // handler yet: blocked from the fork on, they wait until the service catches them
        // (`echoloc_reservoir::service::catch_signals` unblocks them).
        let mut requests = nix::sys::signal::SigSet::empty();
        requests.add(nix::sys::signal::Signal::SIGHUP);
        requests.add(nix::sys::signal::Signal::SIGUSR1);
        // SAFETY: between fork and exec only async-signal-safe calls are allowed, and
        // sigprocmask(2) is one; it allocates nothing.
        unsafe {
            cmd.pre_exec(move || {
                nix::sys::signal::sigprocmask(
                    nix::sys::signal::SigmaskHow::SIG_BLOCK,
                    Some(&requests),
                    None,
                )
                .map_err(std::io::Error::from)
            });
        }
    }
    cmd.args(&args)
        .current_dir(&c.root)
        .env("ECHOLOC_IOX_PREFIX", c.iox_prefix())
        .env("ECHOLOC_SERVICE", &s.name)
        .env(
            progress::DECLARED_CONSUMERS_ENV,
            graph.declared_consumers(i),
        )
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .spawn()
        .map_err(|e| {
            PipelineError::Run(format!("cannot start {} ({}): {e}", s.name, bin.display()))
        })
}

/// Runs each recorder of the config once with `--recover-only`, after every service stopped and
/// before the run's shared memory goes: a recorder that died for good (a crash loop, a kill
/// while the supervisor was dead) left the messages it had taken in its journal, and they go
/// into a new segment instead of being removed with the journal.
fn recover_recorders(c: &Config, bin_dir: &Path, time: u64) {
    for s in c
        .services
        .iter()
        .filter(|s| s.bin == crate::config::Bin::Recorder)
    {
        let (bin, mut args) = c.command(s, bin_dir, time);
        args.push("--recover-only".into());
        let log_path = c.run_dir().join("logs").join(format!("{}.log", s.name));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path);
        let (out, err) = match log.and_then(|l| Ok((l.try_clone()?, l))) {
            Ok((a, b)) => (Stdio::from(a), Stdio::from(b)),
            Err(_) => (Stdio::null(), Stdio::null()),
        };
        let child = Command::new(&bin)
            .args(&args)
            .current_dir(&c.root)
            .env("ECHOLOC_IOX_PREFIX", c.iox_prefix())
            .env("ECHOLOC_SERVICE", &s.name)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn();
        let Ok(mut child) = child else {
            tracing::error!(service = s.name, "cannot run the recorder's recovery");
            continue;
        };
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            match child.try_wait() {
                Ok(Some(st)) => {
                    if !st.success() {
                        tracing::error!(
                            service = s.name,
                            exit = exit_text(st),
                            "the recorder's recovery failed; its journal is left in place"
                        );
                    }
                    break;
                }
                _ if Instant::now() >= deadline => {
                    let _ = child.kill();
                    let _ = child.wait();
                    tracing::error!(
                        service = s.name,
                        "the recorder's recovery did not end within 60 s"
                    );
                    break;
                }
                _ => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }
}

/// How the supervisor starts: a fresh run, or adopting the services a dead supervisor left.
pub enum Start {
    /// New services, new streams (the prefix's leftovers are removed first).
    Fresh,
    /// The services of this state that still run are watched, the rest started.
    Adopt(State),
}

/// SIGHUP and SIGALRM would end the supervisor (their default), leaving its services
/// unsupervised: a handler that only sets a flag nobody reads keeps it (a handler, not
/// SIG_IGN, so that the services it starts get the default back at exec).
fn ignore_stray_signals() -> Result<(), PipelineError> {
    let ignored = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGHUP, signal_hook::consts::SIGALRM] {
        signal_hook::flag::register(sig, std::sync::Arc::clone(&ignored))
            .map_err(|e| PipelineError::Run(format!("cannot handle signal {sig}: {e}")))?;
    }
    Ok(())
}

/// Runs the pipeline until SIGINT/SIGTERM: the supervisor process that `up` detaches.
pub fn supervise(
    c: &Config,
    bin_dir: &Path,
    lock: PrefixLock,
    start: Start,
) -> Result<(), PipelineError> {
    lock.set_owner(&Owner {
        run_dir: c.run_dir(),
        config: c.path.clone(),
        pid: std::process::id(),
    })?;
    ignore_stray_signals()?;
    let iox_prefix = c.iox_prefix();
    let graph = Graph::of(c)?;
    let cfg = bus::config(Some(&iox_prefix)).map_err(|e| PipelineError::Run(e.to_string()))?;
    let node = bus::node(&cfg, "pipeline").map_err(|e| PipelineError::Run(e.to_string()))?;
    restrict_permissions(&iox_prefix);
    let (time, adopted) = match start {
        Start::Fresh => (unix_now() as u64, None),
        Start::Adopt(old) => (old.run_time, Some(old)),
    };
    if adopted.is_some() {
        // Services that died while no supervisor ran left their nodes and ports: cleaned now,
        // as after any crash, before their successors start.
        let cleaned = node.try_cleanup_dead_nodes();
        tracing::info!(dead_nodes_cleaned = cleaned.cleanups, "adopting");
    }
    let mut state = State {
        supervisor_pid: std::process::id(),
        supervisor_start_ticks: start_ticks(std::process::id()),
        config: c.path.clone(),
        prefix: c.prefix(),
        run_time: time,
        ready: false,
        stopping: false,
        services: c
            .services
            .iter()
            .map(|s| ServiceState {
                name: s.name.clone(),
                pid: None,
                start_ticks: None,
                status: Status::Starting,
                health: Health::Starting("not started yet".into()),
                started_unix: 0.0,
                restarts: 0,
                last_exit: None,
                quick_failures: 0,
            })
            .collect(),
    };
    // What the dead supervisor counted, before the first state file: `up` compares later ones
    // with it, and a service that died unsupervised is a restart, not a new failure.
    if let Some(o) = &adopted {
        for st in state.services.iter_mut() {
            let Some(old) = o.services.iter().find(|x| x.name == st.name) else {
                continue;
            };
            let alive = old.pid.is_some_and(|p| same_process(p, old.start_ticks));
            let died = !alive && old.pid.is_some() && old.status == Status::Running;
            st.restarts = old.restarts + u32::from(died);
            st.last_exit = if died {
                Some("died while no supervisor ran (exit status unknown)".into())
            } else {
                old.last_exit.clone()
            };
        }
    }
    let mut running: Vec<Running> = Vec::new();
    let mut failure = None;
    for i in 0..c.services.len() {
        if bus::terminating() {
            break; // `down` while starting: stop what runs already
        }
        let name = &c.services[i].name;
        // A service the dead supervisor left running is watched, not started again.
        let old = adopted
            .as_ref()
            .and_then(|o| o.services.iter().find(|s| &s.name == name))
            .filter(|s| s.pid.is_some_and(|p| same_process(p, s.start_ticks)));
        let st = &mut state.services[i];
        if let Some(old) = old {
            let pid = old.pid.expect("filtered");
            st.pid = Some(pid);
            st.start_ticks = old.start_ticks;
            st.status = Status::Running;
            st.started_unix = old.started_unix;
            tracing::info!(service = name, pid, "adopted");
            running.push(Running {
                proc: Proc::Adopted {
                    pid,
                    ticks: old.start_ticks,
                },
                started: Instant::now(),
                started_ns: (old.started_unix * 1e9) as u64,
                backoff: Duration::from_millis(500),
                restart_at: None,
                record: None,
            });
            continue;
        }
        match spawn(c, &graph, i, bin_dir, time, adopted.is_some()) {
            Ok(child) => {
                st.pid = Some(child.id());
                st.start_ticks = start_ticks(child.id());
                st.status = Status::Running;
                st.started_unix = unix_now();
                tracing::info!(service = name, pid = child.id(), "started");
                running.push(Running {
                    proc: Proc::Child(child),
                    started: Instant::now(),
                    started_ns: shm::unix_ns(),
                    backoff: Duration::from_millis(500),
                    restart_at: None,
                    record: None,
                });
            }
            Err(e) => {
                failure = Some(e);
                break;
            }
        }
        write_state(c, &state)?;
        // Let it open its record and topics before the next one looks for them.
        let deadline = Instant::now() + Duration::from_secs(5);
        let pid = state.services[i].pid;
        while Instant::now() < deadline {
            let r = &mut running[i];
            if r.proc.exited().is_some() {
                break;
            }
            if r.record.is_none() {
                r.record = progress::Reader::open(&cfg, name).ok().flatten();
            }
            if r.record
                .as_ref()
                .and_then(|r| r.snapshot())
                .is_some_and(|s| Some(s.pid as u32) == pid)
            {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    let mut state_error = None;
    if failure.is_none() {
        state.ready = true;
        write_state(c, &state)?;
        tracing::info!("all {} services started", c.services.len());
        let mut last_write = Instant::now();
        let mut outsiders = Outsiders::default();
        // Any signal interrupts the wait (SIGCONT, SIGCHLD, ...): only SIGINT/SIGTERM end it.
        while !matches!(
            node.wait(Duration::from_millis(100)),
            Err(iceoryx2::node::NodeWaitFailure::TerminationRequest)
        ) && !bus::terminating()
        {
            let mut changed = false;
            for (i, r) in running.iter_mut().enumerate() {
                let s = &c.services[i];
                // A consumer that failed for good will not come back for a stage to wait for.
                let failed_consumer = graph
                    .consumers_of(i)
                    .find(|&j| state.services[j].status == Status::Failed)
                    .map(|j| c.services[j].name.clone());
                let st = &mut state.services[i];
                if let Some((exit_ok, how)) = r.proc.exited() {
                    // Finished only if its progress record (of that process) says so: a finite
                    // source that published everything. Any other end, an exit 0 after a
                    // SIGTERM from outside the supervisor included, is a failure to restart.
                    let phase = r
                        .record
                        .as_ref()
                        .and_then(|x| x.snapshot())
                        .filter(|x| Some(x.pid as u32) == st.pid)
                        .and_then(|x| x.phase);
                    let adopted = matches!(r.proc, Proc::Adopted { .. });
                    let success = phase == Some(Phase::Finished) && (exit_ok || adopted);
                    let how = match (adopted, phase) {
                        (true, Some(p)) => format!("exited (adopted: its record says {p:?})"),
                        (false, Some(Phase::Stopped)) if exit_ok => {
                            format!("{how}, stopped by a signal the supervisor did not send")
                        }
                        _ => how,
                    };
                    r.proc = Proc::None;
                    // A lossless stage that gave up on a stalled consumer. Its successor
                    // cannot publish past that consumer (the credit holds it where the
                    // consumer is) and re-sends what the consumer may not have taken (the
                    // retained ring): restarted, it waits for the consumer again instead of
                    // ending the run, and picks up as soon as the consumer does.
                    let stalled = phase == Some(Phase::Stalled) || (!adopted && stall_exit(&how));
                    // A disk that filled: no failure of the service's own, and nothing for it
                    // to do until there is space; what it took waits in its journal.
                    let disk_full = !adopted && disk_full_exit(&how);
                    let again = match s.restart {
                        Restart::Always => true,
                        Restart::OnFailure => !success,
                        Restart::Never => false,
                    } && !(stalled && failed_consumer.is_some());
                    st.pid = None;
                    st.start_ticks = None;
                    st.last_exit = Some(how.clone());
                    // Its shared memory (ports, nodes) stays behind after a crash.
                    let cleaned = node.try_cleanup_dead_nodes();
                    if r.started.elapsed() > Duration::from_secs(30) {
                        r.backoff = Duration::from_millis(500);
                    }
                    if stalled {
                        // Waiting on a consumer is not a failure of its own: no crash loop, and
                        // back soon after the consumer is.
                        r.backoff = Duration::from_millis(500);
                    } else if disk_full {
                        st.quick_failures = 0;
                    } else if !success && r.started.elapsed() < QUICK {
                        st.quick_failures += 1;
                    } else {
                        st.quick_failures = 0;
                    }
                    let last = last_log_lines(c, &s.name, 1, time)
                        .pop()
                        .unwrap_or_default();
                    if again && disk_full {
                        st.status = Status::Restarting;
                        st.health = Health::DiskFull(format!(
                            "{how}: {last}; trying again in {:?} (and on, until there is space)",
                            r.backoff
                        ));
                        r.restart_at = Some(Instant::now() + r.backoff);
                        tracing::error!(
                            service = s.name,
                            exit = how,
                            "disk full; trying again in {:?}",
                            r.backoff
                        );
                        r.backoff = (r.backoff * 2).min(DISK_FULL_RETRY);
                    } else if again && st.quick_failures >= CRASH_LOOP {
                        st.status = Status::Failed;
                        st.health = Health::Failed(format!(
                            "failed {} times in a row within {QUICK:?} of starting; last: {how}: {last}",
                            st.quick_failures
                        ));
                        tracing::error!(
                            service = s.name,
                            exit = how,
                            "crash loop: not restarted again"
                        );
                    } else if again && stalled {
                        st.status = Status::Restarting;
                        st.health = Health::Restarting(format!(
                            "{how}: its lossless delivery gave up on a consumer that stopped consuming (see the consumers' health); restarted, it waits where that consumer is: {last}"
                        ));
                        r.restart_at = Some(Instant::now() + r.backoff);
                        tracing::warn!(
                            service = s.name,
                            exit = how,
                            "stalled on a consumer in lossless mode; restarting in {:?} to wait for it again (it cannot publish past it)",
                            r.backoff
                        );
                    } else if again {
                        st.status = Status::Restarting;
                        st.health = Health::Restarting(format!("{how}: {last}"));
                        r.restart_at = Some(Instant::now() + r.backoff);
                        tracing::warn!(
                            service = s.name,
                            exit = how,
                            dead_nodes_cleaned = cleaned.cleanups,
                            "exited; restarting in {:?}",
                            r.backoff
                        );
                        r.backoff = (r.backoff * 2).min(Duration::from_secs(10));
                    } else if let Some(consumer) = failed_consumer.as_ref().filter(|_| stalled) {
                        st.status = Status::Failed;
                        st.health = Health::Failed(format!(
                            "{how}: its lossless delivery gave up on {consumer}, which failed for good; not restarted (it would wait for it forever): `down`, fix {consumer}, `up`: {last}"
                        ));
                        tracing::error!(
                            service = s.name,
                            consumer,
                            exit = how,
                            "stalled on a consumer that failed for good: not restarted"
                        );
                    } else if success {
                        st.status = Status::Finished;
                        st.health = Health::Finished;
                        tracing::info!(service = s.name, exit = how, "finished");
                    } else {
                        st.status = Status::Failed;
                        st.health = Health::Failed(format!("{how}: {last}"));
                        tracing::warn!(
                            service = s.name,
                            exit = how,
                            "exited; not restarted (restart policy)"
                        );
                    }
                    changed = true;
                }
                if st.status == Status::Failed && take_restart_request(c, &s.name) {
                    // Its cause is gone, says whoever asked (`pipeline restart`): a start as
                    // after any exit, with the crash loop counted afresh.
                    tracing::info!(service = s.name, "restart asked for: starting it again");
                    st.quick_failures = 0;
                    r.backoff = Duration::from_millis(500);
                    r.restart_at = Some(Instant::now());
                }
                if r.restart_at.is_some_and(|t| Instant::now() >= t) {
                    r.restart_at = None;
                    match spawn(c, &graph, i, bin_dir, time, true) {
                        Ok(child) => {
                            st.pid = Some(child.id());
                            st.start_ticks = start_ticks(child.id());
                            st.status = Status::Running;
                            st.started_unix = unix_now();
                            st.restarts += 1;
                            tracing::info!(service = s.name, pid = child.id(), "restarted");
                            r.proc = Proc::Child(child);
                            r.started = Instant::now();
                            r.started_ns = shm::unix_ns();
                        }
                        Err(e) => {
                            tracing::error!(service = s.name, "cannot restart: {e}");
                            r.restart_at = Some(Instant::now() + r.backoff);
                        }
                    }
                    changed = true;
                }
            }
            // Health, from every running service's progress record.
            let snaps: Vec<Option<progress::Snapshot>> = running
                .iter_mut()
                .zip(&c.services)
                .map(|(r, s)| {
                    if r.record.is_none() {
                        r.record = progress::Reader::open(&cfg, &s.name).ok().flatten();
                    }
                    r.record.as_ref().and_then(|x| x.snapshot())
                })
                .collect();
            let observed: Vec<Option<Observed>> = running
                .iter()
                .zip(&snaps)
                .map(|(r, snap)| {
                    r.proc.pid().map(|pid| Observed {
                        pid,
                        started_ns: r.started_ns,
                        record: snap.as_ref(),
                        stopped: health::is_stopped(pid),
                    })
                })
                .collect();
            let now = shm::unix_ns();
            let outside = outsiders.look(&cfg, c);
            for i in 0..running.len() {
                let st = &mut state.services[i];
                if st.status != Status::Running {
                    continue;
                }
                let h = health::evaluate_with(&graph, &observed, outside, i, now);
                if h.name() != st.health.name() {
                    tracing::info!(
                        service = st.name,
                        health = h.name(),
                        reason = h.reason(),
                        "health"
                    );
                    changed = true;
                }
                st.health = h;
            }
            if changed || last_write.elapsed() >= Duration::from_secs(1) {
                keep_state(c, &state, &mut state_error);
                last_write = Instant::now();
            }
        }
    }
    // Stop in reverse order: upstream first, so each drains into the next; the recorder last.
    state.stopping = true;
    keep_state(c, &state, &mut state_error);
    for i in (0..running.len()).rev() {
        let st = &mut state.services[i];
        if let Some(how) = running[i].proc.stop(STOP_GRACE) {
            st.last_exit = Some(how);
            tracing::info!(service = c.services[i].name, exit = st.last_exit, "stopped");
        }
        st.pid = None;
        st.start_ticks = None;
        if st.status == Status::Running {
            st.status = Status::Stopped;
            st.health = Health::Stopped;
        }
        keep_state(c, &state, &mut state_error);
    }
    recover_recorders(c, bin_dir, time);
    node.try_cleanup_dead_nodes();
    drop(node);
    // A consumer started by hand on the run's prefix still maps these files: they go when it
    // does (`down` names it), not under it.
    match live_after_observers(c) {
        Ok(pids) if pids.is_empty() => remove_prefix_files(&iox_prefix),
        Ok(pids) => tracing::warn!(
            ?pids,
            "the run's shared memory is left in place: live processes the config does not declare use its prefix"
        ),
        Err(e) => tracing::warn!(error = %e, "the run's shared memory is left in place"),
    }
    for p in [state_path(c), state_copy_path(c), state_error_path(c)] {
        let _ = std::fs::remove_file(p);
    }
    drop(lock);
    match failure {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Whether a service's exit (as the state file words it) was a full disk.
fn disk_full_exit(how: &str) -> bool {
    how.starts_with(&format!("exit {}", echoloc_cli::DISK_FULL_EXIT))
}

/// The longest wait between two starts of a service that found its disk full: how soon after
/// space returns it writes again, at most.
pub const DISK_FULL_RETRY: Duration = Duration::from_secs(5);

/// Whether a service's exit (as the state file words it) was a lossless stall: its own exit
/// code, or the Stalled phase of an adopted one's record.
fn stall_exit(how: &str) -> bool {
    how.starts_with(&format!("exit {}", echoloc_cli::STALLED_EXIT)) || how.contains("says Stalled")
}

/// The live consumers on the run's prefix that the config does not declare, looked for at most
/// once a second (a directory listing).
#[derive(Default)]
struct Outsiders {
    seen: Vec<health::Outsider>,
    looked: Option<Instant>,
}

impl Outsiders {
    fn look(&mut self, cfg: &iceoryx2::config::Config, c: &Config) -> &[health::Outsider] {
        if self
            .looked
            .is_some_and(|t| t.elapsed() < Duration::from_secs(1))
        {
            return &self.seen;
        }
        self.looked = Some(Instant::now());
        self.seen = progress::record_names(cfg)
            .into_iter()
            .filter(|n| !c.services.iter().any(|s| s.name == *n))
            .filter_map(|name| {
                let record = progress::Reader::open(cfg, &name)
                    .ok()
                    .flatten()?
                    .snapshot()?;
                let pid = u32::try_from(record.pid).ok()?;
                let consumes = record
                    .ports
                    .iter()
                    .any(|p| p.direction == progress::Direction::Input);
                (consumes && !record.closed && alive(pid)).then(|| health::Outsider {
                    name,
                    stopped: health::is_stopped(pid),
                    record,
                })
            })
            .collect();
        &self.seen
    }
}

/// iceoryx2 creates the prefix's node-counter segment readable and writable by every user;
/// the run's files are its user's only.
fn restrict_permissions(iox_prefix: &str) {
    use std::os::unix::fs::PermissionsExt;
    if let Ok(dir) = std::fs::read_dir(shm::SHM_DIR) {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(iox_prefix) {
                let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
            }
        }
    }
}

/// Removes every file of the run with iceoryx2 prefix `iox_prefix` (its shared memory, the
/// stages' progress records and journals, iceoryx2's event sockets and service and node files),
/// once nothing of the run is alive. The prefix ends with `_`, so no other run's files match.
pub fn remove_prefix_files(iox_prefix: &str) {
    /// Removes our files under `dir` (`depth` levels down); how many.
    fn sweep(dir: &Path, iox_prefix: &str, depth: u32) -> usize {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return 0;
        };
        let mut removed = 0;
        for e in entries.flatten() {
            let p = e.path();
            let ours = e.file_name().to_string_lossy().starts_with(iox_prefix);
            match e.file_type() {
                Ok(t) if t.is_dir() && depth > 0 => {
                    let inside = sweep(&p, iox_prefix, depth - 1);
                    // A node's directory (named by its id) holds only that node's files:
                    // emptied of ours, it was ours.
                    if depth == 1 && inside > 0 {
                        let _ = std::fs::remove_dir(&p);
                    }
                    removed += inside;
                }
                Ok(_) if ours && std::fs::remove_file(&p).is_ok() => removed += 1,
                _ => {}
            }
        }
        removed
    }
    let _ = sweep(Path::new(shm::SHM_DIR), iox_prefix, 0);
    let root = bus::config(None)
        .map(|c| PathBuf::from(c.global.root_path().to_string()))
        .unwrap_or_else(|_| PathBuf::from("/tmp/iceoryx2"));
    let _ = sweep(&root, iox_prefix, 2);
}

/// Whether any live process uses the iceoryx2 prefix (its nodes say so), and their pids.
pub fn live_nodes(iox_prefix: &str) -> Result<Vec<u32>, PipelineError> {
    use iceoryx2::prelude::*;
    let cfg = bus::config(Some(iox_prefix)).map_err(|e| PipelineError::Run(e.to_string()))?;
    let mut pids = Vec::new();
    Node::<ipc::Service>::list(&cfg, |n| {
        if let NodeState::Alive(v) = n {
            use iceoryx2::node::NodeView;
            if let Ok(pid) = v.id().pid::<ipc::Service>() {
                pids.push(pid.value() as u32);
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| PipelineError::Run(format!("listing iceoryx2 nodes: {e:?}")))?;
    pids.sort();
    pids.dedup();
    Ok(pids)
}

/// How long a run waits for its fleet's observers (a fleet's viz) to let go of its prefix
/// once its stream is gone: the viz looks every second.
pub const LET_GO: Duration = Duration::from_secs(5);

/// The live services of the runs of the whole fleet that show robot run `c` (a fleet's viz):
/// observers on `c`'s prefix, which let go of it once `c`'s stream is gone.
pub fn fleet_observers(c: &Config) -> Vec<u32> {
    let Some(m) = c.member.as_ref().filter(|m| m.robot.is_some()) else {
        return Vec::new();
    };
    let Ok(all) = Config::load_all(&m.fleet, &c.root, None) else {
        return Vec::new();
    };
    let iox = c.iox_prefix();
    all.iter()
        .filter(|r| {
            r.member
                .as_ref()
                .is_some_and(|rm| rm.robot.is_none() && rm.robots.iter().any(|(_, p)| *p == iox))
        })
        .filter_map(|r| read_state(r).ok().flatten())
        .flat_map(|st| {
            st.live_services()
                .into_iter()
                .filter_map(|s| s.pid)
                .collect::<Vec<_>>()
        })
        .collect()
}

/// `pids` on run `c`'s prefix as messages name them: the fleet's viz is named as such (it lets
/// go of a robot's bus within a second of its stream ending, unless it is stopped).
pub fn holders(c: &Config, pids: &[u32]) -> String {
    let observers = fleet_observers(c);
    let (viz, other): (Vec<u32>, Vec<u32>) = pids.iter().partition(|p| observers.contains(p));
    let mut parts = Vec::new();
    if !other.is_empty() {
        parts.push(format!("pids {other:?}"));
    }
    if !viz.is_empty() {
        parts.push(format!(
            "the fleet's viz, pids {viz:?}, which has not let go of it: is it stopped (SIGSTOP)?"
        ));
    }
    parts.join("; ")
}

/// The live processes on run `c`'s prefix, once the fleet's observers of it that are the only
/// ones left have let go (waited for at most [`LET_GO`]).
pub fn live_after_observers(c: &Config) -> Result<Vec<u32>, PipelineError> {
    let iox = c.iox_prefix();
    let mut live = live_nodes(&iox)?;
    if live.is_empty() {
        return Ok(live);
    }
    let observers = fleet_observers(c);
    let deadline = Instant::now() + LET_GO;
    while !live.is_empty() && live.iter().all(|p| observers.contains(p)) {
        if Instant::now() >= deadline {
            tracing::warn!(
                pids = ?live,
                "the fleet's viz has not let go of the run's prefix"
            );
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
        live = live_nodes(&iox)?;
    }
    Ok(live)
}

/// Names of the services under an iceoryx2 prefix that exist now.
pub fn services_on_prefix(iox_prefix: &str) -> Result<Vec<String>, PipelineError> {
    use iceoryx2::prelude::*;
    let cfg = bus::config(Some(iox_prefix)).map_err(|e| PipelineError::Run(e.to_string()))?;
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

/// A supervisor started by [`spawn_supervisor`] and not yet seen healthy: several runs (a
/// fleet's, whose runs wait for each other across Zenoh) start all at once, then each is
/// waited for.
pub struct Starting {
    child: Child,
    log_path: PathBuf,
    deadline: Instant,
    timeout: Duration,
    adopt: bool,
}

/// Starts the detached supervisor (which inherits `lock`); [`Starting::wait`] waits for its
/// services, at most `timeout` from now.
pub fn spawn_supervisor(
    c: &Config,
    exe: &Path,
    bin_dir: &Path,
    timeout: Duration,
    lock: PrefixLock,
    adopt: bool,
) -> Result<Starting, PipelineError> {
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
        .arg("--lock-fd")
        .arg(lock.fd().to_string())
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err);
    if adopt {
        cmd.arg("--adopt");
    }
    if let Some(m) = &c.member {
        cmd.arg("--fleet").arg(&m.fleet);
        if let Some(r) = &m.robot {
            cmd.arg("--robot").arg(r);
        }
    }
    // SAFETY: the closure runs in the forked child before exec, where only async-signal-safe
    // calls are allowed: setsid(2) is one, and it allocates nothing. It detaches the
    // supervisor from our terminal's session so that it outlives this command and a Ctrl-C
    // here.
    unsafe {
        cmd.pre_exec(|| {
            nix::unistd::setsid()
                .map(drop)
                .map_err(std::io::Error::from)
        });
    }
    lock.inheritable(true)?;
    let spawned = cmd.spawn();
    lock.inheritable(false)?;
    let child =
        spawned.map_err(|e| PipelineError::Run(format!("cannot start the supervisor: {e}")))?;
    // The supervisor holds the lock now (the same open file); ours goes with this process.
    drop(lock);
    Ok(Starting {
        child,
        log_path,
        deadline: Instant::now() + timeout,
        timeout,
        adopt,
    })
}

impl Starting {
    /// Waits, at most until the deadline, until every service of `c`'s run is healthy (or a
    /// finite one finished). If one fails, or the time runs out, it stops the run and returns
    /// what went wrong: each service that is not well, why, and the last lines of its log.
    pub fn wait(self, c: &Config) -> Result<State, PipelineError> {
        let Starting {
            mut child,
            log_path,
            deadline,
            timeout,
            adopt,
        } = self;
        wait_started(c, &mut child, &log_path, deadline, timeout, adopt)
    }
}

fn wait_started(
    c: &Config,
    child: &mut Child,
    log_path: &Path,
    deadline: Instant,
    timeout: Duration,
    adopt: bool,
) -> Result<State, PipelineError> {
    // Restarts an adopted run brought with it are not this start's failures.
    let mut baseline: Option<Vec<u32>> = None;
    let fail = |child: &mut Child, why: String, state: Option<&State>| {
        // A fresh run is stopped whole. An adopted one was running before this `up`, which
        // did not start it: it stays, supervised again (stopping it would drop what a stopped
        // or slow consumer still holds), and the error says what is wrong with it.
        if !adopt {
            signal(child.id(), Signal::SIGTERM);
            let until = Instant::now() + Duration::from_secs(60);
            while Instant::now() < until {
                if let Ok(Some(_)) = child.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        let mut text = why;
        if let Some(s) = state {
            for st in s.services.iter().filter(|s| !s.health.is_ok()) {
                text.push_str(&format!(
                    "\n  {}: {}{}",
                    st.name,
                    st.health.name(),
                    st.health
                        .reason()
                        .map(|r| format!(" ({r})"))
                        .unwrap_or_default()
                ));
                for l in last_log_lines(c, &st.name, 5, s.run_time) {
                    text.push_str(&format!("\n      | {l}"));
                }
            }
        }
        text.push_str(&if adopt {
            format!(
                "\n  the adopted run goes on, supervised again (pid {}): `status` watches it, `down` stops it; the supervisor's log: {}",
                child.id(),
                log_path.display()
            )
        } else {
            format!(
                "\n  everything it started is stopped; the supervisor's log: {}",
                log_path.display()
            )
        });
        PipelineError::Run(text)
    };
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return Err(PipelineError::Run(format!(
                "the supervisor exited ({}) before the services ran; see {}",
                exit_text(status),
                log_path.display()
            )));
        }
        let state = read_state(c)?.filter(|s| s.supervisor_pid == child.id());
        if let Some(s) = &state {
            let base =
                baseline.get_or_insert_with(|| s.services.iter().map(|x| x.restarts).collect());
            if s.ready {
                if let Some(bad) = s
                    .services
                    .iter()
                    .zip(base.iter())
                    .map(|(x, b)| (x, *b))
                    .find(|(x, b)| {
                        x.restarts > *b
                            || matches!(x.status, Status::Failed | Status::Restarting)
                            || (x.status == Status::Finished
                                && !matches!(x.health, Health::Finished))
                    })
                    .map(|(x, _)| x)
                {
                    let exit = bad.last_exit.as_deref().unwrap_or("unhealthy");
                    // A stage that gave up waiting on a consumer restarts to wait again: it did
                    // not fail, a consumer is stuck (its own health below says why).
                    let stalled = bad.status == Status::Restarting && stall_exit(exit);
                    let why = if stalled {
                        format!(
                            "service '{}' gave up waiting for a consumer while the pipeline started ({exit}); it restarts to wait again",
                            bad.name
                        )
                    } else {
                        format!(
                            "service '{}' failed while the pipeline started ({exit})",
                            bad.name
                        )
                    };
                    let mut s = s.clone();
                    for x in s.services.iter_mut() {
                        if x.name == bad.name && !stalled {
                            x.health = match &x.health {
                                Health::Restarting(r) | Health::Failed(r) => {
                                    Health::Failed(r.clone())
                                }
                                h => h.clone(),
                            };
                        }
                    }
                    return Err(fail(child, why, Some(&s)));
                }
                if s.services.iter().all(|x| x.health.is_ok()) {
                    return Ok(s.clone());
                }
            }
        }
        if Instant::now() >= deadline {
            return Err(fail(
                child,
                format!("the services were not all healthy within {timeout:?}"),
                state.as_ref(),
            ));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Stops the run of `c`: asks a live supervisor to stop and waits (at most `timeout`); or, if
/// the supervisor died, stops the services it left (reverse order, SIGTERM then SIGKILL) and
/// removes the run's shared memory. Returns what it stopped.
pub fn stop(c: &Config, bin_dir: &Path, timeout: Duration) -> Result<Stopped, PipelineError> {
    let mut state = read_state(c)?;
    let mut supervised = false;
    if let Some(s) = state.as_ref().filter(|s| s.supervisor_alive()) {
        // SIGCONT too: a stopped supervisor would hold the SIGTERM until continued.
        signal(s.supervisor_pid, Signal::SIGTERM);
        signal(s.supervisor_pid, Signal::SIGCONT);
        let deadline = Instant::now() + timeout;
        while same_process(s.supervisor_pid, s.supervisor_start_ticks) {
            if Instant::now() >= deadline {
                return Err(PipelineError::Run(format!(
                    "the supervisor (pid {}) did not stop within {timeout:?}; see {}",
                    s.supervisor_pid,
                    c.run_dir().join("supervisor.log").display()
                )));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        supervised = true;
        // It may have died before it stopped everything (killed meanwhile, or still starting):
        // what its last state names and still runs is stopped below, as after any dead
        // supervisor.
        state = read_state(c)?;
    }
    // No live supervisor: the lock must be free (else another run owns the prefix).
    let owner = Owner {
        run_dir: c.run_dir(),
        config: c.path.clone(),
        pid: std::process::id(),
    };
    let Some(lock) = PrefixLock::try_acquire(&c.prefix(), &owner)? else {
        return Err(conflict(c));
    };
    let mut stopped = 0;
    if let Some(s) = &state {
        let live: Vec<ServiceState> = s.live_services().into_iter().cloned().collect();
        for st in live.iter().rev() {
            let mut p = Proc::Adopted {
                pid: st.pid.expect("live"),
                ticks: st.start_ticks,
            };
            p.stop(STOP_GRACE);
            stopped += 1;
        }
    }
    let iox = c.iox_prefix();
    // A supervisor that stopped has waited for the fleet's observers already.
    let alive = if supervised {
        live_nodes(&iox)?
    } else {
        live_after_observers(c)?
    };
    if !alive.is_empty() {
        return Err(PipelineError::Run(format!(
            "the run's services are stopped, but prefix '{}' still has live processes ({}) that this run did not start: they were left alone, and so was the shared memory they use; stop them, then `down` again to remove it",
            c.prefix(),
            holders(c, &alive)
        )));
    }
    if let Some(s) = &state {
        recover_recorders(c, bin_dir, s.run_time);
    }
    remove_prefix_files(&iox);
    for p in [state_path(c), state_copy_path(c), state_error_path(c)] {
        let _ = std::fs::remove_file(p);
    }
    drop(lock);
    Ok(if supervised {
        Stopped::Supervised
    } else if stopped > 0 {
        Stopped::Orphans(stopped)
    } else {
        Stopped::NotRunning
    })
}

/// Where `pipeline restart` asks the supervisor to start a failed service again.
fn restart_request(c: &Config, service: &str) -> PathBuf {
    c.run_dir().join(format!("restart-{service}.request"))
}

/// Whether a restart of `service` was asked for (the request is taken).
fn take_restart_request(c: &Config, service: &str) -> bool {
    std::fs::remove_file(restart_request(c, service)).is_ok()
}

/// `pipeline restart`: asks the run's supervisor to start `service`, which failed for good,
/// again (its cause gone: a model file put right, space freed), and waits at most `timeout`
/// until it has; the new process's pid.
pub fn restart(c: &Config, service: &str, timeout: Duration) -> Result<u32, PipelineError> {
    let refuse = |m: String| PipelineError::Run(m);
    let state = read_state(c)?
        .filter(|s| s.supervisor_alive())
        .ok_or_else(|| {
            refuse(format!(
                "{}: not running (`up` starts it)",
                c.path.display()
            ))
        })?;
    let st = state
        .services
        .iter()
        .find(|s| s.name == service)
        .ok_or_else(|| {
            refuse(format!(
                "no service '{service}' in {} (its services: {})",
                c.path.display(),
                state
                    .services
                    .iter()
                    .map(|s| s.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?;
    if st.status != Status::Failed {
        return Err(refuse(format!(
            "service '{service}' is {} ({}), not failed: the supervisor restarts it itself",
            serde_json::to_value(st.status)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default(),
            st.health.name()
        )));
    }
    let path = restart_request(c, service);
    std::fs::write(&path, b"").map_err(io(&path))?;
    let deadline = Instant::now() + timeout;
    loop {
        let now = read_state(c)?;
        let again = now
            .as_ref()
            .and_then(|s| s.services.iter().find(|s| s.name == service))
            .filter(|s| s.status != Status::Failed || s.restarts > st.restarts);
        if let Some(pid) = again.and_then(|s| s.pid) {
            return Ok(pid);
        }
        if !now.is_some_and(|s| s.supervisor_alive()) {
            let _ = std::fs::remove_file(&path);
            return Err(refuse("the supervisor ended before it restarted it".into()));
        }
        if Instant::now() >= deadline {
            let _ = std::fs::remove_file(&path);
            return Err(refuse(format!(
                "the supervisor did not restart '{service}' within {timeout:?}; see {}",
                c.run_dir().join("supervisor.log").display()
            )));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// What [`stop`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stopped {
    /// The supervisor stopped its services.
    Supervised,
    /// The supervisor was dead; this many services it left were stopped.
    Orphans(usize),
    /// Nothing ran.
    NotRunning,
}

/// The error for a prefix held by someone else, naming them.
pub fn conflict(c: &Config) -> PipelineError {
    let prefix = c.prefix();
    match crate::lock::owner(&prefix) {
        Some(o) if o.run_dir == c.run_dir() => PipelineError::Run(format!(
            "{} is already running or being started in {} (pid {}); `deploy/pipeline down{}` first",
            c.path.display(),
            o.run_dir.display(),
            o.pid,
            c.cli_name()
        )),
        Some(o) => PipelineError::Run(format!(
            "prefix '{prefix}' is in use by the run in {} (config {}, pid {}); stop it, or give this config another `prefix`",
            o.run_dir.display(),
            o.config.display(),
            o.pid
        )),
        None => PipelineError::Run(format!(
            "prefix '{prefix}' is locked by another process ({})",
            crate::lock::lock_path(&prefix)
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        )),
    }
}

/// CPU use of a process over its life so far, in % of one core.
pub fn cpu_percent(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    // Fields after the command: state is 3 → index 0; utime 14 → 11, stime 15 → 12, starttime 22 → 19.
    let ticks = |k: usize| rest.get(k)?.parse::<f64>().ok();
    let hz = nix::unistd::sysconf(nix::unistd::SysconfVar::CLK_TCK).ok()?? as f64;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recycled_pid_is_not_the_process_that_had_it() {
        let me = std::process::id();
        let ticks = start_ticks(me);
        assert!(ticks.is_some());
        assert!(same_process(me, ticks));
        assert!(!same_process(me, ticks.map(|t| t + 1)));
        assert!(!same_process(u32::MAX - 1, None));
    }

    #[test]
    fn only_the_runs_own_files_are_removed() {
        let dir = std::path::Path::new(shm::SHM_DIR);
        let mine = format!("rmtest{}_", std::process::id());
        let other = format!("rmtest{}x_", std::process::id());
        for f in [
            format!("{mine}echoloc.a.progress"),
            format!("{mine}0abc.data"),
            format!("{other}0abc.data"),
        ] {
            std::fs::write(dir.join(&f), b"x").unwrap();
        }
        remove_prefix_files(&mine);
        assert!(!dir.join(format!("{mine}0abc.data")).exists());
        assert!(!dir.join(format!("{mine}echoloc.a.progress")).exists());
        assert!(dir.join(format!("{other}0abc.data")).exists());
        let _ = std::fs::remove_file(dir.join(format!("{other}0abc.data")));
    }
}
