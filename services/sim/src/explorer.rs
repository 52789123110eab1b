//! The SINAR model's explorer: a hand-designed reactive controller in place of the paper's
//! trained hierarchical networks (Antonelo et al. 2006), with the same three behaviours: it
//! avoids obstacles, is drawn to targets, and wanders. It reads the 17 distance sensors without
//! their noise (what the robot does is not what is being estimated; the reservoir gets the noisy
//! readings) and the 17 colour sensors.
//!
//! - **Avoid.** Each sensor that sees an obstacle within its range pushes the heading away
//!   from its side, by the square of how near it is: between two walls the pushes balance and
//!   the robot keeps to the middle of a corridor.
//! - **Escape.** When the middle sensors (within ±23° of ahead) see an obstacle nearer than
//!   15 % of the range (4.5 cm), or its last move was blocked (by something beside its nose
//!   that no middle sensor sees), it turns hard toward the more open side and keeps turning
//!   that way until it moves again and the way ahead is clear beyond 30 % (9 cm): it turns
//!   round in dead ends and takes corners.
//! - **Seek.** When colour sensors see a target, it steers toward them.
//! - **Follow a wall.** It keeps 4 cm from the wall on one side (about the middle of an
//!   11.5 cm corridor for a robot 4 cm across), rounds that wall's corners and ends (for at most half a
//!   turn: then it drives straight on to the next wall). The side is always the left: in a
//!   maze without loops (the SINAR worlds e2 and e3) a wall follower drives down
//!   every corridor in both directions and comes back to where it started, so it goes round the
//!   whole maze again and again, each time a little differently (the wander, the sensor-free
//!   but not noise-free way it takes corners, the obstacles that move into its way).
//! - **Wander.** Besides it adds a slowly varying random turn (an Ornstein–Uhlenbeck
//!   process, correlated over about 42 cm of driving): its line through a corridor and round a
//!   corner is never quite the same twice; in an open room it picks its way at random.
//!
//! Why it keeps its side (measured on the development seeds 101 and 102 of the e2 maze, the
//! paper's SINAR locations settings, 3 reservoirs; the measurements are in
//! `services/sim/worlds/make_sinar_worlds.py`): changing sides at random
//! makes the robot retrace and reorders its round, so that a third of the run (the paper's test
//! fold) no longer holds every corridor in the direction and order the other two thirds hold,
//! and test accuracy falls from 94 % to 66–75 % (switching on average every 5.6 m: 66–75 %;
//! every 17 m: 66 %). The paper's own robot went round E2 the same way (after a kidnapping its
//! predictions run on "as if the robot kept the original path (42, 43 and so on)").
//!
//! Its only randomness is the generator it is given: same seed, same run.

use echoloc_schemas::progress::{StateReader, StateWriter};
use rand::Rng;
use rand_distr::StandardNormal;

/// What a colour sensor sees along its ray.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Seen {
    /// Nothing within range.
    Nothing,
    /// An obstacle (a wall, a moving or blinking obstacle: blue in the paper).
    Obstacle,
    /// A target (yellow).
    Target,
}

// The distances are fractions of the 30 cm range, tuned for corridors of 11.5 cm (cells of
// 12.5 cm) and a robot 4 cm across; the gains give the same geometric path at 0.28 mm per
// iteration whatever the fraction.

/// Turn per unit of squared nearness on one side, rad per iteration.
const AVOID_GAIN: f64 = 0.04;
/// Obstacles farther than this fraction of the range are not avoided (the robot drives
/// straight at them until they are near: in an open room it crosses to the far side instead
/// of circling in the middle).
const AVOID_REACH: f64 = 0.25;
/// Turn toward a target per radian of its bearing, rad per iteration.
const SEEK_GAIN: f64 = 0.04;
/// Turn while escaping, rad per iteration (180° in 63 iterations).
const ESCAPE_TURN: f64 = 0.05;
/// The way ahead is blocked below this fraction of the range …
const FRONT_BLOCKED: f64 = 0.15;
/// … and clear again above this one.
const FRONT_CLEAR: f64 = 0.3;
/// The sensors that look ahead: within this angle of the heading, rad.
const FRONT_HALF_ANGLE: f64 = 0.4;
/// Per iteration, the wander turn decays toward 0 by this fraction (a correlation of 1500
/// iterations, 42 cm of driving) …
const WANDER_PULL: f64 = 1.0 / 1500.0;
/// … and takes a random step of this standard deviation, rad per iteration (a stationary
/// spread of 5.2e-5·√750 = 1.4e-3 rad per iteration: a 90° turn in about 31 cm).
const WANDER_NOISE: f64 = 5.2e-5;

/// The sensors that look at the wall followed: at least this far from the heading, rad.
const SIDE_ANGLE: f64 = 0.78;
/// Distance kept from the wall followed, as a fraction of the range (4 cm from the rim: about
/// the middle of an 11.5 cm corridor for a robot 4 cm across, whose middle is 3.75 cm).
const FOLLOW_DISTANCE: f64 = 0.135;
/// Turn per unit of distance error from it, rad per iteration.
const FOLLOW_GAIN: f64 = 0.12;
/// With no wall on the side followed within this fraction of the range …
const FOLLOW_LOST: f64 = 0.45;
/// … it turns toward that side by this much, rad per iteration (round a corner or a wall's end
/// 5.6 cm from its centre).
const CORNER_TURN: f64 = 0.005;
/// It rounds a corner for at most this many iterations (half a turn), then drives straight
/// on until it meets a wall: in the middle of a room it would otherwise circle.
const CORNER_LIMIT: u32 = 628;

/// The explorer's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Explorer {
    /// The wander turn, rad per iteration.
    pub wander: f64,
    /// While escaping: +1 turning left, −1 right; 0 not escaping.
    pub escape: i8,
    /// The side whose wall it follows: +1 left (always, from [`Explorer::default`]: a robot
    /// whose side changed from run to run, or at a kidnapping, would drive a round its model
    /// never saw; measured: 5 % right after a kidnapping that changed it), −1 right.
    pub follow: i8,
    /// Iterations since the side followed last saw a wall.
    pub lost: u32,
}

impl Default for Explorer {
    fn default() -> Explorer {
        Explorer {
            wander: 0.0,
            escape: 0,
            follow: 1,
            lost: 0,
        }
    }
}

impl Explorer {
    /// Writes the state (see [`Explorer::restore`]).
    pub fn save(&self, w: &mut StateWriter) {
        w.f64(self.wander)
            .u64(self.escape as i64 as u64)
            .u64(self.follow as i64 as u64)
            .u64(self.lost as u64);
    }

    /// Reads a state [`Explorer::save`] wrote; `None` if it is not one.
    pub fn restore(r: &mut StateReader) -> Option<Explorer> {
        let side = |v: u64, zero: bool| match v as i64 {
            -1 => Some(-1),
            0 if zero => Some(0),
            1 => Some(1),
            _ => None,
        };
        let e = Explorer {
            wander: r.f64()?,
            escape: side(r.u64()?, true)?,
            follow: side(r.u64()?, false)?,
            lost: u32::try_from(r.u64()?).ok()?,
        };
        e.wander.is_finite().then_some(e)
    }

    /// The turn for this iteration, rad (positive = left), within ±`max_turn`. `near[i]` is
    /// sensor i's noise-free distance as a fraction of its range (1 = nothing in range),
    /// `seen[i]` what its colour sensor sees, `yaw[i]` its direction from the heading, rad;
    /// `blocked`: the last iteration's move would have touched something (an obstacle beside
    /// the nose that no sensor within the front angle sees), which starts an escape too.
    pub fn turn(
        &mut self,
        near: &[f64],
        seen: &[Seen],
        yaw: &[f64],
        max_turn: f64,
        blocked: bool,
        rng: &mut impl Rng,
    ) -> f64 {
        let z: f64 = rng.sample(StandardNormal);
        self.wander += -WANDER_PULL * self.wander + WANDER_NOISE * z;

        let (mut push, mut front) = (0.0, 1.0f64);
        let (mut left_open, mut right_open) = (0.0, 0.0);
        let (mut target_weight, mut target_bearing) = (0.0, 0.0);
        for i in 0..near.len() {
            match seen[i] {
                Seen::Obstacle => {
                    let c = (1.0 - near[i] / AVOID_REACH).max(0.0);
                    push -= AVOID_GAIN * c * c * yaw[i].sin();
                    if yaw[i].abs() <= FRONT_HALF_ANGLE {
                        front = front.min(near[i]);
                    }
                }
                Seen::Target => {
                    let w = 1.1 - near[i];
                    target_weight += w;
                    target_bearing += w * yaw[i];
                }
                Seen::Nothing => {}
            }
            let open = if seen[i] == Seen::Obstacle {
                near[i]
            } else {
                1.0
            };
            if yaw[i] > 0.0 {
                left_open += open;
            } else if yaw[i] < 0.0 {
                right_open += open;
            }
        }
        // The wall followed: the nearest obstacle its side sensors see.
        let side = self.follow as f64;
        let wall = (0..near.len())
            .filter(|&i| seen[i] == Seen::Obstacle && yaw[i] * side >= SIDE_ANGLE)
            .map(|i| near[i])
            .fold(1.0f64, f64::min);
        self.lost = if wall < FOLLOW_LOST {
            0
        } else {
            self.lost.saturating_add(1)
        };
        if self.escape == 0 && (front < FRONT_BLOCKED || blocked) {
            self.escape = match left_open.partial_cmp(&right_open) {
                Some(std::cmp::Ordering::Greater) => 1,
                Some(std::cmp::Ordering::Less) => -1,
                _ => {
                    if rng.random::<bool>() {
                        1
                    } else {
                        -1
                    }
                }
            };
        } else if self.escape != 0 && front > FRONT_CLEAR && !blocked {
            self.escape = 0;
        }
        let turn = if self.escape != 0 {
            self.escape as f64 * ESCAPE_TURN
        } else if target_weight > 0.0 {
            SEEK_GAIN * target_bearing / target_weight + 0.5 * push
        } else if wall < FOLLOW_LOST {
            // Nearer than the distance kept: away from the wall; farther: toward it. Only the
            // other side's obstacles push.
            let other: f64 = (0..near.len())
                .filter(|&i| seen[i] == Seen::Obstacle && yaw[i] * side < 0.0)
                .map(|i| {
                    let c = (1.0 - near[i] / AVOID_REACH).max(0.0);
                    -AVOID_GAIN * c * c * yaw[i].sin()
                })
                .sum();
            side * FOLLOW_GAIN * (wall - FOLLOW_DISTANCE) + other + self.wander
        } else if self.lost < CORNER_LIMIT {
            side * CORNER_TURN + push + self.wander
        } else {
            push + self.wander
        };
        turn.clamp(-max_turn, max_turn)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn yaws() -> Vec<f64> {
        (0..17)
            .map(|i| (-90.0 + 11.25 * i as f64).to_radians())
            .collect()
    }

    #[test]
    fn a_wall_on_the_left_turns_it_right_and_a_target_draws_it() {
        let yaw = yaws();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut seen = vec![Seen::Nothing; 17];
        let mut near = vec![1.0; 17];
        for i in 12..17 {
            seen[i] = Seen::Obstacle;
            near[i] = 0.2;
        }
        // Following the right wall (none there): the left wall pushes it right.
        let right = Explorer {
            follow: -1,
            ..Explorer::default()
        };
        let mut e = right;
        assert!(e.turn(&near, &seen, &yaw, 0.26, false, &mut rng) < -0.005);
        // Following the left wall: 0.2 of the range is farther than it keeps, so it turns
        // toward it; nearer than it keeps, away.
        let left = Explorer { follow: 1, ..right };
        let mut e = left;
        assert!(e.turn(&near, &seen, &yaw, 0.26, false, &mut rng) > 0.001);
        let mut e = left;
        let close: Vec<f64> = near
            .iter()
            .map(|&n| if n < 1.0 { 0.08 } else { n })
            .collect();
        assert!(e.turn(&close, &seen, &yaw, 0.26, false, &mut rng) < -0.001);
        // A target ahead-right.
        let mut e = right;
        let (mut near, mut seen) = (vec![1.0; 17], vec![Seen::Nothing; 17]);
        near[5] = 0.5;
        seen[5] = Seen::Target;
        assert!(e.turn(&near, &seen, &yaw, 0.26, false, &mut rng) < -0.005);
    }

    #[test]
    fn a_blocked_way_ahead_turns_it_toward_the_open_side_until_clear() {
        let yaw = yaws();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut e = Explorer::default();
        let mut seen = vec![Seen::Obstacle; 17];
        let mut near = vec![0.1; 17];
        // Open on the right.
        for n in near.iter_mut().take(4) {
            *n = 0.9;
        }
        let t = e.turn(&near, &seen, &yaw, 0.26, false, &mut rng);
        assert_eq!((e.escape, t), (-1, -ESCAPE_TURN));
        // Still blocked, now more open on the left: it keeps its side.
        for (i, n) in near.iter_mut().enumerate() {
            *n = if i > 12 { 0.9 } else { 0.2 };
        }
        e.turn(&near, &seen, &yaw, 0.26, false, &mut rng);
        assert_eq!(e.escape, -1);
        // Clear ahead: escape ends.
        seen.iter_mut().for_each(|s| *s = Seen::Nothing);
        near.iter_mut().for_each(|n| *n = 1.0);
        e.turn(&near, &seen, &yaw, 0.26, false, &mut rng);
        assert_eq!(e.escape, 0);
    }

    #[test]
    fn a_blocked_move_starts_an_escape_that_lasts_until_it_moves_again() {
        let yaw = yaws();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        // Nothing ahead within the front angle, a wall close on the right beyond it.
        let (mut near, mut seen) = (vec![1.0; 17], vec![Seen::Nothing; 17]);
        for i in 0..5 {
            near[i] = 0.05;
            seen[i] = Seen::Obstacle;
        }
        let mut e = Explorer::default();
        let t = e.turn(&near, &seen, &yaw, 0.26, true, &mut rng);
        assert_eq!((e.escape, t), (1, ESCAPE_TURN), "away from the wall, hard");
        e.turn(&near, &seen, &yaw, 0.26, true, &mut rng);
        assert_eq!(e.escape, 1, "still blocked: still escaping");
        e.turn(&near, &seen, &yaw, 0.26, false, &mut rng);
        assert_eq!(e.escape, 0, "it moved and the way ahead is clear");
    }

    #[test]
    fn the_turn_never_exceeds_the_limit() {
        let yaw = yaws();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut e = Explorer::default();
        for k in 0..10_000 {
            let near: Vec<f64> = (0..17).map(|i| ((i * 7 + k) % 11) as f64 / 10.0).collect();
            let seen = vec![Seen::Obstacle; 17];
            let t = e.turn(&near, &seen, &yaw, 0.1, false, &mut rng);
            assert!(t.abs() <= 0.1);
        }
    }
}
