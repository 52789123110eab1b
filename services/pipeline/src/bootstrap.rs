//! A run's bootstrap: what `up` does on a clone without models before the run starts (records
//! a training run, trains the models the config names), held to the run's rules.
//!
//! - **It belongs to the run.** While it works, `<run_dir>/bootstrap.json` ([`Record`]) names
//!   the `up` doing it, the step and the step's process: `status` shows it, `down` stops it
//!   ([`stop`]), and a SIGTERM, SIGINT or SIGHUP to `up` stops the step's whole process group
//!   before `up` ends. Each step's process also dies with `up` however `up` dies (the kernel's
//!   parent-death signal), so a `kill -9` of `up` orphans nothing.
//! - **Its recording is complete or not there.** `deploy/record` writes aside and renames the
//!   file only once the run is finished; before training on it, the bootstrap checks that it
//!   is whole and holds the frames `[bootstrap]` asks for, and refuses one that does not
//!   (a recording cut short trains models far worse than the settings were chosen for).

use crate::config::Config;
use crate::supervisor::{same_process, start_ticks};
use crate::PipelineError;
use echoloc_schemas::recording::Recording;
use echoloc_schemas::topic;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What a bootstrap is doing, in `<run_dir>/bootstrap.json` while it works.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Record {
    /// The `up` doing it.
    pub up_pid: u32,
    /// That process's start time (clock ticks since boot), which tells it from a later process
    /// with the same pid.
    pub up_start_ticks: Option<u64>,
    /// The step, as `up` says it.
    pub step: String,
    /// The step's process (the leader of its process group), once started.
    pub child: Option<u32>,
    /// When the step began, Unix seconds.
    pub since_unix: u64,
}

impl Record {
    /// Whether the `up` that wrote it still runs.
    pub fn alive(&self) -> bool {
        same_process(self.up_pid, self.up_start_ticks)
    }
}

/// Where a run's bootstrap record is.
pub fn record_path(c: &Config) -> PathBuf {
    c.run_dir().join("bootstrap.json")
}

/// The bootstrap of `c` under way now: its record, if the `up` that wrote it runs.
pub fn current(c: &Config) -> Option<Record> {
    let text = std::fs::read_to_string(record_path(c)).ok()?;
    let r: Record = serde_json::from_str(&text).ok()?;
    r.alive().then_some(r)
}

/// The record of this process's bootstrap: written at each step, removed when it ends,
/// however it ends. Without a path, nothing is written (a `retrain`, which runs beside a
/// running run and says what it does on its own output).
struct Recorder {
    path: Option<PathBuf>,
    record: Record,
}

impl Recorder {
    fn new(path: Option<PathBuf>) -> Recorder {
        let pid = std::process::id();
        Recorder {
            path,
            record: Record {
                up_pid: pid,
                up_start_ticks: start_ticks(pid),
                step: String::new(),
                child: None,
                since_unix: 0,
            },
        }
    }

    fn set(&mut self, step: &str, child: Option<u32>) {
        self.record.step = step.to_string();
        self.record.child = child;
        self.record.since_unix = unix_now();
        let Some(path) = &self.path else {
            return;
        };
        let write = || -> std::io::Result<()> {
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir)?;
            }
            let tmp = path.with_extension("json.tmp");
            std::fs::write(&tmp, serde_json::to_vec_pretty(&self.record)?)?;
            std::fs::rename(&tmp, path)
        };
        // Without it `status` cannot see the bootstrap; the bootstrap itself goes on.
        if let Err(e) = write() {
            eprintln!("pipeline: warning: {}: {e}", path.display());
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if let Some(path) = &self.path {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// Now, Unix seconds.
pub fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// Set by SIGTERM, SIGINT or SIGHUP while a bootstrap runs.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn interrupted(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

const STOP_SIGNALS: [nix::sys::signal::Signal; 3] = [
    nix::sys::signal::Signal::SIGTERM,
    nix::sys::signal::Signal::SIGINT,
    nix::sys::signal::Signal::SIGHUP,
];

/// While it lives, SIGTERM, SIGINT and SIGHUP set [`INTERRUPTED`] instead of ending `up`, so
/// that `up` can stop its step first; dropped, each has its previous handling again. A signal
/// `up` was started ignoring (`nohup`) stays ignored.
struct CatchStop {
    previous: Vec<(nix::sys::signal::Signal, nix::sys::signal::SigAction)>,
}

impl CatchStop {
    fn new() -> CatchStop {
        use nix::sys::signal::{sigaction, SaFlags, SigAction, SigHandler, SigSet};
        INTERRUPTED.store(false, Ordering::SeqCst);
        let ours = SigAction::new(
            SigHandler::Handler(interrupted),
            SaFlags::SA_RESTART,
            SigSet::empty(),
        );
        let mut previous = Vec::new();
        for s in STOP_SIGNALS {
            // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
            match unsafe { sigaction(s, &ours) } {
                Ok(old) if old.handler() == SigHandler::SigIgn => {
                    // SAFETY: puts back the disposition just read (SIG_IGN).
                    let _ = unsafe { sigaction(s, &old) };
                }
                Ok(old) => previous.push((s, old)),
                Err(e) => eprintln!("pipeline: warning: cannot set the handling of {s}: {e}"),
            }
        }
        CatchStop { previous }
    }
}

impl Drop for CatchStop {
    fn drop(&mut self) {
        for (s, old) in &self.previous {
            // SAFETY: restores the disposition `up` had before (SIG_DFL, or a handler of its
            // own that was installed soundly).
            let _ = unsafe { nix::sys::signal::sigaction(*s, old) };
        }
    }
}

fn interrupted_error(what: &str) -> PipelineError {
    PipelineError::Run(format!(
        "{what}: interrupted (a signal to `up`, or `down`); what it started is stopped, and the \
         run did not start"
    ))
}

/// Runs one step as a process group of its own that dies with `up`, recorded; stops the group
/// if `up` is told to stop meanwhile.
fn step(recorder: &mut Recorder, what: &str, cmd: &mut Command) -> Result<(), PipelineError> {
    println!("pipeline: {what}");
    let up = std::process::id() as libc::pid_t;
    // SAFETY: between fork and exec the closure calls only prctl, getppid and raise, which are
    // async-signal-safe, and reads only a copied pid.
    unsafe {
        cmd.pre_exec(move || {
            // SIGTERM when `up` dies, however it dies; if it died already, at once.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != up {
                libc::raise(libc::SIGTERM);
            }
            Ok(())
        });
    }
    cmd.process_group(0);
    let mut child = cmd
        .spawn()
        .map_err(|e| PipelineError::Run(format!("{what}: cannot start {cmd:?}: {e}")))?;
    recorder.set(what, Some(child.id()));
    let group = nix::unistd::Pid::from_raw(child.id() as i32);
    loop {
        match child.try_wait() {
            // Asked to stop as it ended: the step is done, the bootstrap is not to go on.
            Ok(Some(_)) if INTERRUPTED.load(Ordering::SeqCst) => {
                return Err(interrupted_error(what));
            }
            Ok(Some(status)) if status.success() => return Ok(()),
            Ok(Some(status)) => {
                return Err(PipelineError::Run(format!("{what} failed ({status})")))
            }
            Ok(None) => {}
            Err(e) => return Err(PipelineError::Run(format!("{what}: {e}"))),
        }
        if INTERRUPTED.load(Ordering::SeqCst) {
            stop_group(group, &mut child);
            return Err(interrupted_error(what));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// How long a step's processes have to end after SIGTERM (the recorder finishing its file)
/// before SIGKILL.
const STEP_GRACE: Duration = Duration::from_secs(30);

fn stop_group(group: nix::unistd::Pid, child: &mut std::process::Child) {
    use nix::sys::signal::{killpg, Signal};
    println!("pipeline: stopping the bootstrap's processes (group {group})");
    let _ = killpg(group, Signal::SIGTERM);
    let _ = killpg(group, Signal::SIGCONT);
    let deadline = Instant::now() + STEP_GRACE;
    while Instant::now() < deadline {
        // The group is gone once no process is in it.
        if killpg(group, None).is_err() {
            break;
        }
        let _ = child.try_wait();
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = killpg(group, Signal::SIGKILL);
    let _ = child.wait();
}

/// Trains `task` on `recordings` and puts the model at `model` (atomically: running services
/// see only a complete file): `retrain`'s step.
pub fn train(
    c: &Config,
    bin_dir: &Path,
    task: echoloc_schemas::Task,
    recordings: &[PathBuf],
    model: &Path,
    reservoirs: u32,
) -> Result<(), PipelineError> {
    let mut untracked = Recorder::new(None);
    train_step(
        &mut untracked,
        c,
        bin_dir,
        task,
        recordings,
        model,
        reservoirs,
    )
}

fn train_step(
    recorder: &mut Recorder,
    c: &Config,
    bin_dir: &Path,
    task: echoloc_schemas::Task,
    recordings: &[PathBuf],
    model: &Path,
    reservoirs: u32,
) -> Result<(), PipelineError> {
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| PipelineError::Io { path: p, source }
    };
    let out = c.run_dir().join(format!("train-{task}"));
    std::fs::create_dir_all(&out).map_err(io(&out))?;
    let mut cmd = Command::new(bin_dir.join("trainer"));
    cmd.arg("train")
        .arg("--task")
        .arg(task.name())
        .args(recordings)
        .arg("--out-dir")
        .arg(&out)
        .arg("--reservoirs")
        .arg(reservoirs.to_string())
        .current_dir(&c.root);
    step(
        recorder,
        &format!("training the {task} model ({reservoirs} reservoirs)"),
        &mut cmd,
    )?;
    if let Some(dir) = model.parent() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let tmp = model.with_extension("safetensors.new");
    std::fs::copy(out.join(format!("{task}.safetensors")), &tmp).map_err(io(&tmp))?;
    std::fs::rename(&tmp, model).map_err(io(model))?;
    println!(
        "pipeline: {} written (report: {})",
        model.display(),
        out.join(format!("{task}-report.md")).display()
    );
    Ok(())
}

/// Checks that the bootstrap's recording at `rec` is whole, of `world` (by name or path: its
/// files), and holds at least `frames` frames and their truth: the data the `[bootstrap]`
/// settings were chosen for.
pub fn check_recording(rec: &Path, frames: u64, world: &str) -> Result<(), PipelineError> {
    let bad = |message: String| PipelineError::Run(format!("{}: {message}", rec.display()));
    let r = Recording::open(rec).map_err(|e| bad(e.to_string()))?;
    let counts = r.topics().map_err(|e| bad(e.to_string()))?;
    let count = |t: &str| counts.get(t).copied().unwrap_or(0);
    let (sensors, truth) = (
        count(&topic::sensors().mcap_topic()),
        count(&topic::truth().mcap_topic()),
    );
    let again = "remove it, and `up` records the training run again";
    if !r.is_complete() {
        return Err(bad(format!(
            "not a finished recording (cut short: {sensors} frames readable); {again}"
        )));
    }
    let wanted = echoloc_world::identity::WorldId::of_reference(world);
    let recorded = r
        .run_info()
        .ok()
        .and_then(|i| i.get("world").cloned())
        .map(|w| echoloc_world::identity::WorldId::of_reference(&w));
    if let Some(recorded) = recorded.filter(|r| !r.same_world(&wanted)) {
        return Err(bad(format!(
            "recorded in world '{}', and [bootstrap] is for world '{world}'{}; {again}",
            recorded.name,
            if recorded.name == wanted.name {
                " (the same name, other files)"
            } else {
                ""
            }
        )));
    }
    if sensors < frames || truth < frames {
        return Err(bad(format!(
            "holds {sensors} frames and {truth} truths, and [bootstrap] asks for {frames}: \
             models trained on it would not be the ones the settings were chosen for; {again}"
        )));
    }
    Ok(())
}

/// `up`'s bootstrap: records the training run `[bootstrap]` names if it is not there, checks
/// it, and trains every model the config names that is missing. Nothing if none is missing.
pub fn run(c: &Config, bin_dir: &Path) -> Result<(), PipelineError> {
    let missing: Vec<_> = c
        .services
        .iter()
        .filter_map(|s| s.reservoir())
        .filter(|r| !c.resolve(r.model).exists())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let Some(b) = &c.bootstrap else {
        return Err(PipelineError::Run(format!(
            "{}: model {} is missing and the config has no [bootstrap] to train it",
            c.path.display(),
            c.resolve(missing[0].model).display()
        )));
    };
    let _catch = CatchStop::new();
    let mut recorder = Recorder::new(Some(record_path(c)));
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
        step(
            &mut recorder,
            &format!(
                "no model yet: recording a training run ({} frames of world {})",
                b.frames, b.world
            ),
            &mut cmd,
        )?;
    }
    check_recording(&rec, b.frames, &b.world)?;
    for r in missing {
        train_step(
            &mut recorder,
            c,
            bin_dir,
            r.task,
            std::slice::from_ref(&rec),
            &c.resolve(r.model),
            b.reservoirs,
        )?;
    }
    // A stop asked for as the last step ended: the run does not start.
    if INTERRUPTED.load(Ordering::SeqCst) {
        return Err(interrupted_error("the bootstrap"));
    }
    Ok(())
}

/// `down` of a run whose `up` is bootstrapping: tells that `up` to stop (it stops its step's
/// processes and ends), and waits at most `timeout`. Whether there was one.
pub fn stop(c: &Config, timeout: Duration) -> Result<bool, PipelineError> {
    let Some(r) = current(c) else {
        return Ok(false);
    };
    let up = nix::unistd::Pid::from_raw(r.up_pid as i32);
    let _ = nix::sys::signal::kill(up, nix::sys::signal::Signal::SIGTERM);
    let _ = nix::sys::signal::kill(up, nix::sys::signal::Signal::SIGCONT);
    let deadline = Instant::now() + timeout;
    while r.alive() {
        if Instant::now() >= deadline {
            return Err(PipelineError::Run(format!(
                "`up` (pid {}) did not stop its bootstrap ({}) within {timeout:?}",
                r.up_pid, r.step
            )));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(true)
}
