//! From a real robot's raw IR values to the simulator's proximity.
//!
//! Real IR sensors differ from robot to robot, so each robot gets a small calibration file: its
//! raw values at known distances, per sensor. A raw value becomes a distance through that table
//! (piecewise linear), and the distance becomes a proximity through the very curve the
//! simulator uses (`echoloc-ir`, stretched to the same range): an obstacle at 3 cm reads the same
//! proximity on the robot as in simulation, so models trained in simulation apply. Without a
//! file, every sensor is taken to follow Webots' calibrated e-puck curve.
//!
//! ```toml
//! # raw readings (0..4095) of each sensor at the distances below, nearest first
//! distances-m = [0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06]
//! ps0 = [2100, 1420, 380, 230, 160, 118, 100]
//! # … ps1 to ps7; a sensor left out uses `default` (required then)
//! default = [2133, 1466, 384, 235, 158, 120, 104]
//! ```

use echoloc_ir::{IrModel, Noise, CALIBRATION, RAW_MAX};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A bad calibration file: the error names the file and the field.
#[derive(Debug, thiserror::Error)]
#[error("{}: {field}: {message}", path.display())]
pub struct CalibrationError {
    /// The file.
    pub path: PathBuf,
    /// The field (`distances-m`, `ps3`, …).
    pub field: String,
    /// What is wrong and what is expected.
    pub message: String,
}

/// One sensor's table: raw values falling as the distance (m) grows.
#[derive(Debug, Clone, PartialEq)]
struct Table {
    distances: Vec<f64>,
    raw: Vec<f64>,
}

impl Table {
    /// The distance of `raw`; None beyond the farthest calibrated distance (nothing seen).
    fn distance(&self, raw: f64) -> Option<f64> {
        let last = self.raw.len() - 1;
        if raw < self.raw[last] {
            return None;
        }
        if raw >= self.raw[0] {
            return Some(self.distances[0]);
        }
        for i in 0..last {
            let (r0, r1) = (self.raw[i], self.raw[i + 1]);
            if raw <= r0 && raw >= r1 {
                let t = (r0 - raw) / (r0 - r1);
                return Some(self.distances[i] + t * (self.distances[i + 1] - self.distances[i]));
            }
        }
        Some(self.distances[last])
    }
}

/// Raw-to-proximity mapping of one robot.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    tables: [Table; 8],
    sim: IrModel,
    /// Where it came from (a file, or "webots").
    pub source: String,
}

// Unknown keys land in `sensors` (serde cannot deny them next to a flattened map) and are
// refused by name in `load`.
#[derive(Debug, Deserialize)]
#[serde(rename_all = "kebab-case")]
struct RawFile {
    distances_m: Vec<f64>,
    default: Option<Vec<f64>>,
    #[serde(flatten)]
    sensors: BTreeMap<String, Vec<f64>>,
}

impl Calibration {
    /// Every sensor on Webots' calibrated curve (the simulator's own, unstretched), mapped onto
    /// the simulator's curve stretched to `range` m.
    pub fn webots(range: f64) -> Calibration {
        let table = Table {
            distances: CALIBRATION.iter().map(|c| c.0).collect(),
            raw: CALIBRATION.iter().map(|c| c.1).collect(),
        };
        Calibration {
            tables: std::array::from_fn(|_| table.clone()),
            sim: IrModel::new(range, Noise::Relative(0.0)),
            source: "webots".into(),
        }
    }

    /// Reads a calibration file; `range` is the simulator's IR range the models were trained on.
    pub fn load(path: &Path, range: f64) -> Result<Calibration, CalibrationError> {
        let err = |field: &str, message: String| CalibrationError {
            path: path.to_path_buf(),
            field: field.into(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err("file", e.to_string()))?;
        let raw: RawFile = toml::from_str(&text).map_err(|e| err("toml", e.to_string()))?;
        let d = &raw.distances_m;
        if d.len() < 2 {
            return Err(err(
                "distances-m",
                format!("{} distances: expected at least 2", d.len()),
            ));
        }
        if d.iter().any(|x| !(x.is_finite() && *x >= 0.0 && *x <= 1.0))
            || d.windows(2).any(|w| w[1] <= w[0])
        {
            return Err(err(
                "distances-m",
                format!("{d:?}: expected increasing distances in metres, 0..=1"),
            ));
        }
        let names: Vec<String> = (0..8).map(|i| format!("ps{i}")).collect();
        if let Some(unknown) = raw.sensors.keys().find(|k| !names.contains(k)) {
            return Err(err(
                unknown,
                "unknown key: expected distances-m, default or ps0..ps7".into(),
            ));
        }
        let check = |field: &str, v: &Vec<f64>| -> Result<Table, CalibrationError> {
            if v.len() != d.len() {
                return Err(err(
                    field,
                    format!("{} values for {} distances", v.len(), d.len()),
                ));
            }
            if v.iter()
                .any(|x| !(x.is_finite() && *x >= 0.0 && *x <= RAW_MAX))
                || v.windows(2).any(|w| w[1] >= w[0])
            {
                return Err(err(
                    field,
                    format!("{v:?}: expected raw values in 0..=4095 falling as the distance grows"),
                ));
            }
            Ok(Table {
                distances: d.clone(),
                raw: v.clone(),
            })
        };
        let default = raw
            .default
            .as_ref()
            .map(|v| check("default", v))
            .transpose()?;
        let mut tables = Vec::with_capacity(8);
        for name in &names {
            tables.push(match raw.sensors.get(name) {
                Some(v) => check(name, v)?,
                None => default.clone().ok_or_else(|| {
                    err(
                        name,
                        "missing, and no `default` table to use instead".into(),
                    )
                })?,
            });
        }
        Ok(Calibration {
            tables: tables.try_into().expect("8 tables"),
            sim: IrModel::new(range, Noise::Relative(0.0)),
            source: path.display().to_string(),
        })
    }

    /// The simulator's proximity in [0, 1] for sensor `i`'s raw value.
    pub fn proximity(&self, i: usize, raw: u16) -> f32 {
        match self.tables[i].distance(raw as f64) {
            None => 0.0,
            Some(d) => (self.sim.raw(Some(d)) / RAW_MAX) as f32,
        }
    }

    /// The IR range, m, of the simulator curve it maps onto.
    pub fn range(&self) -> f64 {
        self.sim.range()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn on_webots_curve_a_distance_reads_what_the_simulator_reads() {
        let c = Calibration::webots(0.15);
        let sim = IrModel::new(0.15, Noise::Relative(0.0));
        // The robot's raw at 3 cm is 235 (Webots' curve, unstretched); the simulator's
        // stretched curve at 3 cm gives the proximity the model was trained on.
        let expected = (sim.raw(Some(0.03)) / RAW_MAX) as f32;
        assert!((c.proximity(0, 235) - expected).abs() < 1e-6);
        // Touching, and nothing seen.
        assert_eq!(c.proximity(3, 4095), 1.0);
        assert_eq!(c.proximity(3, 10), 0.0);
        // Unstretched (range 7 cm) the mapping is the identity on the table.
        let id = Calibration::webots(0.07);
        assert!((id.proximity(5, 601) - 601.0 / 4095.0).abs() < 1e-6);
    }

    #[test]
    fn a_calibration_file_gives_each_sensor_its_table() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("robot.toml");
        std::fs::write(
            &p,
            "distances-m = [0.01, 0.02, 0.04]\ndefault = [1500, 400, 160]\nps2 = [3000, 800, 320]\n",
        )
        .unwrap();
        let c = Calibration::load(&p, 0.07).unwrap();
        let sim = IrModel::new(0.07, Noise::Relative(0.0));
        let at = |d: f64| (sim.raw(Some(d)) / RAW_MAX) as f32;
        assert!((c.proximity(0, 400) - at(0.02)).abs() < 1e-6);
        assert!((c.proximity(2, 800) - at(0.02)).abs() < 1e-6);
        assert!((c.proximity(2, 560) - at(0.03)).abs() < 1e-6); // halfway between 800 and 320
        assert_eq!(c.proximity(2, 300), 0.0); // beyond 4 cm
        assert!((c.proximity(1, 4000) - at(0.01)).abs() < 1e-6); // nearer than the table
    }

    #[test]
    fn a_bad_calibration_file_names_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.toml");
        for (text, field) in [
            (
                "distances-m = [0.02, 0.01]\ndefault = [400, 1500]\n",
                "distances-m",
            ),
            (
                "distances-m = [0.01, 0.02]\ndefault = [400, 1500]\n",
                "default",
            ),
            ("distances-m = [0.01, 0.02]\nps0 = [1500, 400]\n", "ps1"),
            (
                "distances-m = [0.01, 0.02]\ndefault = [1500, 400]\nps9 = [1500, 400]\n",
                "ps9",
            ),
            (
                "distances-m = [0.01, 0.02]\ndefault = [1500, 400, 100]\n",
                "default",
            ),
            (
                "distances-m = [0.01, 0.02]\ndefault = [5000, 400]\n",
                "default",
            ),
        ] {
            std::fs::write(&p, text).unwrap();
            let e = Calibration::load(&p, 0.15).unwrap_err().to_string();
            assert!(e.contains("bad.toml") && e.contains(field), "{text}: {e}");
        }
    }
}
