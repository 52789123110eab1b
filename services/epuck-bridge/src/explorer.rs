//! A reactive obstacle-avoiding explorer, so that the robot moves by itself while the pipeline
//! localises it: cruise straight, slow down as the front sees something, and turn away from the
//! side that sees more (a Braitenberg vehicle on the calibrated proximities).

use crate::protocol::steps_per_s;

/// Front-right sensors ps0, ps1, ps2 and their weights: an obstacle there turns the robot left.
const RIGHT: [(usize, f64); 3] = [(0, 1.0), (1, 0.8), (2, 0.4)];
/// Front-left sensors ps7, ps6, ps5 and their weights: an obstacle there turns it right.
const LEFT: [(usize, f64); 3] = [(7, 1.0), (6, 0.8), (5, 0.4)];

/// How the explorer drives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Explorer {
    /// Wheel speed with nothing in sight, rad/s (the paper drives at 3 cm/s: 1.46 rad/s).
    pub cruise: f64,
    /// Turn per unit of proximity difference, as a multiple of `cruise`.
    pub turn_gain: f64,
    /// Slow-down per unit of front proximity, as a fraction of `cruise`.
    pub brake_gain: f64,
}

impl Default for Explorer {
    fn default() -> Explorer {
        Explorer {
            cruise: 0.03 / 0.0205,
            turn_gain: 6.0,
            brake_gain: 4.0,
        }
    }
}

impl Explorer {
    /// Wheel speeds [left, right] in steps/s for the proximities ps0..ps7 (in [0, 1]).
    pub fn command(&self, proximity: &[f32; 8]) -> (i16, i16) {
        let side =
            |s: &[(usize, f64)]| s.iter().map(|(i, w)| w * proximity[*i] as f64).sum::<f64>();
        let (right, left) = (side(&RIGHT), side(&LEFT));
        let front = proximity[0].max(proximity[7]) as f64;
        let speed = self.cruise * (1.0 - self.brake_gain * front).clamp(0.0, 1.0);
        let turn = self.cruise * self.turn_gain * (right - left);
        (steps_per_s(speed - turn), steps_per_s(speed + turn))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_in_sight_drives_straight_at_cruise_speed() {
        let e = Explorer::default();
        let (l, r) = e.command(&[0.0; 8]);
        assert_eq!(l, r);
        assert_eq!(l, steps_per_s(e.cruise));
        assert!(l > 0);
    }

    #[test]
    fn an_obstacle_turns_the_robot_away_and_slows_it() {
        let e = Explorer::default();
        let mut p = [0.0f32; 8];
        p[1] = 0.1; // front right
        let (l, r) = e.command(&p);
        assert!(r > l, "turns left: {l} {r}");
        let mut q = [0.0f32; 8];
        q[6] = 0.1; // front left, mirrored
        assert_eq!(e.command(&q), (r, l));
        let (fl, fr) = e.command(&[0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3]);
        assert_eq!(fl, fr); // head-on and symmetric: no turn
        assert!(fl < steps_per_s(e.cruise)); // but slower
    }
}
