//! Helpers for tests that start the real binaries: each with its own iceoryx2 prefix, bounded
//! waits for log lines and exits, and children killed on drop.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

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

/// A unique iceoryx2 prefix for one test; removes the test's leftover shared memory on drop.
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
            "et{}_{}{}_",
            std::process::id(),
            short,
            N.fetch_add(1, Ordering::Relaxed)
        ))
    }
}

impl Drop for Prefix {
    fn drop(&mut self) {
        if let Ok(rd) = std::fs::read_dir("/dev/shm") {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.0) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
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
        unsafe { libc::kill(self.pid(), sig) };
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

/// `epuck-sim` for `prefix` with `args`.
pub fn sim(prefix: &Prefix, args: &[&str]) -> Command {
    let mut cmd = Command::new(bin("epuck-sim"));
    cmd.arg("--iox-prefix").arg(&prefix.0).args(args);
    cmd
}
