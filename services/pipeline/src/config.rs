//! The pipeline config: which services run, in which order, with which arguments.

use crate::PipelineError;
use std::path::{Path, PathBuf};

/// The binaries a service may run (all built by `cargo build --release --bins`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Bin {
    /// The MuJoCo simulator: publishes sensors and truth.
    EpuckSim,
    /// A real e-puck2: publishes sensors.
    EpuckBridge,
    /// A recording played back: publishes sensors (and truth, if recorded).
    Replay,
    /// Block means of the raw stream.
    Downsampler,
    /// An inference service.
    Reservoir,
    /// Records every topic.
    Recorder,
    /// Shows the figures (an observer: never waited for).
    Monitor,
    /// Serves the run to Foxglove (an observer, like the monitor).
    Viz,
    /// `zenoh-bridge export`: the run's sensors and truth onto Zenoh (a consumer of both), or
    /// with `--prediction TASK` its predictions.
    ZenohExport,
    /// `zenoh-bridge import`: a remote robot's sensors and truth, as this run's source, or with
    /// `--prediction TASK` its predictions.
    ZenohImport,
}

impl Bin {
    /// Every binary.
    pub const ALL: [Bin; 10] = [
        Bin::EpuckSim,
        Bin::EpuckBridge,
        Bin::Replay,
        Bin::Downsampler,
        Bin::Reservoir,
        Bin::Recorder,
        Bin::Monitor,
        Bin::Viz,
        Bin::ZenohExport,
        Bin::ZenohImport,
    ];

    /// The executable's file name.
    pub fn file_name(self) -> &'static str {
        match self {
            Bin::EpuckSim => "epuck-sim",
            Bin::EpuckBridge => "epuck-bridge",
            Bin::Replay => "replay",
            Bin::Downsampler => "downsampler",
            Bin::Reservoir => "reservoir",
            Bin::Recorder => "recorder",
            Bin::Monitor => "monitor",
            Bin::Viz => "viz",
            Bin::ZenohExport | Bin::ZenohImport => "zenoh-bridge",
        }
    }

    /// The subcommand the executable takes first, for a binary with several.
    pub fn subcommand(self) -> Option<&'static str> {
        match self {
            Bin::ZenohExport => Some("export"),
            Bin::ZenohImport => Some("import"),
            _ => None,
        }
    }
}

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
    /// Its name (unique; used by `logs` and `status`, and names its progress record).
    pub name: String,
    /// The binary.
    pub bin: Bin,
    /// Its arguments. `{run_dir}` and `{time}` (Unix seconds at the run's first `up`) are
    /// substituted. The supervisor adds the bus flags itself (prefix, subscribers to wait for).
    #[serde(default)]
    pub args: Vec<String>,
    /// When to restart it.
    #[serde(default = "default_restart")]
    pub restart: Restart,
    /// For `reservoir` services: the task and the model file (passed as `--model`); a missing
    /// model is trained by the bootstrap on `up`, and `retrain` replaces it. Private: the loader
    /// checks that a reservoir service has both and any other neither, and the rest of the
    /// code reads them as one pair through [`Service::reservoir`].
    task: Option<echoloc_schemas::Task>,
    /// The model file of a `reservoir` service.
    model: Option<PathBuf>,
}

/// What a `reservoir` service runs: its task and model file (as the config names it).
#[derive(Debug, Clone, Copy)]
pub struct ReservoirOf<'a> {
    /// The task.
    pub task: echoloc_schemas::Task,
    /// The model file, relative to the root unless absolute.
    pub model: &'a Path,
}

fn default_restart() -> Restart {
    Restart::OnFailure
}

impl Service {
    /// A reservoir service's task and model (a loaded config has both for `bin = "reservoir"`
    /// and neither for any other service).
    pub fn reservoir(&self) -> Option<ReservoirOf<'_>> {
        Some(ReservoirOf {
            task: self.task?,
            model: self.model.as_deref()?,
        })
    }

    /// The value of `--flag VALUE` (or `--flag=VALUE`) in its arguments.
    pub fn arg(&self, flag: &str) -> Option<&str> {
        let eq = format!("{flag}=");
        self.args.iter().enumerate().find_map(|(i, a)| {
            if a == flag {
                self.args.get(i + 1).map(String::as_str)
            } else {
                a.strip_prefix(&eq)
            }
        })
    }

    /// Whether `--flag` is among its arguments.
    pub fn has(&self, flag: &str) -> bool {
        let eq = format!("{flag}=");
        self.args.iter().any(|a| a == flag || a.starts_with(&eq))
    }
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

/// Flags the supervisor sets on every service; a config must not set them.
pub const SUPERVISOR_FLAGS: &[&str] = &[
    "--iox-prefix",
    "--min-subscribers",
    "--min-truth-subscribers",
];

/// The longest `prefix` (iceoryx2 file names must stay short).
pub const MAX_PREFIX: usize = 32;

/// A whole pipeline config.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The run's name on the machine's shared memory: letters and digits. Default: one unique
    /// to the checkout and the config (`el` and 8 hex digits), so that two checkouts, or two
    /// configs of one, never share a bus.
    pub prefix: Option<String>,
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
    /// The fleet it is one robot's run of, if it is (not in the file).
    #[serde(skip)]
    pub member: Option<Member>,
}

/// A run of a fleet: a run template (`path`) with the fleet's values in it, for one robot or
/// (`once`) for the whole fleet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Member {
    /// The fleet file.
    pub fleet: PathBuf,
    /// The robot's id (`{robot}`); `None` for a run of the whole fleet.
    pub robot: Option<String>,
    /// Its place in the fleet's robots, from 1 (`{index}`); 0 for a run of the whole fleet.
    pub index: usize,
    /// For a run of the whole fleet: each robot, and the iceoryx2 prefix of the run a `viz`
    /// shows of it (its run with inference services, else its first).
    pub robots: Vec<(String, String)>,
    /// The run as it was made: its template's TOML with the fleet's values in (what the
    /// fleet's record keeps, to find the run again once the fleet file no longer lists it).
    pub filled: String,
    /// A run the fleet's record knows and its file no longer lists (a robot removed from it
    /// while it ran).
    pub removed: bool,
}

impl Member {
    /// "robot R of fleet F" or "the whole fleet F", for messages.
    pub fn describe(&self) -> String {
        match &self.robot {
            Some(r) => format!("robot {r} of fleet {}", self.fleet.display()),
            None => format!("the whole fleet {}", self.fleet.display()),
        }
    }
}

/// A fleet file: the same runs for each of several robots.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct FleetFile {
    fleet: Fleet,
}

/// `[fleet]`: the robots, the run templates each robot gets, and the values put into them.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fleet {
    /// Robot ids (lowercase letters, digits and `-`; unique): `{robot}` in the templates.
    pub robots: Vec<String>,
    /// The run templates (configs with placeholders), each started once per robot, in order.
    pub runs: Vec<PathBuf>,
    /// Run templates started once for the whole fleet, after the robots' runs (`{fleet}` and
    /// the vars filled in; no `{robot}`): a `viz` in one shows every robot.
    #[serde(default)]
    pub once: Vec<PathBuf>,
    /// A robot's own port is `port` + its index (from 1): `{port}` in the templates.
    pub port: Option<u16>,
    /// More values: `{name}` in the templates.
    #[serde(default)]
    pub vars: std::collections::BTreeMap<String, String>,
}

/// The placeholders only a fleet fills: a config that has them is a run template.
pub const FLEET_PLACEHOLDERS: [&str; 4] = ["{robot}", "{index}", "{port}", "{fleet}"];

/// Puts a fleet's `values` (`{robot}` → its id, …) into every string of a template's table;
/// the first `{name}` no value fills, other than the service placeholders (`{run_dir}`,
/// `{time}`, which the supervisor fills), goes to `unfilled`.
fn fill(table: &mut toml::Table, values: &[(String, String)], unfilled: &mut Option<String>) {
    fn value(v: &mut toml::Value, values: &[(String, String)], unfilled: &mut Option<String>) {
        match v {
            toml::Value::String(s) => {
                for (k, x) in values {
                    *s = s.replace(k.as_str(), x);
                }
                if unfilled.is_none() {
                    *unfilled = placeholder_left(s);
                }
            }
            toml::Value::Array(a) => a.iter_mut().for_each(|x| value(x, values, unfilled)),
            toml::Value::Table(t) => fill(t, values, unfilled),
            _ => {}
        }
    }
    for (_, v) in table.iter_mut() {
        value(v, values, unfilled);
    }
}

/// A `{name}` in `s` other than `{run_dir}` and `{time}`.
fn placeholder_left(s: &str) -> Option<String> {
    let mut rest = s;
    while let Some(i) = rest.find('{') {
        rest = &rest[i + 1..];
        let name: String = rest
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect();
        if !name.is_empty()
            && rest[name.len()..].starts_with('}')
            && !matches!(name.as_str(), "run_dir" | "time")
        {
            return Some(name);
        }
    }
    None
}

/// A fleet's run of template `run`: its strings with `values` filled in, parsed and checked.
fn instantiate(
    fleet: &Path,
    root: &Path,
    run: &Path,
    values: &[(String, String)],
    mut member: Member,
) -> Result<Config, PipelineError> {
    let template = if run.is_absolute() {
        run.to_path_buf()
    } else {
        root.join(run)
    };
    let in_template = |message: String| PipelineError::Config {
        path: template.clone(),
        message,
    };
    let t = std::fs::read_to_string(&template).map_err(|e| {
        in_template(format!(
            "a run of fleet {}: cannot read: {e}",
            fleet.display()
        ))
    })?;
    // The values go into the template's strings, never into its TOML: a value cannot add a
    // field or an argument.
    let mut table: toml::Table = toml::from_str(&t)
        .map_err(|e| in_template(format!("a run of fleet {}: {e}", fleet.display())))?;
    let mut unfilled = None;
    fill(&mut table, values, &mut unfilled);
    if let Some(name) = unfilled {
        return Err(in_template(match name.as_str() {
            "robot" | "index" | "port" if member.robot.is_none() => format!(
                "{{{name}}} is used, and a run of the whole fleet (fleet {}'s `once`) is no \
                 robot's",
                fleet.display()
            ),
            "port" => format!(
                "{{port}} is used, and fleet {} sets no `port`",
                fleet.display()
            ),
            _ => format!(
                "{{{name}}} is used, and fleet {} sets no vars.{name}",
                fleet.display()
            ),
        }));
    }
    member.filled = toml::to_string(&table).map_err(|e| in_template(e.to_string()))?;
    Config::parse_table(&template, root, table, Some(member))
}

impl Config {
    /// A fleet's run as its record keeps it ([`Member::filled`]), no longer listed by the
    /// fleet file: the run that was made, whatever the file and its templates say now.
    pub fn removed_member(
        template: &Path,
        root: &Path,
        filled: &str,
        mut member: Member,
    ) -> Result<Config, PipelineError> {
        let table: toml::Table = toml::from_str(filled).map_err(|e| PipelineError::Config {
            path: template.to_path_buf(),
            message: format!("as the fleet's record keeps it: {e}"),
        })?;
        member.filled = filled.to_string();
        member.removed = true;
        Config::parse_table(template, root, table, Some(member))
    }
}

/// Whether a config file's text is a fleet file (a `[fleet]` table, nothing else).
fn is_fleet(text: &str) -> bool {
    toml::from_str::<toml::Table>(text).is_ok_and(|t| t.contains_key("fleet"))
}

impl Config {
    /// Reads and checks a config; relative paths are taken from `root`.
    pub fn load(path: &Path, root: &Path) -> Result<Config, PipelineError> {
        let bad = |message: String| PipelineError::Config {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        if is_fleet(&text) {
            return Err(bad(
                "a fleet file (`[fleet]`): it is several runs, one per robot and template".into(),
            ));
        }
        if let Some(p) = FLEET_PLACEHOLDERS.iter().find(|p| text.contains(*p)) {
            return Err(bad(format!(
                "a fleet's run template ({p} is in it): start it through the fleet file that \
                 lists it in `runs` or `once`"
            )));
        }
        Config::parse(path, root, &text, None)
    }

    /// Every run a config file describes: the config itself, or a fleet's runs (robot by
    /// robot, each robot's in the order of `runs`); with `robot`, only that robot's.
    pub fn load_all(
        path: &Path,
        root: &Path,
        robot: Option<&str>,
    ) -> Result<Vec<Config>, PipelineError> {
        let bad = |message: String| PipelineError::Config {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(format!("cannot read: {e}")))?;
        if !is_fleet(&text) {
            if let Some(r) = robot {
                return Err(bad(format!(
                    "--robot {r}: this config is one run, not a fleet (a `[fleet]` file)"
                )));
            }
            return Ok(vec![Config::load(path, root)?]);
        }
        let f: FleetFile = toml::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let fleet = f.fleet;
        if fleet.robots.is_empty() || fleet.runs.is_empty() {
            return Err(bad("[fleet] needs robots and runs".into()));
        }
        let mut seen = std::collections::HashSet::new();
        for r in &fleet.robots {
            echoloc_schemas::robot::check_robot_id(r).map_err(|e| bad(format!("robot {e}")))?;
            if r == "world" {
                return Err(bad(
                    "robot 'world': the name of the frame a fleet's viz lays the robots' maps out \
                     in; give the robot another id"
                        .into(),
                ));
            }
            if !seen.insert(r.as_str()) {
                return Err(bad(format!(
                    "robot '{r}' is listed twice: each robot needs its own id"
                )));
            }
        }
        if let Some(r) = robot.filter(|r| !fleet.robots.iter().any(|x| x == r)) {
            return Err(bad(format!(
                "--robot {r}: not one of the fleet's robots ({})",
                fleet.robots.join(", ")
            )));
        }
        if let Some(k) = fleet
            .vars
            .keys()
            .find(|k| FLEET_PLACEHOLDERS.contains(&format!("{{{k}}}").as_str()))
        {
            return Err(bad(format!("vars.{k}: a name the fleet fills itself")));
        }
        // `{fleet}`: the fleet file's name, so that two fleet files of the same templates keep
        // their runs apart (run directories, and the default prefix, which hashes the file).
        let fleet_name = path
            .file_stem()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        // A template as a file, however it is spelt (relative, absolute, `./`).
        let file = |r: &PathBuf| {
            let p = if r.is_absolute() {
                r.clone()
            } else {
                root.join(r)
            };
            std::fs::canonicalize(&p).unwrap_or(p)
        };
        let mut seen_runs = std::collections::HashSet::new();
        if let Some(r) = fleet.runs.iter().find(|r| !seen_runs.insert(file(r))) {
            return Err(bad(format!(
                "runs lists {} twice: each template runs once per robot",
                r.display()
            )));
        }
        let mut seen_once = std::collections::HashSet::new();
        if let Some(r) = fleet.once.iter().find(|r| !seen_once.insert(file(r))) {
            return Err(bad(format!(
                "once lists {} twice: each template runs once for the fleet",
                r.display()
            )));
        }
        if let Some(r) = fleet.once.iter().find(|r| seen_runs.contains(&file(r))) {
            return Err(bad(format!(
                "{} is in both runs and once: a template runs per robot or once for the fleet",
                r.display()
            )));
        }
        let mut common: Vec<(String, String)> = vec![("{fleet}".into(), fleet_name.clone())];
        for (k, v) in &fleet.vars {
            common.push((format!("{{{k}}}"), v.clone()));
        }
        let mut out = Vec::new();
        for (i, id) in fleet.robots.iter().enumerate() {
            if robot.is_some_and(|r| r != id) {
                continue;
            }
            let index = i + 1;
            let mut values: Vec<(String, String)> = vec![
                ("{robot}".into(), id.clone()),
                ("{index}".into(), index.to_string()),
            ];
            if let Some(base) = fleet.port {
                let port = u16::try_from(base as usize + index)
                    .map_err(|_| bad(format!("port {base} + {index} is above 65535")))?;
                values.push(("{port}".into(), port.to_string()));
            }
            values.extend(common.iter().cloned());
            for run in &fleet.runs {
                let member = Member {
                    fleet: path.to_path_buf(),
                    robot: Some(id.clone()),
                    index,
                    robots: Vec::new(),
                    filled: String::new(),
                    removed: false,
                };
                out.push(instantiate(path, root, run, &values, member)?);
            }
        }
        // The whole fleet's runs, when every robot's run is there to be shown.
        if robot.is_none() {
            let robots: Vec<(String, String)> = fleet
                .robots
                .iter()
                .map(|id| {
                    let of_robot = || {
                        out.iter().filter(|c| {
                            c.member.as_ref().and_then(|m| m.robot.as_ref()) == Some(id)
                        })
                    };
                    let shown = of_robot()
                        .find(|c| c.has_inference())
                        .or_else(|| of_robot().next())
                        .expect("every robot has a run");
                    (id.clone(), shown.iox_prefix())
                })
                .collect();
            for run in &fleet.once {
                let member = Member {
                    fleet: path.to_path_buf(),
                    robot: None,
                    index: 0,
                    robots: robots.clone(),
                    filled: String::new(),
                    removed: false,
                };
                out.push(instantiate(path, root, run, &common, member)?);
            }
        }
        // One bus and one run directory per run: two that share one would mix their robots.
        for (i, a) in out.iter().enumerate() {
            for b in &out[..i] {
                let whole = |c: &Config| c.member.as_ref().is_some_and(|m| m.robot.is_none());
                if (a.prefix() == b.prefix() || a.run_dir() == b.run_dir())
                    && (whole(a) || whole(b))
                {
                    return Err(bad(format!(
                        "the runs of {} for {} and of {} for {} share a prefix or run_dir: give \
                         each template of the whole fleet its own run_dir (and prefix, if it \
                         sets one)",
                        b.path.display(),
                        b.member.as_ref().map_or("?".into(), Member::describe),
                        a.path.display(),
                        a.member.as_ref().map_or("?".into(), Member::describe),
                    )));
                }
                if a.prefix() == b.prefix() || a.run_dir() == b.run_dir() {
                    return Err(bad(format!(
                        "the runs of {} for {} and of {} for {} share a prefix or run_dir: put \
                         {{robot}} in the template's run_dir (and prefix, if it sets one)",
                        b.path.display(),
                        b.member.as_ref().map_or("?".into(), Member::describe),
                        a.path.display(),
                        a.member.as_ref().map_or("?".into(), Member::describe),
                    )));
                }
            }
        }
        Ok(out)
    }

    /// Parses and checks a config's text (read from `path`).
    fn parse(
        path: &Path,
        root: &Path,
        text: &str,
        member: Option<Member>,
    ) -> Result<Config, PipelineError> {
        let c: Config = toml::from_str(text).map_err(|e| PipelineError::Config {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Config::check(c, path, root, member)
    }

    /// [`Config::parse`] of a fleet's run: its template's table with the robot's values in.
    fn parse_table(
        path: &Path,
        root: &Path,
        table: toml::Table,
        member: Option<Member>,
    ) -> Result<Config, PipelineError> {
        let c: Config = table
            .try_into()
            .map_err(|e: toml::de::Error| PipelineError::Config {
                path: path.to_path_buf(),
                message: format!(
                    "({}) {}",
                    member.as_ref().map_or("?".into(), Member::describe),
                    e.message()
                ),
            })?;
        Config::check(c, path, root, member)
    }

    /// The checks of a parsed config.
    fn check(
        mut c: Config,
        path: &Path,
        root: &Path,
        member: Option<Member>,
    ) -> Result<Config, PipelineError> {
        let bad = |message: String| PipelineError::Config {
            path: path.to_path_buf(),
            message: match &member {
                Some(m) => format!("({}) {message}", m.describe()),
                None => message,
            },
        };
        c.member = member.clone();
        c.path = path.to_path_buf();
        c.root = root.to_path_buf();
        if c.services.is_empty() {
            return Err(bad("no [[service]]: nothing to run".into()));
        }
        if let Some(p) = &c.prefix {
            if p.is_empty()
                || p.len() > MAX_PREFIX
                || !p.chars().all(|ch| ch.is_ascii_alphanumeric())
            {
                return Err(bad(format!(
                    "prefix '{p}': expected 1 to {MAX_PREFIX} letters and digits"
                )));
            }
        }
        let mut names = std::collections::HashSet::new();
        for s in &c.services {
            if !names.insert(s.name.as_str()) {
                return Err(bad(format!("service '{}' is defined twice", s.name)));
            }
            if !echoloc_schemas::progress::valid_name(&s.name) {
                return Err(bad(format!(
                    "service name '{}': expected up to 64 letters, digits, '-', '_' or '.'",
                    s.name
                )));
            }
            if let Some(f) = SUPERVISOR_FLAGS.iter().find(|f| s.has(f)) {
                return Err(bad(format!(
                    "service '{}': {f} is set by the supervisor (from `prefix` and the graph), not in args",
                    s.name
                )));
            }
            match (s.bin, &s.task, &s.model) {
                (Bin::Reservoir, Some(_), Some(_)) => {}
                (Bin::Reservoir, _, _) => {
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
            if s.bin == Bin::Downsampler {
                match s.arg("--d-t").map(str::parse::<u32>) {
                    Some(Ok(d)) if d > 0 => {}
                    _ => {
                        return Err(bad(format!(
                            "service '{}': a downsampler needs `--d-t N` (N ≥ 1) in args",
                            s.name
                        )))
                    }
                }
            }
        }
        Ok(c)
    }

    /// The run's prefix: the configured one, or one unique to this checkout and config.
    pub fn prefix(&self) -> String {
        match &self.prefix {
            Some(p) => p.clone(),
            None => {
                let root = std::fs::canonicalize(&self.root).unwrap_or_else(|_| self.root.clone());
                let config =
                    std::fs::canonicalize(&self.path).unwrap_or_else(|_| self.path.clone());
                // A fleet's run: the fleet file and the robot too (one template, many runs).
                let robot = self
                    .member
                    .as_ref()
                    .map(|m| {
                        let fleet =
                            std::fs::canonicalize(&m.fleet).unwrap_or_else(|_| m.fleet.clone());
                        format!("{}\n{}", fleet.display(), m.robot.as_deref().unwrap_or("*"))
                    })
                    .unwrap_or_default();
                let h = echoloc_schemas::shm::fnv1a(
                    format!("{}\n{}{}", root.display(), config.display(), {
                        if robot.is_empty() {
                            String::new()
                        } else {
                            format!("\n{robot}")
                        }
                    })
                    .as_bytes(),
                );
                format!("el{:08x}", h as u32)
            }
        }
    }

    /// The iceoryx2 prefix of the run's files: the prefix and `_` (so that no run's files
    /// start with another run's prefix).
    pub fn iox_prefix(&self) -> String {
        format!("{}_", self.prefix())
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

    /// The command line of a service: its binary and arguments, placeholders substituted,
    /// `--model` added for a reservoir (the bus flags are the supervisor's, see
    /// [`crate::graph::Graph::bus_args`]).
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
        if let Some(sub) = s.bin.subcommand() {
            args.insert(0, sub.into());
        }
        if let Some(r) = s.reservoir() {
            args.push("--model".into());
            args.push(self.resolve(r.model).display().to_string());
        }
        // A viz of the whole fleet shows every robot, each on its run's bus.
        if s.bin == Bin::Viz {
            for (id, prefix) in self.member.iter().flat_map(|m| &m.robots) {
                args.push("--robot".into());
                args.push(format!("{id}={prefix}"));
            }
        }
        (bin_dir.join(s.bin.file_name()), args)
    }

    /// Whether it has inference services (a fleet robot's run that `monitor`, `retrain` and
    /// a fleet's `viz` act on).
    pub fn has_inference(&self) -> bool {
        self.services.iter().any(|s| s.bin == Bin::Reservoir)
    }

    /// The config as the hints of `up` name it: nothing for the default one.
    pub fn cli_name(&self) -> String {
        if let Some(m) = &self.member {
            return match &m.robot {
                Some(r) => format!(" {} --robot {r}", m.fleet.display()),
                None => format!(" {}", m.fleet.display()),
            };
        }
        let default = self.root.join("deploy/sim.toml");
        let same = std::fs::canonicalize(&self.path).ok() == std::fs::canonicalize(&default).ok();
        if same {
            String::new()
        } else {
            format!(" {}", self.path.display())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> Result<Config, PipelineError> {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, text).unwrap();
        Config::load(&p, dir.path())
    }

    const BASE: &str = "run_dir = \"run\"\n[[service]]\nname = \"sim\"\nbin = \"epuck-sim\"\n";

    /// A fleet file `fleet` with the run template `template` (as fleet/run.toml) in a fresh
    /// root: the runs it makes, or why not.
    fn fleet(fleet: &str, template: &str, robot: Option<&str>) -> Result<Vec<Config>, String> {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("fleet")).unwrap();
        std::fs::write(dir.path().join("fleet/run.toml"), template).unwrap();
        let p = dir.path().join("fleet.toml");
        std::fs::write(&p, fleet).unwrap();
        Config::load_all(&p, dir.path(), robot).map_err(|e| e.to_string())
    }

    const TEMPLATE: &str = "run_dir = \"run/{robot}\"\n[[service]]\nname = \"sim\"\nbin = \"epuck-sim\"\nargs = [\"--seed\", \"{index}\", \"--port\", \"{port}\", \"{host}\"]\n";

    #[test]
    fn a_fleet_is_one_run_per_robot_and_template_with_the_robots_values() {
        let f = "[fleet]\nrobots = [\"a-1\", \"b-2\"]\nruns = [\"fleet/run.toml\"]\nport = 7450\nvars = { host = \"h\" }\n";
        let runs = fleet(f, TEMPLATE, None).unwrap();
        assert_eq!(runs.len(), 2);
        for (k, (c, id)) in runs.iter().zip(["a-1", "b-2"]).enumerate() {
            let m = c.member.as_ref().unwrap();
            assert_eq!((m.robot.as_deref(), m.index), (Some(id), k + 1));
            assert!(c.run_dir().ends_with(format!("run/{id}")));
            let port = (7451 + k).to_string();
            let seed = (k + 1).to_string();
            assert_eq!(
                c.services[0].args,
                ["--seed", seed.as_str(), "--port", port.as_str(), "h"]
            );
            assert_eq!(c.cli_name(), format!(" {} --robot {id}", m.fleet.display()));
        }
        // Each robot's run has its own default prefix, although they share a template.
        assert_ne!(runs[0].prefix(), runs[1].prefix());
        let one = fleet(f, TEMPLATE, Some("b-2")).unwrap();
        assert_eq!(one.len(), 1);
        assert_eq!(one[0].member.as_ref().unwrap().index, 2);
        // A value goes into a string as it is: it cannot add an argument or a field.
        let sneaky = f.replace("host = \"h\"", "host = '1\", \"--no-truth'");
        let runs = fleet(&sneaky, TEMPLATE, None).unwrap();
        assert_eq!(runs[0].services[0].args.len(), 5);
        assert_eq!(runs[0].services[0].args[4], "1\", \"--no-truth");
    }

    #[test]
    fn a_run_of_the_whole_fleet_has_a_viz_of_every_robots_inference_run() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("fleet")).unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.path().join(name), text).unwrap();
        write(
            "fleet/robot.toml",
            "run_dir = \"run/{robot}/r\"\n[[service]]\nname = \"sim\"\nbin = \"epuck-sim\"\n",
        );
        write(
            "fleet/inference.toml",
            "run_dir = \"run/{robot}/i\"\n[[service]]\nname = \"reservoir-rooms\"\nbin = \"reservoir\"\ntask = \"rooms\"\nmodel = \"m.safetensors\"\n",
        );
        write(
            "fleet/viz.toml",
            "run_dir = \"run/{fleet}/viz\"\n[[service]]\nname = \"viz\"\nbin = \"viz\"\nargs = [\"--port\", \"{viz_port}\"]\n",
        );
        let f = dir.path().join("fleet.toml");
        let text = "[fleet]\nrobots = [\"a\", \"b\"]\nruns = [\"fleet/robot.toml\", \"fleet/inference.toml\"]\nonce = [\"fleet/viz.toml\"]\nvars = { viz_port = \"9000\" }\n";
        write("fleet.toml", text);
        let runs = Config::load_all(&f, dir.path(), None).unwrap();
        assert_eq!(runs.len(), 5);
        let viz = &runs[4];
        let m = viz.member.as_ref().unwrap();
        assert_eq!((m.robot.as_deref(), m.index), (None, 0));
        assert!(viz.run_dir().ends_with("run/fleet/viz"));
        assert_eq!(viz.cli_name(), format!(" {}", f.display()));
        // Each robot's run with inference services: runs 1 (a's) and 3 (b's).
        let (_, args) = viz.command(&viz.services[0], Path::new("/bin"), 0);
        let want = [
            "--port".to_string(),
            "9000".into(),
            "--robot".into(),
            format!("a={}", runs[1].iox_prefix()),
            "--robot".into(),
            format!("b={}", runs[3].iox_prefix()),
        ];
        assert_eq!(args, want);
        // A robot's runs alone leave the fleet's out; a robot's viz gets no --robot.
        let one = Config::load_all(&f, dir.path(), Some("b")).unwrap();
        assert_eq!(one.len(), 2);
        assert!(one
            .iter()
            .all(|c| c.member.as_ref().unwrap().robot.as_deref() == Some("b")));
        // What is refused: {robot} in a run of the whole fleet, a template in both lists.
        write(
            "fleet/viz.toml",
            "run_dir = \"run/{robot}/viz\"\n[[service]]\nname = \"viz\"\nbin = \"viz\"\n",
        );
        let e = Config::load_all(&f, dir.path(), None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("{robot} is used, and a run of the whole fleet"),
            "{e}"
        );
        write(
            "fleet.toml",
            &text.replace("fleet/viz.toml", "fleet/robot.toml"),
        );
        let e = Config::load_all(&f, dir.path(), None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("fleet/robot.toml is in both runs and once"),
            "{e}"
        );
        let twice = "[\"fleet/viz.toml\", \"fleet/viz.toml\"]";
        write("fleet.toml", &text.replace("[\"fleet/viz.toml\"]", twice));
        let e = Config::load_all(&f, dir.path(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("once lists fleet/viz.toml twice"), "{e}");
        // However it is spelt.
        let twice = "[\"fleet/viz.toml\", \"./fleet/viz.toml\"]";
        write("fleet.toml", &text.replace("[\"fleet/viz.toml\"]", twice));
        let e = Config::load_all(&f, dir.path(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("once lists ./fleet/viz.toml twice"), "{e}");
    }

    #[test]
    fn two_fleet_files_of_one_template_keep_their_runs_apart() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("fleet")).unwrap();
        std::fs::write(
            dir.path().join("fleet/run.toml"),
            TEMPLATE.replace("run/{robot}", "run/{fleet}/{robot}"),
        )
        .unwrap();
        let text = "[fleet]\nrobots = [\"a\"]\nruns = [\"fleet/run.toml\"]\nport = 1\nvars = { host = \"h\" }\n";
        let load = |name: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            Config::load_all(&p, dir.path(), None).unwrap().remove(0)
        };
        let (one, two) = (load("one.toml"), load("two.toml"));
        assert!(one.run_dir().ends_with("run/one/a") && two.run_dir().ends_with("run/two/a"));
        assert_ne!(one.prefix(), two.prefix());
    }

    #[test]
    fn a_bad_fleet_is_refused_naming_what_is_wrong() {
        let f = |robots: &str, extra: &str| {
            format!("[fleet]\nrobots = {robots}\nruns = [\"fleet/run.toml\"]\n{extra}")
        };
        for (fleet_text, template, robot, needle) in [
            (
                f("[\"a\", \"a\"]", "port = 1\n"),
                TEMPLATE,
                None,
                "robot 'a' is listed twice",
            ),
            (
                f("[\"A/1\"]", "port = 1\n"),
                TEMPLATE,
                None,
                "robot 'A/1': expected",
            ),
            (f("[]", ""), TEMPLATE, None, "needs robots and runs"),
            (
                f("[\"a\"]", ""),
                TEMPLATE,
                None,
                "{port} is used, and fleet",
            ),
            (
                f("[\"a\"]", "port = 65535\n"),
                TEMPLATE,
                None,
                "above 65535",
            ),
            (
                f("[\"a\"]", "port = 1\n"),
                TEMPLATE,
                Some("z"),
                "--robot z: not one of the fleet's robots (a)",
            ),
            (
                f("[\"a\"]", "port = 1\n"),
                TEMPLATE,
                None,
                "{host} is used, and fleet",
            ),
            (
                f("[\"-help\"]", "port = 1\n"),
                TEMPLATE,
                None,
                "not starting with '-'",
            ),
            (
                f("[\"world\"]", "port = 1\n"),
                TEMPLATE,
                None,
                "robot 'world': the name of the frame",
            ),
            (
                "[fleet]\nrobots = [\"a\"]\nruns = [\"fleet/run.toml\", \"fleet/run.toml\"]\nport = 1\n"
                    .to_string(),
                TEMPLATE,
                None,
                "runs lists fleet/run.toml twice",
            ),
            (
                f("[\"a\"]", "port = 1\nvars = { robot = \"x\" }\n"),
                TEMPLATE,
                None,
                "vars.robot: a name the fleet fills",
            ),
            (
                f("[\"a\", \"b\"]", ""),
                BASE,
                None,
                "share a prefix or run_dir",
            ),
            (
                f("[\"a\"]", "nonsense = 1\n"),
                TEMPLATE,
                None,
                "unknown field `nonsense`",
            ),
        ] {
            let e = fleet(&fleet_text, template, robot).unwrap_err();
            assert!(e.contains(needle), "{fleet_text}: {e}");
        }
        // A template is not a config of its own, nor a fleet file one run.
        let e = load(TEMPLATE).unwrap_err().to_string();
        assert!(
            e.contains("a fleet's run template ({robot} is in it)"),
            "{e}"
        );
        let e = load("[fleet]\nrobots = [\"a\"]\nruns = []\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("a fleet file"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, BASE).unwrap();
        let e = Config::load_all(&p, dir.path(), Some("a"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--robot a: this config is one run, not a fleet"),
            "{e}"
        );
    }

    #[test]
    fn the_default_prefix_is_unique_to_the_checkout_and_config() {
        let a = load(BASE).unwrap();
        let b = load(BASE).unwrap();
        assert!(a.prefix().starts_with("el") && a.prefix().len() == 10);
        assert_ne!(a.prefix(), b.prefix(), "two checkouts, two prefixes");
        assert_eq!(a.iox_prefix(), format!("{}_", a.prefix()));
    }

    #[test]
    fn bad_configs_name_what_is_wrong() {
        let check = |text: &str, needle: &str| {
            let e = load(text).unwrap_err().to_string();
            assert!(e.contains(needle), "{e}");
        };
        check(&format!("prefix = \"a_b\"\n{BASE}"), "letters and digits");
        check(
            &BASE.replace("epuck-sim", "nonsense"),
            "unknown variant `nonsense`",
        );
        check(
            &format!("{BASE}args = [\"--min-subscribers\", \"2\"]\n"),
            "--min-subscribers is set by the supervisor",
        );
        check(
            &format!("{BASE}args = [\"--iox-prefix=x\"]\n"),
            "--iox-prefix is set by the supervisor",
        );
        check(
            "run_dir = \"r\"\n[[service]]\nname = \"d\"\nbin = \"downsampler\"\n",
            "needs `--d-t N`",
        );
        check(
            "run_dir = \"r\"\n[[service]]\nname = \"a b\"\nbin = \"recorder\"\n",
            "service name 'a b'",
        );
    }

    #[test]
    fn every_shipped_config_loads() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let mut n = 0;
        for entry in std::fs::read_dir(root.join("deploy")).unwrap() {
            let path = entry.unwrap().path();
            let shipped = path.extension().is_some_and(|e| e == "toml")
                && !path.to_string_lossy().contains(".example.")
                && std::fs::read_to_string(&path)
                    .unwrap()
                    .contains("[[service]]");
            if shipped {
                Config::load(&path, &root).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 4, "{n} configs");
    }

    /// What the shipped configs listen on and connect to: loopback, or (the two-machine
    /// configs) a Zenoh bridge that authenticates its peers; and viz on loopback always (it
    /// has no authentication).
    #[test]
    fn no_shipped_config_reaches_beyond_loopback_without_authentication() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let loopback = |value: &str| {
            let address = value.strip_prefix("tcp/").unwrap_or(value);
            let host = address.rsplit_once(':').map_or(address, |(h, _)| h);
            let host = host.trim_start_matches('[').trim_end_matches(']');
            host == "localhost"
                || host
                    .parse::<std::net::IpAddr>()
                    .is_ok_and(|ip| ip.is_loopback())
        };
        let (mut checked, mut beyond) = (0, 0);
        for entry in std::fs::read_dir(root.join("deploy")).unwrap() {
            let path = entry.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap_or_default();
            let shipped = path.extension().is_some_and(|e| e == "toml")
                && !path.to_string_lossy().contains(".example.")
                && (text.contains("[[service]]") || text.contains("[fleet]"));
            if !shipped {
                continue;
            }
            let runs = Config::load_all(&path, &root, None)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            for c in runs {
                for s in &c.services {
                    for w in s.args.windows(2) {
                        if !["--listen", "--connect", "--router", "--host"].contains(&w[0].as_str())
                        {
                            continue;
                        }
                        checked += 1;
                        if loopback(&w[1]) {
                            continue;
                        }
                        beyond += 1;
                        assert!(
                            matches!(s.bin, Bin::ZenohExport | Bin::ZenohImport) && s.has("--auth"),
                            "{}: service {} {} {} reaches beyond this machine without \
                             authentication",
                            path.display(),
                            s.name,
                            w[0],
                            w[1]
                        );
                    }
                }
            }
        }
        assert!(
            checked >= 10 && beyond >= 2,
            "{checked} endpoints, {beyond} beyond loopback"
        );
    }

    #[test]
    fn args_are_found_in_both_spellings() {
        let c = load(&format!(
            "{BASE}args = [\"--seed\", \"7\", \"--world=p1\"]\n"
        ))
        .unwrap();
        let s = &c.services[0];
        assert_eq!(s.arg("--seed"), Some("7"));
        assert_eq!(s.arg("--world"), Some("p1"));
        assert!(s.has("--world") && !s.has("--frames"));
    }
}
