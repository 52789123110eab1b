//! Helpers for tests that start the real binaries: each with its own iceoryx2 prefix, bounded
//! waits for log lines and exits, and children killed on drop.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Sends signal `sig` (a `libc::SIG*`) to process `pid`; a process already gone (or its pid
/// reused by another user's) is fine.
pub fn send_signal(pid: i32, sig: i32) {
    use nix::sys::signal::{kill, Signal};
    assert!(pid > 0, "pid {pid} is not one process's");
    let sig = Signal::try_from(sig).expect("a signal number");
    match kill(nix::unistd::Pid::from_raw(pid), sig) {
        Ok(()) | Err(nix::errno::Errno::ESRCH | nix::errno::Errno::EPERM) => {}
        Err(e) => panic!("kill({pid}, {sig}): {e}"),
    }
}

/// `pipeline --root <root_dir> --bin-dir <the built binaries> ARGS`.
pub fn pipeline(root_dir: &Path, args: &[&str]) -> Command {
    let mut cmd = Command::new(bin("pipeline"));
    cmd.arg("--root")
        .arg(root_dir)
        .arg("--bin-dir")
        .arg(bin("pipeline").parent().unwrap())
        .args(args);
    cmd
}

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// A release binary of the workspace (built by deploy/setup, which deploy/test runs first).
pub fn bin(name: &str) -> PathBuf {
    // target/release/deps/<test> → target/release/<name>
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().parent().unwrap();
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the binaries first (deploy/setup or cargo build --release --bins)",
        path.display()
    );
    path
}

/// A unique iceoryx2 prefix for one test (`.0`, for `--iox-prefix`; [`Prefix::name`] is the
/// pipeline config's `prefix`); removes the test's leftover files on drop.
pub struct Prefix(pub String);

impl Prefix {
    pub fn new(test: &str) -> Prefix {
        static N: AtomicU32 = AtomicU32::new(0);
        let short: String = test
            .chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .take(12)
            .collect();
        Prefix(format!(
            "et{}{}{}_",
            std::process::id(),
            short,
            N.fetch_add(1, Ordering::Relaxed)
        ))
    }

    /// The config's `prefix` of this run (the iceoryx2 prefix without its `_`).
    pub fn name(&self) -> &str {
        self.0.trim_end_matches('_')
    }

    /// The run's files in /dev/shm now.
    pub fn shm_files(&self) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&self.0))
            .collect()
    }
}

impl Drop for Prefix {
    fn drop(&mut self) {
        echoloc_pipeline::supervisor::remove_prefix_files(&self.0);
    }
}

/// A child process whose stderr (and stdout) are collected; killed on drop.
pub struct Proc {
    pub name: String,
    child: Option<Child>,
    stderr: Arc<Mutex<String>>,
    stdout: Arc<Mutex<String>>,
}

fn collect(r: impl Read + Send + 'static, into: Arc<Mutex<String>>) {
    std::thread::spawn(move || {
        let mut lines = BufReader::new(r).lines();
        while let Some(Ok(l)) = lines.next() {
            let mut s = into.lock().unwrap();
            s.push_str(&l);
            s.push('\n');
        }
    });
}

impl Proc {
    pub fn spawn(mut cmd: Command) -> Proc {
        let name = format!("{:?}", cmd.get_program());
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .env("RUST_LOG", "info")
            .env_remove("ECHOLOC_IOX_PREFIX");
        let mut child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        let stderr = Arc::new(Mutex::new(String::new()));
        let stdout = Arc::new(Mutex::new(String::new()));
        collect(child.stderr.take().unwrap(), stderr.clone());
        collect(child.stdout.take().unwrap(), stdout.clone());
        Proc {
            name,
            child: Some(child),
            stderr,
            stdout,
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    pub fn stdout(&self) -> String {
        self.stdout.lock().unwrap().clone()
    }

    /// Waits until stderr contains `needle`; panics with the log after `timeout`.
    pub fn wait_for(&mut self, needle: &str, timeout: Duration) {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if self.stderr().contains(needle) {
                return;
            }
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(50)); // let the reader catch up
                panic!(
                    "{} exited ({status}) before printing {needle:?}:\n{}",
                    self.name,
                    self.stderr()
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        panic!(
            "{} did not print {needle:?} within {timeout:?}:\n{}",
            self.name,
            self.stderr()
        );
    }

    pub fn signal(&self, sig: i32) {
        send_signal(self.pid(), sig);
    }

    /// Waits for the exit; panics (after killing it) if it takes longer than `timeout`.
    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(50)); // let the readers drain the pipes
                self.child = None;
                return status;
            }
            if start.elapsed() > timeout {
                let _ = self.child.as_mut().unwrap().kill();
                panic!(
                    "{} did not exit within {timeout:?}:\n{}",
                    self.name,
                    self.stderr()
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Runs a command to completion (bounded), returning (status, stdout, stderr).
pub fn run(cmd: Command, timeout: Duration) -> (ExitStatus, String, String) {
    let mut p = Proc::spawn(cmd);
    let status = p.wait(timeout);
    (status, p.stdout(), p.stderr())
}

/// `recorder` for `prefix` into `out`, ready to receive.
pub fn start_recorder(prefix: &Prefix, out: &Path, extra: &[&str]) -> Proc {
    let mut cmd = Command::new(bin("recorder"));
    cmd.arg("--out")
        .arg(out)
        .arg("--iox-prefix")
        .arg(&prefix.0)
        .args(extra);
    let mut p = Proc::spawn(cmd);
    p.wait_for("recorder ready", Duration::from_secs(20));
    p
}

/// Binary `bin_name` of the workspace on `prefix`, with `args`.
pub fn stage(prefix: &Prefix, bin_name: &str, args: &[&str]) -> Proc {
    let mut cmd = Command::new(bin(bin_name));
    cmd.arg("--iox-prefix").arg(&prefix.0).args(args);
    Proc::spawn(cmd)
}

/// `epuck-sim` for `prefix` with `args`.
pub fn sim(prefix: &Prefix, args: &[&str]) -> Command {
    let mut cmd = Command::new(bin("epuck-sim"));
    cmd.arg("--iox-prefix").arg(&prefix.0).args(args);
    cmd
}

/// How one topic of a recording in segments accounts for a stream's `seq`s.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Accounting {
    /// Distinct seqs recorded.
    pub recorded: u64,
    /// Seqs the recorders counted missing (their `gap` metadata).
    pub counted_missing: u64,
    /// Seqs in the range neither recorded nor counted: must be none.
    pub uncounted: Vec<u64>,
    /// Seqs counted missing that were recorded after all: must be none.
    pub false_gaps: Vec<u64>,
    /// Identical repeats across segments.
    pub duplicates: u64,
}

/// Accounts for every seq in `range` of `topic` in the recording `segments`.
pub fn account<T: echoloc_schemas::Message>(
    segments: &[PathBuf],
    topic: &echoloc_schemas::Topic<T>,
    range: std::ops::RangeInclusive<u64>,
) -> Accounting {
    use echoloc_schemas::recording::{read_segments, Recording};
    let read = read_segments(segments, topic).unwrap();
    let seen: std::collections::HashSet<u64> = read.messages.iter().map(|m| m.seq()).collect();
    let mut missing = std::collections::HashSet::new();
    let mut counted = 0;
    for p in segments {
        for (name, m) in Recording::open(p).unwrap().metadata().unwrap() {
            if name != "gap" || m.get("topic").map(String::as_str) != Some(topic.name()) {
                continue;
            }
            let first: u64 = m["first_missing"].parse().unwrap();
            let n: u64 = m["missing"].parse().unwrap();
            counted += n;
            missing.extend(first..first + n);
        }
    }
    Accounting {
        recorded: seen.len() as u64,
        counted_missing: counted,
        uncounted: range
            .clone()
            .filter(|s| !seen.contains(s) && !missing.contains(s))
            .collect(),
        false_gaps: missing
            .iter()
            .copied()
            .filter(|s| seen.contains(s))
            .collect(),
        duplicates: read.duplicates,
    }
}

/// The last line of `text` containing `needle`.
pub fn line_with<'a>(text: &'a str, needle: &str) -> Option<&'a str> {
    text.lines().rev().find(|l| l.contains(needle))
}

/// The progress snapshot of service `name` on `prefix`, if its record exists.
pub fn progress(prefix: &Prefix, name: &str) -> Option<echoloc_schemas::progress::Snapshot> {
    let config = echoloc_schemas::bus::config(Some(&prefix.0)).unwrap();
    echoloc_schemas::progress::Reader::open(&config, name)
        .unwrap()
        .and_then(|r| r.snapshot())
}

/// Messages service `name` has sent on `topic` so far (0 if none or no record).
pub fn sent(prefix: &Prefix, name: &str, topic: &str) -> u64 {
    progress(prefix, name)
        .and_then(|s| {
            s.port(echoloc_schemas::progress::Direction::Output, topic)
                .map(|p| p.count)
        })
        .unwrap_or(0)
}

/// Waits until `ok` holds, checking every 50 ms; panics naming `what` after `timeout`.
pub fn wait_until(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ok() {
        assert!(start.elapsed() < timeout, "{what}: not within {timeout:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A small locations model (d_t 10) trained on a short simulated p2 run.
pub fn model(dir: &Path) -> (PathBuf, PathBuf) {
    model_of(dir, "p2", 2000)
}

/// [`model`] in `world`, from a recording of `frames` frames (seed 3).
#[allow(dead_code)]
pub fn model_of(dir: &Path, world: &str, frames: u64) -> (PathBuf, PathBuf) {
    model_with(dir, world, frames, &[])
}

/// [`model_of`] with more `trainer train` flags (another reservoir).
#[allow(dead_code)]
pub fn model_with(dir: &Path, world: &str, frames: u64, flags: &[&str]) -> (PathBuf, PathBuf) {
    let rec = dir.join("train.mcap");
    let frames = frames.to_string();
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args([
        "--world", world, "--frames", &frames, "--seed", "3", "--out",
    ])
    .arg(&rec);
    let (status, _, stderr) = run(cmd, Duration::from_secs(180));
    assert!(status.success(), "{stderr}");
    let out = dir.join("models");
    let mut cmd = Command::new(bin("trainer"));
    cmd.args([
        "train",
        "--task",
        "locations",
        "--reservoirs",
        "1",
        "--neurons",
        "100",
        // The pipeline tests downsample by 10 whatever the robot (the SINAR defaults are
        // d_t 50 and least squares, too few steps for a short recording).
        "--d-t",
        "10",
        "--readout",
        "ridge",
    ])
    .args(flags)
    .arg("--out-dir")
    .arg(&out)
    .arg(&rec);
    let (status, _, stderr) = run(cmd, Duration::from_secs(180));
    assert!(status.success(), "{stderr}");
    (out.join("locations.safetensors"), rec)
}

/// The port `viz` says it listens on, from its log in the run directory `run_dir`.
#[allow(dead_code)]
pub fn viz_port(run_dir: &Path, timeout: Duration) -> u16 {
    let mut port = None;
    wait_until("viz listening", timeout, || {
        let log = std::fs::read_to_string(run_dir.join("logs/viz.log")).unwrap_or_default();
        port = line_with(&log, "listening on ws://")
            .and_then(|l| l.rsplit(':').next())
            .and_then(|p| p.trim().parse().ok());
        port.is_some()
    });
    port.unwrap()
}

/// The Python with the independent checkers (`deploy/pyenv` makes it on first use).
#[allow(dead_code)]
pub fn python() -> String {
    let (st, so, se) = run(
        Command::new(root().join("deploy/pyenv")),
        Duration::from_secs(600),
    );
    assert!(st.success(), "deploy/pyenv: {se}");
    so.trim().to_string()
}

/// Runs the independent Foxglove client (tests/viz_client.py) against viz on `port` for
/// `seconds`: its exit status, stdout (a JSON report) and stderr.
#[allow(dead_code)]
pub fn viz_client(
    port: u16,
    seconds: u32,
    extra: &[&str],
    timeout: Duration,
) -> (ExitStatus, String, String) {
    let mut client = Command::new(python());
    client
        .arg(root().join("tests/viz_client.py"))
        .arg(format!("ws://127.0.0.1:{port}"))
        .arg(seconds.to_string())
        .args(extra);
    run(client, timeout)
}

/// Every downsampled frame of the recording has exactly one prediction, and the live
/// predictions equal the trainer's offline ones of the same model on the recorded raw frames.
pub fn assert_live_equals_offline(model: &Path, recording: &Path, raw_frames: usize) {
    let rec = echoloc_schemas::recording::Recording::open(recording).unwrap();
    assert!(rec.is_complete());
    let ds: Vec<echoloc_schemas::SensorFrame> =
        rec.read(&echoloc_schemas::topic::downsampled(10)).unwrap();
    let live: Vec<echoloc_schemas::Prediction> = rec
        .read(&echoloc_schemas::topic::prediction(
            echoloc_schemas::Task::Locations,
        ))
        .unwrap();
    assert_eq!(ds.len(), raw_frames / 10);
    assert_eq!(live.len(), ds.len(), "one prediction per downsampled frame");
    for (k, p) in live.iter().enumerate() {
        assert_eq!(p.seq, k as u64, "no gap in the predictions");
        assert_eq!(p.frame_seq, ds[k].seq * 10 + 9);
    }
    let offline = echoloc_trainer::eval(model, recording).unwrap();
    assert_eq!(offline.predictions.len(), live.len());
    for (k, p) in live.iter().enumerate() {
        assert_eq!(p.frame_seq, offline.frame_seqs[k], "block {k}");
        assert_eq!(
            p.winner, offline.predictions[k],
            "block {k}: live and offline classes differ"
        );
        for (c, s) in offline.scores[k].iter().enumerate() {
            assert!(
                (p.scores[c] - s).abs() <= 1e-6 * (1.0 + s.abs()),
                "block {k} class {c}"
            );
        }
    }
}

/// `pipeline down CONFIG` when dropped, however the test ends: a fleet's detached supervisors
/// and services stop before the test's temporary root goes.
#[allow(dead_code)]
pub struct DownOnDrop<'a>(pub &'a Path, pub &'a str);

impl Drop for DownOnDrop<'_> {
    fn drop(&mut self) {
        let _ = run(
            pipeline(self.0, &["down", self.1]),
            Duration::from_secs(180),
        );
    }
}

/// The lowest port the kernel hands out on its own (to a socket bound to port 0, or as an
/// outgoing connection's source port): `/proc/sys/net/ipv4/ip_local_port_range`.
fn ephemeral_low() -> u16 {
    std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(32768)
}

/// The first of `n` consecutive TCP ports on localhost, free now and below the kernel's
/// ephemeral range, for a test whose listener must keep one port across restarts (or a fleet's
/// `port` + 1 … `port` + n), where it cannot bind port 0 and say which it took. A port the
/// kernel picks for someone else (another test's outgoing connection) is never one of these,
/// and each call in this process gets other ports than the calls before it.
pub fn fixed_ports(n: u16) -> u16 {
    use std::sync::atomic::{AtomicU16, Ordering};
    static NEXT: AtomicU16 = AtomicU16::new(0);
    let top = ephemeral_low().clamp(11_000, 32_768);
    let span = top - 10_000;
    // Another checkout's tests start elsewhere in the range.
    let offset = (std::process::id() % u32::from(span)) as u16;
    for _ in 0..2000 {
        let k = NEXT.fetch_add(n + 1, Ordering::Relaxed);
        let base = 10_000 + (offset.wrapping_add(k)) % (span - n - 1);
        let free = (0..=n).all(|i| std::net::TcpListener::bind(("127.0.0.1", base + i)).is_ok());
        if free {
            return base;
        }
    }
    panic!("no {n} consecutive free ports below the ephemeral range");
}

/// The endpoint a Zenoh bridge started with `--listen tcp/127.0.0.1:0` took (its
/// "listening on" line), waiting for it.
pub fn listening(p: &mut Proc) -> String {
    p.wait_for("listening on tcp/", Duration::from_secs(60));
    p.stderr()
        .lines()
        .find_map(|l| l.split("listening on ").nth(1))
        .and_then(|rest| rest.split_whitespace().next())
        .expect("a listening line")
        .to_string()
}

/// The processes of a run: its supervisor and each service it started that runs now (the
/// run's `state.json`).
pub fn run_pids(run_dir: &Path) -> Vec<u32> {
    let text = std::fs::read_to_string(run_dir.join("state.json"))
        .unwrap_or_else(|e| panic!("{}: {e}", run_dir.join("state.json").display()));
    let state: echoloc_pipeline::supervisor::State = serde_json::from_str(&text).unwrap();
    std::iter::once(state.supervisor_pid)
        .chain(state.services.iter().filter_map(|s| s.pid))
        .collect()
}

/// The TCP addresses process `pid` listens on: its sockets (`/proc/<pid>/fd`) in the LISTEN
/// state of `/proc/net/tcp` and `tcp6`.
pub fn tcp_listeners(pid: u32) -> Vec<std::net::SocketAddr> {
    let inodes: std::collections::HashSet<u64> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .map(|d| {
            d.filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
                .filter_map(|l| {
                    let l = l.to_string_lossy().into_owned();
                    l.strip_prefix("socket:[")?.strip_suffix(']')?.parse().ok()
                })
                .collect()
        })
        .unwrap_or_default();
    let mut out = Vec::new();
    for (file, v6) in [("/proc/net/tcp", false), ("/proc/net/tcp6", true)] {
        let Ok(text) = std::fs::read_to_string(file) else {
            continue;
        };
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            let (Some(local), Some(state), Some(inode)) = (f.get(1), f.get(3), f.get(9)) else {
                continue;
            };
            if *state != "0A" || !inode.parse().is_ok_and(|i: u64| inodes.contains(&i)) {
                continue;
            }
            let (ip, port) = local.split_once(':').unwrap();
            let port = u16::from_str_radix(port, 16).unwrap();
            // The kernel prints each 32-bit word of the address in host (little-endian) order.
            let words: Vec<u32> = (0..ip.len() / 8)
                .map(|k| {
                    u32::from_str_radix(&ip[8 * k..8 * k + 8], 16)
                        .unwrap()
                        .swap_bytes()
                })
                .collect();
            let ip: std::net::IpAddr = if v6 {
                let mut b = [0u8; 16];
                for (k, w) in words.iter().enumerate() {
                    b[4 * k..4 * k + 4].copy_from_slice(&w.to_be_bytes());
                }
                std::net::Ipv6Addr::from(b).into()
            } else {
                std::net::Ipv4Addr::from(words[0]).into()
            };
            out.push(std::net::SocketAddr::new(ip, port));
        }
    }
    out
}

/// Panics naming any process of the runs in `run_dirs` that listens beyond loopback.
pub fn assert_only_loopback_listeners(run_dirs: &[PathBuf]) {
    let mut seen = 0;
    for dir in run_dirs {
        for pid in run_pids(dir) {
            for addr in tcp_listeners(pid) {
                seen += 1;
                assert!(
                    addr.ip().is_loopback(),
                    "pid {pid} of {} listens on {addr}, beyond loopback",
                    dir.display()
                );
            }
        }
    }
    assert!(
        seen > 0,
        "no listener at all in {run_dirs:?}: the check saw nothing"
    );
}
