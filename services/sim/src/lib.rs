//! # echoloc-sim: the MuJoCo simulator (binary `epuck-sim`)
//!
//! Simulates the robot a world is for (the e-puck following the world's path graph, or the
//! SINAR model exploring, [`sinar`]) and publishes what it senses on
//! `echoloc/sensors` and the ground truth on `echoloc/truth`, one frame per frame period of
//! simulated time. Live mode paces frames by the wall clock; lossless mode goes as fast as the
//! slowest subscriber allows (for datasets).
//!
//! A restarted simulator continues its predecessor's stream (see `resume_seq`) from its
//! predecessor's physics: lossless, a killed and restarted dataset run is the same stream, bit
//! for bit, as an uninterrupted one; live, it continues at the current frame slot.
//!
//! ```no_run
//! use echoloc_sim::{RawConfig, Settings};
//! let settings = Settings::from_raw(RawConfig { world: Some("p2".into()), frames: Some(1000), ..Default::default() })?;
//! let stats = echoloc_sim::run(&settings)?;
//! println!("{} frames, {:.0}x real time", stats.frames, stats.real_time_factor());
//! # Ok::<(), echoloc_sim::SimError>(())
//! ```
#![warn(missing_docs)]

pub mod controller;
pub mod explorer;
pub mod sim;
pub mod sinar;
pub use echoloc_ir as ir;
pub use echoloc_world as world;

use echoloc_schemas::bus::{self, BusError, Delivery};
use echoloc_schemas::progress::{Phase, StateReader, StateWriter};
use echoloc_schemas::robot::SINAR_RANGE_DU;
use echoloc_schemas::source::{SourcePublisher, SourceSpec};
use echoloc_schemas::{Bodies, Robot, SensorFrame, SourceFrame};
use ir::Noise;
use serde::{Deserialize, Serialize};
use sim::{Kidnap, SimOptions, Simulation};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use world::{World, WorldError};

/// The default time between frames, ms: the control step of Webots' e-puck controllers
/// (`TIME_STEP 64`), in which the paper recorded its datasets. The paper gives its data sizes in
/// frames (40,000 for localisation), so the frame period sets how far the robot drives in them.
pub const DEFAULT_FRAME_PERIOD_MS: f64 = 64.0;

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The world's metadata is missing or wrong.
    #[error(transparent)]
    World(#[from] WorldError),
    /// MuJoCo rejected the world's MJCF, or it lacks a part of the e-puck.
    #[error("{}", with_path(path, source))]
    Mujoco {
        /// The MJCF file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: echoloc_mujoco::Error,
    },
    /// A setting is impossible.
    #[error("invalid setting {field}: {message}")]
    Config {
        /// The setting.
        field: String,
        /// What is wrong and what is expected.
        message: String,
    },
    /// The config file is missing or malformed, or the flags cannot be put over it.
    #[error(transparent)]
    ConfigFile(#[from] echoloc_cli::layer::LayerError),
    /// Publishing failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// Publishing the frames failed.
    #[error(transparent)]
    Source(#[from] echoloc_schemas::source::SourceError),
    /// The progress record cannot be used (another simulator runs on the prefix).
    #[error(transparent)]
    Progress(#[from] echoloc_schemas::progress::ProgressError),
}

/// `path: error`, unless the error already names the file (MuJoCo's load errors do).
fn with_path(path: &Path, e: &echoloc_mujoco::Error) -> String {
    let text = e.to_string();
    let name = path.display().to_string();
    if text.starts_with(&name) {
        text
    } else {
        format!("{name}: {text}")
    }
}

/// The folder of the built-in worlds (`p1`, `p2`, `e1`, `e2`, `e2-moving`, `e3`).
pub fn default_worlds_dir() -> PathBuf {
    world::default_worlds_dir()
}

/// Settings as given by flags or written in a TOML config (the same keys, kebab-case); every
/// field is optional and has the documented default. Flags over a file:
/// [`echoloc_cli::layer::layered`].
#[derive(Debug, Clone, Default, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct RawConfig {
    /// World: `p1` (events), `p2` (localisation), the SINAR robot's `e1` (events), `e2`,
    /// `e2-moving`, `e3` (localisation), or a path to a world's metadata .toml
    /// (default p2).
    #[arg(long)]
    pub world: Option<String>,
    /// Folder of the built-in worlds (default: `services/sim/worlds` of this checkout).
    #[arg(long)]
    pub worlds_dir: Option<PathBuf>,
    /// Frames to simulate (default: until SIGINT/SIGTERM).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Seed of the path choices and the sensor noise: same seed, same stream, bit for bit
    /// (default 1).
    #[arg(long)]
    pub seed: Option<u64>,
    /// IR range, m (default: the world's; the paper uses 0.05 for events, 0.15 for
    /// localisation).
    #[arg(long)]
    pub sensor_range: Option<f64>,
    /// IR noise: relative standard deviation (default 0.3, the paper's 30 %) or `calibrated`.
    #[arg(long)]
    pub noise: Option<String>,
    /// Time between frames, ms of simulated time, a multiple of the 2 ms physics step (default
    /// 64: the control step of Webots' e-puck controllers, in which the paper's datasets were
    /// recorded).
    #[arg(long)]
    pub frame_period_ms: Option<f64>,
    /// `live` (paced by the wall clock; slow subscribers lose old samples; default) or
    /// `lossless` (as fast as the slowest subscriber allows).
    #[arg(long)]
    pub delivery: Option<String>,
    /// Kidnap the robot: at frame FRAME teleport it to the point named POINT (repeatable).
    #[arg(long, value_name = "FRAME:POINT")]
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub kidnap: Vec<String>,
    /// iceoryx2 prefix isolating this run's services from other runs (default: iceoryx2's own,
    /// `iox2_`).
    #[arg(long, env = "ECHOLOC_IOX_PREFIX")]
    pub iox_prefix: Option<String>,
    /// Lossless: subscribers echoloc/sensors must have before the first frame (default 1).
    #[arg(long)]
    pub min_subscribers: Option<usize>,
    /// Lossless: subscribers echoloc/truth must have before the first frame (default 1; 0 if
    /// min-subscribers is 0).
    #[arg(long)]
    pub min_truth_subscribers: Option<usize>,
    /// Lossless: seconds to wait for them (default 30).
    #[arg(long)]
    pub connect_timeout_s: Option<f64>,
    /// Lossless: seconds a send may wait on a full subscriber before giving up (default 30).
    #[arg(long)]
    pub stall_timeout_s: Option<f64>,
    /// Simulate without publishing (benchmarks the physics alone).
    #[arg(long)]
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub no_bus: bool,
}

impl RawConfig {
    /// Reads a TOML config file.
    pub fn load(path: &Path) -> Result<RawConfig, SimError> {
        Ok(echoloc_cli::layer::load(path)?)
    }

    /// `flags` over the settings in the config file `file` (if any).
    pub fn layered(file: Option<&Path>, flags: &RawConfig) -> Result<RawConfig, SimError> {
        Ok(echoloc_cli::layer::layered(file, flags)?)
    }
}

/// Validated settings of a simulator run.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The simulation.
    pub sim: SimOptions,
    /// Delivery mode of the published topics.
    pub delivery: Delivery,
    /// iceoryx2 prefix.
    pub iox_prefix: Option<String>,
    /// Lossless: subscribers to wait for on `echoloc/sensors`.
    pub min_subscribers: usize,
    /// Lossless: subscribers to wait for on `echoloc/truth`.
    pub min_truth_subscribers: usize,
    /// Lossless: how long to wait for them.
    pub connect_timeout: Duration,
    /// Lossless: how long a send may block.
    pub stall_timeout: Duration,
    /// Simulate without publishing.
    pub no_bus: bool,
    /// The kidnap specs as given, for the run's metadata.
    pub kidnap_spec: Vec<String>,
}

fn bad(field: &str, message: String) -> SimError {
    SimError::Config {
        field: field.into(),
        message,
    }
}

fn seconds(field: &str, v: Option<f64>, default: f64) -> Result<Duration, SimError> {
    let s = v.unwrap_or(default);
    if !(s.is_finite() && s > 0.0 && s < 1e6) {
        return Err(bad(
            field,
            format!("{s} s: expected a positive number of seconds"),
        ));
    }
    Ok(Duration::from_secs_f64(s))
}

impl Settings {
    /// Validates raw settings and loads the world, before anything opens.
    pub fn from_raw(raw: RawConfig) -> Result<Settings, SimError> {
        let dir = raw.worlds_dir.clone().unwrap_or_else(default_worlds_dir);
        let world_name = raw
            .world
            .clone()
            .unwrap_or_else(|| world::DEFAULT_WORLD.into());
        let world = World::load(world::resolve(&world_name, &dir)?)?;

        let sinar = world.robot == world::RobotKind::Sinar;
        if sinar && raw.sensor_range.is_some() {
            return Err(bad(
                "sensor-range",
                format!(
                    "world {} is for the SINAR model, whose 17 distance sensors have a fixed range of 300 d.u. ({} m)",
                    world.name, world.sensor_range
                ),
            ));
        }
        let sensor_range = raw.sensor_range.unwrap_or(world.sensor_range);
        if !(sensor_range.is_finite() && (0.005..=2.0).contains(&sensor_range)) {
            return Err(bad(
                "sensor-range",
                format!("{sensor_range} m: expected 0.005..=2.0 m (the paper: 0.05 or 0.15)"),
            ));
        }
        let noise = match raw.noise.as_deref() {
            None if sinar => Noise::Relative(sinar::NOISE_SD_DU / SINAR_RANGE_DU),
            None => Noise::Relative(0.3),
            Some("calibrated") if !sinar => Noise::Calibrated,
            Some(s) => match s.parse::<f64>() {
                Ok(v) if v.is_finite() && (0.0..=2.0).contains(&v) => Noise::Relative(v),
                _ if sinar => {
                    return Err(bad(
                        "noise",
                        format!(
                            "'{s}': expected the SINAR sensors' standard deviation as a fraction of their range, in 0..=2 (the paper's N(0, 60 d.u.): 0.2)"
                        ),
                    ))
                }
                _ => {
                    return Err(bad(
                        "noise",
                        format!(
                        "'{s}': expected a relative std in 0..=2 (the paper: 0.3) or 'calibrated'"
                    ),
                    ))
                }
            },
        };
        let default_period = if sinar {
            sinar::ITERATION_MS
        } else {
            DEFAULT_FRAME_PERIOD_MS
        };
        if sinar
            && raw
                .frame_period_ms
                .is_some_and(|p| p != sinar::ITERATION_MS)
        {
            return Err(bad(
                "frame-period",
                format!(
                    "world {} is for the SINAR model, whose iteration is {} ms: it drives 0.28 d.u. per iteration, so another period would change its speed",
                    world.name,
                    sinar::ITERATION_MS
                ),
            ));
        }
        let period_ms = raw.frame_period_ms.unwrap_or(default_period);
        if !(period_ms.is_finite() && (0.001..=10_000.0).contains(&period_ms)) {
            return Err(bad(
                "frame-period",
                format!("{period_ms} ms: expected a period from 1 µs up to 10 s"),
            ));
        }
        let frame_period_ns = (period_ms * 1e6).round() as u64;
        let delivery = match raw.delivery.as_deref() {
            None => Delivery::Live,
            Some(s) => s.parse().map_err(|m| bad("delivery", m))?,
        };
        if raw.frames == Some(0) {
            return Err(bad("frames", "0: expected at least one frame".into()));
        }
        let mut kidnaps = Vec::new();
        for spec in &raw.kidnap {
            let (frame, point) = spec.split_once(':').ok_or_else(|| {
                bad(
                    "kidnap",
                    format!("'{spec}': expected FRAME:POINT, e.g. 9551:20"),
                )
            })?;
            let frame: u64 = frame.parse().map_err(|_| {
                bad(
                    "kidnap",
                    format!("'{spec}': frame '{frame}' is not a number"),
                )
            })?;
            let point = world.point_index(point).ok_or_else(|| {
                bad(
                    "kidnap",
                    format!(
                        "'{spec}': world {} has no point named '{point}'",
                        world.name
                    ),
                )
            })?;
            if raw.frames.is_some_and(|n| frame >= n) {
                return Err(bad(
                    "kidnap",
                    format!("'{spec}': frame {frame} is past the last frame"),
                ));
            }
            kidnaps.push(Kidnap { frame, point });
        }
        let min_subscribers = raw.min_subscribers.unwrap_or(1);
        let min_truth_subscribers = raw.min_truth_subscribers.unwrap_or(min_subscribers.min(1));
        for (field, v) in [
            ("min-subscribers", min_subscribers),
            ("min-truth-subscribers", min_truth_subscribers),
        ] {
            if v > bus::MAX_SUBSCRIBERS {
                return Err(bad(
                    field,
                    format!("{v}: at most {} can connect", bus::MAX_SUBSCRIBERS),
                ));
            }
        }
        Ok(Settings {
            sim: SimOptions {
                world,
                sensor_range,
                noise,
                frame_period_ns,
                seed: raw.seed.unwrap_or(1),
                kidnaps,
                frames: raw.frames,
            },
            delivery,
            iox_prefix: raw.iox_prefix,
            min_subscribers,
            min_truth_subscribers,
            connect_timeout: seconds("connect-timeout", raw.connect_timeout_s, 30.0)?,
            stall_timeout: seconds("stall-timeout", raw.stall_timeout_s, 30.0)?,
            no_bus: raw.no_bus,
            kidnap_spec: raw.kidnap,
        })
    }

    /// The run's description, attached to `echoloc/sensors` for the recorder's metadata (the
    /// robot's, with the sensors' range, is added on the bus: see [`echoloc_schemas::robot`]).
    pub fn run_info(&self) -> Vec<(&'static str, String)> {
        let noise = match self.sim.noise {
            Noise::Calibrated => "calibrated".to_string(),
            Noise::Relative(v) => v.to_string(),
        };
        let mut info = vec![
            ("source", "epuck-sim".to_string()),
            ("world", world_reference(&self.sim.world)),
            ("seed", self.sim.seed.to_string()),
            ("noise", noise),
            ("frame_period_ns", self.sim.frame_period_ns.to_string()),
        ];
        if !self.kidnap_spec.is_empty() {
            info.push(("kidnap", self.kidnap_spec.join(",")));
        }
        info
    }
}

/// How a run names its world for the recorder and the trainer: a built-in world by its name, any
/// other by the absolute path of its metadata file (so that it can be found again on this
/// machine; the recorder also embeds its files). A path longer than a topic attribute holds
/// (256 bytes) falls back to the name.
pub fn world_reference(w: &World) -> String {
    let builtin = world::default_worlds_dir().join(format!("{}.toml", w.name));
    let same = |a: &std::path::Path, b: &std::path::Path| matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y);
    if same(&w.metadata_path, &builtin) {
        return w.name.clone();
    }
    match w.metadata_path.canonicalize() {
        Ok(p) if p.to_string_lossy().len() < 256 => p.to_string_lossy().into_owned(),
        _ => w.name.clone(),
    }
}

/// A simulation of one robot in one world, as the run loop drives it: the e-puck's
/// ([`Simulation`]) or the SINAR model's ([`sinar::SinarSimulation`]).
pub trait Simulator {
    /// The robot simulated, as its frames describe it.
    fn robot(&self) -> &Robot;
    /// The `seq` of the next frame.
    fn next_seq(&self) -> u64;
    /// Simulates one frame period and returns what the robot sensed at its end.
    fn step_frame(&mut self) -> SourceFrame;
    /// Where the world's moving bodies are after `frame` (`None`: the world has none).
    fn bodies(&self, frame: &SensorFrame) -> Option<Bodies>;
    /// Everything the next frame depends on; restored, the same frames follow, bit for bit.
    fn save(&self, w: &mut StateWriter);
    /// Continues from a saved state; `false` (nothing changed) if it does not fit.
    fn restore(&mut self, r: &mut StateReader) -> bool;
    /// Continues at frame `seq` (a live run's restart).
    fn skip_to(&mut self, seq: u64);
    /// MuJoCo steps taken so far (0 for a kinematic robot).
    fn physics_steps(&self) -> u64;
    /// How often MuJoCo reported an instability (should stay 0).
    fn instability_warnings(&self) -> i32;
}

impl Simulator for Simulation {
    fn robot(&self) -> &Robot {
        Simulation::robot(self)
    }
    fn next_seq(&self) -> u64 {
        Simulation::next_seq(self)
    }
    fn step_frame(&mut self) -> SourceFrame {
        Simulation::step_frame(self)
    }
    /// The e-puck's worlds have no moving bodies (a world refuses them for the e-puck).
    fn bodies(&self, _frame: &SensorFrame) -> Option<Bodies> {
        None
    }
    fn save(&self, w: &mut StateWriter) {
        Simulation::save(self, w)
    }
    fn restore(&mut self, r: &mut StateReader) -> bool {
        Simulation::restore(self, r)
    }
    fn skip_to(&mut self, seq: u64) {
        Simulation::skip_to(self, seq)
    }
    fn physics_steps(&self) -> u64 {
        Simulation::physics_steps(self)
    }
    fn instability_warnings(&self) -> i32 {
        Simulation::instability_warnings(self)
    }
}

impl Simulator for sinar::SinarSimulation {
    fn robot(&self) -> &Robot {
        sinar::SinarSimulation::robot(self)
    }
    fn next_seq(&self) -> u64 {
        sinar::SinarSimulation::next_seq(self)
    }
    fn step_frame(&mut self) -> SourceFrame {
        sinar::SinarSimulation::step_frame(self)
    }
    fn bodies(&self, frame: &SensorFrame) -> Option<Bodies> {
        sinar::SinarSimulation::bodies(self, frame)
    }
    fn save(&self, w: &mut StateWriter) {
        sinar::SinarSimulation::save(self, w)
    }
    fn restore(&mut self, r: &mut StateReader) -> bool {
        sinar::SinarSimulation::restore(self, r)
    }
    fn skip_to(&mut self, seq: u64) {
        sinar::SinarSimulation::skip_to(self, seq)
    }
    fn physics_steps(&self) -> u64 {
        0
    }
    fn instability_warnings(&self) -> i32 {
        0
    }
}

/// The simulation of the robot the world is built for.
pub fn simulator(opts: SimOptions) -> Result<Box<dyn Simulator>, SimError> {
    Ok(match opts.world.robot {
        world::RobotKind::Epuck => Box::new(Simulation::new(opts)?),
        world::RobotKind::Sinar => Box::new(sinar::SinarSimulation::new(opts)?),
    })
}

/// What a run did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunStats {
    /// Frames simulated (and published).
    pub frames: u64,
    /// Simulated time, s.
    pub simulated_s: f64,
    /// Wall time of the frame loop, s.
    pub wall_s: f64,
    /// MuJoCo steps taken.
    pub physics_steps: u64,
    /// Live mode: frames that were later than their wall-clock deadline.
    pub late_frames: u64,
    /// Whether the run ended on SIGINT/SIGTERM before its frame count.
    pub interrupted: bool,
}

impl RunStats {
    /// Simulated time over wall time.
    pub fn real_time_factor(&self) -> f64 {
        self.simulated_s / self.wall_s.max(1e-9)
    }
}

/// Runs the simulator until its frame count or SIGINT/SIGTERM (which the iceoryx2 node
/// catches: the loop checks it every frame and ends cleanly).
pub fn run(settings: &Settings) -> Result<RunStats, SimError> {
    let mut sim = simulator(settings.sim.clone())?;
    if settings.no_bus {
        run_without_bus(sim.as_mut(), settings)
    } else {
        run_on_bus(&mut sim, settings)
    }
}

fn progress_bar(frames: Option<u64>) -> indicatif::ProgressBar {
    let bar = match frames {
        Some(n) => indicatif::ProgressBar::new(n),
        None => indicatif::ProgressBar::new_spinner(),
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} epuck-sim [{elapsed_precise}] {wide_bar} {pos}/{len} frames ({per_sec}, eta {eta})",
        )
        .expect("valid template"),
    );
    bar
}

fn stats(
    sim: &dyn Simulator,
    settings: &Settings,
    frames: u64,
    start: Instant,
    late: u64,
    interrupted: bool,
) -> RunStats {
    RunStats {
        frames,
        simulated_s: frames as f64 * settings.sim.frame_period_ns as f64 * 1e-9,
        wall_s: start.elapsed().as_secs_f64(),
        physics_steps: sim.physics_steps(),
        late_frames: late,
        interrupted,
    }
}

fn run_without_bus(sim: &mut dyn Simulator, settings: &Settings) -> Result<RunStats, SimError> {
    let start = Instant::now();
    let mut frames = 0;
    while settings.sim.frames.is_none_or(|n| sim.next_seq() < n) {
        std::hint::black_box(sim.step_frame());
        frames += 1;
    }
    Ok(stats(sim, settings, frames, start, 0, false))
}

/// Where a restarted simulator continues the stream its predecessor left. It restores the
/// predecessor's physics, walk and random generators as of its last frame (saved with every
/// frame), so lossless it makes the next frame exactly as an uninterrupted run would; live it
/// continues at the frame slot the wall clock has reached (the slots it was down are the gap
/// consumers count), the robot going on from where it was.
fn resume_seq(delivery: Delivery, last: (u64, u64, u64), period_ns: u64, now_ns: u64) -> u64 {
    let (seq, _, wall) = last;
    match delivery {
        Delivery::Lossless => seq + 1,
        Delivery::Live => seq + 1 + now_ns.saturating_sub(wall) / period_ns.max(1),
    }
}

fn run_on_bus(sim: &mut Box<dyn Simulator>, settings: &Settings) -> Result<RunStats, SimError> {
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, "epuck-sim")?;
    let info = settings.run_info();
    let mut identity: Vec<String> = info.iter().map(|(k, v)| format!("{k}={v}")).collect();
    identity.push(format!("robot={}", sim.robot().attribute()));
    identity.push(format!("frames={:?}", settings.sim.frames));
    identity.push(format!("delivery={}", settings.delivery.name()));
    let mut out = SourcePublisher::open(
        &config,
        &node,
        SourceSpec {
            service: "epuck-sim",
            robot: sim.robot(),
            run_info: info,
            fingerprint: echoloc_schemas::shm::fnv1a(identity.join(" ").as_bytes()),
            delivery: settings.delivery,
            truth: true,
            bodies: settings.sim.world.moving_bodies().next().is_some(),
            min_subscribers: settings.min_subscribers,
            min_truth_subscribers: settings.min_truth_subscribers,
            stall_timeout: settings.stall_timeout,
            first_seq: (0, 0),
            stream_id: None,
        },
    )?;
    tracing::info!(
        world = %settings.sim.world.name,
        delivery = settings.delivery.name(),
        seed = settings.sim.seed,
        "epuck-sim ready: publishing {} and {}",
        out.sensors_name(),
        out.truth_name().unwrap_or("")
    );
    let timeout = settings.connect_timeout;
    if let Some(last) = out.resumed().last {
        let stream = out.resumed().sensors;
        let next = resume_seq(
            settings.delivery,
            last,
            settings.sim.frame_period_ns,
            echoloc_schemas::shm::unix_ns(),
        );
        if settings.sim.frames.is_some_and(|n| next >= n) {
            tracing::info!(
                "the predecessor published every frame: only its consumers to see through"
            );
            let go = out.wait_declared(&node, timeout)?;
            let interrupted = out.finish(!go)?;
            return Ok(stats(
                sim.as_ref(),
                settings,
                0,
                Instant::now(),
                0,
                interrupted,
            ));
        }
        // The physics, the walk and the random generators after the last frame published.
        let restored = sim.restore(&mut StateReader::new(&out.resumed().state))
            && sim.next_seq() == last.0 + 1;
        if !restored {
            // No usable state (another build's, or none): make it again from the seed.
            tracing::warn!(
                "{stream}: the predecessor's state does not fit; re-simulating {} frames from the seed",
                last.0 + 1
            );
            *sim = simulator(settings.sim.clone())?;
            out.record().set_phase(Phase::Resuming);
            while sim.next_seq() <= last.0 {
                sim.step_frame();
                if sim.next_seq().is_multiple_of(256) {
                    out.record().heartbeat();
                    if bus::wait_or_stop(&node, Duration::ZERO) {
                        return Ok(stats(sim.as_ref(), settings, 0, Instant::now(), 0, true));
                    }
                }
            }
        }
        match settings.delivery {
            Delivery::Lossless => tracing::info!(
                "resuming {stream} after frame {}, from the predecessor's physics",
                last.0
            ),
            Delivery::Live => {
                tracing::warn!(
                    "resuming {stream} at frame {next} (the predecessor's last was {}; the slots between, while no simulator ran, are a gap); the robot goes on from where it was",
                    last.0
                );
                sim.skip_to(next);
            }
        }
    }
    if !out.wait_declared(&node, timeout)? {
        return Ok(stats(sim.as_ref(), settings, 0, Instant::now(), 0, true));
    }

    let bar = progress_bar(settings.sim.frames);
    let period = Duration::from_nanos(settings.sim.frame_period_ns);
    let start = Instant::now();
    let (mut frames, mut late, mut interrupted) = (0u64, 0u64, false);
    let mut sim_state = StateWriter::new();
    while settings.sim.frames.is_none_or(|n| sim.next_seq() < n) {
        let f = sim.step_frame();
        sim.save(sim_state.clear());
        let truth = f.truth.as_slice();
        let bodies = sim.bodies(&f.sensors);
        if !out.publish_with(&f.sensors, truth, bodies.as_slice(), sim_state.as_slice())? {
            interrupted = true;
            break;
        }
        frames += 1;
        bar.inc(1);
        let wait = match settings.delivery {
            Delivery::Lossless => Duration::ZERO,
            Delivery::Live => {
                let deadline = period * frames as u32;
                let elapsed = start.elapsed();
                if elapsed > deadline + period {
                    late += 1;
                }
                deadline.saturating_sub(elapsed)
            }
        };
        // node.wait sleeps (live pacing) and reports SIGINT/SIGTERM.
        if bus::wait_or_stop(&node, wait) {
            interrupted = true;
            break;
        }
    }
    bar.finish_and_clear();
    let interrupted = out.finish(interrupted)?;
    if sim.instability_warnings() > 0 {
        tracing::warn!(
            count = sim.instability_warnings(),
            "MuJoCo reported instabilities during the run"
        );
    }
    Ok(stats(
        sim.as_ref(),
        settings,
        frames,
        start,
        late,
        interrupted,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(world: &str) -> RawConfig {
        RawConfig {
            world: Some(world.into()),
            ..Default::default()
        }
    }

    #[test]
    fn a_sinar_world_gets_the_sinar_defaults_and_refuses_the_e_pucks_settings() {
        let s = Settings::from_raw(raw("e2")).unwrap();
        assert_eq!(s.sim.frame_period_ns, 10_000_000);
        assert_eq!(s.sim.noise, Noise::Relative(0.2));
        assert_eq!(s.sim.world.robot, world::RobotKind::Sinar);
        let e = Settings::from_raw(RawConfig {
            sensor_range: Some(0.15),
            ..raw("e2")
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("sensor-range") && e.contains("300 d.u."), "{e}");
        let e = Settings::from_raw(RawConfig {
            noise: Some("calibrated".into()),
            ..raw("e3")
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("noise") && e.contains("N(0, 60 d.u.)"), "{e}");
        let e = Settings::from_raw(RawConfig {
            frame_period_ms: Some(64.0),
            ..raw("e1")
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("frame-period") && e.contains("10 ms"), "{e}");
        // The simulation made for it is the SINAR model's, with 17 ranges and 1 actuator.
        let mut sim = simulator(s.sim).unwrap();
        assert_eq!(sim.robot().name, "sinar");
        let f = sim.step_frame();
        assert_eq!(
            (f.sensors.ranges().len(), f.sensors.actuators().len()),
            (17, 1)
        );
    }

    #[test]
    fn defaults_come_from_the_world_and_the_paper() {
        let s = Settings::from_raw(raw("p1")).unwrap();
        assert_eq!(s.sim.sensor_range, 0.05);
        assert_eq!(s.sim.noise, Noise::Relative(0.3));
        assert_eq!(s.sim.frame_period_ns, 64_000_000);
        assert_eq!(s.delivery, Delivery::Live);
        let s = Settings::from_raw(raw("p2")).unwrap();
        assert_eq!(s.sim.sensor_range, 0.15);
    }

    #[test]
    fn bad_settings_name_the_setting() {
        let check = |r: RawConfig, field: &str| {
            let e = Settings::from_raw(r).unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        };
        check(raw("p9"), "unknown world 'p9'");
        check(
            RawConfig {
                noise: Some("loud".into()),
                ..raw("p1")
            },
            "noise",
        );
        check(
            RawConfig {
                sensor_range: Some(-0.1),
                ..raw("p1")
            },
            "sensor-range",
        );
        check(
            RawConfig {
                frame_period_ms: Some(0.0),
                ..raw("p1")
            },
            "frame-period",
        );
        check(
            RawConfig {
                delivery: Some("fast".into()),
                ..raw("p1")
            },
            "delivery",
        );
        check(
            RawConfig {
                frames: Some(0),
                ..raw("p1")
            },
            "frames",
        );
        check(
            RawConfig {
                kidnap: vec!["10".into()],
                ..raw("p2")
            },
            "FRAME:POINT",
        );
        check(
            RawConfig {
                kidnap: vec!["10:99".into()],
                ..raw("p2")
            },
            "no point named '99'",
        );
        check(
            RawConfig {
                kidnap: vec!["x:1".into()],
                ..raw("p2")
            },
            "not a number",
        );
        check(
            RawConfig {
                frames: Some(5),
                kidnap: vec!["10:1".into()],
                ..raw("p2")
            },
            "past the last frame",
        );
        check(
            RawConfig {
                connect_timeout_s: Some(-1.0),
                ..raw("p2")
            },
            "connect-timeout",
        );
    }

    #[test]
    fn a_config_file_with_unknown_keys_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sim.toml");
        std::fs::write(&p, "world = \"p1\"\nspeed = 3\n").unwrap();
        let e = RawConfig::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("sim.toml") && e.contains("unknown field `speed`"),
            "{e}"
        );
        std::fs::write(&p, "world = \"p1\"\nseed = 4\n").unwrap();
        let flags = RawConfig {
            seed: Some(9),
            kidnap: vec!["5:a".into()],
            ..Default::default()
        };
        let r = RawConfig::layered(Some(&p), &flags).unwrap();
        assert_eq!(r.kidnap, ["5:a"]);
        assert_eq!((r.world.as_deref(), r.seed), (Some("p1"), Some(9)));
    }

    #[test]
    fn a_world_whose_mjcf_mujoco_rejects_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let meta = std::fs::read_to_string(default_worlds_dir().join("p1.toml")).unwrap();
        std::fs::write(dir.path().join("p1.toml"), meta).unwrap();
        std::fs::write(
            dir.path().join("p1.xml"),
            "<mujoco><worldbody><geom type='box'/></mujoco>",
        )
        .unwrap();
        let s = Settings::from_raw(RawConfig {
            worlds_dir: Some(dir.path().to_path_buf()),
            no_bus: true,
            frames: Some(1),
            ..raw("p1")
        })
        .unwrap();
        let e = run(&s).unwrap_err().to_string();
        assert!(e.contains("p1.xml") && e.contains("MuJoCo rejected"), "{e}");
        // The file once, not once per layer that wraps the error.
        assert_eq!(e.matches("p1.xml").count(), 1, "{e}");
        // An MJCF without the e-puck: MuJoCo accepts it, the simulator does not.
        std::fs::write(
            dir.path().join("p1.xml"),
            "<mujoco><worldbody><geom type='plane' size='1 1 1'/></worldbody></mujoco>",
        )
        .unwrap();
        let e = run(&s).unwrap_err().to_string();
        assert!(
            e.contains("p1.xml") && e.contains("no joint named 'base'"),
            "{e}"
        );
    }
}
