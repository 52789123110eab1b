//! `reproduce run`: the paper's e-puck experiments (Tables 3, 5 and 6, Fig. 5), its
//! baselines and ablations, and its SINAR rows of Tables 3 and 5 (worlds e1, e2, e2-moving,
//! e3, each with and without the leak rate), cross-validated with the one protocol of [`echoloc_trainer::protocol`] on the
//! project's own recordings. It writes `experiments.json` (every figure the results page shows),
//! the timelines and the occupancy plots (the main rows' and the SINAR rows'), the d_t × n_r
//! plot, the final models of the three e-puck tasks and of `sinar-e2` (the two kidnapping runs
//! use the locations ones), and for the rows compared with ReservoirPy the prepared data that
//! `deploy/reservoirpy_reference.py` reads.

use crate::plots;
use echoloc_schemas::Task;
use echoloc_trainer::protocol::{self, Prepared};
use echoloc_trainer::report::{self, MeanStd};
use echoloc_trainer::{
    data, model_provenance, world_of, write, Features, Labels, RawConfig, Settings, TrainError,
};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// How much of the paper is run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Short recordings, 3 reservoirs, a small sweep: minutes, for CI.
    Quick,
    /// The paper's sizes: 30 reservoirs and the whole d_t × n_r sweep.
    Full,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Mode, String> {
        match s {
            "quick" => Ok(Mode::Quick),
            "full" => Ok(Mode::Full),
            _ => Err(format!("'{s}': expected quick or full")),
        }
    }
}

/// What each mode runs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Plan {
    /// The mode.
    pub mode: Mode,
    /// Random reservoirs per experiment.
    pub reservoirs: usize,
    /// Fig. 5's downsampling factors.
    pub sweep_d_t: Vec<u32>,
    /// Fig. 5's reservoir sizes.
    pub sweep_neurons: Vec<usize>,
    /// Seed of the first reservoir of every experiment.
    pub seed: u64,
}

impl Plan {
    /// The plan of `mode`.
    pub fn of(mode: Mode) -> Plan {
        match mode {
            Mode::Quick => Plan {
                mode,
                reservoirs: 3,
                sweep_d_t: vec![5, 15, 40],
                sweep_neurons: vec![200, 800],
                seed: 1,
            },
            Mode::Full => Plan {
                mode,
                reservoirs: 30,
                sweep_d_t: vec![1, 2, 5, 10, 15, 20, 30, 40, 50],
                sweep_neurons: vec![200, 400, 800],
                seed: 1,
            },
        }
    }
}

/// The recordings the experiments read.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Datasets {
    /// World p1, for events.
    pub events: PathBuf,
    /// World p2, for locations and rooms.
    pub localisation: PathBuf,
    /// Optional: the same two recorded with 32 ms frames (the frame-period sensitivity rows).
    pub events_32ms: Option<PathBuf>,
    /// See `events_32ms`.
    pub localisation_32ms: Option<PathBuf>,
    /// Optional: the p2 run continued to twice the paper's length (same seed, so its first
    /// half is `localisation`): what more driving buys.
    #[serde(default)]
    pub localisation_long: Option<PathBuf>,
    /// Optional: the SINAR robot in its worlds (the paper's experiments 1, 3, 4 and 5).
    #[serde(default)]
    pub sinar: SinarDatasets,
    /// Optional: held-out recordings of p1 and p2 (other seeds, never used for a choice), on
    /// each of which the main rows and the "beyond the paper" rows are run again.
    #[serde(default)]
    pub runs: TestRuns,
}

/// Held-out recordings: each the paper's size, each a seed of its own.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TestRuns {
    /// Recordings of world p1 (events).
    pub events: Vec<PathBuf>,
    /// Recordings of world p2 (locations and rooms).
    pub localisation: Vec<PathBuf>,
    /// The development search's choices, run on these recordings beside the paper's settings.
    #[serde(default)]
    pub choices: Vec<Choice>,
    /// The seeds of the recordings the choices were made on (a held-out run of one of these is
    /// refused).
    #[serde(default)]
    pub development_seeds: Vec<u64>,
}

/// What `deploy/develop` chose for one main row on the development recordings.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Choice {
    /// The main row (`events`, `locations-one-leak`, `locations`, `rooms`).
    pub row: String,
    /// The candidate's name.
    pub candidate: String,
    /// Its `trainer train` flags (beyond `--task`).
    pub flags: Vec<String>,
    /// Its mean test performance over the development recordings.
    pub test_mean: f64,
    /// The settings `flags` give (filled by [`Choice::parse`]; not kept in experiments.json).
    #[serde(skip)]
    pub raw: RawConfig,
}

/// Flags a choice may not set: the protocol's, which every row shares (the plan sets the
/// reservoirs and their seeds; the folds, world and robot are the recording's and the paper's).
const PROTOCOL_FLAGS: [&str; 6] = [
    "--task",
    "--reservoirs",
    "--seed",
    "--folds",
    "--world",
    "--robot",
];

impl Choice {
    /// A choice whose flags are parsed by the trainer's own flag definitions and checked as the
    /// settings of `task` (the row's).
    pub fn parse(
        row: &str,
        task: Task,
        candidate: &str,
        flags: Vec<String>,
        test_mean: f64,
    ) -> Result<Choice, String> {
        #[derive(clap::Parser)]
        #[command(no_binary_name = true)]
        struct Flags {
            #[command(flatten)]
            raw: RawConfig,
        }
        let context = || format!("row {row}, candidate '{candidate}', flags {flags:?}");
        if let Some(f) = flags.iter().find(|f| {
            PROTOCOL_FLAGS
                .iter()
                .any(|p| f.as_str() == *p || f.starts_with(&format!("{p}=")))
        }) {
            return Err(format!(
                "{}: {f} is the protocol's, not a setting a row may choose (refused: {})",
                context(),
                PROTOCOL_FLAGS.join(", ")
            ));
        }
        let parsed = <Flags as clap::Parser>::try_parse_from(&flags)
            .map_err(|e| format!("{}: {e}", context()))?;
        let mut check = parsed.raw.clone();
        check.task = Some(task);
        Settings::from_raw(check).map_err(|e| format!("{}: {e}", context()))?;
        Ok(Choice {
            row: row.into(),
            candidate: candidate.into(),
            flags,
            test_mean,
            raw: parsed.raw,
        })
    }
}

/// `deploy/develop`'s choices and the simulator seeds of the recordings it chose on.
#[derive(Debug, Clone, Default)]
pub struct Development {
    /// Per main row that has one, in the main rows' order.
    pub choices: Vec<Choice>,
    /// Seeds of the development recordings (none of them may be a held-out run's).
    pub seeds: Vec<u64>,
}

/// Reads `deploy/develop`'s JSON (`docs/results/development.json`), every choice checked: a
/// main row's, once, with settings the trainer takes.
pub fn load_choices(path: &Path) -> Result<Development, TrainError> {
    let bad = |message: String| TrainError::Data {
        path: path.to_path_buf(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // Its "results" hold every candidate (row, name, flags, mean), "chosen" each row's name,
    // "recordings" the development recordings per world.
    #[derive(Deserialize)]
    struct Candidate {
        row: String,
        candidate: String,
        flags: Vec<String>,
        test_mean: f64,
    }
    #[derive(Deserialize)]
    struct File {
        results: Vec<Candidate>,
        chosen: BTreeMap<String, String>,
        #[serde(default)]
        seeds: Option<Vec<u64>>,
        #[serde(default)]
        recordings: BTreeMap<String, Vec<String>>,
    }
    let file: File = serde_json::from_str(&text).map_err(|e| {
        bad(format!(
            "not a deploy/develop output (its \"results\" and \"chosen\"): {e}"
        ))
    })?;
    let mut choices = Vec::new();
    // In the main rows' order, whatever the file's.
    for main in over_runs_rows(&[]) {
        let Some(name) = file.chosen.get(&main.id) else {
            continue;
        };
        let mut found = file
            .results
            .iter()
            .filter(|c| c.row == main.id && &c.candidate == name);
        let (Some(c), None) = (found.next(), found.next()) else {
            return Err(bad(format!(
                "row '{}' chose '{name}', which is not exactly one of its results",
                main.id
            )));
        };
        choices.push(
            Choice::parse(
                &c.row,
                main.task,
                &c.candidate,
                c.flags.clone(),
                c.test_mean,
            )
            .map_err(bad)?,
        );
    }
    if let Some(other) = file
        .chosen
        .keys()
        .find(|k| !choices.iter().any(|c| &c.row == *k))
    {
        return Err(bad(format!(
            "chosen row '{other}' is not a main row (expected events, locations-one-leak, \
             locations or rooms)"
        )));
    }
    // The seeds as written, or (files from before they were) from deploy/develop's recording
    // names, `<world>-s<seed>.mcap`.
    let seeds = match file.seeds {
        Some(s) => s,
        None => {
            let mut seeds = Vec::new();
            for p in file.recordings.values().flatten() {
                let seed = recording_name(Path::new(p))
                    .rsplit_once("-s")
                    .and_then(|(_, s)| s.parse::<u64>().ok())
                    .ok_or_else(|| {
                        bad(format!(
                            "development recording '{p}' has no seed in its name \
                             (<world>-s<seed>.mcap) and the file no \"seeds\""
                        ))
                    })?;
                if !seeds.contains(&seed) {
                    seeds.push(seed);
                }
            }
            seeds
        }
    };
    if !choices.is_empty() && seeds.is_empty() {
        return Err(bad(
            "no development seeds: a choice must say what it was chosen on".into(),
        ));
    }
    Ok(Development { choices, seeds })
}

/// The SINAR robot's recordings, each optional.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SinarDatasets {
    /// World e1 (events, Table 3's SINAR row).
    pub e1: Option<PathBuf>,
    /// World e2 (locations, Table 5).
    pub e2: Option<PathBuf>,
    /// World e2-moving (locations with 11 moving obstacles, Table 5).
    pub e2_moving: Option<PathBuf>,
    /// World e3 (locations with identical areas, Table 5).
    pub e3: Option<PathBuf>,
}

/// Which recording an experiment reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dataset {
    /// [`Datasets::events`].
    Events,
    /// [`Datasets::localisation`].
    Localisation,
    /// [`Datasets::events_32ms`].
    Events32ms,
    /// [`Datasets::localisation_32ms`].
    Localisation32ms,
    /// [`Datasets::localisation_long`].
    LocalisationLong,
    /// [`SinarDatasets::e1`].
    SinarE1,
    /// [`SinarDatasets::e2`].
    SinarE2,
    /// [`SinarDatasets::e2_moving`].
    SinarE2Moving,
    /// [`SinarDatasets::e3`].
    SinarE3,
    /// The held-out p1 recording [`TestRuns::events`]`[i]`.
    EventsRun(usize),
    /// The held-out p2 recording [`TestRuns::localisation`]`[i]`.
    LocalisationRun(usize),
}

impl Datasets {
    fn path(&self, d: Dataset) -> Option<&Path> {
        match d {
            Dataset::Events => Some(&self.events),
            Dataset::Localisation => Some(&self.localisation),
            Dataset::Events32ms => self.events_32ms.as_deref(),
            Dataset::Localisation32ms => self.localisation_32ms.as_deref(),
            Dataset::LocalisationLong => self.localisation_long.as_deref(),
            Dataset::SinarE1 => self.sinar.e1.as_deref(),
            Dataset::SinarE2 => self.sinar.e2.as_deref(),
            Dataset::SinarE2Moving => self.sinar.e2_moving.as_deref(),
            Dataset::SinarE3 => self.sinar.e3.as_deref(),
            Dataset::EventsRun(i) => self.runs.events.get(i).map(PathBuf::as_path),
            Dataset::LocalisationRun(i) => self.runs.localisation.get(i).map(PathBuf::as_path),
        }
    }
}

/// A recording's name on the page and in row ids: its file name without `.mcap`.
pub fn recording_name(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

/// The paper's figures for a row (fractions), from its Tables 3, 5 and 6.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PaperRow {
    /// Where it comes from.
    pub table: String,
    /// Train performance.
    pub train: f64,
    /// Test performance.
    pub test: f64,
    /// Std of the test performance over reservoirs, where given.
    pub test_std: Option<f64>,
    /// Per-class test performance, where given (classes in order).
    pub per_class: Vec<f64>,
}

/// The paper's rows: the e-puck's, then the SINAR robot's (`sinar-…`; Table 5's "no" is
/// `-no-leak`, α = 1).
pub fn paper_row(id: &str) -> Option<PaperRow> {
    let row = |table: &str, train, test, test_std, per_class: &[f64]| PaperRow {
        table: table.into(),
        train,
        test,
        test_std,
        per_class: per_class.to_vec(),
    };
    match id {
        "events" => Some(row(
            "Table 3",
            0.932,
            0.923,
            None,
            &[0.869, 0.972, 0.967, 0.826],
        )),
        "locations-one-leak" => Some(row("Table 5", 0.872, 0.789, Some(0.004), &[])),
        "locations" => Some(row("Table 5", 0.904, 0.851, Some(0.005), &[])),
        "rooms" => Some(row(
            "Table 6",
            0.972,
            0.931,
            None,
            &[0.954, 0.915, 0.918, 0.931],
        )),
        "sinar-events" => Some(row(
            "Table 3",
            0.947,
            0.932,
            None,
            &[0.955, 0.956, 1.0, 0.996],
        )),
        "sinar-e2-no-leak" => Some(row("Table 5", 0.940, 0.892, Some(0.004), &[])),
        "sinar-e2" => Some(row("Table 5", 0.943, 0.907, Some(0.001), &[])),
        "sinar-e3-no-leak" => Some(row("Table 5", 0.944, 0.886, Some(0.003), &[])),
        "sinar-e3" => Some(row("Table 5", 0.944, 0.891, Some(0.003), &[])),
        "sinar-e2-moving-no-leak" => Some(row("Table 5", 0.930, 0.760, Some(0.007), &[])),
        "sinar-e2-moving" => Some(row("Table 5", 0.942, 0.791, Some(0.005), &[])),
        _ => None,
    }
}

/// One cross-validated configuration.
#[derive(Debug, Clone)]
pub struct Experiment {
    /// Short id (`events`, `locations-no-wheels`, …).
    pub id: String,
    /// What it shows.
    pub label: String,
    /// The task.
    pub task: Task,
    /// The recording.
    pub dataset: Dataset,
    /// Overrides of the task's defaults.
    pub raw: RawConfig,
    /// Reservoir or inputs only.
    pub features: Features,
    /// Wheel inputs zeroed.
    pub proximity_only: bool,
    /// Its prepared data goes to the ReservoirPy reference.
    pub reference: bool,
    /// Its final model is written, `models/<id>.safetensors` (the three main rows, and
    /// `sinar-e2` for the SINAR kidnapping run).
    pub model: bool,
    /// Its timeline (and, for locations, occupancy) figures are written: `<id>-timeline.png`,
    /// `<id>-occupancy.png`.
    pub figures: bool,
    /// The row over held-out runs this is one run of ([`OverRunsRow::id`]).
    pub group: Option<String>,
}

/// A row run on every held-out recording of its world ([`TestRuns`]): a main row with the
/// paper's settings, or with the development search's choice (`-beyond`).
#[derive(Debug, Clone)]
pub struct OverRunsRow {
    /// `events`, `locations-one-leak`, `locations`, `rooms`, or one of those with `-beyond`.
    pub id: String,
    /// What it is.
    pub label: String,
    /// The task.
    pub task: Task,
    /// The paper's row it is held against ([`paper_row`]).
    pub paper: String,
    /// Overrides of the task's defaults.
    pub raw: RawConfig,
}

/// The rows over held-out runs: the four main rows with the paper's settings, then each row
/// of `choices` with the setting `deploy/develop` chose on the development recordings (seeds
/// 1, 3, 4, 5; its table is docs/development.md) as `<row>-beyond`. The test recordings
/// (seeds 101…) chose nothing. `choices` are [`load_choices`]' (checked).
pub fn over_runs_rows(choices: &[Choice]) -> Vec<OverRunsRow> {
    let row = |id: &str, label: &str, task, paper: &str, raw| OverRunsRow {
        id: id.into(),
        label: label.into(),
        task,
        paper: paper.into(),
        raw,
    };
    let leak = |rates: &[f64]| RawConfig {
        leak_rates: Some(rates.to_vec()),
        ..RawConfig::default()
    };
    let mut rows = vec![
        row(
            "events",
            "events, the paper's settings (Table 2: α = 0.8)",
            Task::Events,
            "events",
            RawConfig::default(),
        ),
        row(
            "locations-one-leak",
            "locations, one leak rate α = 1 (Table 5 \"no\")",
            Task::Locations,
            "locations-one-leak",
            leak(&[1.0]),
        ),
        row(
            "locations",
            "locations, 3 pools α = 0.05, 0.8, 1 (Table 4)",
            Task::Locations,
            "locations",
            RawConfig::default(),
        ),
        row(
            "rooms",
            "rooms, 3 pools α = 0.05, 0.8, 1 (Table 4)",
            Task::Rooms,
            "rooms",
            RawConfig::default(),
        ),
    ];
    let mains = rows.clone();
    for c in choices {
        let Some(main) = mains.iter().find(|m| m.id == c.row) else {
            continue;
        };
        rows.push(OverRunsRow {
            id: format!("{}-beyond", c.row),
            label: format!(
                "{}, chosen on development runs: {}",
                match main.id.as_str() {
                    "locations-one-leak" => "locations, one leak rate",
                    _ => main.id.as_str(),
                },
                c.candidate
            ),
            task: main.task,
            paper: main.paper.clone(),
            raw: c.raw.clone(),
        });
    }
    rows
}

impl Experiment {
    fn new(id: &str, label: &str, task: Task, dataset: Dataset) -> Experiment {
        Experiment {
            id: id.into(),
            label: label.into(),
            task,
            dataset,
            raw: RawConfig::default(),
            features: Features::Reservoir,
            proximity_only: false,
            reference: false,
            model: false,
            figures: false,
            group: None,
        }
    }
}

/// The experiments of `plan` on `data` (rows whose recording is absent are left out), then the
/// Fig. 5 sweep.
pub fn experiments(plan: &Plan, data: &Datasets) -> Vec<Experiment> {
    use Dataset::*;
    let mut v = Vec::new();
    for (task, dataset, name) in [
        (Task::Events, Events, "events"),
        (Task::Locations, Localisation, "locations"),
        (Task::Rooms, Localisation, "rooms"),
    ] {
        let mut main = Experiment::new(
            name,
            match task {
                Task::Events => "events, the paper's settings (Table 2)",
                Task::Locations => "locations, 3 pools α = 0.05, 0.8, 1 (Table 4)",
                Task::Rooms => "rooms, 3 pools α = 0.05, 0.8, 1 (Table 4)",
            },
            task,
            dataset,
        );
        main.reference = true;
        main.model = true;
        main.figures = true;
        v.push(main);
        // One leak rate against 3 pools for every task: Table 5 has both for locations; the
        // paper ran events with one (Table 2) and rooms with the pools (Table 4).
        match task {
            Task::Locations | Task::Rooms => {
                let mut one = Experiment::new(
                    &format!("{name}-one-leak"),
                    &format!("{name}, one leak rate α = 1 (resampling only, Table 5 \"no\")"),
                    task,
                    dataset,
                );
                one.raw.leak_rates = Some(vec![1.0]);
                one.reference = task == Task::Locations;
                v.push(one);
            }
            Task::Events => {
                let mut pools = Experiment::new(
                    "events-pools",
                    "events, 3 pools α = 0.05, 0.8, 1 (Table 4's) instead of α = 0.8",
                    task,
                    dataset,
                );
                pools.raw.leak_rates = Some(vec![0.05, 0.8, 1.0]);
                v.push(pools);
            }
        }
        let mut inputs = Experiment::new(
            &format!("{name}-no-reservoir"),
            &format!("{name}, no reservoir: the same readout on the inputs of each block"),
            task,
            dataset,
        );
        inputs.features = Features::Inputs;
        v.push(inputs);
        let mut prox = Experiment::new(
            &format!("{name}-no-wheels"),
            &format!("{name}, distance sensors only (wheel speeds zeroed)"),
            task,
            dataset,
        );
        prox.proximity_only = true;
        v.push(prox);
    }
    let mut fisher = Experiment::new(
        "events-fisher",
        "events, Fisher labels always (eq. 5) instead of chosen on validation",
        Task::Events,
        Events,
    );
    fisher.raw.labels = Some(Labels::Fisher);
    v.push(fisher);
    for (task, dataset, name) in [
        (Task::Events, Events32ms, "events"),
        (Task::Locations, Localisation32ms, "locations"),
        (Task::Rooms, Localisation32ms, "rooms"),
    ] {
        if data.path(dataset).is_some() {
            v.push(Experiment::new(
                &format!("{name}-32ms"),
                &format!("{name}, the same number of frames at 32 ms (half the driving)"),
                task,
                dataset,
            ));
        }
    }
    for (task, name) in [(Task::Locations, "locations"), (Task::Rooms, "rooms")] {
        if data.path(LocalisationLong).is_some() {
            v.push(Experiment::new(
                &format!("{name}-long"),
                &format!("{name}, the same run continued to twice the paper's frames"),
                task,
                LocalisationLong,
            ));
        }
    }
    // The SINAR rows: the paper's settings for that robot (its column of Tables 2 and 4), with
    // the leak rate α = 0.6 and without it (α = 1, Table 5's "no").
    for (task, dataset, id, world) in [
        (Task::Events, SinarE1, "sinar-events", "e1"),
        (Task::Locations, SinarE2, "sinar-e2", "e2"),
        (
            Task::Locations,
            SinarE2Moving,
            "sinar-e2-moving",
            "e2-moving",
        ),
        (Task::Locations, SinarE3, "sinar-e3", "e3"),
    ] {
        if data.path(dataset).is_none() {
            continue;
        }
        let table = if task == Task::Events { 2 } else { 4 };
        let mut with = Experiment::new(
            id,
            &format!("SINAR, {task} in {world}, the paper's settings (Table {table}: α = 0.6)"),
            task,
            dataset,
        );
        with.raw.robot = Some("sinar".into());
        with.figures = true;
        // The SINAR kidnapping run (the paper's, in E2) uses this one.
        with.model = id == "sinar-e2";
        let mut without = Experiment::new(
            &format!("{id}-no-leak"),
            &format!("SINAR, {task} in {world}, no leak rate (α = 1, Table 5 \"no\")"),
            task,
            dataset,
        );
        without.raw.robot = Some("sinar".into());
        without.raw.leak_rates = Some(vec![1.0]);
        v.push(without);
        v.push(with);
    }
    // Every row over runs on each held-out recording of its world.
    for row in over_runs_rows(&data.runs.choices) {
        let (count, dataset): (usize, fn(usize) -> Dataset) = match row.task {
            Task::Events => (data.runs.events.len(), EventsRun),
            Task::Locations | Task::Rooms => (data.runs.localisation.len(), LocalisationRun),
        };
        for i in 0..count {
            let name = recording_name(data.path(dataset(i)).expect("i < count"));
            let mut e = Experiment::new(
                &format!("{}@{name}", row.id),
                &format!("{} on {name}", row.label),
                row.task,
                dataset(i),
            );
            e.raw = row.raw.clone();
            e.group = Some(row.id.clone());
            v.push(e);
        }
    }
    for &d_t in &plan.sweep_d_t {
        for &n in &plan.sweep_neurons {
            let mut e = Experiment::new(
                &format!("sweep-dt{d_t}-n{n}"),
                &format!("events, d_t = {d_t}, n_r = {n}"),
                Task::Events,
                Events,
            );
            e.raw.d_t = Some(d_t);
            e.raw.neurons = Some(n);
            v.push(e);
        }
    }
    v
}

/// What one experiment measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExperimentResult {
    /// Its id.
    pub id: String,
    /// What it shows.
    pub label: String,
    /// The task.
    pub task: Task,
    /// The recording.
    pub recording: String,
    /// Raw frames scored.
    pub frames: usize,
    /// d_t.
    pub d_t: u32,
    /// Neurons (0: no reservoir).
    pub neurons: usize,
    /// Leak rates of the pools.
    pub leak_rates: Vec<f64>,
    /// Rates of the pools' band-pass stages (empty: leaky neurons, the paper).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub band_rates: Vec<f64>,
    /// How W_res was stored (`int8`, `f32`, or `bf16` in runs before it was retired; empty in runs before it was recorded).
    #[serde(default)]
    pub storage: String,
    /// Folds.
    pub folds: usize,
    /// Reservoirs.
    pub reservoirs: usize,
    /// Train performance over reservoirs.
    pub train: MeanStd,
    /// Test performance over reservoirs.
    pub test: MeanStd,
    /// Share of the most frequent class.
    pub chance: f64,
    /// Per class (then "none" where present): name, raw test frames, performance.
    pub per_class: Vec<(String, u64, Option<f64>)>,
    /// Folds (over all reservoirs) that chose Fisher labels, of all folds.
    pub fisher_folds: (usize, usize),
    /// Wall time, s.
    pub seconds: f64,
    /// The earlier row whose results these are (the same settings on the same recording).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub same_as: Option<String>,
    /// Where its reservoirs' time went, summed over them (s on the trainer's threads; zero for
    /// a row that took an earlier row's results, or in runs before it was recorded).
    #[serde(default)]
    pub phases: protocol::Phases,
    /// For a localisation row with a model: the map its reservoir holds ([`crate::map`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<crate::map::HeldMap>,
}

/// Everything `reproduce run` measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Reproduction {
    /// The plan.
    pub plan: Plan,
    /// The recordings.
    pub datasets: Datasets,
    /// Per recording: its run metadata (world, seed, frame period, …) and frames.
    pub recordings: BTreeMap<String, (BTreeMap<String, String>, usize)>,
    /// Every experiment, in order.
    pub experiments: Vec<ExperimentResult>,
    /// The rows over held-out runs (empty when none were given).
    #[serde(default)]
    pub over_runs: Vec<OverRuns>,
    /// Wall time of all experiments, s.
    pub seconds: f64,
    /// echoloc's version (the workspace's, which the trainer shares).
    pub version: String,
}

impl Reproduction {
    /// The result of experiment `id`.
    pub fn get(&self, id: &str) -> Option<&ExperimentResult> {
        self.experiments.iter().find(|e| e.id == id)
    }
}

/// One row over held-out runs: its runs' results pooled.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OverRuns {
    /// [`OverRunsRow::id`].
    pub id: String,
    /// What it is.
    pub label: String,
    /// The task.
    pub task: Task,
    /// The paper's row it is held against.
    pub paper: String,
    /// Its experiment on each recording, in order (ids of [`Reproduction::experiments`]).
    pub runs: Vec<String>,
    /// Each recording's name and the simulator seed it was recorded with.
    pub recordings: Vec<(String, String)>,
    /// Train performance over every recording × reservoir.
    pub train: MeanStd,
    /// Test performance over every recording × reservoir.
    pub test: MeanStd,
    /// Each recording's mean test performance over its reservoirs, in order.
    pub run_means: Vec<f64>,
    /// Mean and std of `run_means`: how much the run the robot drove moves the row.
    pub between_runs: MeanStd,
}

/// Mean and population std over the union of groups of equal size, from each group's own
/// (population) mean and std: the mean of the means, and the mean of std² + (mean − grand)².
pub fn pooled(groups: &[MeanStd]) -> MeanStd {
    let n = groups.len().max(1) as f64;
    let mean = groups.iter().map(|g| g.mean).sum::<f64>() / n;
    let var = groups
        .iter()
        .map(|g| g.std * g.std + (g.mean - mean).powi(2))
        .sum::<f64>()
        / n;
    MeanStd {
        mean,
        std: var.sqrt(),
    }
}

/// Pools each [`over_runs_rows`] row's runs among `results` (rows with no run are left out).
fn over_runs(
    list: &[Experiment],
    results: &[ExperimentResult],
    recordings: &BTreeMap<String, (BTreeMap<String, String>, usize)>,
    choices: &[Choice],
) -> Vec<OverRuns> {
    over_runs_rows(choices)
        .into_iter()
        .filter_map(|row| {
            let runs: Vec<&ExperimentResult> = list
                .iter()
                .zip(results)
                .filter(|(e, _)| e.group.as_deref() == Some(row.id.as_str()))
                .map(|(_, r)| r)
                .collect();
            if runs.is_empty() {
                return None;
            }
            let run_means: Vec<f64> = runs.iter().map(|r| r.test.mean).collect();
            Some(OverRuns {
                recordings: runs
                    .iter()
                    .map(|r| {
                        let seed = recordings
                            .get(&r.recording)
                            .and_then(|(run, _)| run.get("seed").cloned())
                            .unwrap_or_default();
                        (recording_name(Path::new(&r.recording)), seed)
                    })
                    .collect(),
                train: pooled(&runs.iter().map(|r| r.train).collect::<Vec<_>>()),
                test: pooled(&runs.iter().map(|r| r.test).collect::<Vec<_>>()),
                between_runs: MeanStd::of(&run_means),
                run_means,
                runs: runs.iter().map(|r| r.id.clone()).collect(),
                id: row.id,
                label: row.label,
                task: row.task,
                paper: row.paper,
            })
        })
        .collect()
}

/// The prepared data of one experiment for the ReservoirPy reference: the same normalised
/// block inputs, labels, folds, λ grid and reservoir hyper-parameters.
#[derive(Debug, Serialize)]
struct ReferenceExport<'a> {
    id: &'a str,
    task: Task,
    d_t: u32,
    classes: usize,
    allow_none: bool,
    folds: usize,
    reservoirs: usize,
    seed: u64,
    neurons: usize,
    leak_rates: &'a [f64],
    spectral_radius: f64,
    input_scaling: f64,
    bias_scaling: f64,
    lambdas: &'a [f64],
    labels: Labels,
    /// Per recording: blocks × inputs.
    inputs: &'a [Vec<Vec<f32>>],
    block_labels: &'a [i32],
    raw_labels: &'a [i32],
    /// Our own result on the same data, for the comparison.
    ours_test: MeanStd,
    ours_train: MeanStd,
}

/// Runs every experiment of `plan` on `data` into `out` (created). `progress(done, total, id)`
/// is told after each experiment.
pub fn run(
    plan: &Plan,
    data: &Datasets,
    out: &Path,
    progress: &(dyn Fn(usize, usize, &str) + Sync),
) -> Result<Reproduction, TrainError> {
    let mkdir = |p: &Path| {
        std::fs::create_dir_all(p).map_err(|source| TrainError::Io {
            path: p.to_path_buf(),
            source,
        })
    };
    mkdir(out)?;
    mkdir(&out.join("models"))?;
    mkdir(&out.join("reference"))?;
    let start = std::time::Instant::now();
    let list = experiments(plan, data);
    let mut segments: BTreeMap<PathBuf, data::Segment> = BTreeMap::new();
    let mut recordings = BTreeMap::new();
    let mut results = Vec::new();
    let mut earlier: HashMap<String, (String, Vec<protocol::ReservoirResult>)> = HashMap::new();
    let mut held_out_seeds = Vec::new();
    // The held-out runs are read and checked first: a wrong one fails in seconds, not after the
    // rows before it.
    for path in data.runs.events.iter().chain(&data.runs.localisation) {
        if segments.contains_key(path) {
            return Err(TrainError::Data {
                path: path.clone(),
                message: "given twice as a held-out run: its rows would be counted twice".into(),
            });
        }
        let s = data::load(path)?;
        check_held_out(path, &s, &data.runs.development_seeds, &mut held_out_seeds)?;
        keep(path, s, &mut segments, &mut recordings);
    }
    for (i, e) in list.iter().enumerate() {
        let path = data
            .path(e.dataset)
            .expect("experiments() keeps present datasets");
        if !segments.contains_key(path) {
            keep(path, data::load(path)?, &mut segments, &mut recordings);
        }
        let seg = std::slice::from_ref(&segments[path]);
        let mut raw = e.raw.clone();
        raw.task = Some(e.task);
        raw.reservoirs = Some(plan.reservoirs);
        raw.seed = Some(plan.seed);
        let mut settings = Settings::from_raw(raw)?;
        settings.features = e.features;
        settings.proximity_only = e.proximity_only;
        let world = world_of(&settings, seg)?;
        let names = world.class_names(e.task);
        let t0 = std::time::Instant::now();
        let prepared = protocol::prepare(seg, &settings, names.len())?;
        // A row with the settings and recording of an earlier row (Fig. 5's d_t 15, n_r 800
        // point is the events row) takes its results: the same bits, computed once.
        let key = format!(
            "{}\n{}",
            path.display(),
            serde_json::to_string(&settings).expect("settings serialise")
        );
        let (rs, same_as) = match earlier.get(&key) {
            Some((id, rs)) => (rs.clone(), Some(id.clone())),
            None => (protocol::evaluate(&settings, &prepared, &|| {})?, None),
        };
        let mut result = summarise(e, &settings, &prepared, &rs, &names, path, t0.elapsed());
        if same_as.is_some() {
            result.phases = protocol::Phases::default();
        }
        result.same_as = same_as;
        if result.same_as.is_none() {
            // Kept without the per-frame predictions (only this row's figures use them).
            let kept = rs
                .iter()
                .map(|r| protocol::ReservoirResult {
                    predictions: Vec::new(),
                    ..r.clone()
                })
                .collect();
            earlier.insert(key, (e.id.clone(), kept));
        }
        if e.reference {
            // ReservoirPy's reservoir is the leaky one: it would run another one than ours.
            assert!(
                settings.reservoir.band_rates.is_empty(),
                "{}: a ReservoirPy reference of band-pass neurons",
                e.id
            );
            let export = ReferenceExport {
                id: &e.id,
                task: e.task,
                d_t: settings.d_t,
                classes: prepared.classes,
                allow_none: e.task == Task::Events,
                folds: settings.folds,
                reservoirs: settings.reservoirs,
                seed: settings.seed,
                neurons: settings.reservoir.neurons,
                leak_rates: &settings.reservoir.leak_rates,
                spectral_radius: settings.reservoir.spectral_radius,
                input_scaling: settings.reservoir.input_scaling,
                bias_scaling: settings.reservoir.bias_scaling,
                lambdas: &settings.lambdas,
                labels: settings.labels,
                inputs: &prepared.inputs,
                block_labels: &prepared.block_labels,
                raw_labels: &prepared.raw_labels,
                ours_test: result.test,
                ours_train: result.train,
            };
            let p = out.join("reference").join(format!("{}.json", e.id));
            write(&p, serde_json::to_string(&export).unwrap().as_bytes())?;
        }
        if e.model {
            let chosen = rs[0].final_readout()?.clone();
            let provenance = model_provenance(
                &settings,
                &prepared,
                &chosen,
                &echoloc_world::identity::WorldId::of(&world),
                format!("reproduce: {}", e.id),
            );
            let model = protocol::final_model(
                &settings,
                &prepared,
                settings.seed,
                &chosen,
                names.clone(),
                provenance,
            )?;
            model.save(&out.join("models").join(format!("{}.safetensors", e.id)))?;
        }
        if e.model && e.task == Task::Locations {
            // The map its reservoir holds (the paper's section 6), over the world.
            let map = crate::map::held_map(&settings, &prepared, &rs[0], &names)?;
            // Distances up to the sensors' range; proximities (mostly far below 1 at a point's
            // centre) up to the largest mean reading drawn.
            let full_scale = match prepared.robot.ranges.first() {
                Some(r) if r.reads == echoloc_schemas::robot::Reading::Distance => r.range_m,
                _ => map
                    .points
                    .iter()
                    .flat_map(|p| p.expected.iter().chain(&p.measured))
                    .fold(1e-6f64, |a, b| a.max(*b)),
            };
            plots::held_map(
                &out.join(format!("{}-map.png", e.id)),
                &format!(
                    "{}: expected (filled, from the belief) and measured (outlined) sensing per \
                     point, last fold; full bar = {full_scale:.2}",
                    e.id
                ),
                &world,
                &map,
                full_scale,
            )?;
            result.map = Some(map);
        }
        if e.figures {
            echoloc_trainer::plots::task_figures(
                out,
                &format!("{}-timeline.png", e.id),
                &format!("{}-occupancy.png", e.id),
                e.task,
                &rs[0],
                &prepared,
                &world,
            )?;
        }
        results.push(result);
        progress(i + 1, list.len(), &e.id);
    }
    let reproduction = Reproduction {
        plan: plan.clone(),
        datasets: data.clone(),
        over_runs: over_runs(&list, &results, &recordings, &data.runs.choices),
        recordings,
        experiments: results,
        seconds: start.elapsed().as_secs_f64(),
        version: env!("CARGO_PKG_VERSION").into(),
    };
    plots::sweep(
        &out.join("fig5-dt-size.png"),
        "events: test performance over d_t and reservoir size (mean over reservoirs)",
        &sweep_points(&reproduction),
    )?;
    write(
        &out.join("experiments.json"),
        serde_json::to_string_pretty(&reproduction)
            .unwrap()
            .as_bytes(),
    )?;
    Ok(reproduction)
}

/// Keeps a loaded recording for the rows that read it, and its metadata and frames for the page.
fn keep(
    path: &Path,
    s: data::Segment,
    segments: &mut BTreeMap<PathBuf, data::Segment>,
    recordings: &mut BTreeMap<String, (BTreeMap<String, String>, usize)>,
) {
    // The page's setup table shows the sensors' range, which the robot description holds (the
    // `run` metadata did before there were descriptions).
    let mut run = s.run.clone();
    if let Some(r) = s.robot.ranges.first() {
        run.insert("sensor_range_m".into(), r.range_m.to_string());
    }
    recordings.insert(path.display().to_string(), (run, s.frames.len()));
    segments.insert(path.to_path_buf(), s);
}

/// A held-out run must be of a seed no choice was made on, and not a repeat of another held-out
/// run of its world (its results would be counted twice).
fn check_held_out(
    path: &Path,
    s: &data::Segment,
    development: &[u64],
    seen: &mut Vec<(String, u64)>,
) -> Result<(), TrainError> {
    let bad = |message: String| TrainError::Data {
        path: path.to_path_buf(),
        message,
    };
    let world = s.run.get("world").cloned().unwrap_or_default();
    let seed = s
        .run
        .get("seed")
        .and_then(|v| v.parse::<u64>().ok())
        .ok_or_else(|| {
            bad("a held-out run must say its simulator seed (run metadata \"seed\")".into())
        })?;
    if development.contains(&seed) {
        return Err(bad(format!(
            "held-out run of seed {seed}, a development seed ({}): the settings it would test \
             were chosen on it",
            development
                .iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    if seen.contains(&(world.clone(), seed)) {
        return Err(bad(format!(
            "a second held-out run of world {world} with seed {seed}: every run must be its own walk"
        )));
    }
    seen.push((world, seed));
    Ok(())
}

/// Fig. 5's points: (n_r, d_t, test mean, test std).
pub fn sweep_points(r: &Reproduction) -> Vec<(usize, u32, f64, f64)> {
    r.experiments
        .iter()
        .filter(|e| e.id.starts_with("sweep-"))
        .map(|e| (e.neurons, e.d_t, e.test.mean, e.test.std))
        .collect()
}

fn summarise(
    e: &Experiment,
    settings: &Settings,
    prepared: &Prepared,
    rs: &[protocol::ReservoirResult],
    names: &[String],
    path: &Path,
    took: std::time::Duration,
) -> ExperimentResult {
    let per_class = report::pooled_classes(rs, names)
        .1
        .into_iter()
        .map(|c| (c.name, c.frames, c.performance))
        .collect();
    let chance = report::majority_share(&prepared.raw_labels);
    let folds: Vec<&protocol::FoldResult> = rs.iter().flat_map(|r| &r.folds).collect();
    ExperimentResult {
        id: e.id.clone(),
        label: e.label.clone(),
        task: e.task,
        recording: path.display().to_string(),
        frames: prepared.raw_labels.len(),
        d_t: settings.d_t,
        neurons: match e.features {
            Features::Reservoir => settings.reservoir.neurons,
            Features::Inputs => 0,
        },
        leak_rates: settings.reservoir.leak_rates.clone(),
        band_rates: settings.reservoir.band_rates.clone(),
        storage: serde_json::to_value(settings.reservoir.storage())
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default(),
        folds: settings.folds,
        reservoirs: settings.reservoirs,
        train: MeanStd::of(&rs.iter().map(|r| r.train).collect::<Vec<_>>()),
        test: MeanStd::of(&rs.iter().map(|r| r.test).collect::<Vec<_>>()),
        chance,
        per_class,
        fisher_folds: (folds.iter().filter(|f| f.fisher).count(), folds.len()),
        seconds: took.as_secs_f64(),
        same_as: None,
        phases: protocol::Phases::total(rs.iter().map(|r| r.seconds)),
        map: None,
    }
}

/// Reads a `reproduce run` output.
pub fn load(dir: &Path) -> Result<Reproduction, TrainError> {
    let p = dir.join("experiments.json");
    let text = std::fs::read_to_string(&p).map_err(|source| TrainError::Io {
        path: p.clone(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| TrainError::Data {
        path: p,
        message: format!("not a `reproduce run` output: {e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn datasets(with_32: bool) -> Datasets {
        Datasets {
            events: "p1.mcap".into(),
            localisation: "p2.mcap".into(),
            events_32ms: with_32.then(|| "p1-32.mcap".into()),
            localisation_32ms: with_32.then(|| "p2-32.mcap".into()),
            localisation_long: with_32.then(|| "p2-80k.mcap".into()),
            sinar: SinarDatasets::default(),
            runs: TestRuns::default(),
        }
    }

    #[test]
    fn every_paper_row_is_run_with_its_baselines_and_the_sweep() {
        let plan = Plan::of(Mode::Quick);
        let ids: Vec<String> = experiments(&plan, &datasets(false))
            .into_iter()
            .map(|e| e.id)
            .collect();
        for id in [
            "events",
            "locations",
            "locations-one-leak",
            "rooms",
            "events-no-reservoir",
            "locations-no-wheels",
            "rooms-no-reservoir",
            "events-fisher",
        ] {
            assert!(ids.contains(&id.to_string()), "{id} missing from {ids:?}");
            if !id.contains('-') || id == "locations-one-leak" {
                assert!(paper_row(id).is_some(), "{id} has no paper row");
            }
        }
        assert!(!ids.iter().any(|i| i.ends_with("-32ms")));
        let sweep = ids.iter().filter(|i| i.starts_with("sweep-")).count();
        assert_eq!(sweep, plan.sweep_d_t.len() * plan.sweep_neurons.len());
        let with = experiments(&plan, &datasets(true));
        assert_eq!(with.iter().filter(|e| e.id.ends_with("-32ms")).count(), 3);
        assert_eq!(with.iter().filter(|e| e.id.ends_with("-long")).count(), 2);
        assert!(!ids.iter().any(|i| i.starts_with("sinar-")));
    }

    #[test]
    fn every_sinar_recording_gives_its_rows_with_and_without_the_leak_rate() {
        let mut data = datasets(false);
        data.sinar = SinarDatasets {
            e1: Some("e1.mcap".into()),
            e2: Some("e2.mcap".into()),
            e2_moving: None,
            e3: Some("e3.mcap".into()),
        };
        let list = experiments(&Plan::of(Mode::Full), &data);
        let sinar: Vec<&Experiment> = list.iter().filter(|e| e.id.starts_with("sinar-")).collect();
        let ids: Vec<&str> = sinar.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                "sinar-events-no-leak",
                "sinar-events",
                "sinar-e2-no-leak",
                "sinar-e2",
                "sinar-e3-no-leak",
                "sinar-e3",
            ]
        );
        for e in &sinar {
            // The SINAR column of the paper's tables, and the paper's figure to set it beside
            // (Table 3 has the events row with the leak rate only).
            assert_eq!(e.raw.robot.as_deref(), Some("sinar"));
            let alpha_one = e.id.ends_with("-no-leak");
            let mut raw = e.raw.clone();
            raw.task = Some(e.task);
            let settings = Settings::from_raw(raw).unwrap();
            let alpha = if alpha_one { 1.0 } else { 0.6 };
            assert_eq!(settings.reservoir.leak_rates, [alpha], "{}", e.id);
            assert_eq!(
                e.figures, !alpha_one,
                "{}: figures of the row with the leak rate",
                e.id
            );
            assert_eq!(
                e.model,
                e.id == "sinar-e2",
                "{}: the kidnapping run's model",
                e.id
            );
            assert_eq!(
                paper_row(&e.id).is_some(),
                e.id != "sinar-events-no-leak",
                "{}",
                e.id
            );
        }
    }

    #[test]
    fn only_the_main_rows_write_models_and_the_one_leak_row_has_alpha_one() {
        let list = experiments(&Plan::of(Mode::Full), &datasets(false));
        let models: Vec<&str> = list
            .iter()
            .filter(|e| e.model)
            .map(|e| e.id.as_str())
            .collect();
        assert_eq!(models, ["events", "locations", "rooms"]);
        let one = list.iter().find(|e| e.id == "locations-one-leak").unwrap();
        assert_eq!(one.raw.leak_rates, Some(vec![1.0]));
    }

    #[test]
    fn every_row_over_runs_runs_once_on_each_held_out_recording_of_its_world() {
        let mut data = datasets(false);
        data.runs = TestRuns {
            events: vec!["a/p1-s101.mcap".into(), "a/p1-s102.mcap".into()],
            localisation: vec![
                "b/p2-s101.mcap".into(),
                "b/p2-s102.mcap".into(),
                "b/p2-s103.mcap".into(),
            ],
            choices: vec![Choice::parse(
                "rooms",
                Task::Rooms,
                "4 pools",
                vec!["--leak-rates".into(), "0.05,0.2,0.8,1".into()],
                0.9,
            )
            .unwrap()],
            development_seeds: vec![1, 3],
        };
        let list = experiments(&Plan::of(Mode::Quick), &data);
        let rows = over_runs_rows(&data.runs.choices);
        assert_eq!(rows.last().unwrap().id, "rooms-beyond");
        for row in rows {
            let runs: Vec<&Experiment> = list
                .iter()
                .filter(|e| e.group.as_deref() == Some(row.id.as_str()))
                .collect();
            let (world, n) = match row.task {
                Task::Events => ("p1", 2),
                _ => ("p2", 3),
            };
            assert_eq!(runs.len(), n, "{}", row.id);
            for (i, e) in runs.iter().enumerate() {
                let name = format!("{world}-s{}", 101 + i);
                assert_eq!(e.id, format!("{}@{name}", row.id));
                assert_eq!(recording_name(data.path(e.dataset).unwrap()), name);
                assert_eq!(e.raw.leak_rates, row.raw.leak_rates, "{}", e.id);
                assert_eq!(e.task, row.task);
                assert!(!e.model && !e.figures && !e.reference, "{}", e.id);
            }
            assert!(paper_row(&row.paper).is_some(), "{}", row.id);
        }
        // No held-out recordings: no rows over runs, and the seed-1 rows are not touched.
        let plain = experiments(&Plan::of(Mode::Quick), &datasets(false));
        assert!(plain.iter().all(|e| e.group.is_none()));
        assert_eq!(
            plain.iter().map(|e| &e.id).collect::<Vec<_>>(),
            list.iter()
                .filter(|e| e.group.is_none())
                .map(|e| &e.id)
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn pooled_groups_give_the_mean_and_std_of_all_their_members() {
        let groups = [
            vec![0.81, 0.80, 0.83],
            vec![0.90, 0.88, 0.91],
            vec![0.70, 0.74, 0.72],
        ];
        let all: Vec<f64> = groups.iter().flatten().copied().collect();
        let direct = MeanStd::of(&all);
        let from_groups = pooled(&groups.iter().map(|g| MeanStd::of(g)).collect::<Vec<_>>());
        assert!((direct.mean - from_groups.mean).abs() < 1e-12);
        assert!((direct.std - from_groups.std).abs() < 1e-12);
    }

    fn development_file(dir: &Path, results: &str, chosen: &str) -> PathBuf {
        let p = dir.join("development.json");
        let recordings = r#""recordings": {"localisation": ["t/p2-s1.mcap", "t/p2-s3.mcap"]}"#;
        std::fs::write(
            &p,
            format!(r#"{{"results": [{results}], "chosen": {{{chosen}}}, {recordings}}}"#),
        )
        .unwrap();
        p
    }

    const RESULTS: &str = r#"
        {"row": "locations", "candidate": "paper", "flags": [], "test_mean": 0.86},
        {"row": "locations", "candidate": "2 pools", "flags": ["--leak-rates", "0.1,0.3"], "test_mean": 0.87},
        {"row": "rooms", "candidate": "sr", "flags": ["--spectral-radius", "0.99"], "test_mean": 0.9}"#;

    #[test]
    fn the_development_choices_become_rows_beyond_with_the_trainers_own_flags() {
        let dir = tempfile::tempdir().unwrap();
        let p = development_file(
            dir.path(),
            RESULTS,
            r#""rooms": "sr", "locations": "2 pools""#,
        );
        let development = load_choices(&p).unwrap();
        // From deploy/develop's recording names, in a file from before it wrote the seeds.
        assert_eq!(development.seeds, [1, 3]);
        let choices = development.choices;
        // In the main rows' order, not the file's.
        assert_eq!(
            choices.iter().map(|c| c.row.as_str()).collect::<Vec<_>>(),
            ["locations", "rooms"]
        );
        let rows = over_runs_rows(&choices);
        let ids: Vec<&str> = rows.iter().map(|r| r.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                "events",
                "locations-one-leak",
                "locations",
                "rooms",
                "locations-beyond",
                "rooms-beyond"
            ]
        );
        assert_eq!(rows[4].raw.leak_rates, Some(vec![0.1, 0.3]));
        assert_eq!(rows[4].paper, "locations");
        assert_eq!(rows[5].raw.spectral_radius, Some(0.99));
        assert_eq!(rows[5].task, Task::Rooms);
        assert!(rows[5].label.contains("sr"), "{}", rows[5].label);
    }

    #[test]
    fn a_bad_development_file_is_refused_with_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        for (results, chosen, want) in [
            (RESULTS, r#""walls": "sr""#, "'walls' is not a main row"),
            (RESULTS, r#""rooms": "nothing""#, "chose 'nothing'"),
            (
                r#"{"row": "rooms", "candidate": "x", "flags": ["--leak-rates", "fast"], "test_mean": 0.9}"#,
                r#""rooms": "x""#,
                "fast",
            ),
            (
                r#"{"row": "rooms", "candidate": "x", "flags": ["--task", "events"], "test_mean": 0.9}"#,
                r#""rooms": "x""#,
                "--task is the protocol's",
            ),
            (
                r#"{"row": "rooms", "candidate": "x", "flags": ["--reservoirs=3"], "test_mean": 0.9}"#,
                r#""rooms": "x""#,
                "--reservoirs=3 is the protocol's",
            ),
            (
                r#"{"row": "rooms", "candidate": "x", "flags": ["--leak-rates", "0"], "test_mean": 0.9}"#,
                r#""rooms": "x""#,
                "leak",
            ),
            (
                r#"{"row": "rooms", "candidate": "x", "flags": ["--spectral-radius", "-1"], "test_mean": 0.9}"#,
                r#""rooms": "x""#,
                "spectral",
            ),
        ] {
            let p = development_file(dir.path(), results, chosen);
            let e = load_choices(&p).unwrap_err().to_string();
            assert!(
                e.contains(want) && e.contains("development.json"),
                "{want:?} not in {e}"
            );
        }
        // A choice that cannot say what it was chosen on.
        std::fs::write(
            dir.path().join("development.json"),
            format!(r#"{{"results": [{RESULTS}], "chosen": {{"rooms": "sr"}}}}"#),
        )
        .unwrap();
        let e = load_choices(&dir.path().join("development.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no development seeds"), "{e}");
        std::fs::write(dir.path().join("development.json"), "{}").unwrap();
        let e = load_choices(&dir.path().join("development.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a deploy/develop output"), "{e}");
    }

    #[test]
    fn a_held_out_run_of_a_development_seed_or_a_repeat_is_refused() {
        let segment = |seed: &str| data::Segment {
            path: "p2-s.mcap".into(),
            frames: Vec::new(),
            truth: Vec::new(),
            gaps: 0,
            missing: 0,
            run: BTreeMap::from([
                ("world".to_string(), "p2".to_string()),
                ("seed".to_string(), seed.to_string()),
            ]),
            robot: echoloc_schemas::Robot::epuck(0.15).unwrap(),
        };
        let mut seen = Vec::new();
        let dev = [1, 3, 4, 5];
        let p = Path::new("r/p2-s101.mcap");
        check_held_out(p, &segment("101"), &dev, &mut seen).unwrap();
        check_held_out(p, &segment("102"), &dev, &mut seen).unwrap();
        let e = check_held_out(p, &segment("101"), &dev, &mut seen)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("second held-out run of world p2 with seed 101"),
            "{e}"
        );
        let e = check_held_out(p, &segment("4"), &dev, &mut seen)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("seed 4, a development seed (1, 3, 4, 5)") && e.contains("p2-s101"),
            "{e}"
        );
        let e = check_held_out(p, &segment("x"), &dev, &mut seen)
            .unwrap_err()
            .to_string();
        assert!(e.contains("simulator seed"), "{e}");
    }
}
