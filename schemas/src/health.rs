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
    /// No supervisor runs this prefix (its processes were started by hand).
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

fn read_file(iox_prefix: &str, now_unix_ns: u64) -> Result<Supervision, String> {
    let p = path(iox_prefix);
    let bytes = match std::fs::read(&p) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Supervision::None),
        Err(e) => return Err(format!("{}: {e}", p.display())),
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
        std::fs::remove_file(path(&prefix)).unwrap();
    }
}
