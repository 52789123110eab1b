//! The e-puck's IR proximity sensor: the calibrated response curve of Webots' e-puck model
//! (distance → raw 0..4095), stretched to a configurable range, with relative Gaussian noise.
//!
//! Proximity on the wire is `raw / 4095`: 0 = nothing in range, 1 = touching. The hardware
//! bridge maps a real robot's raw values onto the same curve, so both feed the same model.

use rand::Rng;
use rand_distr::StandardNormal;

/// Raw value of a sensor touching an obstacle.
pub const RAW_MAX: f64 = 4095.0;

/// The calibrated response: (distance m, raw value, relative noise std) of Webots' e-puck.
pub const CALIBRATION: [(f64, f64, f64); 10] = [
    (0.000, 4095.0, 0.002),
    (0.005, 2133.0, 0.003),
    (0.010, 1466.0, 0.007),
    (0.015, 601.0, 0.041),
    (0.020, 384.0, 0.015),
    (0.030, 235.0, 0.024),
    (0.040, 158.0, 0.029),
    (0.050, 120.0, 0.042),
    (0.060, 104.0, 0.031),
    (0.070, 67.0, 0.049),
];

/// The last calibrated distance, m: the curve's own range.
pub const CALIBRATED_RANGE: f64 = 0.07;

/// How the relative noise of a reading is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Noise {
    /// The calibrated per-distance noise of the curve.
    Calibrated,
    /// One relative standard deviation for every distance (the paper: 0.3).
    Relative(f64),
}

/// An IR sensor model with its range stretched to `range` m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IrModel {
    range: f64,
    noise: Noise,
}

impl IrModel {
    /// A sensor that sees up to `range` m (the paper: 0.05 for events, 0.15 for localisation).
    pub fn new(range: f64, noise: Noise) -> IrModel {
        IrModel { range, noise }
    }

    /// The range, m.
    pub fn range(&self) -> f64 {
        self.range
    }

    /// Noise-free raw value (0..=4095) for an obstacle at `distance` m; `None` (nothing hit,
    /// MuJoCo's −1) or farther than the range reads 0.
    pub fn raw(&self, distance: Option<f64>) -> f64 {
        self.lookup(distance).0
    }

    /// (raw, relative noise std) at `distance`, interpolating the stretched curve linearly.
    fn lookup(&self, distance: Option<f64>) -> (f64, f64) {
        let d = match distance {
            Some(d) if d >= 0.0 && d <= self.range => d,
            _ => return (0.0, 0.0),
        };
        // Stretch: the curve's 7 cm become the configured range.
        let d = d * CALIBRATED_RANGE / self.range;
        for w in CALIBRATION.windows(2) {
            let ((d0, r0, n0), (d1, r1, n1)) = (w[0], w[1]);
            if d <= d1 {
                let t = (d - d0) / (d1 - d0);
                return (r0 + t * (r1 - r0), n0 + t * (n1 - n0));
            }
        }
        let (_, r, n) = CALIBRATION[CALIBRATION.len() - 1];
        (r, n)
    }

    /// A noisy proximity reading in [0, 1] for an obstacle at `distance` m.
    pub fn proximity(&self, distance: Option<f64>, rng: &mut impl Rng) -> f32 {
        let (raw, calibrated) = self.lookup(distance);
        if raw == 0.0 {
            return 0.0; // nothing in range: no reflection to be noisy
        }
        let sigma = match self.noise {
            Noise::Calibrated => calibrated,
            Noise::Relative(s) => s,
        };
        let z: f64 = rng.sample(StandardNormal);
        let noisy = (raw * (1.0 + sigma * z)).clamp(0.0, RAW_MAX);
        (noisy / RAW_MAX) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn unstretched_curve_reproduces_the_calibration_points() {
        let ir = IrModel::new(CALIBRATED_RANGE, Noise::Calibrated);
        for (d, raw, _) in CALIBRATION {
            assert!((ir.raw(Some(d)) - raw).abs() < 1e-9, "{d}");
        }
        assert!((ir.raw(Some(0.0025)) - (4095.0 + 2133.0) / 2.0).abs() < 1e-9);
    }

    #[test]
    fn stretching_moves_the_curve_out_to_the_range() {
        let ir = IrModel::new(0.15, Noise::Relative(0.3));
        // 0.15 m is the stretched 0.07 m: the last calibrated value, then nothing.
        assert!((ir.raw(Some(0.15)) - 67.0).abs() < 1e-9);
        assert_eq!(ir.raw(Some(0.1501)), 0.0);
        // 0.0643 m stretched is 0.03 m.
        assert!((ir.raw(Some(0.03 * 0.15 / 0.07)) - 235.0).abs() < 1e-9);
    }

    #[test]
    fn nothing_in_range_reads_exactly_zero() {
        let ir = IrModel::new(0.05, Noise::Relative(0.3));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for d in [None, Some(-1.0), Some(0.051), Some(3.0)] {
            assert_eq!(ir.proximity(d, &mut rng), 0.0);
        }
    }

    #[test]
    fn noise_has_the_configured_relative_spread() {
        let ir = IrModel::new(0.05, Noise::Relative(0.3));
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let d = Some(0.02);
        let clean = ir.raw(d) / RAW_MAX;
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| ir.proximity(d, &mut rng) as f64).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        assert!((mean / clean - 1.0).abs() < 0.01, "mean {mean} vs {clean}");
        assert!(
            (sd / clean - 0.3).abs() < 0.01,
            "relative sd {}",
            sd / clean
        );
        assert!(xs.iter().all(|x| (0.0..=1.0).contains(x)));
    }
}
