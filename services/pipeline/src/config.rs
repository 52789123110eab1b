//! The pipeline config: which services run, in which order, with which arguments.

use crate::PipelineError;
use std::path::{Path, PathBuf};

/// Binaries a service may run (all built by `cargo build --release --bins`).
pub const KNOWN_BINARIES: &[&str] = &[
    "epuck-sim",
    "epuck-bridge",
    "replay",
    "downsampler",
    "reservoir",
    "recorder",
    "monitor",
];

/// When a service that exits is started again.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// Whenever it exits.
    Always,
    /// When it exits with an error or a signal (a finished finite run stays finished).
    OnFailure,
    /// Never.
    Never,
}

/// One service of the graph.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Service {
    /// Its name (unique; used by `logs` and `status`).
    pub name: String,
    /// The binary, one of [`KNOWN_BINARIES`].
    pub bin: String,
    /// Its arguments. `{run_dir}` and `{time}` (Unix seconds at `up`) are substituted.
    #[serde(default)]
    pub args: Vec<String>,
    /// When to restart it.
    #[serde(default = "default_restart")]
    pub restart: Restart,
    /// For `reservoir` services: the task and the model file (passed as `--model`); a missing
    /// model is trained by the bootstrap on `up`, and `retrain` replaces it.
    pub task: Option<String>,
    /// The model file of a `reservoir` service.
    pub model: Option<PathBuf>,
}

fn default_restart() -> Restart {
    Restart::OnFailure
}

/// How `up` makes the models a fresh clone lacks: a simulated training recording, then the
/// trainer.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bootstrap {
    /// World of the training run.
    pub world: String,
    /// Raw frames to record.
    pub frames: u64,
    /// Seed of the training run.
    #[serde(default = "one")]
    pub seed: u64,
    /// Where the training recording goes.
    pub recording: PathBuf,
    /// Random reservoirs the trainer evaluates (the model is the first one's).
    #[serde(default = "three")]
    pub reservoirs: u32,
}

fn one() -> u64 {
    1
}
fn three() -> u32 {
    3
}

/// A whole pipeline config.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// iceoryx2 prefix of this pipeline's services (isolates it from other runs).
    pub prefix: String,
    /// Where the supervisor keeps its state and the services' logs.
    pub run_dir: PathBuf,
    /// How to make missing models (absent: a missing model is an error).
    pub bootstrap: Option<Bootstrap>,
    /// The services, in start order (`down` stops them in reverse).
    #[serde(rename = "service")]
    pub services: Vec<Service>,
    /// Where the config file is (not in the file).
    #[serde(skip)]
    pub path: PathBuf,
    /// The repository root that relative paths are taken from (not in the file).
    #[serde(skip)]
    pub root: PathBuf,
}

impl Config {
    /// Reads and checks a config; relative paths are taken from `root`.
    pub fn load(path: &Path, root: &Path) -> Result<Config, PipelineError> {
        let bad = |message: String| PipelineError::Config {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        let mut c: Config = toml::from_str(&text).map_err(|e| bad(e.to_string()))?;
        c.path = path.to_path_buf();
        c.root = root.to_path_buf();
        if c.services.is_empty() {
            return Err(bad("no [[service]]: nothing to run".into()));
        }
        if c.prefix.is_empty()
            || !c
                .prefix
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '_')
        {
            return Err(bad(format!(
                "prefix '{}': expected letters, digits and '_'",
                c.prefix
            )));
        }
        let mut names = std::collections::HashSet::new();
        for s in &c.services {
            if !names.insert(s.name.as_str()) {
                return Err(bad(format!("service '{}' is defined twice", s.name)));
            }
            if !KNOWN_BINARIES.contains(&s.bin.as_str()) {
                return Err(bad(format!(
                    "service '{}': unknown binary '{}' (expected one of {})",
                    s.name,
                    s.bin,
                    KNOWN_BINARIES.join(", ")
                )));
            }
            match (s.bin.as_str(), &s.task, &s.model) {
                ("reservoir", Some(task), Some(_)) => {
                    task.parse::<echoloc_schemas::Task>()
                        .map_err(|e| bad(format!("service '{}': {e}", s.name)))?;
                }
                ("reservoir", _, _) => {
                    return Err(bad(format!(
                        "service '{}': a reservoir service needs `task` and `model`",
                        s.name
                    )))
                }
                (_, None, None) => {}
                _ => {
                    return Err(bad(format!(
                        "service '{}': `task` and `model` are for reservoir services",
                        s.name
                    )))
                }
            }
        }
        Ok(c)
    }

    /// A path of the config, resolved against the repository root.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.root.join(p)
        }
    }

    /// The run directory.
    pub fn run_dir(&self) -> PathBuf {
        self.resolve(&self.run_dir)
    }

    /// A service by name.
    pub fn service(&self, name: &str) -> Result<&Service, PipelineError> {
        self.services
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| PipelineError::Config {
                path: self.path.clone(),
                message: format!(
                    "no service '{name}' (services: {})",
                    self.services
                        .iter()
                        .map(|s| s.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            })
    }

    /// The command line of a service: its binary and arguments, placeholders substituted.
    pub fn command(&self, s: &Service, bin_dir: &Path, time: u64) -> (PathBuf, Vec<String>) {
        let run_dir = self.run_dir().display().to_string();
        let mut args: Vec<String> = s
            .args
            .iter()
            .map(|a| {
                a.replace("{run_dir}", &run_dir)
                    .replace("{time}", &time.to_string())
            })
            .collect();
        if let Some(m) = &s.model {
            args.push("--model".into());
            args.push(self.resolve(m).display().to_string());
        }
        (bin_dir.join(&s.bin), args)
    }
}
