//! A fleet's own record: every run `up` started for a fleet file, kept as it was made, so that
//! `status` and `down` find a run the file no longer lists (a robot removed while it ran) and
//! never say "not running" or "stopped" while it runs.
//!
//! The record is `<root>/run/fleets/<file name>-<hash of its path>.json`; `up` writes it once
//! the fleet's runs are started (the file's runs, and any recorded run that still runs), and
//! `down` writes what still runs after it stopped them (nothing: the record goes).

use crate::config::{Config, Member};
use crate::supervisor;
use crate::PipelineError;
use std::path::{Path, PathBuf};

/// One run of the record.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RecordedRun {
    /// Its template.
    pub template: PathBuf,
    /// The robot it is for; `None` for a run of the whole fleet.
    pub robot: Option<String>,
    /// The robot's place in the fleet when it was made (`{index}`).
    pub index: usize,
    /// The template's TOML with the fleet's values in ([`Member::filled`]).
    pub filled: String,
}

/// A fleet's record.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FleetRecord {
    /// The runs started for the fleet and not known to be stopped.
    pub runs: Vec<RecordedRun>,
}

/// Where the record of fleet file `fleet` is.
pub fn record_path(root: &Path, fleet: &Path) -> PathBuf {
    let canonical = std::fs::canonicalize(fleet).unwrap_or_else(|_| fleet.to_path_buf());
    let stem = fleet
        .file_stem()
        .map_or("fleet".into(), |s| s.to_string_lossy().into_owned());
    let hash = echoloc_schemas::shm::fnv1a(canonical.to_string_lossy().as_bytes());
    root.join("run/fleets")
        .join(format!("{stem}-{:08x}.json", hash as u32))
}

fn read(root: &Path, fleet: &Path) -> FleetRecord {
    std::fs::read_to_string(record_path(root, fleet))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

fn write(root: &Path, fleet: &Path, record: &FleetRecord) -> Result<(), PipelineError> {
    let path = record_path(root, fleet);
    let io = |source| PipelineError::Io {
        path: path.clone(),
        source,
    };
    if record.runs.is_empty() {
        return match std::fs::remove_file(&path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io(e)),
            _ => Ok(()),
        };
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(record).expect("a record serialises");
    std::fs::write(&tmp, text).map_err(io)?;
    std::fs::rename(&tmp, &path).map_err(io)
}

fn recorded(c: &Config) -> Option<RecordedRun> {
    let m = c.member.as_ref()?;
    Some(RecordedRun {
        template: c.path.clone(),
        robot: m.robot.clone(),
        index: m.index,
        filled: m.filled.clone(),
    })
}

/// Whether anything of run `c` runs: its supervisor or a service it started, or any process
/// on its prefix.
pub fn running(c: &Config) -> bool {
    let supervised = supervisor::read_state(c)
        .ok()
        .flatten()
        .is_some_and(|s| s.supervisor_alive() || !s.live_services().is_empty());
    supervised || supervisor::live_nodes(&c.iox_prefix()).is_ok_and(|l| !l.is_empty())
}

/// The runs of fleet file `fleet` that its record knows and the file (`current`, its runs
/// now) no longer lists, and that still run, made as they were made. With `current` one
/// robot's runs (`up --robot`), the other robots' count as not listed: they are kept if they
/// run.
pub fn removed_runs(
    root: &Path,
    fleet: &Path,
    current: &[Config],
) -> Result<Vec<Config>, PipelineError> {
    let mut out = Vec::new();
    for r in read(root, fleet).runs {
        let listed = current
            .iter()
            .any(|c| c.path == r.template && c.member.as_ref().is_some_and(|m| m.robot == r.robot));
        if listed {
            continue;
        }
        let member = Member {
            fleet: fleet.to_path_buf(),
            robot: r.robot.clone(),
            index: r.index,
            robots: Vec::new(),
            filled: String::new(),
            removed: true,
        };
        // One that cannot be made again (a record of another version) is said, and the
        // others go on being found.
        match Config::removed_member(&r.template, root, &r.filled, member) {
            Ok(c) if running(&c) => out.push(c),
            Ok(_) => {}
            Err(e) => eprintln!(
                "pipeline: warning: {}: a run the fleet's record keeps cannot be read: {e}",
                record_path(root, fleet).display()
            ),
        }
    }
    Ok(out)
}

/// `up`'s part: the record is the fleet's runs `started` (all of them, or one robot's), and any
/// other it knew that still runs.
pub fn record_started(root: &Path, fleet: &Path, started: &[Config]) -> Result<(), PipelineError> {
    let mut record = FleetRecord {
        runs: started.iter().filter_map(recorded).collect(),
    };
    for c in removed_runs(root, fleet, started)? {
        record.runs.extend(recorded(&c));
    }
    write(root, fleet, &record)
}

/// `down`'s part: the record keeps only the runs of `all` (the file's and the removed ones
/// `down` was given) that still run.
pub fn record_stopped(root: &Path, fleet: &Path, all: &[Config]) -> Result<(), PipelineError> {
    let mut record = read(root, fleet);
    record.runs.retain(|r| {
        all.iter()
            .find(|c| c.path == r.template && c.member.as_ref().is_some_and(|m| m.robot == r.robot))
            .is_none_or(running)
    });
    write(root, fleet, &record)
}
