//! The path follower: a random walk on the world's path graph, driven by a differential-drive
//! heading controller, at the speed tier of the nearest obstacle.

use crate::world::{angle_diff, World};
use rand::Rng;

pub use crate::world::epuck::{AXLE_LENGTH, MAX_WHEEL_SPEED, WHEEL_RADIUS};

/// A point counts as reached within this distance, m.
pub const REACH_RADIUS: f64 = 0.01;
/// Heading error above which the robot turns on the spot, rad.
const TURN_IN_PLACE: f64 = 0.5;
/// Proportional gain of the heading controller, 1/s.
const HEADING_GAIN: f64 = 2.0;
/// Fastest rotation the controller asks for, rad/s.
const MAX_TURN_RATE: f64 = 0.8;

/// Wheel speeds (rad/s) for a linear speed `v` (m/s) and turn rate `omega` (rad/s).
pub fn wheel_speeds(v: f64, omega: f64) -> [f64; 2] {
    let left = (v - omega * AXLE_LENGTH / 2.0) / WHEEL_RADIUS;
    let right = (v + omega * AXLE_LENGTH / 2.0) / WHEEL_RADIUS;
    [
        left.clamp(-MAX_WHEEL_SPEED, MAX_WHEEL_SPEED),
        right.clamp(-MAX_WHEEL_SPEED, MAX_WHEEL_SPEED),
    ]
}

/// The walk on the graph: where the robot came from and where it is going.
#[derive(Debug, Clone, PartialEq)]
pub struct PathFollower {
    from: usize,
    target: usize,
}

impl PathFollower {
    /// Starts at `from`, driving to `target` (a neighbour).
    pub fn new(from: usize, target: usize) -> PathFollower {
        PathFollower { from, target }
    }

    /// The point being driven to.
    pub fn target(&self) -> usize {
        self.target
    }

    /// The point last reached.
    pub fn from(&self) -> usize {
        self.from
    }

    /// Picks the next point after reaching the target: uniformly among its neighbours other than
    /// the one it came from; at a reversible point the way back is one more equal choice; at a
    /// dead end it turns back.
    fn advance(&mut self, world: &World, rng: &mut impl Rng) {
        let here = &world.points[self.target];
        let mut options: Vec<usize> = here
            .neighbours
            .iter()
            .copied()
            .filter(|&n| n != self.from || here.reversible)
            .collect();
        if options.is_empty() {
            options.push(self.from);
        }
        let next = options[rng.random_range(0..options.len())];
        self.from = self.target;
        self.target = next;
    }

    /// Restarts the walk at `point` (after a kidnapping) toward a random neighbour.
    pub fn restart_at(&mut self, world: &World, point: usize, rng: &mut impl Rng) {
        let n = &world.points[point].neighbours;
        self.from = point;
        self.target = n[rng.random_range(0..n.len())];
    }

    /// One control decision for pose (x, y, heading) with the nearest obstacle at `clearance`
    /// m: the wheel speeds (rad/s), and whether the target was reached (and a new one chosen).
    pub fn control(
        &mut self,
        world: &World,
        (x, y, heading): (f64, f64, f64),
        clearance: f64,
        rng: &mut impl Rng,
    ) -> ([f64; 2], bool) {
        let mut reached = false;
        let mut t = &world.points[self.target];
        if (t.x - x).hypot(t.y - y) < REACH_RADIUS {
            self.advance(world, rng);
            reached = true;
            t = &world.points[self.target];
        }
        let error = angle_diff((t.y - y).atan2(t.x - x), heading);
        let omega = (HEADING_GAIN * error).clamp(-MAX_TURN_RATE, MAX_TURN_RATE);
        let v = if error.abs() > TURN_IN_PLACE {
            0.0
        } else {
            world.speed_for(clearance) * error.cos()
        };
        (wheel_speeds(v, omega), reached)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use std::path::Path;

    fn world() -> World {
        World::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("worlds/p2.toml")).unwrap()
    }

    #[test]
    fn wheel_speeds_follow_the_kinematics() {
        let [l, r] = wheel_speeds(0.0205, 0.0);
        assert!((l - 1.0).abs() < 1e-12 && (r - 1.0).abs() < 1e-12);
        let [l, r] = wheel_speeds(0.0, 1.0);
        assert!(
            (l + r).abs() < 1e-12 && r > 0.0,
            "turning left: right wheel forward"
        );
        assert_eq!(wheel_speeds(10.0, 0.0), [MAX_WHEEL_SPEED; 2]);
    }

    #[test]
    fn branches_are_equally_likely_and_it_never_turns_back_on_a_plain_point() {
        let w = world();
        let seven = w.point_index("7").unwrap(); // neighbours 6, 8, 26
        let six = w.point_index("6").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut counts = std::collections::HashMap::new();
        for _ in 0..4000 {
            let mut f = PathFollower::new(six, seven);
            f.advance(&w, &mut rng);
            *counts.entry(w.points[f.target()].name.clone()).or_insert(0) += 1;
        }
        assert!(!counts.contains_key("6"));
        for name in ["8", "26"] {
            let share = counts[name] as f64 / 4000.0;
            assert!((share - 0.5).abs() < 0.03, "{name}: {share}");
        }
    }

    #[test]
    fn reversible_points_turn_back_half_the_time() {
        let w = World::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("worlds/p1.toml")).unwrap();
        let (t0, west) = (w.point_index("T0").unwrap(), w.point_index("T-2").unwrap());
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let back = (0..4000)
            .filter(|_| {
                let mut f = PathFollower::new(west, t0);
                f.advance(&w, &mut rng);
                f.target() == west
            })
            .count();
        assert!((back as f64 / 4000.0 - 0.5).abs() < 0.03, "{back}");
    }

    #[test]
    fn control_turns_toward_the_target_and_drives_when_aligned() {
        let w = world();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (one, two) = (w.point_index("1").unwrap(), w.point_index("2").unwrap());
        // At point 1 facing +x; point 2 is straight north: turn left on the spot.
        let mut f = PathFollower::new(one, two);
        let ([l, r], reached) = f.control(&w, (-0.45, 0.1125, 0.0), 1.0, &mut rng);
        assert!(!reached && l < 0.0 && r > 0.0 && (l + r).abs() < 1e-12);
        // Facing north: drive at the open-space speed, 3 cm/s.
        let ([l, r], _) = f.control(
            &w,
            (-0.45, 0.1125, std::f64::consts::FRAC_PI_2),
            1.0,
            &mut rng,
        );
        assert!((l * WHEEL_RADIUS - 0.03).abs() < 1e-9 && (l - r).abs() < 1e-9);
        // Near an obstacle it slows down to 0.63 cm/s.
        let ([l, _], _) = f.control(
            &w,
            (-0.45, 0.1125, std::f64::consts::FRAC_PI_2),
            0.02,
            &mut rng,
        );
        assert!((l * WHEEL_RADIUS - 0.0063).abs() < 1e-9);
        // Reaching the target picks the next one.
        let (_, reached) = f.control(
            &w,
            (-0.45, 0.333, std::f64::consts::FRAC_PI_2),
            1.0,
            &mut rng,
        );
        assert!(reached && f.from() == two);
    }
}
