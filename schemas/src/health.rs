//! A run's health as its supervisor judges it, for the processes of the run: the supervisor
//! writes it to the run's shared memory ([`path`]) every time it writes its state (at least
//! every second), and the predictions' exporter puts it on Zenoh for machines without the run's
//! files. `status` reads the supervisor's state file itself; this is the part of it that a
//! process on the run's prefix may need, with nothing of the supervisor's own bookkeeping.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Duration;

/// Version of [`RunHealth`]'s layout.
pub const VERSION: u32 = 1;

/// How old the supervisor's last word may be before it is taken as not responding: it writes
/// at least every second.
pub const STALE: Duration = Duration::from_secs(5);

/// One service of the run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceHealth {
    /// Its name in the config.
    pub name: String,
    /// What it is doing, in `status`'s one word (`healthy`, `waiting`, `disk full`, `failed`…).
    pub state: String,
    /// Why, where the state has a reason.
    pub reason: Option<String>,
    /// Its restarts so far.
    pub restarts: u32,
    /// How its last process ended, if one did (`exit 1`, `signal 9`).
    pub last_exit: Option<String>,
}

/// The run's services, as the supervisor judged them at `written_unix_ns`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunHealth {
    /// [`VERSION`].
    pub version: u32,
    /// When the supervisor wrote it (Unix ns).
    pub written_unix_ns: u64,
    /// The config the supervisor runs.
    pub config: String,
    /// Whether the run is being stopped.
    pub stopping: bool,
    /// Per service, in start order.
    pub services: Vec<ServiceHealth>,
}

/// Where the health of the run with iceoryx2 prefix `iox_prefix` is.
pub fn path(iox_prefix: &str) -> PathBuf {
    crate::shm::path(iox_prefix, "supervisor.health.json")
}

/// Writes `health` for the run's processes (whole or not at all: written aside, then renamed),
/// readable by this user only, as the rest of the run's shared memory.
pub fn write(iox_prefix: &str, health: &RunHealth) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let p = path(iox_prefix);
    let tmp = p.with_extension("json.tmp");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)?;
    f.write_all(&serde_json::to_vec(health).expect("the health serialises"))?;
    drop(f);
    std::fs::rename(&tmp, &p)
}

/// What a process of the run knows of the run's supervisor.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "supervisor", rename_all = "kebab-case")]
pub enum Supervision {
    /// The supervisor's word is current.
    Running {
        /// Its word.
        run: RunHealth,
    },
    /// The supervisor's last word is older than [`STALE`]: it is stopped, hung or gone, and
    /// the services' states are what they were then.
    NotResponding {
        /// Seconds since its last word.
        silent_s: f64,
        /// Its last word.
        run: RunHealth,
    },
    /// No supervisor has written this prefix's health: its processes were started by hand
    /// (or the file was removed).
    None,
    /// The supervisor's word cannot be read: why.
    Unreadable {
        /// The file and what is wrong with it.
        error: String,
    },
}

/// Reads the run's health as of `now_unix_ns`; a file that is not one is
/// [`Supervision::Unreadable`], naming it.
pub fn read(iox_prefix: &str, now_unix_ns: u64) -> Supervision {
    read_file(iox_prefix, now_unix_ns).unwrap_or_else(|error| Supervision::Unreadable { error })
}

/// The most a run's health may take (a few hundred bytes a service).
pub const MAX_BYTES: u64 = 1 << 20;

/// The file's bytes, if it is there: only a regular file of this user's, not followed through
/// a link and not waited on (`/dev/shm` is every user's to write in: a FIFO or a link put there
/// must not hang or feed the reader).
fn read_bytes(p: &std::path::Path) -> Result<Option<Vec<u8>>, String> {
    use std::io::Read;
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
    let bad = |what: String| format!("{}: {what}", p.display());
    let f = match std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(p)
    {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(bad(format!("{e} (expected the supervisor's file)"))),
    };
    let m = f.metadata().map_err(|e| bad(e.to_string()))?;
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    if !m.file_type().is_file() || m.uid() != me {
        return Err(bad(format!(
            "not a regular file of this user (uid {me}): not the supervisor's"
        )));
    }
    if m.len() > MAX_BYTES {
        return Err(bad(format!(
            "{} bytes, more than a run's health ({MAX_BYTES})",
            m.len()
        )));
    }
    let mut bytes = Vec::new();
    f.take(MAX_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| bad(e.to_string()))?;
    Ok(Some(bytes))
}

fn read_file(iox_prefix: &str, now_unix_ns: u64) -> Result<Supervision, String> {
    let p = path(iox_prefix);
    let Some(bytes) = read_bytes(&p)? else {
        return Ok(Supervision::None);
    };
    let run: RunHealth = serde_json::from_slice(&bytes).map_err(|e| {
        format!(
            "{}: not a run's health of version {VERSION} ({e})",
            p.display()
        )
    })?;
    if run.version != VERSION {
        return Err(format!(
            "{}: a run's health of version {}, this build reads version {VERSION}",
            p.display(),
            run.version
        ));
    }
    let ahead = Duration::from_nanos(run.written_unix_ns.saturating_sub(now_unix_ns));
    if ahead > STALE {
        return Err(format!(
            "{}: written {:.0} s from now: the clock went back, or it is not the supervisor's",
            p.display(),
            ahead.as_secs_f64()
        ));
    }
    let silent = Duration::from_nanos(now_unix_ns.saturating_sub(run.written_unix_ns));
    Ok(if silent > STALE {
        Supervision::NotResponding {
            silent_s: silent.as_secs_f64(),
            run,
        }
    } else {
        Supervision::Running { run }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(written_unix_ns: u64) -> RunHealth {
        RunHealth {
            version: VERSION,
            written_unix_ns,
            config: "deploy/sim.toml".into(),
            stopping: false,
            services: vec![ServiceHealth {
                name: "reservoir-locations".into(),
                state: "disk full".into(),
                reason: Some("recordings: no space".into()),
                restarts: 2,
                last_exit: Some("exit 74".into()),
            }],
        }
    }

    #[test]
    fn the_health_reads_back_as_written_and_an_old_one_is_a_supervisor_not_responding() {
        let prefix = format!("health_test_{}_", std::process::id());
        assert_eq!(read(&prefix, 0), Supervision::None);
        let t = 1_000_000_000_000;
        write(&prefix, &run(t)).unwrap();
        assert_eq!(read(&prefix, t + 1), Supervision::Running { run: run(t) });
        let later = t + STALE.as_nanos() as u64 + 1_000_000_000;
        let Supervision::NotResponding { silent_s, .. } = read(&prefix, later) else {
            panic!("not a silent supervisor");
        };
        assert!((silent_s - 6.0).abs() < 1e-6, "{silent_s}");
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(path(&prefix))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600);
        std::fs::write(path(&prefix), b"{\"version\": 2}").unwrap();
        let Supervision::Unreadable { error: e } = read(&prefix, t) else {
            panic!("a file of another version read");
        };
        assert!(
            e.contains("supervisor.health.json") && e.contains("version"),
            "{e}"
        );
        // From the future: not taken for a live supervisor's word.
        write(&prefix, &run(u64::MAX)).unwrap();
        let Supervision::Unreadable { error: e } = read(&prefix, t) else {
            panic!("a file from the future read");
        };
        assert!(e.contains("from now"), "{e}");
        std::fs::remove_file(path(&prefix)).unwrap();
    }

    #[test]
    fn a_fifo_a_link_or_a_huge_file_in_its_place_is_refused_without_waiting() {
        let prefix = format!("health_trap_{}_", std::process::id());
        let p = path(&prefix);
        let unreadable = |what: &str| {
            let Supervision::Unreadable { error } = read(&prefix, 0) else {
                panic!("{what} read as a run's health");
            };
            error
        };
        let fifo = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(fifo.as_ptr(), 0o600) }, 0);
        assert!(unreadable("a FIFO").contains("not a regular file"));
        std::fs::remove_file(&p).unwrap();
        std::os::unix::fs::symlink("/dev/zero", &p).unwrap();
        unreadable("a link");
        std::fs::remove_file(&p).unwrap();
        std::fs::write(&p, vec![b' '; MAX_BYTES as usize + 1]).unwrap();
        assert!(unreadable("a huge file").contains("bytes"));
        std::fs::remove_file(&p).unwrap();
    }
}
