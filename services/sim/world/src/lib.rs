//! # echoloc-world: a world's metadata and its labels
//!
//! A world is an MJCF file and a metadata file (labelled points, the path graph, rooms, events,
//! speed tiers). This crate loads and validates the metadata and computes the labels of a pose;
//! the simulator drives by it and the trainer names its classes from it, without MuJoCo.
//! The format is documented in `services/sim/worlds/README.md`.
#![warn(missing_docs)]

pub mod bundle;
pub mod identity;
pub use bundle::{unpack, WorldFile};

use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Errors of loading a world. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// No such world file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The metadata file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Not valid TOML, or keys/types not the documented ones.
    #[error("{}: {message}", path.display())]
    Parse {
        /// The metadata file.
        path: PathBuf,
        /// What the parser said (with line and column).
        message: String,
    },
    /// Well-formed but wrong: a field's value is impossible.
    #[error("{}: {field}: {message}", path.display())]
    Invalid {
        /// The metadata file.
        path: PathBuf,
        /// The field, e.g. `edges[3]` or `point "L7".x`.
        field: String,
        /// What is wrong and what was expected.
        message: String,
    },
    /// A world name that is neither a built-in world nor a metadata file.
    #[error("unknown world '{name}': expected one of {known} in {}, or a path to a world's .toml", dir.display())]
    Unknown {
        /// The name given.
        name: String,
        /// The built-in worlds found.
        known: String,
        /// Where they were looked for.
        dir: PathBuf,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawWorld {
    name: String,
    #[serde(default)]
    description: String,
    #[serde(default)]
    robot: Option<String>,
    mjcf: PathBuf,
    sensor_range: Option<f64>,
    start: RawStart,
    #[serde(default)]
    speed: Vec<RawSpeed>,
    point: Vec<RawPoint>,
    #[serde(default)]
    edges: Vec<[String; 2]>,
    #[serde(default)]
    room: Vec<RawRegion>,
    #[serde(default)]
    event: Vec<RawEvent>,
    #[serde(default)]
    obstacle: Vec<RawObstacle>,
    #[serde(default)]
    blinker: Vec<RawBlinker>,
    #[serde(default)]
    target: Vec<RawTarget>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawStart {
    point: String,
    toward: Option<String>,
    heading_deg: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawObstacle {
    body: String,
    path: Vec<[f64; 2]>,
    speed: f64,
    #[serde(default)]
    back_and_forth: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawBlinker {
    body: String,
    on_mean_s: f64,
    off_mean_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawTarget {
    body: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawSpeed {
    clearance_below: Option<f64>,
    speed: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawPoint {
    name: String,
    x: f64,
    y: f64,
    #[serde(default)]
    reversible: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawRegion {
    name: String,
    polygon: Vec<[f64; 2]>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct RawEvent {
    name: String,
    polygon: Vec<[f64; 2]>,
    heading_deg: f64,
    tolerance_deg: f64,
}

/// A labelled point of the path graph.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Its label, e.g. "L7".
    pub name: String,
    /// Position, m.
    pub x: f64,
    /// Position, m.
    pub y: f64,
    /// The robot may turn back here (with the same probability as each other branch).
    pub reversible: bool,
    /// Indices of the points joined to this one.
    pub neighbours: Vec<usize>,
}

/// A named polygonal region (a room).
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    /// Its name.
    pub name: String,
    /// Vertices, m.
    pub polygon: Vec<[f64; 2]>,
}

/// An event: the robot is inside a region with a heading near a given one.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Its name.
    pub name: String,
    /// Where, m.
    pub polygon: Vec<[f64; 2]>,
    /// Heading, rad.
    pub heading: f64,
    /// Largest heading difference that still counts, rad.
    pub tolerance: f64,
}

/// Speed of the robot while the nearest obstacle is closer than `clearance_below`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedTier {
    /// Distance from the nearest IR sensor to an obstacle, m (`INFINITY` for the default tier).
    pub clearance_below: f64,
    /// Linear speed, m/s.
    pub speed: f64,
}

/// Which robot a world is built for: what its MJCF includes and how the simulator drives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RobotKind {
    /// The e-puck (`epuck.xml`): wheels in MuJoCo's physics, a random walk on the path graph.
    Epuck,
    /// The SINAR model (`sinar.xml`): a kinematic round body at constant speed, steered by a
    /// reactive explorer (see `services/sim/src/sinar.rs`).
    Sinar,
}

impl RobotKind {
    /// Its name in a world file (`robot = "sinar"`) and in robot descriptions.
    pub fn name(self) -> &'static str {
        match self {
            RobotKind::Epuck => "epuck",
            RobotKind::Sinar => "sinar",
        }
    }

    /// The description of the robot the simulator streams in a world for it: the e-puck's IR
    /// sensing to `sensor_range` m, or the SINAR model's fixed one (`sensor_range` not taken).
    pub fn description(
        self,
        sensor_range: f64,
    ) -> Result<echoloc_schemas::Robot, echoloc_schemas::robot::RobotError> {
        match self {
            RobotKind::Epuck => echoloc_schemas::Robot::epuck(sensor_range),
            RobotKind::Sinar => Ok(echoloc_schemas::Robot::sinar()),
        }
    }
}

/// An obstacle that moves along a path at a constant speed (a mocap body of the MJCF).
#[derive(Debug, Clone, PartialEq)]
pub struct MovingObstacle {
    /// The MJCF body it is.
    pub body: String,
    /// The path of its centre, m: a closed loop (back to the first vertex), or, with
    /// `back_and_forth`, an open line it drives to the end of and back.
    pub path: Vec<[f64; 2]>,
    /// Its speed along the path, m/s.
    pub speed: f64,
    /// Drive the path to its end and back instead of round a loop.
    pub back_and_forth: bool,
}

/// An obstacle that appears and disappears at random intervals (a mocap body of the MJCF).
#[derive(Debug, Clone, PartialEq)]
pub struct Blinker {
    /// The MJCF body it is.
    pub body: String,
    /// Mean time it stays there, s (intervals are exponential).
    pub on_mean_s: f64,
    /// Mean time it stays away, s.
    pub off_mean_s: f64,
}

/// A body of the world that moves: its kind, and its index in that kind's list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MovingBody {
    /// `obstacles[i]`.
    Obstacle(usize),
    /// `blinkers[i]`.
    Blinker(usize),
    /// `targets[i]`.
    Target(usize),
}

/// A validated world.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// Its name, e.g. "p2".
    pub name: String,
    /// One line on what it is.
    pub description: String,
    /// The metadata file it was loaded from.
    pub metadata_path: PathBuf,
    /// The MJCF file (resolved against the metadata file's folder).
    pub mjcf_path: PathBuf,
    /// The robot it is built for.
    pub robot: RobotKind,
    /// The range sensors' range this world is meant for, m (the e-puck: 5 cm events, 15 cm
    /// localisation; the SINAR model's is fixed, 300 d.u.).
    pub sensor_range: f64,
    /// Start point index.
    pub start: usize,
    /// The e-puck: the first point it drives to (a neighbour of the start).
    pub start_toward: Option<usize>,
    /// The SINAR model: its heading at the start, rad.
    pub start_heading: Option<f64>,
    /// The e-puck: speed tiers, nearest clearance first; the last one has
    /// `clearance_below = INFINITY`. Empty for the SINAR model (constant speed).
    pub speeds: Vec<SpeedTier>,
    /// Labelled points with the path graph.
    pub points: Vec<Point>,
    /// Rooms.
    pub rooms: Vec<Region>,
    /// Events.
    pub events: Vec<Event>,
    /// Obstacles that move (SINAR worlds).
    pub obstacles: Vec<MovingObstacle>,
    /// Obstacles that blink (SINAR worlds).
    pub blinkers: Vec<Blinker>,
    /// Targets the explorer is drawn to and captures, in the order they are put back (the
    /// MJCF bodies; SINAR worlds).
    pub targets: Vec<String>,
}

/// The e-puck's geometry (GCtronic; Webots' calibrated model).
pub mod epuck {
    /// Wheel radius, m.
    pub const WHEEL_RADIUS: f64 = 0.0205;
    /// Distance between the wheels, m.
    pub const AXLE_LENGTH: f64 = 0.052;
    /// Top wheel speed, rad/s (the robot description's bound).
    pub const MAX_WHEEL_SPEED: f64 = echoloc_schemas::robot::EPUCK_MAX_WHEEL_SPEED;
}

/// The e-puck's top speed: 6.28 rad/s on 20.5 mm wheels, m/s.
pub const MAX_LINEAR_SPEED: f64 = epuck::MAX_WHEEL_SPEED * epuck::WHEEL_RADIUS;

/// The folder of the built-in worlds (`p1`, `p2`, `e1`, `e2`, `e2-moving`, `e3`) of this
/// checkout.
pub fn default_worlds_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../worlds")
}

/// The world a simulator runs when none is named.
pub const DEFAULT_WORLD: &str = "p2";

/// Loads a world by name (built in, from [`default_worlds_dir`]) or by path to its metadata
/// file: how a stream's `world` attribute and a `--world` flag name one.
pub fn load_reference(name_or_path: &str) -> Result<World, WorldError> {
    resolve(name_or_path, &default_worlds_dir()).and_then(World::load)
}

/// Finds a world by name (`p1` → `<dir>/p1.toml`) or by path to its metadata file.
pub fn resolve(name_or_path: &str, dir: &Path) -> Result<PathBuf, WorldError> {
    let as_path = Path::new(name_or_path);
    if name_or_path.ends_with(".toml") || as_path.components().count() > 1 {
        return Ok(as_path.to_path_buf());
    }
    let candidate = dir.join(format!("{name_or_path}.toml"));
    if candidate.is_file() {
        return Ok(candidate);
    }
    let mut known: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter_map(|e| {
                    let p = e.path();
                    if p.extension()? != "toml" {
                        return None;
                    }
                    Some(p.file_stem()?.to_string_lossy().into_owned())
                })
                .collect()
        })
        .unwrap_or_default();
    known.sort();
    Err(WorldError::Unknown {
        name: name_or_path.to_string(),
        known: if known.is_empty() {
            "(none)".into()
        } else {
            known.join(", ")
        },
        dir: dir.to_path_buf(),
    })
}

impl World {
    /// Loads and validates a world's metadata file.
    pub fn load(path: impl AsRef<Path>) -> Result<World, WorldError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| WorldError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates metadata text; `path` names it in errors and anchors `mjcf`.
    pub fn parse(text: &str, path: &Path) -> Result<World, WorldError> {
        let raw: RawWorld = toml::from_str(text).map_err(|e| WorldError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let invalid = |field: String, message: String| WorldError::Invalid {
            path: path.to_path_buf(),
            field,
            message,
        };
        let finite = |field: String, v: f64| {
            if v.is_finite() {
                Ok(v)
            } else {
                Err(invalid(field, format!("{v} is not a finite number")))
            }
        };

        if raw.name.trim().is_empty() {
            return Err(invalid("name".into(), "must not be empty".into()));
        }
        let robot = match raw.robot.as_deref() {
            None | Some("epuck") => RobotKind::Epuck,
            Some("sinar") => RobotKind::Sinar,
            Some(other) => {
                return Err(invalid(
                    "robot".into(),
                    format!(
                        "unknown robot '{other}': expected \"epuck\" (the default) or \"sinar\""
                    ),
                ))
            }
        };
        // What belongs to one robot's world and not the other's.
        let sinar = robot == RobotKind::Sinar;
        let only = |field: &str, present: bool, needed_by: RobotKind| -> Result<(), WorldError> {
            let kind = if needed_by == RobotKind::Epuck {
                "the e-puck's (the SINAR model has a fixed 300 d.u. range, a constant speed and no path graph)"
            } else {
                "the SINAR model's (the e-puck simulator moves nothing but the robot)"
            };
            if present && robot != needed_by {
                return Err(invalid(
                    field.into(),
                    format!("is {kind}, but this world is for robot {}", robot.name()),
                ));
            }
            Ok(())
        };
        only("sensor-range", raw.sensor_range.is_some(), RobotKind::Epuck)?;
        only("speed", !raw.speed.is_empty(), RobotKind::Epuck)?;
        only("edges", !raw.edges.is_empty(), RobotKind::Epuck)?;
        only("start.toward", raw.start.toward.is_some(), RobotKind::Epuck)?;
        only(
            "start.heading-deg",
            raw.start.heading_deg.is_some(),
            RobotKind::Sinar,
        )?;
        only("obstacle", !raw.obstacle.is_empty(), RobotKind::Sinar)?;
        only("blinker", !raw.blinker.is_empty(), RobotKind::Sinar)?;
        only("target", !raw.target.is_empty(), RobotKind::Sinar)?;
        let range = if sinar {
            echoloc_schemas::robot::SINAR_RANGE_DU * echoloc_schemas::robot::SINAR_METRES_PER_DU
        } else {
            let range = finite(
                "sensor-range".into(),
                raw.sensor_range.ok_or_else(|| {
                    invalid(
                        "sensor-range".into(),
                        "missing: an e-puck world needs the IR range it is meant for".into(),
                    )
                })?,
            )?;
            if !(0.01..=1.0).contains(&range) {
                return Err(invalid(
                    "sensor-range".into(),
                    format!("{range} m is outside 0.01..=1.0 m"),
                ));
            }
            range
        };

        // Points: unique names, finite coordinates.
        let mut index = HashMap::new();
        let mut points = Vec::with_capacity(raw.point.len());
        for (i, p) in raw.point.iter().enumerate() {
            let field = format!("point \"{}\"", p.name);
            if p.name.trim().is_empty() {
                return Err(invalid(
                    format!("point[{i}].name"),
                    "must not be empty".into(),
                ));
            }
            if index.insert(p.name.clone(), i).is_some() {
                return Err(invalid(field, "duplicate point name".into()));
            }
            points.push(Point {
                name: p.name.clone(),
                x: finite(format!("{field}.x"), p.x)?,
                y: finite(format!("{field}.y"), p.y)?,
                reversible: p.reversible,
                neighbours: Vec::new(),
            });
        }
        if points.len() < 2 {
            return Err(invalid(
                "point".into(),
                format!("{} points, expected at least 2", points.len()),
            ));
        }
        if points.len() > echoloc_schemas::MAX_CLASSES {
            return Err(invalid(
                "point".into(),
                format!(
                    "{} points, at most {} fit a Prediction",
                    points.len(),
                    echoloc_schemas::MAX_CLASSES
                ),
            ));
        }
        let lookup = |field: String, name: &str| {
            index
                .get(name)
                .copied()
                .ok_or_else(|| invalid(field, format!("no point named \"{name}\"")))
        };

        // Edges: existing points, no self-loops, no duplicates.
        for (i, [a, b]) in raw.edges.iter().enumerate() {
            let (ia, ib) = (
                lookup(format!("edges[{i}]"), a)?,
                lookup(format!("edges[{i}]"), b)?,
            );
            if ia == ib {
                return Err(invalid(
                    format!("edges[{i}]"),
                    format!("joins \"{a}\" to itself"),
                ));
            }
            if points[ia].neighbours.contains(&ib) {
                return Err(invalid(
                    format!("edges[{i}]"),
                    format!("\"{a}\"-\"{b}\" is listed twice"),
                ));
            }
            points[ia].neighbours.push(ib);
            points[ib].neighbours.push(ia);
        }
        // Connected: every point reachable from the first (the e-puck walks the graph).
        if !sinar {
            let mut seen = vec![false; points.len()];
            let mut stack = vec![0];
            seen[0] = true;
            while let Some(i) = stack.pop() {
                for &j in &points[i].neighbours {
                    if !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
            if let Some(i) = seen.iter().position(|s| !s) {
                return Err(invalid(
                    "edges".into(),
                    format!(
                        "point \"{}\" cannot be reached from \"{}\": the path graph must be connected",
                        points[i].name, points[0].name
                    ),
                ));
            }
        }

        let start = lookup("start.point".into(), &raw.start.point)?;
        let (start_toward, start_heading) = if sinar {
            let h = raw.start.heading_deg.ok_or_else(|| {
                invalid(
                    "start.heading-deg".into(),
                    "missing: the SINAR model starts at a point with a heading".into(),
                )
            })?;
            (
                None,
                Some(finite("start.heading-deg".into(), h)?.to_radians()),
            )
        } else {
            let toward = raw.start.toward.as_deref().ok_or_else(|| {
                invalid(
                    "start.toward".into(),
                    "missing: the e-puck starts driving from a point toward a neighbour".into(),
                )
            })?;
            let start_toward = lookup("start.toward".into(), toward)?;
            if !points[start].neighbours.contains(&start_toward) {
                return Err(invalid(
                    "start.toward".into(),
                    format!(
                        "\"{}\" is not joined to the start point \"{}\"",
                        toward, raw.start.point
                    ),
                ));
            }
            (Some(start_toward), None)
        };

        // Speed tiers: increasing clearance, one default tier last.
        let mut speeds = Vec::new();
        for (i, s) in raw.speed.iter().enumerate() {
            let field = format!("speed[{i}]");
            let v = finite(format!("{field}.speed"), s.speed)?;
            if !(v > 0.0 && v <= MAX_LINEAR_SPEED) {
                return Err(invalid(
                    format!("{field}.speed"),
                    format!("{v} m/s is outside (0, {MAX_LINEAR_SPEED:.4}] m/s (the e-puck's top speed)"),
                ));
            }
            let last = i + 1 == raw.speed.len();
            let clearance = match (s.clearance_below, last) {
                (None, true) => f64::INFINITY,
                (None, false) => {
                    return Err(invalid(
                        format!("{field}.clearance-below"),
                        "missing: only the last tier may omit it (the default speed)".into(),
                    ))
                }
                (Some(_), true) => {
                    return Err(invalid(
                        format!("{field}.clearance-below"),
                        "the last tier is the default speed and must not have one".into(),
                    ))
                }
                (Some(c), false) => finite(format!("{field}.clearance-below"), c)?,
            };
            if let Some(prev) = speeds.last().map(|t: &SpeedTier| t.clearance_below) {
                if clearance <= prev {
                    return Err(invalid(
                        format!("{field}.clearance-below"),
                        format!("{clearance} m is not above the previous tier's {prev} m"),
                    ));
                }
            }
            if clearance <= 0.0 {
                return Err(invalid(
                    format!("{field}.clearance-below"),
                    format!("{clearance} m must be positive"),
                ));
            }
            speeds.push(SpeedTier {
                clearance_below: clearance,
                speed: v,
            });
        }
        if speeds.is_empty() && !sinar {
            return Err(invalid(
                "speed".into(),
                "at least one speed tier is needed".into(),
            ));
        }

        let polygon = |field: String, poly: &[[f64; 2]]| -> Result<Vec<[f64; 2]>, WorldError> {
            if poly.len() < 3 {
                return Err(invalid(
                    field,
                    format!("{} vertices, expected at least 3", poly.len()),
                ));
            }
            for (k, v) in poly.iter().enumerate() {
                finite(format!("{field}[{k}].x"), v[0])?;
                finite(format!("{field}[{k}].y"), v[1])?;
            }
            if polygon_area(poly).abs() < 1e-9 {
                return Err(invalid(field, "has zero area".into()));
            }
            // A bow-tie's inside is not what its area or `contains` says it is.
            if let Some((a, b)) = self_intersection(poly) {
                return Err(invalid(
                    field,
                    format!(
                        "crosses itself: its edges {a}-{} and {b}-{} intersect (list the vertices in order around the shape)",
                        (a + 1) % poly.len(),
                        (b + 1) % poly.len()
                    ),
                ));
            }
            Ok(poly.to_vec())
        };
        let mut rooms = Vec::new();
        for r in &raw.room {
            rooms.push(Region {
                name: r.name.clone(),
                polygon: polygon(format!("room \"{}\".polygon", r.name), &r.polygon)?,
            });
        }
        let mut events = Vec::new();
        for e in &raw.event {
            let field = format!("event \"{}\"", e.name);
            let tol = finite(format!("{field}.tolerance-deg"), e.tolerance_deg)?;
            if !(tol > 0.0 && tol <= 180.0) {
                return Err(invalid(
                    format!("{field}.tolerance-deg"),
                    format!("{tol} is outside (0, 180] degrees"),
                ));
            }
            events.push(Event {
                name: e.name.clone(),
                polygon: polygon(format!("{field}.polygon"), &e.polygon)?,
                heading: finite(format!("{field}.heading-deg"), e.heading_deg)?.to_radians(),
                tolerance: tol.to_radians(),
            });
        }
        // Points are places the robot can be told apart at: two at one place are two labels
        // for it, and no readout can learn which one to answer.
        for (i, a) in points.iter().enumerate() {
            if let Some(b) = points[..i]
                .iter()
                .find(|b| (a.x - b.x).hypot(a.y - b.y) < MIN_POINT_SPACING)
            {
                return Err(invalid(
                    format!("point \"{}\"", a.name),
                    format!(
                        "at ({}, {}) is within {MIN_POINT_SPACING} m of point \"{}\" at ({}, {}): two labels for one place",
                        a.x, a.y, b.name, b.x, b.y
                    ),
                ));
            }
        }
        for (label, n) in [("room", rooms.len()), ("event", events.len())] {
            if n > echoloc_schemas::MAX_CLASSES {
                return Err(invalid(
                    label.into(),
                    format!("{n} entries, at most 64 fit a Prediction"),
                ));
            }
        }
        let mut obstacles = Vec::new();
        let mut bodies = std::collections::HashSet::new();
        let mut body = |field: String, name: &str| {
            if name.trim().is_empty() {
                return Err(invalid(field, "the body name must not be empty".into()));
            }
            if !bodies.insert(name.to_string()) {
                return Err(invalid(
                    field,
                    format!("body \"{name}\" is named twice: one body can do one thing"),
                ));
            }
            Ok(name.to_string())
        };
        for (i, o) in raw.obstacle.iter().enumerate() {
            let field = format!("obstacle[{i}]");
            let name = body(format!("{field}.body"), &o.body)?;
            let v = finite(format!("{field}.speed"), o.speed)?;
            if !(v > 0.0 && v <= MAX_OBSTACLE_SPEED) {
                return Err(invalid(
                    format!("{field}.speed"),
                    format!(
                        "{v} m/s is outside (0, {MAX_OBSTACLE_SPEED}] m/s (obstacles move slowly)"
                    ),
                ));
            }
            if o.path.len() < 2 {
                return Err(invalid(
                    format!("{field}.path"),
                    format!("{} vertices, expected at least 2", o.path.len()),
                ));
            }
            for (k, v) in o.path.iter().enumerate() {
                finite(format!("{field}.path[{k}].x"), v[0])?;
                finite(format!("{field}.path[{k}].y"), v[1])?;
            }
            if let Some((k, v)) = o
                .path
                .iter()
                .enumerate()
                .find(|(_, v)| v[0].abs().max(v[1].abs()) > 100.0)
            {
                return Err(invalid(
                    format!("{field}.path[{k}]"),
                    format!("({}, {}) is more than 100 m from the origin", v[0], v[1]),
                ));
            }
            if path_length(&o.path, !o.back_and_forth) > 100.0 {
                return Err(invalid(
                    format!("{field}.path"),
                    "is longer than 100 m".into(),
                ));
            }
            if path_length(&o.path, !o.back_and_forth) < 1e-3 {
                return Err(invalid(
                    format!("{field}.path"),
                    "is shorter than 1 mm: an obstacle that does not move is a wall".into(),
                ));
            }
            obstacles.push(MovingObstacle {
                body: name,
                path: o.path.clone(),
                speed: v,
                back_and_forth: o.back_and_forth,
            });
        }
        let mut blinkers = Vec::new();
        for (i, b) in raw.blinker.iter().enumerate() {
            let field = format!("blinker[{i}]");
            let name = body(format!("{field}.body"), &b.body)?;
            let mean = |key: &str, v: f64| {
                let v = finite(format!("{field}.{key}"), v)?;
                if !(v > 0.0 && v <= 3600.0) {
                    return Err(invalid(
                        format!("{field}.{key}"),
                        format!("{v} s is outside (0, 3600] s"),
                    ));
                }
                Ok(v)
            };
            blinkers.push(Blinker {
                body: name,
                on_mean_s: mean("on-mean-s", b.on_mean_s)?,
                off_mean_s: mean("off-mean-s", b.off_mean_s)?,
            });
        }
        let mut targets = Vec::new();
        for (i, t) in raw.target.iter().enumerate() {
            targets.push(body(format!("target[{i}].body"), &t.body)?);
        }
        if targets.len() == 1 {
            return Err(invalid(
                "target".into(),
                "one target: the explorer captures targets in turn, so a world has none or at least two".into(),
            ));
        }
        let moving = obstacles.len() + blinkers.len() + targets.len();
        if moving > echoloc_schemas::MAX_BODIES {
            return Err(invalid(
                "obstacle".into(),
                format!(
                    "{} obstacles, {} blinkers and {} targets: {moving} moving bodies, more than the {} a frame's bodies message carries",
                    obstacles.len(),
                    blinkers.len(),
                    targets.len(),
                    echoloc_schemas::MAX_BODIES
                ),
            ));
        }

        let base = path.parent().unwrap_or(Path::new("."));
        Ok(World {
            name: raw.name,
            description: raw.description,
            metadata_path: path.to_path_buf(),
            mjcf_path: base.join(&raw.mjcf),
            robot,
            sensor_range: range,
            start,
            start_toward,
            start_heading,
            speeds,
            points,
            rooms,
            events,
            obstacles,
            blinkers,
            targets,
        })
    }

    /// The bodies that move, in the order of `echoloc/bodies` (the one place that order is
    /// made): the obstacles, then the blinkers, then the targets.
    pub fn moving(&self) -> impl Iterator<Item = MovingBody> {
        (0..self.obstacles.len())
            .map(MovingBody::Obstacle)
            .chain((0..self.blinkers.len()).map(MovingBody::Blinker))
            .chain((0..self.targets.len()).map(MovingBody::Target))
    }

    /// The MJCF bodies that move, in the order of [`World::moving`].
    pub fn moving_bodies(&self) -> impl Iterator<Item = &str> {
        self.moving().map(|m| match m {
            MovingBody::Obstacle(i) => self.obstacles[i].body.as_str(),
            MovingBody::Blinker(i) => self.blinkers[i].body.as_str(),
            MovingBody::Target(i) => self.targets[i].as_str(),
        })
    }

    /// Index of the labelled point nearest to (x, y).
    pub fn nearest_point(&self, x: f64, y: f64) -> usize {
        let d2 = |p: &Point| (p.x - x).powi(2) + (p.y - y).powi(2);
        let mut best = 0;
        for (i, p) in self.points.iter().enumerate() {
            if d2(p) < d2(&self.points[best]) {
                best = i;
            }
        }
        best
    }

    /// Index of the room containing (x, y), if any.
    pub fn room_at(&self, x: f64, y: f64) -> Option<usize> {
        self.rooms.iter().position(|r| contains(&r.polygon, x, y))
    }

    /// Index of the event happening at pose (x, y, heading), if any.
    pub fn event_at(&self, x: f64, y: f64, heading: f64) -> Option<usize> {
        self.events.iter().position(|e| {
            contains(&e.polygon, x, y) && angle_diff(heading, e.heading).abs() <= e.tolerance
        })
    }

    /// The e-puck's speed for the nearest obstacle at `clearance` m.
    pub fn speed_for(&self, clearance: f64) -> f64 {
        self.speeds
            .iter()
            .find(|t| clearance < t.clearance_below)
            .unwrap_or(self.speeds.last().expect("validated: at least one tier"))
            .speed
    }

    /// Index of a point by name.
    pub fn point_index(&self, name: &str) -> Option<usize> {
        self.points.iter().position(|p| p.name == name)
    }

    /// The class names of `task` in this world, in label order: what a model of it predicts.
    pub fn class_names(&self, task: echoloc_schemas::Task) -> Vec<String> {
        use echoloc_schemas::Task;
        match task {
            Task::Events => self.events.iter().map(|e| e.name.clone()).collect(),
            Task::Locations => self.points.iter().map(|p| p.name.clone()).collect(),
            Task::Rooms => self.rooms.iter().map(|r| r.name.clone()).collect(),
        }
    }
}

/// a − b wrapped to (−π, π].
pub fn angle_diff(a: f64, b: f64) -> f64 {
    let mut d = (a - b) % std::f64::consts::TAU;
    if d > std::f64::consts::PI {
        d -= std::f64::consts::TAU;
    } else if d <= -std::f64::consts::PI {
        d += std::f64::consts::TAU;
    }
    d
}

/// Even-odd point-in-polygon test (a point on a left or bottom edge is inside).
pub fn contains(poly: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut inside = false;
    let mut j = poly.len() - 1;
    for i in 0..poly.len() {
        let ([xi, yi], [xj, yj]) = (poly[i], poly[j]);
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// The fastest a moving obstacle may go, m/s (slower than the robots it is in the way of).
pub const MAX_OBSTACLE_SPEED: f64 = 0.02;

/// Length of a path, m; `closed` adds the way from the last vertex back to the first.
pub fn path_length(path: &[[f64; 2]], closed: bool) -> f64 {
    let n = path.len();
    let segs = if closed { n } else { n.saturating_sub(1) };
    (0..segs)
        .map(|i| {
            let (a, b) = (path[i], path[(i + 1) % n]);
            (b[0] - a[0]).hypot(b[1] - a[1])
        })
        .sum()
}

/// Two labelled points closer than this, m, are one place.
pub const MIN_POINT_SPACING: f64 = 0.01;
/// The first pair of edges (by their first vertex) of `poly` that meet although they are not
/// neighbours, or neighbours that overlap (a spike back along the same line).
fn self_intersection(poly: &[[f64; 2]]) -> Option<(usize, usize)> {
    let n = poly.len();
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let on = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| {
        q[0] >= p[0].min(r[0])
            && q[0] <= p[0].max(r[0])
            && q[1] >= p[1].min(r[1])
            && q[1] <= p[1].max(r[1])
    };
    let meet = |p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]| {
        let (d1, d2) = (cross(q1, q2, p1), cross(q1, q2, p2));
        let (d3, d4) = (cross(p1, p2, q1), cross(p1, p2, q2));
        if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
            && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
        {
            return true;
        }
        (d1 == 0.0 && on(q1, p1, q2))
            || (d2 == 0.0 && on(q1, p2, q2))
            || (d3 == 0.0 && on(p1, q1, p2))
            || (d4 == 0.0 && on(p1, q2, p2))
    };
    for a in 0..n {
        for b in a + 1..n {
            let (p1, p2) = (poly[a], poly[(a + 1) % n]);
            let (q1, q2) = (poly[b], poly[(b + 1) % n]);
            let neighbours = b == a + 1 || (a == 0 && b == n - 1);
            if neighbours {
                // They share a vertex; they cross only if they fold back onto each other.
                let (shared, x, y) = if b == a + 1 {
                    (p2, p1, q2)
                } else {
                    (p1, p2, q1)
                };
                let folds = cross(shared, x, y) == 0.0
                    && (x[0] - shared[0]) * (y[0] - shared[0])
                        + (x[1] - shared[1]) * (y[1] - shared[1])
                        > 0.0;
                if folds {
                    return Some((a, b));
                }
            } else if meet(p1, p2, q1, q2) {
                return Some((a, b));
            }
        }
    }
    None
}

fn polygon_area(poly: &[[f64; 2]]) -> f64 {
    let mut a = 0.0;
    for i in 0..poly.len() {
        let ([x0, y0], [x1, y1]) = (poly[i], poly[(i + 1) % poly.len()]);
        a += x0 * y1 - x1 * y0;
    }
    a / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn worlds_dir() -> PathBuf {
        default_worlds_dir()
    }

    const MINI: &str = r#"
name = "mini"
mjcf = "mini.xml"
sensor-range = 0.05
start = { point = "A", toward = "B" }
speed = [{ clearance-below = 0.03, speed = 0.0063 }, { speed = 0.0125 }]
point = [
  { name = "A", x = 0.0, y = 0.0 },
  { name = "B", x = 1.0, y = 0.0, reversible = true },
  { name = "C", x = 1.0, y = 1.0 },
]
edges = [["A", "B"], ["B", "C"]]
room = [{ name = "left", polygon = [[-1, -1], [0.5, -1], [0.5, 2], [-1, 2]] }]
event = [{ name = "east", polygon = [[0.5, -0.5], [1.5, -0.5], [1.5, 0.5], [0.5, 0.5]], heading-deg = 0, tolerance-deg = 45 }]
"#;

    fn mini() -> World {
        World::parse(MINI, Path::new("/w/mini.toml")).unwrap()
    }

    fn err(text: &str) -> String {
        World::parse(text, Path::new("/w/bad.toml"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn parses_and_builds_the_graph() {
        let w = mini();
        assert_eq!(w.mjcf_path, Path::new("/w/mini.xml"));
        assert_eq!(w.points[1].neighbours, vec![0, 2]);
        assert!(w.points[1].reversible);
        assert_eq!((w.start, w.start_toward), (0, Some(1)));
        assert_eq!(w.speed_for(0.01), 0.0063);
        assert_eq!(w.speed_for(0.03), 0.0125);
        assert_eq!(w.speed_for(f64::INFINITY), 0.0125);
    }

    #[test]
    fn labels_on_hand_checked_poses() {
        let w = mini();
        assert_eq!(w.nearest_point(0.4, 0.1), 0);
        assert_eq!(w.nearest_point(0.6, 0.1), 1);
        assert_eq!(w.nearest_point(0.9, 0.8), 2);
        assert_eq!(w.room_at(0.0, 0.0), Some(0));
        assert_eq!(w.room_at(0.9, 0.0), None);
        assert_eq!(w.event_at(1.0, 0.0, 0.3), Some(0));
        assert_eq!(w.event_at(1.0, 0.0, -0.7), Some(0)); // within 45 degrees
        assert_eq!(w.event_at(1.0, 0.0, 0.9), None); // heading too far off
        assert_eq!(w.event_at(1.0, 0.0, std::f64::consts::PI), None);
        assert_eq!(w.event_at(0.0, 0.0, 0.0), None); // outside the place
    }

    #[test]
    fn angle_diff_wraps() {
        use std::f64::consts::PI;
        assert!((angle_diff(PI - 0.1, -PI + 0.1) + 0.2).abs() < 1e-12);
        assert!((angle_diff(0.1, 2.0 * PI) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn bad_metadata_gets_an_error_naming_file_and_field() {
        let e = err("name = \"x\"\nmjcf = 3");
        assert!(e.starts_with("/w/bad.toml:") && e.contains("mjcf"), "{e}");
        let e = err(&MINI.replace("sensor-range = 0.05", "sensor-range = 0.05\ncolour = 1"));
        assert!(e.contains("unknown field `colour`"), "{e}");
        let e = err(&MINI.replace("[\"B\", \"C\"]", "[\"B\", \"Z\"]"));
        assert!(
            e.contains("edges[1]") && e.contains("no point named \"Z\""),
            "{e}"
        );
        let e = err(&MINI.replace("[\"B\", \"C\"]", "[\"B\", \"B\"]"));
        assert!(e.contains("itself"), "{e}");
        let e = err(&MINI.replace(", [\"B\", \"C\"]", ""));
        assert!(e.contains("cannot be reached"), "{e}");
        let e = err(&MINI.replace("toward = \"B\"", "toward = \"C\""));
        assert!(e.contains("start.toward"), "{e}");
        let e = err(&MINI.replace("speed = 0.0125", "speed = 0.5"));
        assert!(
            e.contains("speed[1].speed") && e.contains("top speed"),
            "{e}"
        );
        let e = err(&MINI.replace("sensor-range = 0.05", "sensor-range = -1"));
        assert!(e.contains("sensor-range"), "{e}");
        let e = err(&MINI.replace("tolerance-deg = 45", "tolerance-deg = 270"));
        assert!(e.contains("tolerance-deg"), "{e}");
        let e = err(&MINI.replace(
            "[[-1, -1], [0.5, -1], [0.5, 2], [-1, 2]]",
            "[[0, 0], [1, 1]]",
        ));
        assert!(
            e.contains("room \"left\".polygon") && e.contains("at least 3"),
            "{e}"
        );
        let e = err(&MINI.replace("name = \"C\"", "name = \"A\""));
        assert!(e.contains("duplicate"), "{e}");
        let e = err(&MINI.replace("x = 1.0, y = 1.0", "x = nan, y = 1.0"));
        assert!(e.contains("not a finite number"), "{e}");
        // An asymmetric bow-tie (its area is not zero, so that check let it through).
        let e = err(&MINI.replace(
            "[[-1, -1], [0.5, -1], [0.5, 2], [-1, 2]]",
            "[[-1, -1], [0.5, 2], [0.5, -1], [-1, 3]]",
        ));
        assert!(
            e.contains("room \"left\".polygon") && e.contains("crosses itself"),
            "{e}"
        );
        // A spike back along one edge.
        let e = err(&MINI.replace(
            "[[-1, -1], [0.5, -1], [0.5, 2], [-1, 2]]",
            "[[-1, -1], [0.5, -1], [0.0, -1], [0.5, 2], [-1, 2]]",
        ));
        assert!(e.contains("crosses itself"), "{e}");
        // Two labels for one place.
        let e = err(&MINI.replace("x = 1.0, y = 1.0", "x = 1.0, y = 0.005"));
        assert!(
            e.contains("point \"C\"") && e.contains("of point \"B\"") && e.contains("one place"),
            "{e}"
        );
    }

    #[test]
    fn a_world_names_its_robot_and_holds_only_what_that_robot_uses() {
        let e = err(&MINI.replace("mjcf = ", "robot = \"unicycle\"\nmjcf = "));
        assert!(
            e.contains("robot") && e.contains("unknown robot 'unicycle'"),
            "{e}"
        );
        let sinar = "name = \"s\"\nrobot = \"sinar\"\nmjcf = \"s.xml\"\nstart = { point = \"A\", heading-deg = 90 }\npoint = [{ name = \"A\", x = 0.0, y = 0.0 }, { name = \"B\", x = 1.0, y = 0.0 }]\n";
        let w = World::parse(sinar, Path::new("/w/s.toml")).unwrap();
        assert_eq!((w.robot, w.start_toward), (RobotKind::Sinar, None));
        assert!((w.start_heading.unwrap() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((w.sensor_range - 0.3).abs() < 1e-12);
        for (extra, field) in [
            ("sensor-range = 0.15\n", "sensor-range"),
            ("edges = [[\"A\", \"B\"]]\n", "edges"),
            ("speed = [{ speed = 0.01 }]\n", "speed"),
        ] {
            let e = err(&format!("{extra}{sinar}"));
            assert!(
                e.contains(field) && e.contains("this world is for robot sinar"),
                "{e}"
            );
        }
        let e = err(&sinar.replace(", heading-deg = 90", ""));
        assert!(
            e.contains("start.heading-deg") && e.contains("missing"),
            "{e}"
        );
        let e = err(&format!(
            "{MINI}\n[[obstacle]]\nbody = \"m\"\npath = [[0, 0], [1, 0]]\nspeed = 0.01\n"
        ));
        assert!(e.contains("obstacle") && e.contains("robot epuck"), "{e}");
        let moving = |body: &str, path: &str, speed: f64| {
            format!("{sinar}\n[[obstacle]]\nbody = \"{body}\"\npath = {path}\nspeed = {speed}\n")
        };
        let e = err(&moving("m", "[[0, 0], [1, 0]]", 0.5));
        assert!(
            e.contains("obstacle[0].speed") && e.contains("slowly"),
            "{e}"
        );
        let e = err(&moving("m", "[[0, 0]]", 0.01));
        assert!(
            e.contains("obstacle[0].path") && e.contains("at least 2"),
            "{e}"
        );
        let e = err(&moving("", "[[0, 0], [1, 0]]", 0.01));
        assert!(e.contains("obstacle[0].body"), "{e}");
        let e = err(&format!("{sinar}\n[[target]]\nbody = \"t\"\n"));
        assert!(e.contains("one target"), "{e}");
        let e = err(&format!(
            "{}[[blinker]]\nbody = \"m\"\non-mean-s = 1\noff-mean-s = 1\n",
            moving("m", "[[0, 0], [1, 0]]", 0.01)
        ));
        assert!(
            e.contains("blinker[0].body") && e.contains("named twice"),
            "{e}"
        );
    }

    #[test]
    fn convex_and_concave_polygons_do_not_cross_themselves() {
        let square = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        let l_shape = [
            [0.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [1.0, 1.0],
            [1.0, 2.0],
            [0.0, 2.0],
        ];
        // A vertex on a straight run (collinear neighbours going on) is not a fold.
        let straight = [[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        for p in [&square[..], &l_shape[..], &straight[..]] {
            assert_eq!(self_intersection(p), None, "{p:?}");
        }
        assert!(self_intersection(&[[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]).is_some());
    }

    #[test]
    fn resolve_finds_built_in_worlds_and_rejects_unknown_names() {
        let dir = worlds_dir();
        assert_eq!(resolve("p2", &dir).unwrap(), dir.join("p2.toml"));
        assert_eq!(
            resolve("other/w.toml", &dir).unwrap(),
            Path::new("other/w.toml")
        );
        let e = resolve("p9", &dir).unwrap_err().to_string();
        assert!(
            e.contains("unknown world 'p9'") && e.contains("e1, e2, e2-moving, e3, p1, p2"),
            "{e}"
        );
    }

    #[test]
    fn the_built_in_worlds_are_valid_and_label_their_own_points() {
        for name in ["p1", "p2", "e1", "e2", "e2-moving", "e3"] {
            let w = World::load(worlds_dir().join(format!("{name}.toml"))).unwrap();
            assert!(w.mjcf_path.is_file(), "{}", w.mjcf_path.display());
            for (i, p) in w.points.iter().enumerate() {
                assert_eq!(w.nearest_point(p.x, p.y), i, "{name} {}", p.name);
            }
        }
        let p2 = World::load(worlds_dir().join("p2.toml")).unwrap();
        assert_eq!((p2.points.len(), p2.rooms.len()), (30, 4));
        // Every point of p2 lies in exactly one room.
        for p in &p2.points {
            let n = p2
                .rooms
                .iter()
                .filter(|r| contains(&r.polygon, p.x, p.y))
                .count();
            assert_eq!(n, 1, "point {} is in {n} rooms", p.name);
        }
        let p1 = World::load(worlds_dir().join("p1.toml")).unwrap();
        assert_eq!(p1.events.len(), 4);
        let count = |name: &str| {
            let w = World::load(worlds_dir().join(format!("{name}.toml"))).unwrap();
            assert_eq!(w.robot, RobotKind::Sinar);
            (
                w.points.len(),
                w.events.len(),
                w.obstacles.len(),
                w.blinkers.len(),
                w.targets.len(),
            )
        };
        assert_eq!(count("e1"), (3, 4, 0, 1, 2));
        assert_eq!(count("e2"), (64, 0, 0, 0, 0));
        assert_eq!(count("e2-moving"), (64, 0, 11, 0, 0));
        assert_eq!(count("e3"), (29, 0, 0, 0, 0));
        let e1 = World::load(worlds_dir().join("e1.toml")).unwrap();
        assert_eq!(
            e1.moving_bodies().collect::<Vec<_>>(),
            ["blinker", "target_east", "target_west"]
        );
    }

    #[test]
    fn a_world_with_more_moving_bodies_than_a_bodies_message_holds_is_refused() {
        let text = std::fs::read_to_string(worlds_dir().join("e2-moving.toml")).unwrap();
        let one = text.find("[[obstacle]]").expect("e2-moving has obstacles");
        let end = text[one + 1..]
            .find("[[obstacle]]")
            .map_or(text.len(), |k| one + 1 + k);
        let block = &text[one..end];
        let mut more = text.clone();
        let first = block.lines().nth(1).expect("the body's line");
        for k in 0..(echoloc_schemas::MAX_BODIES + 1 - 11) {
            more.push('\n');
            more.push_str(&block.replace(first, &format!("body = \"extra{k}\"")));
        }
        let e = World::parse(&more, &worlds_dir().join("e2-moving.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("33 moving bodies") && e.contains("more than the 32"),
            "{e}"
        );
    }
}
