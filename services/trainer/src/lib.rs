//! # echoloc-trainer: from MCAP recordings to a trained model, a report and plots
//!
//! `trainer train --task rooms recordings/p2-s1.mcap` reads the recordings' sensors and truth,
//! runs the paper's protocol ([`protocol`]) over N random reservoirs, and writes the final model
//! (reservoir of the first seed, trained on all data with the λ and labelling that score best
//! on the validation folds pooled), a report (markdown and JSON) and plots. `trainer eval MODEL RECORDING` scores a saved model on another
//! recording through the same streaming predictor the inference service uses.
//!
//! The downsampling is `echoloc-downsampler`'s and the reservoir `echoloc-reservoir`'s: the
//! stages' own code, so offline and live agree.
#![warn(missing_docs)]

pub mod data;
pub mod online;
pub mod plots;
pub mod protocol;
pub mod report;

use echoloc_reservoir::esn::ReservoirConfig;
use echoloc_reservoir::ReservoirError;
use echoloc_schemas::Task;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors of training and evaluation. No model file is written after any of them.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A setting is impossible.
    #[error("invalid setting {field}: {message}")]
    Config {
        /// The setting (kebab-case, as in the config file).
        field: String,
        /// What is wrong and what is expected.
        message: String,
    },
    /// The config file is missing or malformed, or the flags cannot be put over it.
    #[error(transparent)]
    ConfigFile(#[from] echoloc_cli::layer::LayerError),
    /// A recording cannot be used.
    #[error("{}: {message}", path.display())]
    Data {
        /// The recording.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Reading a recording failed.
    #[error(transparent)]
    Recording(#[from] echoloc_schemas::recording::RecordingError),
    /// The world (class names) could not be loaded.
    #[error(transparent)]
    World(#[from] echoloc_world::WorldError),
    /// A recording's world cannot be had, or disagrees with `--world`.
    #[error(transparent)]
    RecordedWorld(#[from] echoloc_world::bundle::RecordedWorldError),
    /// Too little data for the folds.
    #[error(
        "{blocks} blocks of d_t = {d_t} raw frames are too few for {folds} folds: they need at least {needed} blocks ({} per fold), {} raw frames without gaps; record more frames or use fewer folds",
        protocol::MIN_BLOCKS_PER_FOLD,
        *needed as u64 * *d_t as u64
    )]
    TooShort {
        /// Downsampled frames available.
        blocks: usize,
        /// The downsampling factor.
        d_t: u32,
        /// Blocks needed.
        needed: usize,
        /// Folds asked for.
        folds: usize,
    },
    /// Reservoir or readout failure.
    #[error(transparent)]
    Reservoir(#[from] ReservoirError),
    /// A model file failure.
    #[error(transparent)]
    Model(#[from] echoloc_reservoir::model::ModelError),
    /// A numerical failure in the protocol.
    #[error("{0}")]
    Numerics(String),
    /// Writing the outputs failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
}

/// How the readout is fitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ReadoutKind {
    /// Ridge regression, λ by grid search on a validation fold.
    Ridge,
    /// Plain least squares (QR).
    LeastSquares,
}

/// How the ±1 class targets are labelled before the readout is fitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Labels {
    /// Fisher labels (the paper's eq. 5): each output's targets rescaled to sum to 0.
    Fisher,
    /// The plain ±1 targets.
    Plain,
    /// Whichever of the two scores better on the validation fold, chosen together with λ.
    /// Fisher labels equalise the classes' weight, which moves a "none" decision (all outputs
    /// negative) toward false alarms when "none" is most frames; the validation fold decides.
    Validated,
}

impl Labels {
    /// The Fisher settings to try: `true` = Fisher labels.
    pub fn candidates(self) -> &'static [bool] {
        match self {
            Labels::Fisher => &[true],
            Labels::Plain => &[false],
            Labels::Validated => &[true, false],
        }
    }
}

/// What the readout sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Features {
    /// The reservoir's state (the paper).
    #[default]
    Reservoir,
    /// The normalised downsampled inputs themselves: the same readout without a reservoir, so
    /// without memory beyond one block of d_t frames (a baseline; no model file).
    Inputs,
}

/// Settings as given by flags or written in a TOML config (the same keys, kebab-case); unset
/// fields take the task's defaults (the paper's Tables 2 and 4). Flags over a file:
/// [`echoloc_cli::layer::layered`].
#[derive(Debug, Clone, Default, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct RawConfig {
    /// `events`, `locations` or `rooms`.
    #[arg(long)]
    pub task: Option<Task>,
    /// Raw frames per reservoir step (default: events 15, locations 10, rooms 20).
    #[arg(long)]
    pub d_t: Option<u32>,
    /// Leak rate per pool, comma-separated, each in (0, 1] (default: events 0.8, else
    /// 0.05,0.8,1).
    #[arg(long, value_delimiter = ',')]
    pub leak_rates: Option<Vec<f64>>,
    /// Band-pass neurons: the rate of each pool's second low-pass stage, comma-separated, one per
    /// pool, each in [0, the pool's leak rate); 0 keeps a pool's neurons leaky (default: none,
    /// the paper).
    #[arg(long, value_delimiter = ',')]
    pub band_rates: Option<Vec<f64>>,
    /// Reservoir neurons (default 800).
    #[arg(long)]
    pub neurons: Option<usize>,
    /// W_in scaling s of {-s, 0, +s} (default: events 0.2, else 0.9).
    #[arg(long)]
    pub input_scaling: Option<f64>,
    /// Bias weight scaling (default: the input scaling).
    #[arg(long)]
    pub bias_scaling: Option<f64>,
    /// Spectral radius of W_res (default 0.9).
    #[arg(long)]
    pub spectral_radius: Option<f64>,
    /// Fraction of non-zero W_res entries (default 1: dense).
    #[arg(long)]
    pub connectivity: Option<f64>,
    /// Storage of W_res: `auto` (default: int8 up to 16,384 neurons, f32 beyond), `int8` or
    /// `f32`.
    #[arg(long, value_enum, hide_possible_values = true)]
    pub precision: Option<echoloc_reservoir::esn::Precision>,
    /// Cross-validation folds (default: events 8, locations 7, rooms 5).
    #[arg(long)]
    pub folds: Option<usize>,
    /// Random reservoirs to average over (default 30).
    #[arg(long)]
    pub reservoirs: Option<usize>,
    /// Ridge λ grid, comma-separated, each ≥ 0 (default 1e-5,…,1e4).
    #[arg(long, value_delimiter = ',')]
    pub lambdas: Option<Vec<f64>>,
    /// `ridge` (λ from the grid, chosen on validation; default) or `least-squares` (plain, no λ).
    #[arg(long, value_enum)]
    pub readout: Option<ReadoutKind>,
    /// Target labelling: `fisher` (eq. 5), `plain` (±1), or `validated`: the better of the two
    /// on the validation folds, chosen with λ (default).
    #[arg(long, value_enum)]
    pub labels: Option<Labels>,
    /// Seed of the first reservoir; reservoir r has seed + r (default 1).
    #[arg(long)]
    pub seed: Option<u64>,
    /// World (name or metadata path) naming the classes (default: the recording's).
    #[arg(long)]
    pub world: Option<String>,
    /// Whose column of the paper's Tables 2 and 4 the defaults come from: `epuck` or `sinar`
    /// (default: the recordings' robot; `epuck` for any other robot). Recordings of the other
    /// of the paper's two robots are refused.
    #[arg(long)]
    pub robot: Option<String>,
}

impl RawConfig {
    /// Reads a TOML config file.
    pub fn load(path: &Path) -> Result<RawConfig, TrainError> {
        Ok(echoloc_cli::layer::load(path)?)
    }

    /// `flags` over the settings in the config file `file` (if any).
    pub fn layered(file: Option<&Path>, flags: &RawConfig) -> Result<RawConfig, TrainError> {
        Ok(echoloc_cli::layer::layered(file, flags)?)
    }
}

/// The paper's robots, whose columns of Tables 2 and 4 give the defaults.
pub const PAPER_ROBOTS: [&str; 2] = ["epuck", "sinar"];

/// The paper's defaults for a task and robot (`"sinar"`, else the e-puck's): (d_t, leak rates,
/// input scaling, folds, readout). The paper has no SINAR rooms: they take its locations row.
pub fn task_defaults(task: Task, robot: &str) -> (u32, Vec<f64>, f64, usize, ReadoutKind) {
    match (task, robot == "sinar") {
        (Task::Events, false) => (15, vec![0.8], 0.2, 8, ReadoutKind::Ridge),
        (Task::Locations, false) => (10, vec![0.05, 0.8, 1.0], 0.9, 7, ReadoutKind::Ridge),
        (Task::Rooms, false) => (20, vec![0.05, 0.8, 1.0], 0.9, 5, ReadoutKind::Ridge),
        // Table 2: n_i 18, d_t 20, α 0.6, 7 folds, W_in ±0.2, ridge.
        (Task::Events, true) => (20, vec![0.6], 0.2, 7, ReadoutKind::Ridge),
        // Table 4: d_t 50, α 0.6, 3 folds, W_in ±0.1, least squares.
        (Task::Locations | Task::Rooms, true) => (50, vec![0.6], 0.1, 3, ReadoutKind::LeastSquares),
    }
}

/// The default ridge λ grid: 10 values, 1e-5 … 1e4.
pub fn default_lambdas() -> Vec<f64> {
    (0..10).map(|i| 10f64.powi(i - 5)).collect()
}

/// Validated training settings.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Settings {
    /// The task.
    pub task: Task,
    /// Raw frames per reservoir step.
    pub d_t: u32,
    /// The reservoir (its seed is the first reservoir's).
    pub reservoir: ReservoirConfig,
    /// Folds.
    pub folds: usize,
    /// Reservoirs.
    pub reservoirs: usize,
    /// λ grid, ascending.
    pub lambdas: Vec<f64>,
    /// Readout fit.
    pub readout: ReadoutKind,
    /// Target labelling.
    pub labels: Labels,
    /// What the readout sees (reservoir states, or the inputs alone as a baseline).
    pub features: Features,
    /// The wheel-speed inputs are zeroed after normalisation (the paper's ablation: distance
    /// sensors alone). Cross-validation only: no model file can express it.
    pub proximity_only: bool,
    /// Seed of the first reservoir.
    pub seed: u64,
    /// World override.
    pub world: Option<String>,
    /// The paper's robot whose defaults were asked for (`None`: the e-puck's, unasked).
    pub robot: Option<String>,
}

fn bad(field: &str, message: String) -> TrainError {
    TrainError::Config {
        field: field.into(),
        message,
    }
}

impl Settings {
    /// Validates raw settings; the error names the setting and value.
    pub fn from_raw(raw: RawConfig) -> Result<Settings, TrainError> {
        let task = raw.task.ok_or_else(|| {
            bad(
                "task",
                "missing: expected events, locations or rooms".into(),
            )
        })?;
        let robot = raw.robot.clone().unwrap_or_else(|| "epuck".into());
        if !PAPER_ROBOTS.contains(&robot.as_str()) {
            return Err(bad(
                "robot",
                format!("'{robot}': expected epuck or sinar (the paper's robots, whose defaults these are)"),
            ));
        }
        let (d_t, leak, scaling, folds, readout) = task_defaults(task, &robot);
        let d_t = raw.d_t.unwrap_or(d_t);
        if d_t == 0 {
            return Err(bad(
                "d-t",
                "0: the downsampling factor must be at least 1".into(),
            ));
        }
        let folds = raw.folds.unwrap_or(folds);
        if folds < 3 {
            return Err(bad(
                "folds",
                format!("{folds}: expected at least 3 (test, validation and training folds)"),
            ));
        }
        let reservoirs = raw.reservoirs.unwrap_or(30);
        if reservoirs == 0 {
            return Err(bad("reservoirs", "0: expected at least 1".into()));
        }
        let mut lambdas = raw.lambdas.unwrap_or_else(default_lambdas);
        if lambdas.is_empty() {
            return Err(bad("lambdas", "empty: expected at least one λ".into()));
        }
        if let Some(l) = lambdas.iter().find(|l| !(l.is_finite() && **l >= 0.0)) {
            return Err(bad(
                "lambdas",
                format!("{l}: a ridge λ must be finite and >= 0"),
            ));
        }
        lambdas.sort_by(f64::total_cmp);
        lambdas.dedup();
        let input_scaling = raw.input_scaling.unwrap_or(scaling);
        let seed = raw.seed.unwrap_or(1);
        let reservoir = ReservoirConfig {
            neurons: raw.neurons.unwrap_or(800),
            // Set from the recordings' robot when the reservoirs are built.
            inputs: 10,
            leak_rates: raw.leak_rates.unwrap_or(leak),
            band_rates: raw.band_rates.unwrap_or_default(),
            spectral_radius: raw.spectral_radius.unwrap_or(0.9),
            input_scaling,
            bias_scaling: raw.bias_scaling.unwrap_or(input_scaling),
            connectivity: raw.connectivity.unwrap_or(1.0),
            seed,
            precision: raw.precision.unwrap_or_default(),
        };
        reservoir.validate().map_err(|e| match e {
            ReservoirError::Config { field, message } => TrainError::Config { field, message },
            other => TrainError::Reservoir(other),
        })?;
        Ok(Settings {
            task,
            d_t,
            reservoir,
            folds,
            reservoirs,
            lambdas,
            readout: raw.readout.unwrap_or(readout),
            labels: raw.labels.unwrap_or(Labels::Validated),
            features: Features::Reservoir,
            proximity_only: false,
            seed,
            world: raw.world,
            robot: raw.robot,
        })
    }
}

/// Loads the world that names the classes: the one the first recording carries, or
/// `settings.world` (which must agree with a carried one), or the one its `run` metadata names;
/// every other recording must name the same world.
pub fn world_of(
    settings: &Settings,
    segments: &[data::Segment],
) -> Result<echoloc_world::World, TrainError> {
    let first = &segments[0];
    let rec = echoloc_schemas::recording::Recording::open(&first.path)?;
    let found = echoloc_world::bundle::recorded_world(&rec, settings.world.as_deref())?;
    if settings.world.is_none() {
        let first_id = recorded_world_id(&first.path, &first.run);
        for s in &segments[1..] {
            let id = recorded_world_id(&s.path, &s.run);
            if !id.same_world(&first_id) {
                return Err(TrainError::Data {
                    path: s.path.clone(),
                    message: format!(
                        "recorded in world '{}' ({}), the first recording in '{}' ({}){}",
                        id.name,
                        s.run.get("world").map_or("?", |w| w.as_str()),
                        first_id.name,
                        first.run.get("world").map_or("?", |w| w.as_str()),
                        if id.name == first_id.name {
                            ": the same name, other files"
                        } else {
                            ""
                        }
                    ),
                });
            }
        }
    }
    tracing::debug!(world = %found.world.name, source = found.source, "world");
    Ok(found.world)
}

/// The identity of the world a recording was made in: the one it carries, else the one its
/// `run` metadata names (see [`echoloc_world::identity`]).
pub fn recorded_world_id(
    path: &Path,
    run: &std::collections::BTreeMap<String, String>,
) -> echoloc_world::identity::WorldId {
    use echoloc_world::identity::WorldId;
    echoloc_schemas::recording::Recording::open(path)
        .ok()
        .and_then(|rec| echoloc_world::bundle::recorded_world(&rec, None).ok())
        .map(|found| WorldId::of(&found.world))
        .or_else(|| run.get("world").map(|r| WorldId::of_reference(r)))
        .unwrap_or(WorldId {
            name: "?".into(),
            fingerprint: None,
        })
}

/// What `train` wrote.
#[derive(Debug)]
pub struct TrainOutput {
    /// The model file.
    pub model: PathBuf,
    /// The markdown report.
    pub report_md: PathBuf,
    /// The JSON report.
    pub report_json: PathBuf,
    /// The plots.
    pub plots: Vec<PathBuf>,
    /// The report itself.
    pub report: report::Report,
}

/// What a model file records of how it was made (every writer of models: `train` and
/// `reproduce`): the reservoir, the readout's λ and labelling, the world, and `training`.
pub fn model_provenance(
    settings: &Settings,
    prepared: &protocol::Prepared,
    readout: &protocol::ChosenReadout,
    world: &echoloc_world::identity::WorldId,
    training: String,
) -> std::collections::HashMap<String, String> {
    // The reservoir as built, with its robot's number of inputs (seed: the final model's).
    let reservoir = protocol::reservoir_config(settings, prepared, settings.seed);
    std::collections::HashMap::from([
        (
            "reservoir".to_string(),
            serde_json::to_string(&reservoir).expect("a config serialises"),
        ),
        (
            "lambda".to_string(),
            readout.lambda.map_or("none".into(), |l| l.to_string()),
        ),
        ("readout".to_string(), format!("{:?}", settings.readout)),
        ("fisher_labels".to_string(), readout.fisher.to_string()),
        ("readout_choice".to_string(), readout.how.clone()),
        ("training".to_string(), training),
    ])
    .into_iter()
    .chain(world.provenance())
    .collect()
}

/// Writes `bytes` to `path`; an error names the file.
pub fn write(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    std::fs::write(path, bytes).map_err(|source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Refuses settings for one of the paper's robots on recordings of the other.
fn check_robot_column(
    settings: &Settings,
    robot: &echoloc_schemas::Robot,
    recordings: &[PathBuf],
) -> Result<(), TrainError> {
    match &settings.robot {
        Some(want) if PAPER_ROBOTS.contains(&robot.name.as_str()) && robot.name != *want => {
            Err(bad(
                "robot",
                format!(
                    "the settings are the paper's for robot {want}, but {} {} robot {}: train with --robot {} (or without --robot)",
                    recordings[0].display(),
                    if recordings.len() > 1 { "and the others are of" } else { "is of" },
                    robot.summary(),
                    robot.name
                ),
            ))
        }
        _ => Ok(()),
    }
}

/// The paper's robot whose defaults a recording's robot takes: its own if it is one of the
/// paper's two, else the e-puck's.
pub fn default_robot_column(robot: &echoloc_schemas::Robot) -> &'static str {
    if robot.name == "sinar" {
        "sinar"
    } else {
        "epuck"
    }
}

/// Runs the protocol on `recordings` and writes the model and the report into `out_dir`.
/// `progress` is told each time a reservoir is done.
pub fn train(
    settings: &Settings,
    recordings: &[PathBuf],
    out_dir: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<TrainOutput, TrainError> {
    if recordings.is_empty() {
        return Err(bad(
            "recordings",
            "none given: expected at least one .mcap".into(),
        ));
    }
    let segments = recordings
        .iter()
        .map(|p| data::load(p))
        .collect::<Result<Vec<_>, _>>()?;
    let world = world_of(settings, &segments)?;
    let names = world.class_names(settings.task);
    if names.is_empty() {
        return Err(TrainError::Data {
            path: world.metadata_path.clone(),
            message: format!("world {} defines no {} classes", world.name, settings.task),
        });
    }
    let prepared = protocol::prepare(&segments, settings, names.len())?;
    check_robot_column(settings, &prepared.robot, recordings)?;
    let start = std::time::Instant::now();
    let results = protocol::evaluate(settings, &prepared, progress)?;
    let seconds = start.elapsed().as_secs_f64();
    let chosen = results[0].final_readout()?.clone();
    let summaries: Vec<report::RecordingSummary> = segments
        .iter()
        .map(|s| report::RecordingSummary {
            path: s.path.display().to_string(),
            frames: s.frames.len(),
            gaps: s.gaps,
            run: s.run.clone(),
        })
        .collect();
    let report = report::Report::new(
        settings,
        summaries,
        &prepared,
        results,
        chosen.clone(),
        &names,
        seconds,
    );
    let provenance = model_provenance(
        settings,
        &prepared,
        &chosen,
        &echoloc_world::identity::WorldId::of(&world),
        serde_json::json!({
            "recordings": recordings.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "test_mean": report.test.mean,
            "test_std": report.test.std,
            "train_mean": report.train.mean,
            "reservoirs": settings.reservoirs,
            "folds": settings.folds,
        })
        .to_string(),
    );
    let model = protocol::final_model(
        settings,
        &prepared,
        settings.seed,
        &chosen,
        names,
        provenance,
    )?;
    std::fs::create_dir_all(out_dir).map_err(|source| TrainError::Io {
        path: out_dir.to_path_buf(),
        source,
    })?;
    let task = settings.task;
    let plots = plots::task_figures(
        out_dir,
        &format!("{task}-classes.png"),
        "locations-occupancy.png",
        task,
        &report.reservoirs[0],
        &prepared,
        &world,
    )?;
    let out = TrainOutput {
        model: out_dir.join(format!("{task}.safetensors")),
        report_md: out_dir.join(format!("{task}-report.md")),
        report_json: out_dir.join(format!("{task}-report.json")),
        plots,
        report,
    };
    let mut md = out.report.markdown();
    md += "
## Plots

";
    for p in &out.plots {
        let name = p.file_name().unwrap_or_default().to_string_lossy();
        md += &format!(
            "![{name}]({name})

"
        );
    }
    write(&out.report_md, md.as_bytes())?;
    write(
        &out.report_json,
        serde_json::to_string_pretty(&out.report)
            .unwrap()
            .as_bytes(),
    )?;
    model.save(&out.model)?;
    Ok(out)
}

/// A saved model scored on a recording, through the streaming predictor.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalOutput {
    /// Fraction of raw frames right.
    pub performance: f64,
    /// Per class (then "none"): name and performance.
    pub classes: Vec<(String, Option<f64>)>,
    /// Raw frames scored.
    pub frames: usize,
    /// Confusion counts[true][predicted], none last.
    pub confusion: protocol::Confusion,
    /// The winner per downsampled frame (−1: none), for comparisons with live predictions.
    pub predictions: Vec<i32>,
    /// `seq` of the last raw frame of each downsampled frame (a live prediction's `frame_seq`).
    pub frame_seqs: Vec<u64>,
    /// The readout scores per downsampled frame.
    #[serde(skip)]
    pub scores: Vec<Vec<f32>>,
}

/// Scores `model` on `recording`.
pub fn eval(model_path: &Path, recording: &Path) -> Result<EvalOutput, TrainError> {
    eval_segments(model_path, &[recording.to_path_buf()])
}

/// [`eval`] of a recording in segments, read as one stream (see [`data::load_segments`]).
pub fn eval_segments(
    model_path: &Path,
    segments: &[std::path::PathBuf],
) -> Result<EvalOutput, TrainError> {
    let recording = segments
        .first()
        .map(|p| p.as_path())
        .unwrap_or(Path::new(""));
    let model = echoloc_reservoir::model::Model::load(model_path)?;
    let seg = data::load_segments(segments)?;
    // A model scores the classes of the world it was trained in: another world's labels would
    // be scored against the wrong names (a p2 rooms model on a p1 recording: 0.2 %).
    if let Some(theirs) = echoloc_world::identity::WorldId::from_provenance(&model.provenance) {
        let ours = recorded_world_id(recording, &seg.run);
        if let Err(why) = ours.check_model(&theirs) {
            return Err(TrainError::Data {
                path: recording.to_path_buf(),
                message: format!("{why} (the model: {})", model_path.display()),
            });
        }
    }
    // A model takes one robot's frames: another robot's (or the same robot's with other sensors)
    // would be read as if they were its own.
    if let Some(d) = model.robot.difference(&seg.robot) {
        return Err(TrainError::Data {
            path: recording.to_path_buf(),
            message: format!(
                "its frames are from robot {}, but the model {} is for robot {} ({d})",
                seg.robot.summary(),
                model_path.display(),
                model.robot.summary()
            ),
        });
    }
    // ... and its classes are that world's places of its task (a rooms model with 30 classes
    // would score winners 0–29 against 4 rooms).
    let rec = echoloc_schemas::recording::Recording::open(recording)?;
    if let Ok(found) = echoloc_world::bundle::recorded_world(&rec, None) {
        model
            .check_classes(&found.world.name, &found.world.class_names(model.task))
            .map_err(|e| TrainError::Data {
                path: model_path.to_path_buf(),
                message: e.to_string(),
            })?;
    }
    let blocks = echoloc_downsampler::downsample(&seg.frames, model.d_t)
        .map_err(|e| bad("d_t", e.to_string()))?;
    if blocks.is_empty() {
        return Err(TrainError::Data {
            path: recording.to_path_buf(),
            message: format!(
                "{} frames are fewer than one block of d_t = {}",
                seg.frames.len(),
                model.d_t
            ),
        });
    }
    let labels = seg.labels(model.task);
    let classes = model.class_names.len();
    if let Some(l) = labels.iter().find(|l| **l >= classes as i32) {
        return Err(TrainError::Data {
            path: recording.to_path_buf(),
            message: format!("label {l} is outside the model's {classes} classes (another world?)"),
        });
    }
    let mut predictor = model.predictor();
    let ranges = echoloc_downsampler::block_ranges(&seg.frames, &blocks);
    let mut confusion = protocol::Confusion::new(classes);
    let (mut predictions, mut scores) = (Vec::new(), Vec::new());
    let mut frames = 0;
    for (b, r) in blocks.iter().zip(ranges) {
        let (s, w) = predictor.step(b.frame.inputs());
        let w = w.map_or(-1, |c| c as i32);
        for t in &labels[r.clone()] {
            confusion.add(*t, w, 1);
        }
        frames += r.len();
        predictions.push(w);
        scores.push(s.to_vec());
    }
    let per = confusion.per_class();
    let names = model
        .class_names
        .iter()
        .cloned()
        .chain(std::iter::once("none".to_string()));
    Ok(EvalOutput {
        performance: confusion.accuracy(),
        classes: names.zip(per).collect(),
        frames,
        confusion,
        frame_seqs: blocks.iter().map(|b| b.last_seq).collect(),
        predictions,
        scores,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(task: &str) -> RawConfig {
        RawConfig {
            task: Some(task.parse().unwrap()),
            ..Default::default()
        }
    }

    #[test]
    fn defaults_are_the_papers_tables() {
        let s = Settings::from_raw(raw("events")).unwrap();
        assert_eq!((s.d_t, s.folds, s.reservoirs), (15, 8, 30));
        assert_eq!(s.reservoir.leak_rates, vec![0.8]);
        assert_eq!((s.reservoir.input_scaling, s.reservoir.neurons), (0.2, 800));
        let s = Settings::from_raw(raw("locations")).unwrap();
        assert_eq!((s.d_t, s.folds), (10, 7));
        assert_eq!(s.reservoir.leak_rates, vec![0.05, 0.8, 1.0]);
        let s = Settings::from_raw(raw("rooms")).unwrap();
        assert_eq!((s.d_t, s.folds, s.reservoir.input_scaling), (20, 5, 0.9));
        assert_eq!(s.reservoir.spectral_radius, 0.9);
        // The SINAR column.
        let sinar = |task: &str| {
            Settings::from_raw(RawConfig {
                robot: Some("sinar".into()),
                ..raw(task)
            })
            .unwrap()
        };
        let s = sinar("events");
        assert_eq!((s.d_t, s.folds, s.reservoir.input_scaling), (20, 7, 0.2));
        assert_eq!(
            (s.reservoir.leak_rates.clone(), s.readout),
            (vec![0.6], ReadoutKind::Ridge)
        );
        let s = sinar("locations");
        assert_eq!((s.d_t, s.folds, s.reservoir.input_scaling), (50, 3, 0.1));
        assert_eq!(
            (
                s.reservoir.leak_rates.clone(),
                s.readout,
                s.reservoir.neurons
            ),
            (vec![0.6], ReadoutKind::LeastSquares, 800)
        );
        let e = Settings::from_raw(RawConfig {
            robot: Some("roomba".into()),
            ..raw("events")
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("robot") && e.contains("'roomba'"), "{e}");
    }

    #[test]
    fn impossible_values_name_the_setting() {
        let check = |r: RawConfig, needle: &str| {
            let e = Settings::from_raw(r).unwrap_err().to_string();
            assert!(e.contains(needle), "{e}");
        };
        check(RawConfig::default(), "task");
        check(
            RawConfig {
                d_t: Some(0),
                ..raw("rooms")
            },
            "d-t",
        );
        check(
            RawConfig {
                leak_rates: Some(vec![0.5, 1.2]),
                ..raw("rooms")
            },
            "leak-rates: 1.2",
        );
        check(
            RawConfig {
                leak_rates: Some(vec![0.0]),
                ..raw("rooms")
            },
            "leak-rates: 0",
        );
        check(
            RawConfig {
                leak_rates: Some(vec![0.3, 1.0]),
                band_rates: Some(vec![0.3, 0.1]),
                ..raw("rooms")
            },
            "band-rates: 0.3 for a pool of leak rate 0.3",
        );
        check(
            RawConfig {
                band_rates: Some(vec![0.01]),
                ..raw("rooms")
            },
            "band-rates: 1 rates for 3 pools",
        );
        check(
            RawConfig {
                lambdas: Some(vec![1.0, -0.1]),
                ..raw("rooms")
            },
            "lambdas: -0.1",
        );
        check(
            RawConfig {
                folds: Some(2),
                ..raw("rooms")
            },
            "folds",
        );
        check(
            RawConfig {
                reservoirs: Some(0),
                ..raw("rooms")
            },
            "reservoirs",
        );
        check(
            RawConfig {
                connectivity: Some(1.5),
                ..raw("rooms")
            },
            "connectivity",
        );
    }

    #[test]
    fn a_config_file_with_unknown_keys_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.toml");
        std::fs::write(&p, "task = \"rooms\"\nleak = 0.3\n").unwrap();
        let e = RawConfig::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("t.toml") && e.contains("unknown field `leak`"),
            "{e}"
        );
        std::fs::write(&p, "task = \"rooms\"\nd-t = 12\nleak-rates = [0.3]\n").unwrap();
        let s = Settings::from_raw(RawConfig::load(&p).unwrap()).unwrap();
        assert_eq!((s.d_t, s.reservoir.leak_rates.clone()), (12, vec![0.3]));
        std::fs::write(&p, "task = \"walls\"\n").unwrap();
        let e = RawConfig::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("t.toml") && e.contains("walls") && e.contains("rooms"),
            "{e}"
        );
    }

    #[test]
    fn flags_override_the_config_file_key_by_key() {
        use clap::Parser;
        #[derive(Parser)]
        struct Flags {
            #[command(flatten)]
            settings: RawConfig,
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.toml");
        std::fs::write(
            &p,
            "task = \"rooms\"\nd-t = 12\nlambdas = [0.5]\nreadout = \"least-squares\"\nseed = 9\n",
        )
        .unwrap();
        let flags = Flags::try_parse_from([
            "trainer",
            "--task",
            "locations",
            "--lambdas",
            "1,2",
            "--readout",
            "ridge",
            "--spectral-radius",
            "0.7",
        ])
        .unwrap()
        .settings;
        let s = Settings::from_raw(RawConfig::layered(Some(&p), &flags).unwrap()).unwrap();
        assert_eq!(s.task, Task::Locations);
        assert_eq!(s.d_t, 12, "the file's d-t stays: no flag set it");
        assert_eq!(s.seed, 9);
        assert_eq!(s.lambdas, vec![1.0, 2.0]);
        assert_eq!(s.readout, ReadoutKind::Ridge);
        assert_eq!(s.reservoir.spectral_radius, 0.7);
        // Without the file, the flags alone; a bad task on the command line is clap's error.
        let s = Settings::from_raw(RawConfig::layered(None, &flags).unwrap()).unwrap();
        assert_eq!((s.d_t, s.seed), (10, 1));
        let e = Flags::try_parse_from(["trainer", "--task", "walls"])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("walls") && e.contains("expected events"), "{e}");
    }
}

#[cfg(test)]
mod data_tests {
    //! Bad recordings: each is a clear error naming the file, and no model is written.
    use super::*;
    use echoloc_schemas::recording::RecordingOptions;
    use echoloc_schemas::{topic, SensorFrame, Truth};
    use std::collections::BTreeMap;

    fn frame(seq: u64) -> (SensorFrame, Truth) {
        let stamp_ns = (seq + 1) * 32_000_000;
        let s = SensorFrame::new(
            seq,
            stamp_ns,
            &[((seq % 17) as f32) / 40.0; 8],
            &[1.0, 1.0 + (seq % 5) as f32 * 0.1],
        );
        let t = Truth {
            seq,
            stamp_ns,
            room: ((seq / 100) % 4) as i32,
            location: ((seq / 30) % 30) as i32,
            event: -1,
            ..Default::default()
        };
        (s, t)
    }

    /// Writes a recording of `n` frames, letting `edit` change each (sensors, truth) pair or
    /// drop it (None).
    fn record(
        path: &Path,
        n: u64,
        truth_topic: bool,
        edit: impl Fn(u64, SensorFrame, Truth) -> (Option<SensorFrame>, Option<Truth>),
    ) {
        record_in("p2", path, n, truth_topic, edit)
    }

    /// [`record`], of a run in `world`.
    fn record_in(
        world: &str,
        path: &Path,
        n: u64,
        truth_topic: bool,
        edit: impl Fn(u64, SensorFrame, Truth) -> (Option<SensorFrame>, Option<Truth>),
    ) {
        let mut w = RecordingOptions::new().create(path).unwrap();
        let sc = w.channel(&topic::sensors()).unwrap();
        let tc = w.channel(&topic::truth()).unwrap();
        w.write_robot(&echoloc_schemas::Robot::epuck(0.15).unwrap())
            .unwrap();
        for i in 0..n {
            let (s, t) = frame(i);
            let (s, t) = edit(i, s, t);
            if let Some(s) = s {
                w.write(sc, &s).unwrap();
            }
            if let (Some(t), true) = (t, truth_topic) {
                w.write(tc, &t).unwrap();
            }
        }
        w.write_metadata(
            "run",
            BTreeMap::from([("world".to_string(), world.to_string())]),
        )
        .unwrap();
        w.finish().unwrap();
    }

    fn settings() -> Settings {
        Settings::from_raw(RawConfig {
            task: Some(Task::Rooms),
            neurons: Some(50),
            reservoirs: Some(2),
            ..Default::default()
        })
        .unwrap()
    }

    fn fails(path: &Path, needles: &[&str]) {
        let out = path.parent().unwrap().join("out");
        let e = train(&settings(), &[path.to_path_buf()], &out, &|| {})
            .unwrap_err()
            .to_string();
        for n in needles {
            assert!(e.contains(n), "expected {n:?} in: {e}");
        }
        assert!(
            !out.join("rooms.safetensors").exists(),
            "a model was written"
        );
    }

    #[test]
    fn a_good_synthetic_recording_trains_and_writes_everything() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("good.mcap");
        record(&p, 4000, true, |_, s, t| (Some(s), Some(t)));
        let out = train(
            &settings(),
            std::slice::from_ref(&p),
            &dir.path().join("out"),
            &|| {},
        )
        .unwrap();
        assert!(out.model.is_file() && out.report_md.is_file() && out.report_json.is_file());
        assert_eq!(out.report.raw_frames, 4000);
        assert_eq!(out.report.blocks, 200);
        let e = eval(&out.model, &p).unwrap();
        assert_eq!(e.frames, 4000);
        assert_eq!(e.predictions.len(), 200);
        // The same model on a run of another world is refused, naming both worlds.
        let p1 = dir.path().join("p1.mcap");
        record_in("p1", &p1, 4000, true, |_, s, t| (Some(s), Some(t)));
        let e = eval(&out.model, &p1).unwrap_err().to_string();
        assert!(
            e.contains("p1.mcap") && e.contains("world 'p1'") && e.contains("world 'p2'"),
            "{e}"
        );
        // ... and on a run of another robot (the e-puck sensing to 5 cm), naming both robots.
        let near = dir.path().join("near.mcap");
        record_robot(
            &near,
            Some(&echoloc_schemas::Robot::epuck(0.05).unwrap()),
            8,
        );
        let e = eval(&out.model, &near).unwrap_err().to_string();
        assert!(
            e.contains("near.mcap")
                && e.contains(
                    "frames are from robot epuck (8 range sensors ps0..ps7, proximity to 0.05 m"
                )
                && e.contains("is for robot epuck (8 range sensors ps0..ps7, proximity to 0.15 m"),
            "{e}"
        );
        // The model says how it was made (what `reproduce` writes too: one function).
        let mut m = echoloc_reservoir::model::Model::load(&out.model).unwrap();
        for key in [
            "reservoir",
            "lambda",
            "readout",
            "fisher_labels",
            "world",
            "training",
        ] {
            assert!(m.provenance.contains_key(key), "{key}: {:?}", m.provenance);
        }
        assert_eq!(m.provenance["world"], "p2");
        // A model whose task does not match its classes (its metadata edited to say
        // locations, its readout still the 4 rooms') is refused by eval and by the service.
        m.task = Task::Locations;
        let edited = dir.path().join("edited.safetensors");
        m.save(&edited).unwrap();
        let e = eval(&edited, &p).unwrap_err().to_string();
        assert!(
            e.contains("edited.safetensors")
                && e.contains("task is locations with classes 4 locations (1, 2, 3, 4)")
                && e.contains("world 'p2' has 30 locations"),
            "{e}"
        );
        let e = echoloc_reservoir::service::check_model(&edited, &m, m.d_t)
            .unwrap_err()
            .to_string();
        assert!(e.contains("world 'p2' has 30 locations"), "{e}");
    }

    #[test]
    fn a_recording_without_truth_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("notruth.mcap");
        record(&p, 500, false, |_, s, t| (Some(s), Some(t)));
        fails(&p, &["notruth.mcap", "/echoloc/truth"]);
    }

    #[test]
    fn a_frame_whose_seq_has_no_truth_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("unmatched.mcap");
        record(&p, 500, true, |i, s, t| (Some(s), (i != 321).then_some(t)));
        fails(&p, &["unmatched.mcap", "seq 321", "no truth"]);
    }

    #[test]
    fn nan_and_infinite_values_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("nan.mcap");
        record(&p, 500, true, |i, mut s, t| {
            if i == 77 {
                s.value[3] = f32::NAN;
            }
            (Some(s), Some(t))
        });
        fails(
            &p,
            &["nan.mcap", "seq 77", "value[3] (ps3 of robot epuck)", "NaN"],
        );
        let p = dir.path().join("inf.mcap");
        record(&p, 500, true, |i, mut s, t| {
            if i == 78 {
                s.value[9] = f32::INFINITY;
            }
            (Some(s), Some(t))
        });
        fails(&p, &["inf.mcap", "seq 78", "value[9] (wheel_right", "inf"]);
    }

    #[test]
    fn too_few_frames_for_the_folds_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("short.mcap");
        record(&p, 150, true, |_, s, t| (Some(s), Some(t))); // 7 blocks of 20 for 5 folds
        fails(
            &p,
            &[
                "7 blocks",
                "5 folds",
                "at least 100 blocks",
                "2000 raw frames",
            ],
        );
        // A crash-cut file of 192 frames trained a model before (2 blocks per fold were
        // enough); 1999 frames are one block short of 20 per fold.
        for n in [192, 1999] {
            record(&p, n, true, |_, s, t| (Some(s), Some(t)));
            fails(&p, &["too few for 5 folds", "2000 raw frames"]);
        }
    }

    /// A recording a recorder still writes is a part of its run: refused (before, eval scored
    /// the partial file with exit 0); once finished, the same file trains.
    #[test]
    fn a_recording_still_being_written_is_refused_until_it_is_finished() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("live.mcap");
        let mut w = RecordingOptions::new().create(&p).unwrap();
        let robot = echoloc_schemas::Robot::epuck(0.15).unwrap();
        write_run(&mut w, Some(&robot), 4000, 8);
        w.flush().unwrap();
        fails(&p, &["live.mcap", "still being written"]);
        w.finish().unwrap();
        let out = dir.path().join("out");
        train(&settings(), std::slice::from_ref(&p), &out, &|| {}).unwrap();
    }

    /// Writes a p2 run of `n` frames with the robot record `robot` (none: no record), each
    /// frame carrying its first `ranges` proximities and both wheel speeds.
    fn write_run(
        w: &mut echoloc_schemas::recording::RecordingWriter,
        robot: Option<&echoloc_schemas::Robot>,
        n: u64,
        ranges: usize,
    ) {
        let sc = w.channel(&topic::sensors()).unwrap();
        let tc = w.channel(&topic::truth()).unwrap();
        if let Some(r) = robot {
            w.write_robot(r).unwrap();
        }
        for i in 0..n {
            let (s, t) = frame(i);
            let s = SensorFrame::new(s.seq, s.stamp_ns, &s.ranges()[..ranges], s.actuators());
            w.write(sc, &s).unwrap();
            w.write(tc, &t).unwrap();
        }
        w.write_metadata(
            "run",
            BTreeMap::from([("world".to_string(), "p2".to_string())]),
        )
        .unwrap();
    }

    /// A finished recording of [`write_run`]'s 3,000 frames.
    fn record_robot(path: &Path, robot: Option<&echoloc_schemas::Robot>, ranges: usize) {
        let mut w = RecordingOptions::new().create(path).unwrap();
        write_run(&mut w, robot, 3000, ranges);
        w.finish().unwrap();
    }

    #[test]
    fn the_sinar_settings_on_an_e_puck_recording_are_refused_naming_both() {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("epuck.mcap");
        record_robot(&rec, Some(&echoloc_schemas::Robot::epuck(0.15).unwrap()), 8);
        let sinar = Settings {
            robot: Some("sinar".into()),
            ..settings()
        };
        let e = train(
            &sinar,
            std::slice::from_ref(&rec),
            &dir.path().join("out"),
            &|| {},
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("robot")
                && e.contains("the paper's for robot sinar")
                && e.contains("epuck.mcap is of robot epuck (8 range sensors")
                && e.contains("--robot epuck"),
            "{e}"
        );
        // The e-puck's column on it is right, asked for or not.
        for robot in [Some("epuck".to_string()), None] {
            let s = Settings {
                robot,
                ..settings()
            };
            assert!(train(
                &s,
                std::slice::from_ref(&rec),
                &dir.path().join("ok"),
                &|| {}
            )
            .is_ok());
        }
    }

    #[test]
    fn recordings_of_two_robots_or_of_none_are_refused_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let near = dir.path().join("near.mcap");
        let far = dir.path().join("far.mcap");
        record_robot(
            &near,
            Some(&echoloc_schemas::Robot::epuck(0.05).unwrap()),
            8,
        );
        record_robot(&far, Some(&echoloc_schemas::Robot::epuck(0.15).unwrap()), 8);
        let out = dir.path().join("out");
        let e = train(&settings(), &[near.clone(), far.clone()], &out, &|| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("far.mcap")
                && e.contains("near.mcap")
                && e.contains("to 0.15 m")
                && e.contains("to 0.05 m"),
            "{e}"
        );
        let none = dir.path().join("none.mcap");
        record_robot(&none, None, 8);
        fails(
            &none,
            &["none.mcap", "no 'robot' metadata record", "record it again"],
        );
        // Frames whose layout is not the recorded robot's.
        let short = dir.path().join("short.mcap");
        record_robot(
            &short,
            Some(&echoloc_schemas::Robot::epuck(0.15).unwrap()),
            5,
        );
        fails(
            &short,
            &["short.mcap", "5 range values", "robot epuck has 8"],
        );
    }

    #[test]
    fn not_an_mcap_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.mcap");
        std::fs::write(&p, b"hello").unwrap();
        fails(&p, &["junk.mcap"]);
    }
}
