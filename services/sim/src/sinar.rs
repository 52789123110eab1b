//! The SINAR model (the paper's section 3 and Table 1) in MuJoCo: a round robot that drives at a
//! constant 0.28 d.u. per iteration and, each iteration, turns by at most ±15°, with 17 distance
//! sensors spread uniformly over its front (−90° … +90°) that saturate at 300 d.u. and carry
//! Gaussian noise of standard deviation 60 d.u., and a colour sensor at each of the same
//! positions (obstacles blue, targets yellow) that only its controller reads; they see a target
//! along the whole line of sight, so that the robot is drawn to it down a corridor.
//!
//! echoloc's choices where the paper gives no number (recorded in the robot description):
//! - **1 d.u. = 1 mm** ([`echoloc_schemas::robot::SINAR_METRES_PER_DU`]), so the sensors reach
//!   30 cm and the robot (2 cm in radius) drives 0.28 mm per iteration;
//! - **one iteration = 10 ms** ([`ITERATION_MS`]), so it drives at 2.8 cm/s, about the e-puck's
//!   3 cm/s, and the paper's 180,000 iterations are 30 minutes and 50 m of driving;
//! - **N(0, 60) is a standard deviation of 60 d.u.** (a variance of 60 would be 7.7 d.u., 2.6 %
//!   of the range: not the "noisy" sensors the paper describes). The reading is the distance,
//!   saturated at the range, plus the noise, clamped to [0, range]: on the wire in metres, so
//!   0 = touching and the range (0.3 m) = far or nothing; the model's input normalisation maps
//!   it to the paper's 0 … 1.
//!
//! The body is kinematic (a mocap body, as the paper's 2D simulator has no dynamics): each
//! iteration the explorer ([`crate::explorer`]) picks the turn, the robot turns and moves
//! forward unless that would put it into a wall or an obstacle (then it only turns), the
//! world's moving obstacles, blinking obstacle and targets move on, and the rays are cast by
//! MuJoCo (`mj_ray`) against everything drawn. Same options and seed, same frames, bit for bit.

use crate::explorer::{Explorer, Seen};
use crate::ir::Noise;
use crate::sim::{kidnap_skipped_now, restore_rng, save_rng, SimOptions};
use crate::world::{MovingBody, RobotKind, World, WorldError};
use crate::SimError;
use echoloc_mujoco::{Data, GeomShape, MocapBody, Model};
use echoloc_schemas::progress::{StateReader, StateWriter};
use echoloc_schemas::robot::{SINAR_MAX_TURN_DEG, SINAR_METRES_PER_DU, SINAR_RADIUS_M};
use echoloc_schemas::{Bodies, Robot, SensorFrame, SourceFrame, Truth, NONE};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::sync::Arc;

/// The robot's body in every SINAR world's MJCF (through `sinar.xml`).
pub const BODY: &str = "sinar";
/// One iteration of the SINAR model, ms: echoloc's choice (the paper gives speeds per
/// iteration).
pub const ITERATION_MS: f64 = 10.0;
/// Distance driven per iteration, d.u. (the paper's Table 1).
pub const SPEED_DU: f64 = 0.28;
/// Standard deviation of the distance sensors' noise, d.u. (the paper's N(0, 60)).
pub const NOISE_SD_DU: f64 = 60.0;
/// Height of the sensors' rays above the floor, m (inside the walls' and obstacles' height).
const RAY_HEIGHT: f64 = 0.025;
/// Where a hidden body goes: below the floor, under every ray.
const HIDDEN_Z: f64 = -1.0;
/// The robot captures its target when its rim comes this close to it, m.
const CAPTURE_DISTANCE: f64 = 0.01;
/// The first word of a SINAR simulation's saved state and of its version: the e-puck
/// simulator's state, or this one's from a build with another layout, is refused.
const STATE_TAG: u64 = u64::from_le_bytes(*b"sinar\0s1");
/// Gap an obstacle keeps from the robot's rim: it waits rather than come closer, m.
const OBSTACLE_GAP: f64 = 0.005;

/// A 2D footprint, for the robot's and the obstacles' collisions.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Shape {
    /// A circle of this radius, m.
    Circle(f64),
    /// A rectangle of these half extents, m.
    Rect(f64, f64),
}

/// A footprint placed in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Placed {
    shape: Shape,
    x: f64,
    y: f64,
    yaw: f64,
}

impl Placed {
    /// Signed distance from (px, py) to the footprint's edge, m (negative inside).
    fn distance(&self, px: f64, py: f64) -> f64 {
        let (dx, dy) = (px - self.x, py - self.y);
        match self.shape {
            Shape::Circle(r) => dx.hypot(dy) - r,
            Shape::Rect(hx, hy) => {
                let (c, s) = (self.yaw.cos(), self.yaw.sin());
                let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
                let (ox, oy) = (lx.abs() - hx, ly.abs() - hy);
                if ox > 0.0 || oy > 0.0 {
                    ox.max(0.0).hypot(oy.max(0.0))
                } else {
                    ox.max(oy)
                }
            }
        }
    }
}

fn yaw_of(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// The footprint of a geom seen from above: boxes and upright cylinders, what SINAR worlds are
/// built of (a lying capsule's or a sphere's would need more than a circle).
fn footprint(shape: GeomShape, size: [f64; 3]) -> Option<Shape> {
    match shape {
        GeomShape::Box => Some(Shape::Rect(size[0], size[1])),
        GeomShape::Cylinder | GeomShape::Sphere | GeomShape::Capsule => {
            Some(Shape::Circle(size[0]))
        }
        _ => None,
    }
}

/// What the colour sensors tell apart: yellow (targets) from anything else (obstacles).
fn is_yellow(rgba: [f32; 4]) -> bool {
    rgba[0] > 0.6 && rgba[1] > 0.6 && rgba[2] < 0.4
}

/// A body the simulator moves, with its footprint and where the MJCF puts it.
#[derive(Debug, Clone)]
struct Mover {
    body: MocapBody,
    shape: Shape,
}

impl Mover {
    /// Its footprint where the MJCF puts it (a blinker's or a target's place).
    fn home(&self) -> Placed {
        Placed {
            shape: self.shape,
            x: self.body.pos[0],
            y: self.body.pos[1],
            yaw: yaw_of(self.body.quat),
        }
    }
}

fn mover(model: &Model, world: &World, name: &str, what: &str) -> Result<Mover, SimError> {
    let err = |message: String| {
        SimError::World(WorldError::Invalid {
            path: world.metadata_path.clone(),
            field: format!("{what} \"{name}\""),
            message,
        })
    };
    let body = model
        .mocap_body(name)
        .map_err(|e| err(format!("{e} in {}", world.mjcf_path.display())))?;
    let [g] = body.geoms.as_slice() else {
        return Err(err(format!(
            "body \"{name}\" of {} has {} geoms: a moving body has one box or cylinder, at its origin",
            world.mjcf_path.display(),
            body.geoms.len()
        )));
    };
    let at_origin = g.pos[0] == 0.0 && g.pos[1] == 0.0 && g.quat == [1.0, 0.0, 0.0, 0.0];
    let Some(shape) = footprint(g.shape, g.size).filter(|_| at_origin) else {
        return Err(err(format!(
            "body \"{name}\" of {}: its geom is a {:?} at ({}, {}); a moving body has one box or cylinder, at its origin",
            world.mjcf_path.display(),
            g.shape,
            g.pos[0],
            g.pos[1]
        )));
    };
    Ok(Mover { body, shape })
}

/// A moving obstacle's progress.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Progress {
    /// Distance along its path, m.
    s: f64,
    /// On a back-and-forth path: driving toward the end.
    forward: bool,
}

/// The point at arc length `s` of `path` (back to its start if `closed`).
fn point_at(path: &[[f64; 2]], closed: bool, s: f64) -> [f64; 2] {
    let n = path.len();
    let segs = if closed { n } else { n - 1 };
    let mut left = s;
    for i in 0..segs {
        let (a, b) = (path[i], path[(i + 1) % n]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        if left <= len || i + 1 == segs {
            let t = if len > 0.0 {
                (left / len).clamp(0.0, 1.0)
            } else {
                0.0
            };
            return [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
        }
        left -= len;
    }
    path[0]
}

/// A running SINAR simulation.
pub struct SinarSimulation {
    opts: SimOptions,
    description: Robot,
    data: Data,
    robot: MocapBody,
    /// Footprints of everything that never moves.
    walls: Vec<Placed>,
    obstacles: Vec<Mover>,
    /// Path lengths of the obstacles, m.
    lengths: Vec<f64>,
    blinkers: Vec<Mover>,
    targets: Vec<Mover>,
    /// What each geom shows the colour sensors.
    seen_as: Vec<Seen>,
    /// Each sensor's mount (x, y in the body frame, m) and direction (rad from the heading).
    mounts: Vec<(f64, f64, f64)>,
    yaws: Vec<f64>,
    range: f64,
    noise_sd: f64,
    step: f64,
    max_turn: f64,
    /// Sensed at the end of the last iteration: noise-free distances (m, capped at the range)
    /// and colours.
    clean: Vec<f64>,
    seen: Vec<Seen>,
    /// `clean` as fractions of the range: the explorer's input, a buffer refilled every
    /// iteration (no allocation per frame).
    near: Vec<f64>,
    // The state (what `save` writes):
    seq: u64,
    pose: (f64, f64, f64),
    turn: f64,
    moved: bool,
    explorer: Explorer,
    progress: Vec<Progress>,
    /// Per blinker: whether it is there, and the iteration it next changes at.
    blink: Vec<(bool, u64)>,
    active_target: usize,
    /// Set when kidnapped: the point it was put at (the flag lasts until the nearest point is
    /// another).
    kidnapped: Option<usize>,
    control_rng: ChaCha8Rng,
    noise_rng: ChaCha8Rng,
    blocked: u64,
    captures: u64,
}

fn mujoco_err(path: &std::path::Path) -> impl Fn(echoloc_mujoco::Error) -> SimError + '_ {
    move |source| SimError::Mujoco {
        path: path.to_path_buf(),
        source,
    }
}

impl SinarSimulation {
    /// Loads a SINAR world's MJCF, checks that everything it moves fits where it moves, and
    /// puts the robot at the world's start.
    pub fn new(mut opts: SimOptions) -> Result<SinarSimulation, SimError> {
        let world = opts.world.clone();
        let invalid = |field: &str, message: String| {
            SimError::World(WorldError::Invalid {
                path: world.metadata_path.clone(),
                field: field.into(),
                message,
            })
        };
        if world.robot != RobotKind::Sinar {
            return Err(SimError::Config {
                field: "world".into(),
                message: format!(
                    "{} is a world for robot {}, not sinar",
                    world.metadata_path.display(),
                    world.robot.name()
                ),
            });
        }
        let mjcf = &world.mjcf_path;
        let model = Arc::new(Model::from_file(mjcf).map_err(mujoco_err(mjcf))?);
        let description = Robot::sinar();
        let robot = model.mocap_body(BODY).map_err(|e| {
            invalid(
                "robot",
                format!(
                    "{e} in {}: a SINAR world includes sinar.xml, the robot's body",
                    mjcf.display()
                ),
            )
        })?;
        let radius_ok = matches!(robot.geoms.first(), Some(g) if g.shape == GeomShape::Cylinder
            && (g.size[0] - SINAR_RADIUS_M).abs() < 1e-9);
        if !radius_ok {
            return Err(invalid(
                "robot",
                format!(
                    "body \"{BODY}\" of {} must start with a cylinder of radius {SINAR_RADIUS_M} m, the robot description's",
                    mjcf.display()
                ),
            ));
        }
        let mut walls = Vec::new();
        for g in model.static_geoms().map_err(mujoco_err(mjcf))? {
            if g.shape == GeomShape::Plane {
                continue; // the floor
            }
            let Some(shape) = footprint(g.shape, g.size) else {
                return Err(invalid(
                    "mjcf",
                    format!(
                        "geom \"{}\" of {} is a {:?}: a SINAR world is built of boxes and cylinders",
                        g.name,
                        mjcf.display(),
                        g.shape
                    ),
                ));
            };
            walls.push(Placed {
                shape,
                x: g.pos[0],
                y: g.pos[1],
                yaw: yaw_of(g.quat),
            });
        }
        if let Some(b) = world
            .obstacles
            .iter()
            .map(|o| &o.body)
            .chain(world.blinkers.iter().map(|b| &b.body))
            .chain(&world.targets)
            .find(|b| b.as_str() == BODY)
        {
            return Err(invalid(
                "robot",
                format!(
                    "body \"{b}\" is the robot's; an obstacle, blinker or target is another body"
                ),
            ));
        }
        let movers = |names: Vec<&str>, what: &str| -> Result<Vec<Mover>, SimError> {
            names
                .into_iter()
                .map(|n| mover(&model, &world, n, what))
                .collect()
        };
        let obstacles = movers(
            world.obstacles.iter().map(|o| o.body.as_str()).collect(),
            "obstacle",
        )?;
        let blinkers = movers(
            world.blinkers.iter().map(|b| b.body.as_str()).collect(),
            "blinker",
        )?;
        let targets = movers(world.targets.iter().map(|t| t.as_str()).collect(), "target")?;

        // Colours: yellow is a target's, and only a target's.
        let target_geoms: Vec<usize> = targets
            .iter()
            .flat_map(|t| t.body.geoms.iter().map(|g| g.id))
            .collect();
        let mut seen_as = Vec::new();
        for g in 0..model.ngeom() {
            let yellow = is_yellow(model.geom_rgba(g));
            let target = target_geoms.contains(&g);
            let own = robot.geoms.iter().any(|r| r.id == g);
            if yellow != target && !own {
                return Err(invalid(
                    "target",
                    format!(
                        "geom {g} of {} is {} but {} a target's: the colour sensors tell targets by their yellow",
                        mjcf.display(),
                        if yellow { "yellow" } else { "not yellow" },
                        if target { "is" } else { "not" }
                    ),
                ));
            }
            seen_as.push(if target { Seen::Target } else { Seen::Obstacle });
        }

        let range = description.ranges[0].range_m;
        let noise_sd = match opts.noise {
            Noise::Relative(f) => f * range,
            Noise::Calibrated => {
                return Err(SimError::Config {
                    field: "noise".into(),
                    message: "'calibrated' is the e-puck's IR noise; the SINAR model's is a standard deviation relative to its range (default 0.2: N(0, 60 d.u.))".into(),
                })
            }
        };
        for k in &opts.kidnaps {
            if k.point >= world.points.len() {
                return Err(SimError::Config {
                    field: "kidnap".into(),
                    message: format!("point index {} is not in the world", k.point),
                });
            }
        }
        opts.kidnaps.sort_by_key(|k| k.frame);
        let mounts: Vec<(f64, f64, f64)> = description
            .ranges
            .iter()
            .map(|r| (r.x_m, r.y_m, r.yaw_deg.to_radians()))
            .collect();
        let mut control_rng = ChaCha8Rng::seed_from_u64(opts.seed);
        control_rng.set_stream(1);
        let mut noise_rng = ChaCha8Rng::seed_from_u64(opts.seed);
        noise_rng.set_stream(2);
        let start = world.points[world.start].clone();
        let heading = world
            .start_heading
            .expect("validated: a SINAR world has a start heading");
        let data = Data::new(&model).map_err(mujoco_err(mjcf))?;
        let n = mounts.len();
        let mut sim = SinarSimulation {
            yaws: mounts.iter().map(|m| m.2).collect(),
            mounts,
            range,
            noise_sd,
            step: SPEED_DU * SINAR_METRES_PER_DU,
            max_turn: SINAR_MAX_TURN_DEG.to_radians(),
            description,
            data,
            robot,
            walls,
            lengths: world
                .obstacles
                .iter()
                .map(|o| crate::world::path_length(&o.path, !o.back_and_forth))
                .collect(),
            obstacles,
            blinkers,
            targets,
            seen_as,
            clean: vec![range; n],
            near: vec![1.0; n],
            seen: vec![Seen::Nothing; n],
            seq: 0,
            pose: (start.x, start.y, heading),
            turn: 0.0,
            moved: true, // nothing blocked it before the first iteration
            explorer: Explorer::default(),
            progress: world
                .obstacles
                .iter()
                .map(|_| Progress {
                    s: 0.0,
                    forward: true,
                })
                .collect(),
            blink: vec![(false, 0); world.blinkers.len()],
            active_target: 0,
            kidnapped: None,
            control_rng,
            noise_rng,
            blocked: 0,
            captures: 0,
            opts,
        };
        sim.apply();
        sim.check_paths()?;
        // Every labelled point must hold the robot (walls only: moving obstacles in the way
        // postpone a kidnapping): where it cannot stand, no frame has that label.
        for (i, p) in world.points.iter().enumerate() {
            let clear = sim
                .walls
                .iter()
                .map(|w| w.distance(p.x, p.y))
                .fold(f64::INFINITY, f64::min);
            if clear < SINAR_RADIUS_M {
                return Err(invalid(
                    &format!("point \"{}\" (index {i})", p.name),
                    format!(
                        "at ({}, {}) is {:.1} cm from a wall or fixed obstacle of {}: the robot, {:.1} cm in radius, cannot stand there",
                        p.x,
                        p.y,
                        100.0 * clear.max(0.0),
                        world.mjcf_path.display(),
                        100.0 * SINAR_RADIUS_M
                    ),
                ));
            }
        }
        // A target put back must not appear on the robot, which stands at the one it captured.
        for (i, a) in sim.targets.iter().enumerate() {
            for (j, b) in sim.targets.iter().enumerate().filter(|(j, _)| *j != i) {
                let (ha, hb) = (a.home(), b.home());
                let reach = match ha.shape {
                    Shape::Circle(r) => r,
                    Shape::Rect(hx, hy) => hx.hypot(hy),
                };
                let apart = hb.distance(ha.x, ha.y) - reach;
                let need = 2.0 * SINAR_RADIUS_M + CAPTURE_DISTANCE + OBSTACLE_GAP;
                if apart < need {
                    return Err(invalid(
                        &format!("target[{j}]"),
                        format!(
                            "body \"{}\" is within {:.1} cm of target[{i}] (\"{}\"): put back while the robot stands at the other, it could appear on it (at least {:.1} cm apart)",
                            world.targets[j], 100.0 * apart.max(0.0), world.targets[i], 100.0 * need
                        ),
                    ));
                }
            }
        }
        // Blinkers start away, each due after a first off interval.
        for i in 0..sim.blink.len() {
            let off = sim.opts.world.blinkers[i].off_mean_s;
            sim.blink[i] = (false, sim.interval(off));
        }
        if sim.clearance(start.x, start.y) < 0.0 {
            return Err(invalid(
                "start.point",
                format!(
                    "the robot ({:.1} cm in radius) does not fit at point \"{}\" ({}, {})",
                    100.0 * SINAR_RADIUS_M,
                    start.name,
                    start.x,
                    start.y
                ),
            ));
        }
        sim.apply();
        sim.sense();
        Ok(sim)
    }

    /// Refuses a moving obstacle whose path runs into a wall or leaves the world, or comes
    /// nearer another's path than the two obstacles need to pass.
    fn check_paths(&self) -> Result<(), SimError> {
        let world = &self.opts.world;
        let samples = |i: usize| -> Vec<[f64; 2]> {
            let o = &world.obstacles[i];
            let n = (self.lengths[i] / 0.002).ceil() as usize + 1;
            (0..=n)
                .map(|k| {
                    point_at(
                        &o.path,
                        !o.back_and_forth,
                        self.lengths[i] * k as f64 / n as f64,
                    )
                })
                .collect()
        };
        let radius = |m: &Mover| match m.shape {
            Shape::Circle(r) => r,
            Shape::Rect(hx, hy) => hx.hypot(hy),
        };
        let invalid = |i: usize, message: String| {
            SimError::World(WorldError::Invalid {
                path: world.metadata_path.clone(),
                field: format!("obstacle[{i}] (body \"{}\")", world.obstacles[i].body),
                message,
            })
        };
        let all: Vec<Vec<[f64; 2]>> = (0..world.obstacles.len()).map(samples).collect();
        for (i, pts) in all.iter().enumerate() {
            let r = radius(&self.obstacles[i]);
            for p in pts {
                // Out of the world: a ray from it meets no wall.
                let out = (0..8).any(|k| {
                    let a = k as f64 * std::f64::consts::TAU / 8.0;
                    self.data
                        .ray_static([p[0], p[1], RAY_HEIGHT], [a.cos(), a.sin(), 0.0])
                        .is_none()
                });
                if out {
                    return Err(invalid(
                        i,
                        format!(
                            "its path leaves the world at ({:.3}, {:.3}): no wall of {} encloses it there",
                            p[0],
                            p[1],
                            world.mjcf_path.display()
                        ),
                    ));
                }
                if let Some(w) = self.walls.iter().find(|w| w.distance(p[0], p[1]) < r) {
                    return Err(invalid(
                        i,
                        format!(
                            "its path runs into a wall of {} at ({:.3}, {:.3}) (the obstacle is {:.1} cm in radius; the wall's centre is at ({:.3}, {:.3}))",
                            world.mjcf_path.display(),
                            p[0],
                            p[1],
                            100.0 * r,
                            w.x,
                            w.y
                        ),
                    ));
                }
            }
            for (j, other) in all.iter().enumerate().skip(i + 1) {
                let need = r + radius(&self.obstacles[j]);
                let near = pts.iter().find(|p| {
                    other
                        .iter()
                        .any(|q| (p[0] - q[0]).hypot(p[1] - q[1]) < need)
                });
                if let Some(p) = near {
                    return Err(invalid(
                        i,
                        format!(
                            "its path comes within {:.1} cm of obstacle[{j}]'s (body \"{}\") near ({:.3}, {:.3}): two obstacles could meet",
                            100.0 * need,
                            world.obstacles[j].body,
                            p[0],
                            p[1]
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The robot simulated, as its frames describe it.
    pub fn robot(&self) -> &Robot {
        &self.description
    }

    /// The world simulated.
    pub fn world(&self) -> &World {
        &self.opts.world
    }

    /// Robot pose: x, y (m), heading (rad).
    pub fn pose(&self) -> (f64, f64, f64) {
        self.pose
    }

    /// Iterations in which the robot could not move forward without touching something (it
    /// only turned).
    pub fn blocked_iterations(&self) -> u64 {
        self.blocked
    }

    /// Targets captured so far.
    pub fn captures(&self) -> u64 {
        self.captures
    }

    /// The `seq` of the next frame.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    /// Where obstacle `i` is now, m.
    pub fn obstacle_position(&self, i: usize) -> [f64; 2] {
        let o = &self.opts.world.obstacles[i];
        point_at(&o.path, !o.back_and_forth, self.progress[i].s)
    }

    /// Where the world's moving bodies are now, stamped as `frame` (after which they are
    /// here), in the world's order ([`World::moving_bodies`]); `None` for a world without any.
    pub fn bodies(&self, frame: &SensorFrame) -> Option<Bodies> {
        let mut b = Bodies {
            seq: frame.seq,
            stamp_ns: frame.stamp_ns,
            ..Bodies::default()
        };
        let at_home = |m: &Mover, there: bool| {
            let h = m.home();
            (h.x, h.y, h.yaw, there)
        };
        for (i, m) in self.opts.world.moving().enumerate() {
            let (x, y, yaw, there) = match m {
                MovingBody::Obstacle(k) => {
                    let [x, y] = self.obstacle_position(k);
                    (x, y, yaw_of(self.obstacles[k].body.quat), true)
                }
                MovingBody::Blinker(k) => at_home(&self.blinkers[k], self.blink[k].0),
                MovingBody::Target(k) => at_home(&self.targets[k], k == self.active_target),
            };
            // The world refuses more moving bodies than a message holds.
            (b.x[i], b.y[i], b.yaw[i]) = (x as f32, y as f32, yaw as f32);
            b.present[i] = there as u8;
            b.count += 1;
        }
        (b.count > 0).then_some(b)
    }

    /// An exponential interval of mean `mean_s` from now, as the iteration it ends at.
    fn interval(&mut self, mean_s: f64) -> u64 {
        let u: f64 = self.control_rng.random();
        let s = -mean_s * (1.0 - u).ln();
        let iterations = (s * 1e9 / self.opts.frame_period_ns as f64).ceil() as u64;
        self.seq + iterations.max(1)
    }

    /// The footprints of everything that moves and is there now.
    fn movers_placed(&self) -> impl Iterator<Item = Placed> + '_ {
        let obstacles = (0..self.obstacles.len()).map(|i| {
            let p = self.obstacle_position(i);
            Placed {
                shape: self.obstacles[i].shape,
                x: p[0],
                y: p[1],
                yaw: yaw_of(self.obstacles[i].body.quat),
            }
        });
        let blinkers = self
            .blinkers
            .iter()
            .zip(&self.blink)
            .filter(|(_, b)| b.0)
            .map(|(m, _)| m.home());
        let target = self.targets.get(self.active_target).map(Mover::home);
        obstacles.chain(blinkers).chain(target)
    }

    /// How far the robot's rim would be from the nearest wall or obstacle with its centre at
    /// (x, y), m (negative: overlapping).
    pub fn clearance(&self, x: f64, y: f64) -> f64 {
        self.walls
            .iter()
            .copied()
            .chain(self.movers_placed())
            .map(|p| p.distance(x, y))
            .fold(f64::INFINITY, f64::min)
            - SINAR_RADIUS_M
    }

    /// Puts every mocap body where the state says and recomputes the geometry.
    fn apply(&mut self) {
        let (x, y, h) = self.pose;
        self.data
            .set_mocap_pose(self.robot.mocap, [x, y, self.robot.pos[2]], h);
        for i in 0..self.obstacles.len() {
            let p = self.obstacle_position(i);
            let b = &self.obstacles[i].body;
            self.data
                .set_mocap_pose(b.mocap, [p[0], p[1], b.pos[2]], yaw_of(b.quat));
        }
        for (m, (there, _)) in self.blinkers.iter().zip(&self.blink) {
            let b = &m.body;
            let z = if *there { b.pos[2] } else { HIDDEN_Z };
            self.data
                .set_mocap_pose(b.mocap, [b.pos[0], b.pos[1], z], yaw_of(b.quat));
        }
        for (i, m) in self.targets.iter().enumerate() {
            let b = &m.body;
            let z = if i == self.active_target {
                b.pos[2]
            } else {
                HIDDEN_Z
            };
            self.data
                .set_mocap_pose(b.mocap, [b.pos[0], b.pos[1], z], yaw_of(b.quat));
        }
        self.data.kinematics();
    }

    /// Casts the 17 rays from where the robot is: noise-free distances and colours.
    fn sense(&mut self) {
        let (x, y, h) = self.pose;
        let (c, s) = (h.cos(), h.sin());
        for (i, &(mx, my, yaw)) in self.mounts.iter().enumerate() {
            let from = [x + c * mx - s * my, y + s * mx + c * my, RAY_HEIGHT];
            let dir = [(h + yaw).cos(), (h + yaw).sin(), 0.0];
            let hit = self.data.ray(from, dir, Some(self.robot.body));
            self.clean[i] = hit.map_or(self.range, |(d, _)| d.min(self.range));
            // The colour sensors see a target as far as the line of sight goes (the paper
            // gives a range for the distance sensors only), anything else within the range.
            self.seen[i] = match hit {
                Some((_, g)) if self.seen_as[g] == Seen::Target => Seen::Target,
                Some((d, g)) if d < self.range => self.seen_as[g],
                _ => Seen::Nothing,
            };
        }
    }

    /// Moves the obstacles on (each waits while going on would bring it too near the robot),
    /// blinks the blinkers (one due to appear on the robot waits), and puts the next target
    /// back when the robot captures the one it is after.
    fn move_world(&mut self) {
        let (rx, ry, _) = self.pose;
        let dt = self.opts.frame_period_ns as f64 * 1e-9;
        for i in 0..self.obstacles.len() {
            let o = &self.opts.world.obstacles[i];
            let (len, was) = (self.lengths[i], self.progress[i]);
            let ds = o.speed * dt;
            let next = if o.back_and_forth {
                let s = if was.forward { was.s + ds } else { was.s - ds };
                if s >= len {
                    Progress {
                        s: len,
                        forward: false,
                    }
                } else if s <= 0.0 {
                    Progress {
                        s: 0.0,
                        forward: true,
                    }
                } else {
                    Progress {
                        s,
                        forward: was.forward,
                    }
                }
            } else {
                Progress {
                    s: (was.s + ds) % len,
                    forward: true,
                }
            };
            let p = point_at(&o.path, !o.back_and_forth, next.s);
            let shape = Placed {
                shape: self.obstacles[i].shape,
                x: p[0],
                y: p[1],
                yaw: yaw_of(self.obstacles[i].body.quat),
            };
            if shape.distance(rx, ry) >= SINAR_RADIUS_M + OBSTACLE_GAP {
                self.progress[i] = next;
            }
        }
        for i in 0..self.blink.len() {
            let (there, due) = self.blink[i];
            if self.seq < due {
                continue;
            }
            let spec = &self.opts.world.blinkers[i];
            let (on, off) = (spec.on_mean_s, spec.off_mean_s);
            if there {
                self.blink[i] = (false, self.interval(off));
            } else if self.blinkers[i].home().distance(rx, ry) >= SINAR_RADIUS_M + OBSTACLE_GAP {
                self.blink[i] = (true, self.interval(on));
            }
        }
        if let Some(t) = self.targets.get(self.active_target) {
            if t.home().distance(rx, ry) < SINAR_RADIUS_M + CAPTURE_DISTANCE {
                self.active_target = (self.active_target + 1) % self.targets.len();
                self.captures += 1;
            }
        }
    }

    /// Simulates one iteration and returns what the robot sensed at its end.
    pub fn step_frame(&mut self) -> SourceFrame {
        let seq = self.seq;
        // Of kidnappings due now (two planned for one frame, or one postponed onto another's),
        // the last in the plan is where the robot ends up, as in `skip_to`.
        if let Some(k) = self.opts.kidnaps.iter().rfind(|k| k.frame == seq).copied() {
            let p = &self.opts.world.points[k.point];
            if self.clearance(p.x, p.y) >= 0.0 {
                self.pose = (p.x, p.y, self.pose.2);
                self.kidnapped = Some(k.point);
                // Its controller is the same robot's: it keeps its wander and its side, and only
                // forgets what it was escaping.
                self.explorer = Explorer {
                    wander: self.explorer.wander,
                    follow: self.explorer.follow,
                    ..Explorer::default()
                };
                // Nothing blocks it where it lands (its last move may have been blocked where
                // it was).
                self.moved = true;
                self.apply();
                self.sense();
            } else {
                // Something stands on the point now: try again next iteration.
                for kk in self.opts.kidnaps.iter_mut().filter(|kk| kk.frame == seq) {
                    kk.frame += 1;
                }
            }
        }
        for (n, d) in self.near.iter_mut().zip(&self.clean) {
            *n = d / self.range;
        }
        self.turn = self.explorer.turn(
            &self.near,
            &self.seen,
            &self.yaws,
            self.max_turn,
            !self.moved,
            &mut self.control_rng,
        );
        let (x, y, h) = self.pose;
        let h = crate::world::angle_diff(h + self.turn, 0.0);
        let (nx, ny) = (x + self.step * h.cos(), y + self.step * h.sin());
        self.moved = self.clearance(nx, ny) >= 0.0;
        self.pose = if self.moved { (nx, ny, h) } else { (x, y, h) };
        if !self.moved {
            self.blocked += 1;
        }
        self.move_world();
        self.apply();
        self.sense();

        let mut ranges = [0.0f32; echoloc_schemas::robot::MAX_RANGES];
        for (r, &d) in ranges.iter_mut().zip(&self.clean) {
            let z: f64 = self.noise_rng.sample(StandardNormal);
            *r = (d + self.noise_sd * z).clamp(0.0, self.range) as f32;
        }
        let n = self.clean.len();
        let stamp_ns = (seq + 1) * self.opts.frame_period_ns;
        let (x, y, heading) = self.pose;
        let world = &self.opts.world;
        let location = world.nearest_point(x, y);
        if self.kidnapped.is_some_and(|p| p != location) {
            self.kidnapped = None;
        }
        let label = |v: Option<usize>| v.map_or(NONE, |i| i as i32);
        let speed = if self.moved {
            self.step / (self.opts.frame_period_ns as f64 * 1e-9)
        } else {
            0.0
        };
        let frame = SourceFrame {
            sensors: SensorFrame::new(seq, stamp_ns, &ranges[..n], &[self.turn as f32]),
            truth: Some(Truth {
                seq,
                stamp_ns,
                x,
                y,
                heading,
                linear_speed: speed,
                event: label(world.event_at(x, y, heading)),
                location: location as i32,
                room: label(world.room_at(x, y)),
                kidnapped: self.kidnapped.is_some() as u8,
                reserved: [0; 3],
            }),
        };
        self.seq += 1;
        frame
    }

    /// Everything the next frame depends on (see [`crate::sim::Simulation::save`]).
    pub fn save(&self, w: &mut StateWriter) {
        let (x, y, h) = self.pose;
        w.u64(STATE_TAG)
            .u64(self.seq)
            .f64(x)
            .f64(y)
            .f64(h)
            .f64(self.turn)
            .u64(self.moved as u64)
            .u64(self.active_target as u64)
            .u64(self.kidnapped.map_or(u64::MAX, |p| p as u64))
            .u64(self.blocked)
            .u64(self.captures)
            .u64(self.progress.len() as u64);
        self.explorer.save(w);
        for p in &self.progress {
            w.f64(p.s).u64(p.forward as u64);
        }
        w.u64(self.blink.len() as u64);
        for &(there, due) in &self.blink {
            w.u64(there as u64).u64(due);
        }
        w.u64(self.opts.kidnaps.len() as u64);
        for k in &self.opts.kidnaps {
            w.u64(k.frame);
        }
        save_rng(w, &self.control_rng);
        save_rng(w, &self.noise_rng);
    }

    /// Continues from a [`SinarSimulation::save`]d state; `false` (nothing changed) if it is
    /// not a state of this world.
    pub fn restore(&mut self, r: &mut StateReader) -> bool {
        let points = self.opts.world.points.len();
        let mut parse = || -> Option<Saved> {
            (r.u64()? == STATE_TAG).then_some(())?;
            let mut s = Saved {
                seq: r.u64()?,
                pose: (r.f64()?, r.f64()?, r.f64()?),
                turn: r.f64()?,
                moved: r.u64()? != 0,
                explorer: Explorer::default(),
                active_target: r.u64()? as usize,
                kidnapped: match r.u64()? {
                    u64::MAX => None,
                    p if (p as usize) < points => Some(p as usize),
                    _ => return None,
                },
                blocked: r.u64()?,
                captures: r.u64()?,
                progress: Vec::new(),
                blink: Vec::new(),
                kidnap_frames: Vec::new(),
                rngs: Vec::new(),
            };
            if r.u64()? as usize != self.progress.len() {
                return None;
            }
            s.explorer = Explorer::restore(r)?;
            for len in &self.lengths {
                let p = Progress {
                    s: r.f64()?,
                    forward: r.u64()? != 0,
                };
                (p.s.is_finite() && (0.0..=*len).contains(&p.s)).then_some(())?;
                s.progress.push(p);
            }
            if r.u64()? as usize != self.blink.len() {
                return None;
            }
            for _ in 0..self.blink.len() {
                s.blink.push((r.u64()? != 0, r.u64()?));
            }
            if r.u64()? as usize != self.opts.kidnaps.len() {
                return None;
            }
            for _ in 0..self.opts.kidnaps.len() {
                s.kidnap_frames.push(r.u64()?);
            }
            s.rngs = vec![restore_rng(r)?, restore_rng(r)?];
            r.is_at_end().then_some(())?;
            let (x, y, h) = s.pose;
            let finite = [x, y, h, s.turn].iter().all(|v| v.is_finite());
            let target_ok = s.targets_fit(self.targets.len());
            (finite && target_ok).then_some(s)
        };
        let Some(mut s) = parse() else {
            return false;
        };
        self.seq = s.seq;
        self.pose = s.pose;
        self.turn = s.turn;
        self.moved = s.moved;
        self.explorer = s.explorer;
        self.active_target = s.active_target;
        self.kidnapped = s.kidnapped;
        self.blocked = s.blocked;
        self.captures = s.captures;
        self.progress = s.progress;
        self.blink = s.blink;
        for (k, f) in self.opts.kidnaps.iter_mut().zip(s.kidnap_frames) {
            k.frame = f;
        }
        self.noise_rng = s.rngs.pop().expect("two");
        self.control_rng = s.rngs.pop().expect("two");
        self.apply();
        self.sense();
        true
    }

    /// Continues at frame `seq`, later than the next one (a live run's restart; see
    /// [`crate::sim::Simulation::skip_to`]).
    pub fn skip_to(&mut self, seq: u64) {
        kidnap_skipped_now(&mut self.opts.kidnaps, self.seq, seq);
        // Blinkers due in the skipped slots change at the first one simulated.
        for b in &mut self.blink {
            b.1 = b.1.max(seq);
        }
        self.seq = self.seq.max(seq);
    }
}

/// A state read back by [`SinarSimulation::restore`], before it is taken.
struct Saved {
    seq: u64,
    pose: (f64, f64, f64),
    turn: f64,
    moved: bool,
    explorer: Explorer,
    active_target: usize,
    kidnapped: Option<usize>,
    blocked: u64,
    captures: u64,
    progress: Vec<Progress>,
    blink: Vec<(bool, u64)>,
    kidnap_frames: Vec<u64>,
    rngs: Vec<ChaCha8Rng>,
}

impl Saved {
    fn targets_fit(&self, targets: usize) -> bool {
        if targets == 0 {
            self.active_target == 0
        } else {
            self.active_target < targets
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::Kidnap;
    use std::collections::BTreeMap;
    use std::path::Path;

    fn world(name: &str) -> World {
        World::load(Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("worlds/{name}.toml")))
            .unwrap()
    }

    fn options(name: &str, seed: u64) -> SimOptions {
        let world = world(name);
        SimOptions {
            sensor_range: world.sensor_range,
            world,
            noise: Noise::Relative(NOISE_SD_DU / 300.0),
            frame_period_ns: 10_000_000,
            seed,
            kidnaps: vec![],
            frames: None,
        }
    }

    /// What a run of `n` iterations did: visits per point, events seen, frames per event.
    struct Tour {
        visits: BTreeMap<i32, u64>,
        events: BTreeMap<i32, u64>,
        blocked: u64,
        captures: u64,
        min_clearance: f64,
    }

    fn tour(name: &str, seed: u64, n: u64) -> Tour {
        let mut sim = SinarSimulation::new(options(name, seed)).unwrap();
        let mut t = Tour {
            visits: BTreeMap::new(),
            events: BTreeMap::new(),
            blocked: 0,
            captures: 0,
            min_clearance: f64::INFINITY,
        };
        for _ in 0..n {
            let f = sim.step_frame();
            let truth = f.truth.unwrap();
            *t.visits.entry(truth.location).or_default() += 1;
            *t.events.entry(truth.event).or_default() += 1;
            t.min_clearance = t.min_clearance.min(sim.clearance(truth.x, truth.y));
        }
        t.blocked = sim.blocked_iterations();
        t.captures = sim.captures();
        t
    }

    #[test]
    fn the_sensors_read_the_distance_to_a_wall_and_saturate_at_the_range() {
        let mut opts = options("e1", 1);
        opts.noise = Noise::Relative(0.0);
        let mut sim = SinarSimulation::new(opts).unwrap();
        // In the west half of the corridor (inner faces at y = ±0.1), 4 cm left of its middle
        // line, facing east along it: the side sensors (d0 right, d16 left) see the walls
        // 0.14 - 0.02 and 0.06 - 0.02 away; straight ahead (d8) the open gate (4 cm north of
        // the middle line) and, 75 cm off, the east target: beyond the distance sensor's range,
        // but the colour sensor sees the target yellow.
        sim.pose = (-0.3, 0.04, 0.0);
        sim.apply();
        sim.sense();
        assert!((sim.clean[0] - 0.12).abs() < 1e-9, "{:?}", sim.clean);
        assert!((sim.clean[16] - 0.04).abs() < 1e-9);
        assert_eq!(sim.clean[8], 0.3);
        assert_eq!((sim.seen[0], sim.seen[8]), (Seen::Obstacle, Seen::Target));
        // Noise of 60 d.u.: readings scatter around the distance by 0.06 m.
        let mut sim = SinarSimulation::new(options("e1", 2)).unwrap();
        let xs: Vec<f64> = (0..2000)
            .map(|_| {
                sim.pose = (-0.3, 0.04, 0.0);
                sim.apply();
                sim.sense();
                let z: f64 = sim.noise_rng.sample(StandardNormal);
                (sim.clean[0] + sim.noise_sd * z).clamp(0.0, sim.range)
            })
            .collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let sd = (xs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
        assert!(
            (mean - 0.12).abs() < 0.005 && (sd - 0.06).abs() < 0.005,
            "{mean} {sd}"
        );
    }

    #[test]
    fn a_target_is_seen_yellow_and_the_frame_has_17_ranges_and_the_turn() {
        let mut sim = SinarSimulation::new(options("e1", 3)).unwrap();
        sim.pose = (0.4, 0.0, 0.0); // facing the east target, 0.485 - 0.01 - 0.4 - 0.02 m ahead
        sim.apply();
        sim.sense();
        assert_eq!(sim.seen[8], Seen::Target);
        assert!((sim.clean[8] - (0.485 - 0.01 - 0.4 - 0.02)).abs() < 1e-9);
        let f = sim.step_frame();
        assert_eq!(
            (f.sensors.ranges().len(), f.sensors.actuators().len()),
            (17, 1)
        );
        assert!(f.sensors.actuators()[0].abs() <= 15f32.to_radians());
        assert!(f.sensors.ranges().iter().all(|r| (0.0..=0.3).contains(r)));
        sim.robot().check_frame(&f.sensors).unwrap();
    }

    #[test]
    fn it_explores_the_maze_without_touching_a_wall() {
        // The paper's 180,000 iterations (50 m of driving) on three seeds. In a maze without
        // loops the wall follower drives down every corridor: every run sees every cell.
        for seed in 1..=3 {
            let t = tour("e2", seed, 180_000);
            let least = t.visits.values().min().unwrap();
            eprintln!(
                "e2 seed {seed}, 180,000 iterations: {} of 64 points visited, fewest frames at one {least}, blocked {}",
                t.visits.len(),
                t.blocked
            );
            assert_eq!(t.visits.len(), 64, "seed {seed}: {:?}", t.visits);
            // No point holds the robot: the most visited has under 8 % of the frames.
            assert!(
                t.visits.values().all(|&n| n < 14_400),
                "seed {seed}: {:?}",
                t.visits
            );
            assert!(t.min_clearance >= 0.0);
            // It turns without moving (its way ahead touches a wall) in under 2 % of them.
            assert!(t.blocked < 3_600, "blocked {} iterations", t.blocked);
        }
    }

    #[test]
    fn in_e1_it_drives_the_corridor_captures_targets_and_passes_every_event() {
        let t = tour("e1", 1, 126_000);
        eprintln!(
            "e1, 126,000 iterations: events {:?}, captures {}, blocked {}",
            t.events, t.captures, t.blocked
        );
        assert!(t.captures >= 4, "{}", t.captures);
        for e in 0..4 {
            assert!(
                t.events.get(&e).copied().unwrap_or(0) > 1000,
                "{:?}",
                t.events
            );
        }
    }

    #[test]
    fn moving_obstacles_keep_to_their_paths_clear_of_walls_and_of_the_robot() {
        let mut sim = SinarSimulation::new(options("e2-moving", 4)).unwrap();
        let start: Vec<[f64; 2]> = (0..11).map(|i| sim.obstacle_position(i)).collect();
        let mut moved = [0.0f64; 11];
        for _ in 0..60_000 {
            let f = sim.step_frame();
            let t = f.truth.unwrap();
            for (i, m) in moved.iter_mut().enumerate() {
                let p = sim.obstacle_position(i);
                let r = 0.01;
                assert!(
                    sim.walls.iter().all(|w| w.distance(p[0], p[1]) >= r),
                    "obstacle {i} at {p:?} is in a wall"
                );
                assert!((p[0] - t.x).hypot(p[1] - t.y) >= r + SINAR_RADIUS_M);
                *m = m.max((p[0] - start[i][0]).hypot(p[1] - start[i][1]));
            }
            assert!(sim.clearance(t.x, t.y) >= 0.0);
        }
        // 600 s at 5 mm/s (3 m): each has driven the whole of its run of 25 or 12.5 cm (unless
        // the robot held it up).
        for (i, m) in moved.iter().enumerate() {
            assert!(
                *m > 0.99 * sim.lengths[i],
                "obstacle {i}: {m} of {}",
                sim.lengths[i]
            );
        }
    }

    #[test]
    fn the_bodies_message_puts_each_moving_body_where_the_simulation_has_it() {
        let mut sim = SinarSimulation::new(options("e2-moving", 4)).unwrap();
        for _ in 0..500 {
            let f = sim.step_frame();
            let b = sim.bodies(&f.sensors).expect("e2-moving has moving bodies");
            assert_eq!(
                (b.seq, b.stamp_ns, b.count),
                (f.sensors.seq, f.sensors.stamp_ns, 11)
            );
            for i in 0..11 {
                let [x, y] = sim.obstacle_position(i);
                assert_eq!((b.x[i], b.y[i], b.present[i]), (x as f32, y as f32, 1));
            }
            assert!(b.x[11..].iter().chain(&b.y[11..]).all(|v| *v == 0.0));
        }
        // e1: the blinker while it is there, the one target put out.
        let mut sim = SinarSimulation::new(options("e1", 2)).unwrap();
        let (mut blinker_seen, mut captures) = ([false; 2], 0);
        for _ in 0..30_000 {
            let f = sim.step_frame();
            let b = sim.bodies(&f.sensors).unwrap();
            assert_eq!(b.count, 3);
            assert_eq!(b.present[0] == 1, sim.blink[0].0);
            blinker_seen[b.present[0] as usize] = true;
            let target = [b.present[1], b.present[2]];
            let want = [
                (sim.active_target == 0) as u8,
                (sim.active_target == 1) as u8,
            ];
            assert_eq!(target, want);
            let home = sim.blinkers[0].home();
            assert_eq!((b.x[0], b.y[0]), (home.x as f32, home.y as f32));
            captures = sim.captures();
        }
        assert_eq!(blinker_seen, [true, true], "the blinker came and went");
        assert!(captures > 0, "a target was captured and the other put out");
        // A world without moving bodies has no message.
        let mut sim = SinarSimulation::new(options("e2", 1)).unwrap();
        let f = sim.step_frame();
        assert!(sim.bodies(&f.sensors).is_none());
    }

    #[test]
    fn a_restored_simulation_makes_the_same_frames_bit_for_bit() {
        for name in ["e1", "e2-moving"] {
            let mut opts = options(name, 5);
            opts.kidnaps = vec![Kidnap {
                frame: 7000,
                point: 1,
            }];
            let bits = |f: &SourceFrame| {
                let mut b = bytemuck::bytes_of(&f.sensors).to_vec();
                b.extend_from_slice(bytemuck::bytes_of(&f.truth.unwrap()));
                b
            };
            let mut a = SinarSimulation::new(opts.clone()).unwrap();
            let whole: Vec<Vec<u8>> = (0..10_000).map(|_| bits(&a.step_frame())).collect();
            let mut b = SinarSimulation::new(opts.clone()).unwrap();
            let mut frames: Vec<Vec<u8>> = (0..6_131).map(|_| bits(&b.step_frame())).collect();
            let mut w = StateWriter::new();
            b.save(&mut w);
            let mut c = SinarSimulation::new(opts.clone()).unwrap();
            assert!(c.restore(&mut StateReader::new(w.as_slice())));
            frames.extend((6_131..10_000).map(|_| bits(&c.step_frame())));
            assert!(frames == whole, "{name}: the restored run differs");
            assert!(!c.restore(&mut StateReader::new(&w.as_slice()[..40])));
            // Followed by more, or under another simulator's tag: not this state.
            let mut longer = w.as_slice().to_vec();
            longer.extend_from_slice(&[0; 8]);
            assert!(!c.restore(&mut StateReader::new(&longer)));
            let mut epuck = w.as_slice().to_vec();
            epuck[..8].copy_from_slice(b"epuck\0s1");
            assert!(!c.restore(&mut StateReader::new(&epuck)));
        }
        // Another world's state does not fit.
        let mut e2 = SinarSimulation::new(options("e2", 5)).unwrap();
        let mut w = StateWriter::new();
        SinarSimulation::new(options("e2-moving", 5))
            .unwrap()
            .save(&mut w);
        assert!(!e2.restore(&mut StateReader::new(w.as_slice())));
    }

    #[test]
    fn same_seed_same_frames_other_seed_other_frames() {
        let run = |seed| {
            let mut sim = SinarSimulation::new(options("e3", seed)).unwrap();
            (0..3000)
                .flat_map(|_| bytemuck::bytes_of(&sim.step_frame().sensors).to_vec())
                .collect::<Vec<u8>>()
        };
        assert_eq!(run(11), run(11));
        assert_ne!(run(11), run(12));
    }

    #[test]
    fn kidnapping_puts_it_on_the_point_and_flags_it_until_it_leaves() {
        let mut opts = options("e2", 6);
        let p = opts.world.point_index("20").unwrap();
        opts.kidnaps = vec![Kidnap {
            frame: 500,
            point: p,
        }];
        let mut sim = SinarSimulation::new(opts).unwrap();
        let frames: Vec<Truth> = (0..20_000)
            .map(|_| sim.step_frame().truth.unwrap())
            .collect();
        assert!(frames[..500].iter().all(|t| t.kidnapped == 0));
        assert_eq!((frames[500].kidnapped, frames[500].location), (1, p as i32));
        let end = frames[500..].iter().position(|t| t.kidnapped == 0).unwrap() + 500;
        assert!(frames[500..end].iter().all(|t| t.location == p as i32));
        assert_ne!(frames[end].location, p as i32);
    }

    #[test]
    fn the_twin_areas_of_e3_look_alike_and_the_rest_does_not() {
        let w = world("e3");
        assert_eq!(w.points.len(), 29);
        let mut sim = SinarSimulation::new(options("e3", 7)).unwrap();
        // The noise-free view from (x, y) at 32 headings.
        let mut views = |x: f64, y: f64| -> Vec<Vec<f64>> {
            (0..32)
                .map(|k| {
                    sim.pose = (x, y, k as f64 * std::f64::consts::PI / 16.0);
                    sim.apply();
                    sim.sense();
                    sim.clean.clone()
                })
                .collect()
        };
        // The share of rays that read the same, and the headings at which all 17 do.
        let alike = |a: &[Vec<f64>], b: &[Vec<f64>]| {
            let same = |x: &f64, y: &f64| (x - y).abs() < 1e-9;
            let rays = a
                .iter()
                .zip(b)
                .flat_map(|(u, v)| u.iter().zip(v).map(|(x, y)| same(x, y) as usize))
                .sum::<usize>() as f64
                / (32.0 * 17.0);
            let whole = a
                .iter()
                .zip(b)
                .filter(|(u, v)| u.iter().zip(v.iter()).all(|(x, y)| same(x, y)))
                .count();
            (rays, whole)
        };
        // The twin areas: 2 x 3 cells of 12.5 cm, the second 37.5 cm east of the first.
        let in_area = |x: f64, y: f64| (-0.26..-0.1).contains(&x) && (-0.14..0.14).contains(&y);
        let area: Vec<_> = w.points.iter().filter(|p| in_area(p.x, p.y)).collect();
        assert_eq!(area.len(), 5, "6 cells, one of them solid");
        for p in &area {
            let q = w
                .points
                .iter()
                .find(|q| (q.x - p.x - 0.375).abs() < 1e-9 && (q.y - p.y).abs() < 1e-9)
                .unwrap_or_else(|| panic!("point {} has no twin", p.name));
            let (rays, whole) = alike(&views(p.x, p.y), &views(q.x, q.y));
            // Measured: 78 to 94 % of the rays, all 17 at 9 to 14 of the 32 headings (the
            // rest see out of the area, where the two differ).
            assert!(
                rays >= 0.75 && whole >= 8,
                "{} / {}: {rays} {whole}",
                p.name,
                q.name
            );
            // Every other point looks less like it (at most 69 % and 6 headings measured).
            for o in w
                .points
                .iter()
                .filter(|o| o.name != p.name && o.name != q.name)
            {
                let (r, wh) = alike(&views(p.x, p.y), &views(o.x, o.y));
                assert!(r < rays && wh < whole, "{} / {}: {r} {wh}", p.name, o.name);
            }
        }
    }

    #[test]
    fn bad_worlds_are_refused_naming_the_body_and_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let worlds = Path::new(env!("CARGO_MANIFEST_DIR")).join("worlds");
        for f in ["e2-moving.xml", "sinar.xml", "epuck.xml", "p2.xml"] {
            std::fs::copy(worlds.join(f), dir.path().join(f)).unwrap();
        }
        let toml = std::fs::read_to_string(worlds.join("e2-moving.toml")).unwrap();
        let load = |text: &str| {
            let path = dir.path().join("bad.toml");
            std::fs::write(&path, text).unwrap();
            let world = World::load(&path).unwrap();
            SinarSimulation::new(SimOptions {
                world,
                ..options("e2-moving", 1)
            })
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
        };
        let with_path = |path: &str| {
            let mut lines: Vec<String> = toml.lines().map(str::to_string).collect();
            let at = lines.iter().position(|l| l == "body = \"mover1\"").unwrap() + 1;
            lines[at] = format!("path = {path}");
            lines.join("\n")
        };
        // A path that starts inside a wall (the outer west wall's inner face at x = -0.5).
        let e = load(&with_path("[[-0.495, 0.4375], [-0.3, 0.4375]]"));
        assert!(
            e.contains("obstacle[0] (body \"mover1\")") && e.contains("runs into a wall"),
            "{e}"
        );
        // A path that leaves the world.
        let e = load(&with_path("[[-0.8, 0.4375], [-0.45, 0.4375]]"));
        assert!(
            e.contains("mover1") && e.contains("leaves the world"),
            "{e}"
        );
        // A body that is not in the MJCF.
        let e = load(&toml.replacen("body = \"mover1\"", "body = \"ghost\"", 1));
        assert!(
            e.contains("obstacle \"ghost\"") && e.contains("no body named 'ghost'"),
            "{e}"
        );
        // The robot's own body named as an obstacle.
        let e = load(&toml.replacen("body = \"mover1\"", "body = \"sinar\"", 1));
        assert!(e.contains("\"sinar\" is the robot's"), "{e}");
        // A labelled point the robot cannot stand on (5 mm from the outer west wall).
        let first = toml
            .lines()
            .find(|l| l.starts_with("  { name = \"1\","))
            .unwrap();
        let e = load(&toml.replace(first, "  { name = \"1\", x = -0.4950, y = 0.4375 },"));
        assert!(
            e.contains("point \"1\" (index 0)") && e.contains("cannot stand there"),
            "{e}"
        );
        // Targets so near each other that one put back could appear on the robot.
        for f in ["e1.xml", "e1.toml"] {
            std::fs::copy(worlds.join(f), dir.path().join(f)).unwrap();
        }
        let xml = std::fs::read_to_string(worlds.join("e1.xml")).unwrap();
        let near = xml.replace(
            "<body name=\"target_west\" mocap=\"true\" pos=\"-0.4850 0 0.025\">",
            "<body name=\"target_west\" mocap=\"true\" pos=\"0.4450 0 0.025\">",
        );
        assert_ne!(near, xml);
        std::fs::write(dir.path().join("e1.xml"), near).unwrap();
        let e1 = std::fs::read_to_string(worlds.join("e1.toml")).unwrap();
        let e = load(&e1);
        assert!(
            e.contains("target[1]") && e.contains("could appear on it"),
            "{e}"
        );
        // A world whose MJCF holds the e-puck, not the SINAR robot.
        let e = load(
            toml.replace("mjcf = \"e2-moving.xml\"", "mjcf = \"p2.xml\"")
                .split("[[obstacle]]")
                .next()
                .unwrap(),
        );
        assert!(
            e.contains("no body named 'sinar'") && e.contains("sinar.xml"),
            "{e}"
        );
    }
}
