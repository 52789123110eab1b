//! What a robot is, to echoloc: its name, its range sensors and its actuators, described once
//! and carried with its data, so that every stage sizes itself from the description and a model
//! refuses a stream from another robot.
//!
//! Where a description travels:
//! - **On the bus**: a source writes it once, as JSON, to a content-addressed file of its run
//!   (`/dev/shm/<iox prefix>echoloc.robot.<fingerprint>.json`, removed with the run's shared
//!   memory) and names it in the sensor topic's `robot` attribute as `<name>@<fingerprint>`.
//!   iceoryx2 allows a service 8 attributes of at most 256 bytes, too little for a robot with 17
//!   sensors; the fingerprint makes the file's content checkable ([`lookup`] refuses a file that
//!   does not hash to it).
//! - **In a recording**: the `robot` metadata record holds the JSON ([`Robot::to_json`]).
//! - **In a model file**: the `robot` metadata entry holds the same JSON.
//!
//! A frame ([`crate::SensorFrame`]) carries the readings in the description's order, range
//! sensors first, then actuators; the description says what each value is and in which unit.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The most range sensors a robot may have ([`crate::SensorFrame::value`]'s range part).
pub const MAX_RANGES: usize = 32;
/// The most actuators a robot may have.
pub const MAX_ACTUATORS: usize = 4;
/// Capacity of [`crate::SensorFrame::value`]: range sensors, then actuators.
pub const MAX_VALUES: usize = MAX_RANGES + MAX_ACTUATORS;

/// A robot as echoloc sees it. Build one with [`Robot::epuck`], [`Robot::sinar`] or from a
/// TOML file ([`Robot::load`]); every constructor validates it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Robot {
    /// Its name: lowercase letters, digits and `-` (e.g. `epuck`, `sinar`).
    pub name: String,
    /// Its range sensors, in wire order.
    pub ranges: Vec<RangeSensor>,
    /// Its actuators, in wire order after the range sensors.
    #[serde(default)]
    pub actuators: Vec<Actuator>,
}

/// One range sensor: where it looks from and what its reading means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeSensor {
    /// Its name (e.g. `ps0`), unique on the robot.
    pub name: String,
    /// Position on the robot, m: x forward, y left of the robot's centre.
    pub x_m: f64,
    /// See `x_m`.
    pub y_m: f64,
    /// Direction it looks in, degrees from the robot's forward axis, counter-clockwise positive.
    pub yaw_deg: f64,
    /// How far it senses, m: beyond this it reads "nothing in range".
    pub range_m: f64,
    /// What its value on the wire is.
    pub reads: Reading,
}

/// What a range sensor's value on the wire means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reading {
    /// Dimensionless, in [0, 1]: 1 = touching, 0 = nothing within `range_m` (the e-puck's IR).
    Proximity,
    /// Distance to the nearest obstacle, m, in [0, `range_m`]: `range_m` = nothing within range.
    Distance,
}

impl Reading {
    /// The unit of the value, for labels.
    pub fn unit(self) -> &'static str {
        match self {
            Reading::Proximity => "1 = touching",
            Reading::Distance => "m",
        }
    }
}

/// One actuator: what the robot did this frame, fed to the reservoir with the ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Actuator {
    /// Its name (e.g. `wheel_left`), unique on the robot.
    pub name: String,
    /// The unit of its value, e.g. `rad/s`.
    pub unit: String,
    /// The least value it takes, in `unit`.
    pub min: f64,
    /// The greatest value it takes, in `unit`.
    pub max: f64,
}

/// Errors of a robot description; each names where it came from.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// The description breaks a rule (see [`Robot::validate`]).
    #[error("{origin}: {field}: {message}")]
    Invalid {
        /// Where the description came from (a file, a recording, a model, a built-in).
        origin: String,
        /// The field, e.g. `ranges[3].range_m`.
        field: String,
        /// What is wrong and what was expected.
        message: String,
    },
    /// Cannot read or write a description file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Not a description: the text does not parse.
    #[error("{origin}: not a robot description: {message}")]
    Parse {
        /// Where the text came from.
        origin: String,
        /// What the parser said.
        message: String,
    },
    /// A stream names a description that is not on this run (or whose content changed).
    #[error("{attribute}: {message}")]
    Missing {
        /// The `robot` attribute the stream carries.
        attribute: String,
        /// What was looked for.
        message: String,
    },
}

/// The e-puck's IR sensors (Webots' calibrated model): name, x and y (m), yaw (degrees).
const EPUCK_IR: [(&str, f64, f64, f64); 8] = [
    ("ps0", 0.030, -0.010, -17.2),
    ("ps1", 0.022, -0.025, -45.9),
    ("ps2", 0.0, -0.031, -90.0),
    ("ps3", -0.030, -0.015, -151.5),
    ("ps4", -0.030, 0.015, 151.2),
    ("ps5", 0.0, 0.031, 90.0),
    ("ps6", 0.022, 0.025, 45.8),
    ("ps7", 0.030, 0.010, 17.1),
];

/// The IR range the paper's e-puck models are trained with (world p2), m: what the e-puck2
/// bridge stretches its readings to unless told another.
pub const EPUCK_DEFAULT_RANGE_M: f64 = 0.15;

/// The e-puck's top wheel speed, rad/s (GCtronic's figure; it merely looks like 2π).
#[allow(clippy::approx_constant)]
pub const EPUCK_MAX_WHEEL_SPEED: f64 = 6.28;

/// Metres per SINAR distance unit (d.u.): echoloc's choice, 1 mm. The paper gives every SINAR
/// length in d.u. only; at 1 mm its 300 d.u. range is 30 cm and its speed of 0.28 d.u. per
/// iteration is 2.8 cm/s at 10 ms iterations, the e-puck's scale.
pub const SINAR_METRES_PER_DU: f64 = 0.001;
/// SINAR's distance sensors.
pub const SINAR_SENSORS: usize = 17;
/// How far a SINAR distance sensor senses, d.u.
pub const SINAR_RANGE_DU: f64 = 300.0;
/// The largest direction adjustment of one SINAR iteration, degrees (left or right).
pub const SINAR_MAX_TURN_DEG: f64 = 15.0;
/// SINAR's body radius, m (the paper draws a small round robot without a size: 4 cm across,
/// small beside its 30 cm range, so that its mazes can be small beside the paper's 50 m of
/// driving; see `services/sim/worlds/make_sinar_worlds.py`).
pub const SINAR_RADIUS_M: f64 = 0.02;

impl Robot {
    /// The e-puck: 8 IR proximity sensors sensing to `range_m` (the simulator stretches the
    /// real ~7 cm, as the paper does), then the two measured wheel speeds in rad/s.
    pub fn epuck(range_m: f64) -> Result<Robot, RobotError> {
        let robot = Robot {
            name: "epuck".into(),
            ranges: EPUCK_IR
                .iter()
                .map(|&(name, x_m, y_m, yaw_deg)| RangeSensor {
                    name: name.into(),
                    x_m,
                    y_m,
                    yaw_deg,
                    range_m,
                    reads: Reading::Proximity,
                })
                .collect(),
            actuators: ["wheel_left", "wheel_right"]
                .iter()
                .map(|name| Actuator {
                    name: (*name).into(),
                    unit: "rad/s".into(),
                    min: -EPUCK_MAX_WHEEL_SPEED,
                    max: EPUCK_MAX_WHEEL_SPEED,
                })
                .collect(),
        };
        robot.validate("the built-in e-puck")?;
        Ok(robot)
    }

    /// The SINAR robot of the paper (section 3, Table 1), in metres: 17 distance sensors spread
    /// uniformly over its front from −90° to +90° (every 11.25°) on its rim, each sensing to
    /// 300 distance units, then its one actuator, the direction adjustment of each iteration
    /// (rad, within ±15°). echoloc takes 1 distance unit as 1 mm ([`SINAR_METRES_PER_DU`]).
    pub fn sinar() -> Robot {
        let du = SINAR_METRES_PER_DU;
        let robot = Robot {
            name: "sinar".into(),
            ranges: (0..SINAR_SENSORS)
                .map(|i| {
                    let yaw_deg = -90.0 + 180.0 * i as f64 / (SINAR_SENSORS - 1) as f64;
                    let yaw = yaw_deg.to_radians();
                    RangeSensor {
                        name: format!("d{i}"),
                        x_m: SINAR_RADIUS_M * yaw.cos(),
                        y_m: SINAR_RADIUS_M * yaw.sin(),
                        yaw_deg,
                        range_m: SINAR_RANGE_DU * du,
                        reads: Reading::Distance,
                    }
                })
                .collect(),
            actuators: vec![Actuator {
                name: "steer".into(),
                unit: "rad".into(),
                min: -SINAR_MAX_TURN_DEG.to_radians(),
                max: SINAR_MAX_TURN_DEG.to_radians(),
            }],
        };
        robot
            .validate("the built-in SINAR robot")
            .expect("the built-in SINAR description is valid");
        robot
    }

    /// Reads a description from a TOML file (the fields of [`Robot`]).
    pub fn load(path: &Path) -> Result<Robot, RobotError> {
        let text = std::fs::read_to_string(path).map_err(|source| RobotError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let origin = path.display().to_string();
        let robot: Robot = toml::from_str(&text).map_err(|e| RobotError::Parse {
            origin: origin.clone(),
            message: e.message().to_string(),
        })?;
        robot.validate(&origin)?;
        Ok(robot)
    }

    /// Reads the JSON of [`Robot::to_json`], from `origin` (named in errors).
    pub fn from_json(text: &str, origin: &str) -> Result<Robot, RobotError> {
        let robot: Robot = serde_json::from_str(text).map_err(|e| RobotError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        robot.validate(origin)?;
        Ok(robot)
    }

    /// The canonical JSON of the description (one line; what recordings and models hold and
    /// what the fingerprint is of).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a robot description serialises")
    }

    /// FNV-1a (64 bits) of [`Robot::to_json`]: equal descriptions have one fingerprint; two
    /// that differ share one by chance only (and [`lookup`] also compares the name).
    pub fn fingerprint(&self) -> u64 {
        crate::shm::fnv1a(self.to_json().as_bytes())
    }

    /// The sensor topic's `robot` attribute: `<name>@<fingerprint, 16 hex digits>`.
    pub fn attribute(&self) -> String {
        format!("{}@{:016x}", self.name, self.fingerprint())
    }

    /// Range sensors, then actuators: the length of a frame's values.
    pub fn num_values(&self) -> usize {
        self.ranges.len() + self.actuators.len()
    }

    /// The name of every value in wire order (range sensors, then actuators).
    pub fn value_names(&self) -> Vec<String> {
        self.ranges
            .iter()
            .map(|s| s.name.clone())
            .chain(self.actuators.iter().map(|a| a.name.clone()))
            .collect()
    }

    /// The unit of value `k` in wire order, for labels.
    pub fn value_unit(&self, k: usize) -> &str {
        match self.ranges.get(k) {
            Some(s) => s.reads.unit(),
            None => self
                .actuators
                .get(k - self.ranges.len())
                .map_or("?", |a| a.unit.as_str()),
        }
    }

    /// One line for messages: `epuck (8 range sensors ps0..ps7, proximity to 0.15 m; 2
    /// actuators wheel_left, wheel_right)`.
    pub fn summary(&self) -> String {
        let first = self.ranges.first().map_or("", |s| s.name.as_str());
        let last = self.ranges.last().map_or("", |s| s.name.as_str());
        let mut ranges: Vec<f64> = self.ranges.iter().map(|s| s.range_m).collect();
        ranges.dedup();
        let range = match ranges.as_slice() {
            [r] => format!("to {r} m"),
            _ => "with several ranges".to_string(),
        };
        let reads = match self.ranges.first().map(|s| s.reads) {
            Some(Reading::Distance) => "distance",
            _ => "proximity",
        };
        format!(
            "{} ({} range sensors {first}..{last}, {reads} {range}; {} actuators {})",
            self.name,
            self.ranges.len(),
            self.actuators.len(),
            self.actuators
                .iter()
                .map(|a| a.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )
    }

    /// Where `self` and `other` first differ, for an error naming both (`None`: equal).
    pub fn difference(&self, other: &Robot) -> Option<String> {
        if self == other {
            return None;
        }
        if self.name != other.name {
            return Some(format!("robot '{}' against '{}'", self.name, other.name));
        }
        if self.ranges.len() != other.ranges.len() || self.actuators.len() != other.actuators.len()
        {
            return Some(format!(
                "{} range sensors and {} actuators against {} and {}",
                self.ranges.len(),
                self.actuators.len(),
                other.ranges.len(),
                other.actuators.len()
            ));
        }
        // The first differing field, named, with both values.
        let field = |what: &str, i: usize, name: &str, fields: &[(&str, String, String)]| {
            fields
                .iter()
                .find(|(_, a, b)| a != b)
                .map(|(f, a, b)| format!("{what} {i} ({name}): {f} {a} against {b}"))
        };
        for (i, (a, b)) in self.ranges.iter().zip(&other.ranges).enumerate() {
            let d = field(
                "range sensor",
                i,
                &a.name,
                &[
                    ("name", a.name.clone(), b.name.clone()),
                    ("range_m", a.range_m.to_string(), b.range_m.to_string()),
                    ("reads", format!("{:?}", a.reads), format!("{:?}", b.reads)),
                    ("x_m", a.x_m.to_string(), b.x_m.to_string()),
                    ("y_m", a.y_m.to_string(), b.y_m.to_string()),
                    ("yaw_deg", a.yaw_deg.to_string(), b.yaw_deg.to_string()),
                ],
            );
            if d.is_some() {
                return d;
            }
        }
        for (i, (a, b)) in self.actuators.iter().zip(&other.actuators).enumerate() {
            let d = field(
                "actuator",
                i,
                &a.name,
                &[
                    ("name", a.name.clone(), b.name.clone()),
                    ("unit", a.unit.clone(), b.unit.clone()),
                    ("min", a.min.to_string(), b.min.to_string()),
                    ("max", a.max.to_string(), b.max.to_string()),
                ],
            );
            if d.is_some() {
                return d;
            }
        }
        Some("the descriptions differ".into())
    }

    /// Checks the rules: a name of lowercase letters, digits and `-`; 1..=[`MAX_RANGES`] range
    /// sensors and at most [`MAX_ACTUATORS`] actuators, all names unique and non-empty; finite
    /// poses, a positive finite range, `min < max`. Errors name `origin` and the field.
    pub fn validate(&self, origin: &str) -> Result<(), RobotError> {
        let bad = |field: String, message: String| RobotError::Invalid {
            origin: origin.to_string(),
            field,
            message,
        };
        // Short: `<name>@<fingerprint>` must fit an iceoryx2 attribute (256 bytes).
        let name_ok = !self.name.is_empty()
            && self.name.len() <= 64
            && self
                .name
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
        if !name_ok {
            return Err(bad(
                "name".into(),
                format!(
                    "'{}': expected 1 to 64 lowercase letters, digits and '-'",
                    self.name
                ),
            ));
        }
        if self.ranges.is_empty() || self.ranges.len() > MAX_RANGES {
            return Err(bad(
                "ranges".into(),
                format!(
                    "{} range sensors: a frame carries 1 to {MAX_RANGES}",
                    self.ranges.len()
                ),
            ));
        }
        if self.actuators.len() > MAX_ACTUATORS {
            return Err(bad(
                "actuators".into(),
                format!(
                    "{} actuators: a frame carries at most {MAX_ACTUATORS}",
                    self.actuators.len()
                ),
            ));
        }
        let mut seen = std::collections::HashSet::new();
        for (i, s) in self.ranges.iter().enumerate() {
            let f = |k: &str| format!("ranges[{i}].{k}");
            if s.name.is_empty() || !seen.insert(s.name.as_str()) {
                return Err(bad(
                    f("name"),
                    format!("'{}': expected a name no other value has", s.name),
                ));
            }
            for (k, v) in [("x_m", s.x_m), ("y_m", s.y_m), ("yaw_deg", s.yaw_deg)] {
                if !v.is_finite() {
                    return Err(bad(f(k), format!("{v}: expected a finite number")));
                }
            }
            if !(s.range_m.is_finite() && s.range_m > 0.0) {
                return Err(bad(
                    f("range_m"),
                    format!("{}: expected a positive distance in metres", s.range_m),
                ));
            }
        }
        for (i, a) in self.actuators.iter().enumerate() {
            let f = |k: &str| format!("actuators[{i}].{k}");
            if a.name.is_empty() || !seen.insert(a.name.as_str()) {
                return Err(bad(
                    f("name"),
                    format!("'{}': expected a name no other value has", a.name),
                ));
            }
            if !(a.min.is_finite() && a.max.is_finite() && a.min < a.max) {
                return Err(bad(
                    f("min"),
                    format!(
                        "[{}, {}]: expected finite bounds with min < max",
                        a.min, a.max
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Whether `frame` has this robot's layout (its counts).
    pub fn check_frame(&self, frame: &crate::SensorFrame) -> Result<(), String> {
        if frame.num_ranges as usize != self.ranges.len()
            || frame.num_actuators as usize != self.actuators.len()
        {
            return Err(format!(
                "frame seq {} has {} range values and {} actuator values; robot {} has {} and {}",
                frame.seq,
                frame.num_ranges,
                frame.num_actuators,
                self.name,
                self.ranges.len(),
                self.actuators.len()
            ));
        }
        Ok(())
    }
}

/// Where the description with fingerprint `fingerprint` is kept on the run with iceoryx2 prefix
/// `iox_prefix`.
pub fn path(iox_prefix: &str, fingerprint: u64) -> PathBuf {
    crate::shm::path(iox_prefix, &format!("robot.{fingerprint:016x}.json"))
}

/// Makes `robot` findable on the run of `config` and returns the `robot` attribute that names
/// it. The file is content-addressed, so a second source of the same robot writes the same
/// bytes; it is written to a temporary name and renamed, so a reader never sees half of it.
pub fn publish(config: &iceoryx2::config::Config, robot: &Robot) -> Result<String, RobotError> {
    let prefix = crate::progress::iox_prefix(config);
    let target = path(&prefix, robot.fingerprint());
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| RobotError::Io { path, source }
    };
    // A name of its own (two sources of one run may publish at once), created new (never
    // through a link someone left), 0600 as every file of a run (see `crate::shm`).
    let tmp = target.with_extension(format!(
        "json.{}-{:016x}.tmp",
        std::process::id(),
        crate::shm::random_u64()
    ));
    let write = || {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&tmp)?;
        f.write_all(robot.to_json().as_bytes())
    };
    let done = write()
        .map_err(io(&tmp))
        .and_then(|_| std::fs::rename(&tmp, &target).map_err(io(&target)));
    if done.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    done.map(|_| robot.attribute())
}

/// The description a sensor topic's `robot` attribute names, on the run of `config`.
pub fn lookup(config: &iceoryx2::config::Config, attribute: &str) -> Result<Robot, RobotError> {
    let missing = |message: String| RobotError::Missing {
        attribute: attribute.to_string(),
        message,
    };
    let (name, hex) = attribute
        .split_once('@')
        .ok_or_else(|| missing("expected <name>@<fingerprint>".into()))?;
    let fingerprint = u64::from_str_radix(hex, 16)
        .ok()
        .filter(|_| hex.len() == 16)
        .ok_or_else(|| missing(format!("'{hex}' is not a 16-digit hex fingerprint")))?;
    let file = path(&crate::progress::iox_prefix(config), fingerprint);
    let text = std::fs::read_to_string(&file).map_err(|e| {
        missing(format!(
            "the description {} cannot be read ({e}): its source did not publish it on this run",
            file.display()
        ))
    })?;
    let robot = Robot::from_json(&text, &file.display().to_string())?;
    if robot.fingerprint() != fingerprint || robot.name != name {
        return Err(missing(format!(
            "{} holds robot {}, not the one named",
            file.display(),
            robot.attribute()
        )));
    }
    Ok(robot)
}

/// The robot a sensor topic's frames are from: its `robot` attribute, looked up on the run of
/// `config`.
pub fn of_channel(
    config: &iceoryx2::config::Config,
    channel: &crate::bus::Channel<crate::SensorFrame>,
) -> Result<Robot, RobotError> {
    let attribute = channel
        .attribute("robot")
        .ok_or_else(|| RobotError::Missing {
            attribute: channel.name().to_string(),
            message: "the topic names no robot (no 'robot' attribute): its source is older than \
                  echoloc's robot descriptions, or not an echoloc source"
                .into(),
        })?;
    lookup(config, &attribute)
}

/// Checks a fleet robot's id (a fleet's `{robot}`, the Zenoh key chunk of `echoloc/<id>/…`, a
/// command-line value): 1 to 64 lowercase letters, digits and `-`, not starting with `-` (so it
/// holds none of Zenoh's `*`, `$`, `?`, `#`, `/` or a leading `@`, and is never a flag). The
/// error says what was expected.
pub fn check_robot_id(id: &str) -> Result<(), String> {
    let ok = !id.is_empty()
        && id.len() <= 64
        && !id.starts_with('-')
        && id
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "'{id}': expected 1 to 64 lowercase letters, digits and '-', not starting with '-'"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_epuck_has_8_ranges_and_2_wheels_in_wire_order() {
        let r = Robot::epuck(0.15).unwrap();
        assert_eq!(r.num_values(), 10);
        assert_eq!(
            r.value_names(),
            [
                "ps0",
                "ps1",
                "ps2",
                "ps3",
                "ps4",
                "ps5",
                "ps6",
                "ps7",
                "wheel_left",
                "wheel_right"
            ]
        );
        assert_eq!(r.value_unit(0), "1 = touching");
        assert_eq!(r.value_unit(9), "rad/s");
    }

    #[test]
    fn sinar_has_17_distances_over_its_front_and_one_steering_value() {
        let r = Robot::sinar();
        assert_eq!(r.num_values(), 18);
        assert_eq!(r.ranges.first().unwrap().yaw_deg, -90.0);
        assert_eq!(r.ranges[8].yaw_deg, 0.0);
        assert_eq!(r.ranges.last().unwrap().yaw_deg, 90.0);
        assert!(r
            .ranges
            .iter()
            .all(|s| s.range_m == 0.3 && s.reads == Reading::Distance));
        // On the rim, looking outward.
        for s in &r.ranges {
            assert!((s.x_m.hypot(s.y_m) - SINAR_RADIUS_M).abs() < 1e-12);
        }
        assert_eq!(r.value_names()[17], "steer");
        assert!((r.actuators[0].max - 15f64.to_radians()).abs() < 1e-15);
        assert!(r
            .summary()
            .starts_with("sinar (17 range sensors d0..d16, distance to 0.3 m"));
        let e = Robot::epuck(0.15).unwrap();
        assert!(r
            .difference(&e)
            .unwrap()
            .contains("'sinar' against 'epuck'"));
    }

    #[test]
    fn json_round_trips_and_the_fingerprint_tells_ranges_apart() {
        let a = Robot::epuck(0.15).unwrap();
        let back = Robot::from_json(&a.to_json(), "test").unwrap();
        assert_eq!(back, a);
        assert_eq!(back.fingerprint(), a.fingerprint());
        // Every bit of every float comes back (the SINAR mounts are 0.02·cos(yaw)).
        let s = Robot::sinar();
        let back = Robot::from_json(&s.to_json(), "test").unwrap();
        assert_eq!(back, s);
        assert_eq!(back.fingerprint(), s.fingerprint());
        let b = Robot::epuck(0.05).unwrap();
        assert_ne!(a.fingerprint(), b.fingerprint());
        let d = a.difference(&b).unwrap();
        assert_eq!(d, "range sensor 0 (ps0): range_m 0.15 against 0.05");
        let mut c = a.clone();
        c.actuators[1].unit = "deg/s".into();
        assert_eq!(
            a.difference(&c).unwrap(),
            "actuator 1 (wheel_right): unit rad/s against deg/s"
        );
        assert!(a.attribute().starts_with("epuck@") && a.attribute().len() == 6 + 16);
    }

    #[test]
    fn bad_descriptions_are_refused_naming_the_field() {
        let good = Robot::epuck(0.15).unwrap();
        type Change = Box<dyn Fn(&mut Robot)>;
        let cases: Vec<(Change, &str)> = vec![
            (Box::new(|r| r.name = "E-puck".into()), "name"),
            (Box::new(|r| r.name = "a".repeat(65)), "name"),
            (Box::new(|r| r.ranges.clear()), "ranges"),
            (
                Box::new(|r| {
                    let s = r.ranges[0].clone();
                    r.ranges.resize(MAX_RANGES + 1, s)
                }),
                "ranges",
            ),
            (
                Box::new(|r| r.ranges[3].name = "ps2".into()),
                "ranges[3].name",
            ),
            (
                Box::new(|r| r.actuators[1].name = "ps0".into()),
                "actuators[1].name",
            ),
            (Box::new(|r| r.ranges[2].range_m = 0.0), "ranges[2].range_m"),
            (
                Box::new(|r| r.ranges[1].yaw_deg = f64::NAN),
                "ranges[1].yaw_deg",
            ),
            (Box::new(|r| r.actuators[0].max = -7.0), "actuators[0].min"),
            (
                Box::new(|r| {
                    let a = r.actuators[0].clone();
                    r.actuators.resize(MAX_ACTUATORS + 1, a)
                }),
                "actuators",
            ),
        ];
        for (change, field) in cases {
            let mut r = good.clone();
            change(&mut r);
            let e = r.validate("my.toml").unwrap_err().to_string();
            assert!(e.starts_with(&format!("my.toml: {field}:")), "{e}");
        }
    }

    #[test]
    fn a_toml_file_loads_and_a_misspelt_key_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bot.toml");
        std::fs::write(
            &p,
            "name = \"bot\"\n[[ranges]]\nname = \"front\"\nx_m = 0.05\ny_m = 0.0\nyaw_deg = 0.0\n\
             range_m = 2.0\nreads = \"distance\"\n[[actuators]]\nname = \"speed\"\nunit = \"m/s\"\n\
             min = -1.0\nmax = 1.0\n",
        )
        .unwrap();
        let r = Robot::load(&p).unwrap();
        assert_eq!(r.value_names(), ["front", "speed"]);
        std::fs::write(&p, "name = \"bot\"\n[[ranges]]\nnmae = \"front\"\n").unwrap();
        let e = Robot::load(&p).unwrap_err().to_string();
        assert!(e.contains("bot.toml") && e.contains("nmae"), "{e}");
    }

    #[test]
    fn publish_then_lookup_gives_the_description_and_a_changed_file_is_refused() {
        let prefix = format!("echoloc_robot_test_{}_", std::process::id());
        let config = crate::bus::config(Some(&prefix)).unwrap();
        let r = Robot::epuck(0.15).unwrap();
        let attr = publish(&config, &r).unwrap();
        assert_eq!(lookup(&config, &attr).unwrap(), r);
        let file = path(&prefix, r.fingerprint());
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&file).unwrap().permissions().mode();
        assert_eq!(
            mode & 0o077,
            0,
            "{mode:o}: a run's files are its user's only"
        );
        std::fs::write(&file, Robot::epuck(0.05).unwrap().to_json()).unwrap();
        let e = lookup(&config, &attr).unwrap_err().to_string();
        assert!(e.contains("not the one named"), "{e}");
        std::fs::remove_file(&file).unwrap();
        let e = lookup(&config, &attr).unwrap_err().to_string();
        assert!(e.contains("did not publish it"), "{e}");
        for bad in ["epuck", "epuck@xyz", "epuck@12"] {
            assert!(lookup(&config, bad).is_err(), "{bad}");
        }
    }
}
