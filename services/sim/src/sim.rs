//! The simulation: MuJoCo physics of the e-puck in a world, producing one sensor frame and its
//! ground truth per frame period. Same options and seed give the same frames, bit for bit.

use crate::controller::PathFollower;
use crate::ir::{IrModel, Noise};
use crate::world::{RobotKind, World};
use crate::SimError;
use echoloc_mujoco::{Actuator, Data, Joint, Model, Sensor};
use echoloc_schemas::progress::{StateReader, StateWriter};
use echoloc_schemas::{FrameSource, Robot, SensorFrame, SourceFrame, Truth, NONE};

/// The e-puck's IR sensors.
const NUM_PROXIMITY: usize = 8;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// Names of the IR rangefinders every world's MJCF must have (through `epuck.xml`).
pub const SENSOR_NAMES: [&str; NUM_PROXIMITY] =
    ["ps0", "ps1", "ps2", "ps3", "ps4", "ps5", "ps6", "ps7"];

/// At frame `frame`, teleport the robot to point `point` (an index into the world's points).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Kidnap {
    /// Sequence number of the first frame sensed at the new place.
    pub frame: u64,
    /// Index of the point the robot is put on.
    pub point: usize,
}

/// Of the kidnappings planned in frames `from..to` (skipped by a live restart), the last
/// happens at `to` instead; the others are dropped by it (the robot ends where the last put it).
pub fn kidnap_skipped_now(kidnaps: &mut [Kidnap], from: u64, to: u64) {
    if let Some(k) = kidnaps.iter_mut().rfind(|k| (from..to).contains(&k.frame)) {
        k.frame = to;
    }
}

/// Writes a generator's seed, stream and position: [`restore_rng`] gives it back, to continue
/// with the same numbers.
pub fn save_rng(w: &mut StateWriter, rng: &ChaCha8Rng) {
    let pos = rng.get_word_pos();
    w.bytes(&rng.get_seed())
        .u64(rng.get_stream())
        .u64(pos as u64)
        .u64((pos >> 64) as u64);
}

/// The first word of an e-puck simulation's saved state and of its version: another
/// simulator's state, or this one's from a build with another layout, is refused by it.
const STATE_TAG: u64 = u64::from_le_bytes(*b"epuck\0s1");

/// Reads a generator [`save_rng`] wrote; `None` if it is not one.
pub fn restore_rng(r: &mut StateReader) -> Option<ChaCha8Rng> {
    let seed: [u8; 32] = r.bytes()?.try_into().ok()?;
    let stream = r.u64()?;
    let pos = r.u64()? as u128 | ((r.u64()? as u128) << 64);
    let mut rng = ChaCha8Rng::from_seed(seed);
    rng.set_stream(stream);
    rng.set_word_pos(pos);
    Some(rng)
}

/// What a simulation is made of.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// The world.
    pub world: World,
    /// IR range, m.
    pub sensor_range: f64,
    /// IR noise.
    pub noise: Noise,
    /// Time between frames, ns (a multiple of the physics timestep).
    pub frame_period_ns: u64,
    /// Seed of the controller's choices and the sensor noise.
    pub seed: u64,
    /// Kidnappings, by frame.
    pub kidnaps: Vec<Kidnap>,
    /// Frames to produce; `None` runs until stopped.
    pub frames: Option<u64>,
}

/// Cached model indices of the e-puck.
struct Handles {
    base: Joint,
    wheels: [Joint; 2],
    motors: [Actuator; 2],
    rays: [Sensor; NUM_PROXIMITY],
}

/// A running simulation.
pub struct Simulation {
    opts: SimOptions,
    ir: IrModel,
    data: Data,
    robot: Handles,
    description: Robot,
    steps_per_frame: u64,
    follower: PathFollower,
    control_rng: ChaCha8Rng,
    noise_rng: ChaCha8Rng,
    seq: u64,
    kidnapped: bool,
    physics_steps: u64,
}

fn mujoco_err(path: &std::path::Path) -> impl Fn(echoloc_mujoco::Error) -> SimError + '_ {
    move |source| SimError::Mujoco {
        path: path.to_path_buf(),
        source,
    }
}

/// The e-puck's chassis radius, m (the `chassis` cylinder of epuck.xml).
const BODY_RADIUS: f64 = 0.0355;
/// Rays cast around each labelled point to find the walls (every 5°).
const POINT_RAYS: usize = 72;
/// Their height above the floor, m: inside the walls' 5 cm, above the floor.
const POINT_RAY_HEIGHT: f64 = 0.02;

/// Refuses a world whose labelled points the robot cannot stand on: inside a wall or an
/// obstacle, outside the arena's walls (a ray from the point meets no wall: the run would drive
/// toward it and never get there) or nearer a wall or an obstacle than the robot's radius. The world file alone cannot tell; its
/// MJCF can.
fn check_points(model: &Arc<Model>, world: &World) -> Result<(), SimError> {
    let mut data = Data::new(model).map_err(mujoco_err(&world.mjcf_path))?;
    data.forward();
    let geoms = model.static_geoms().map_err(mujoco_err(&world.mjcf_path))?;
    for (i, p) in world.points.iter().enumerate() {
        // Inside an obstacle, rays leave through its far faces and can all be long.
        let at = [p.x, p.y, POINT_RAY_HEIGHT];
        if let Some(g) = geoms.iter().find(|g| g.contains(at) == Some(true)) {
            return Err(SimError::World(crate::world::WorldError::Invalid {
                path: world.metadata_path.clone(),
                field: format!("point \"{}\" (index {i})", p.name),
                message: format!(
                    "at ({}, {}) is inside geom \"{}\" of {}: the robot cannot stand there",
                    p.x,
                    p.y,
                    g.name,
                    world.mjcf_path.display()
                ),
            }));
        }
        let mut nearest = (f64::INFINITY, 0.0);
        for k in 0..POINT_RAYS {
            let angle = k as f64 * std::f64::consts::TAU / POINT_RAYS as f64;
            let dir = [angle.cos(), angle.sin(), 0.0];
            let invalid = |message: String| {
                SimError::World(crate::world::WorldError::Invalid {
                    path: world.metadata_path.clone(),
                    field: format!("point \"{}\" (index {i})", p.name),
                    message,
                })
            };
            match data.ray_static([p.x, p.y, POINT_RAY_HEIGHT], dir) {
                None => {
                    return Err(invalid(format!(
                        "at ({}, {}) is outside the arena's walls in {}: a ray from it toward \
                         {:.0}° meets no wall",
                        p.x,
                        p.y,
                        world.mjcf_path.display(),
                        angle.to_degrees()
                    )))
                }
                Some(d) if d < nearest.0 => nearest = (d, angle),
                Some(_) => {}
            }
        }
        if nearest.0 < BODY_RADIUS {
            return Err(SimError::World(crate::world::WorldError::Invalid {
                path: world.metadata_path.clone(),
                field: format!("point \"{}\" (index {i})", p.name),
                message: format!(
                    "at ({}, {}) is {:.1} cm from a wall or obstacle of {} (toward {:.0}°): the \
                     robot, {:.1} cm in radius, cannot stand there",
                    p.x,
                    p.y,
                    100.0 * nearest.0,
                    world.mjcf_path.display(),
                    nearest.1.to_degrees(),
                    100.0 * BODY_RADIUS
                ),
            }));
        }
    }
    Ok(())
}

impl Simulation {
    /// Loads the world's MJCF and places the robot at the world's start point.
    pub fn new(mut opts: SimOptions) -> Result<Simulation, SimError> {
        let Some(toward) = opts
            .world
            .start_toward
            .filter(|_| opts.world.robot == RobotKind::Epuck)
        else {
            return Err(SimError::Config {
                field: "world".into(),
                message: format!(
                    "{} is a world for robot {}, not the e-puck",
                    opts.world.metadata_path.display(),
                    opts.world.robot.name()
                ),
            });
        };
        let mjcf = opts.world.mjcf_path.clone();
        let err = mujoco_err(&mjcf);
        let model = Arc::new(Model::from_file(&mjcf).map_err(&err)?);
        let robot = Handles {
            base: model.joint("base").map_err(&err)?,
            wheels: [
                model.joint("left_wheel").map_err(&err)?,
                model.joint("right_wheel").map_err(&err)?,
            ],
            motors: [
                model.actuator("left_motor").map_err(&err)?,
                model.actuator("right_motor").map_err(&err)?,
            ],
            rays: {
                let mut rays = Vec::with_capacity(NUM_PROXIMITY);
                for name in SENSOR_NAMES {
                    rays.push(model.sensor(name).map_err(&err)?);
                }
                rays.try_into().expect("8 sensors")
            },
        };
        check_points(&model, &opts.world)?;
        let timestep_ns = (model.timestep() * 1e9).round() as u64;
        if timestep_ns == 0
            || opts.frame_period_ns == 0
            || !opts.frame_period_ns.is_multiple_of(timestep_ns)
        {
            return Err(SimError::Config {
                field: "frame-period".into(),
                message: format!(
                    "{} ns is not a positive multiple of the physics timestep of {} ({timestep_ns} ns)",
                    opts.frame_period_ns,
                    opts.world.mjcf_path.display()
                ),
            });
        }
        for k in &opts.kidnaps {
            if k.point >= opts.world.points.len() {
                return Err(SimError::Config {
                    field: "kidnap".into(),
                    message: format!("point index {} is not in the world", k.point),
                });
            }
        }
        opts.kidnaps.sort_by_key(|k| k.frame);
        let data = Data::new(&model).map_err(&err)?;
        let mut control_rng = ChaCha8Rng::seed_from_u64(opts.seed);
        control_rng.set_stream(1);
        let mut noise_rng = ChaCha8Rng::seed_from_u64(opts.seed);
        noise_rng.set_stream(2);
        let world = &opts.world;
        let description = (opts.world.robot)
            .description(opts.sensor_range)
            .map_err(|e| SimError::Config {
                field: "sensor-range".into(),
                message: e.to_string(),
            })?;
        let mut sim = Simulation {
            description,
            ir: IrModel::new(opts.sensor_range, opts.noise),
            data,
            robot,
            steps_per_frame: opts.frame_period_ns / timestep_ns,
            follower: PathFollower::new(world.start, toward),
            control_rng,
            noise_rng,
            seq: 0,
            kidnapped: false,
            physics_steps: 0,
            opts,
        };
        let (from, to) = (
            world_point(&sim, sim.opts.world.start),
            world_point(&sim, toward),
        );
        sim.place(from, (to.1 - from.1).atan2(to.0 - from.0));
        Ok(sim)
    }

    /// The robot simulated, as its frames describe it.
    pub fn robot(&self) -> &Robot {
        &self.description
    }

    /// The world simulated.
    pub fn world(&self) -> &World {
        &self.opts.world
    }

    /// MuJoCo steps taken so far.
    pub fn physics_steps(&self) -> u64 {
        self.physics_steps
    }

    /// Time between frames, ns of simulated time.
    pub fn frame_period_ns(&self) -> u64 {
        self.opts.frame_period_ns
    }

    /// MuJoCo steps per frame.
    pub fn steps_per_frame(&self) -> u64 {
        self.steps_per_frame
    }

    /// How often MuJoCo reported an instability (should stay 0).
    pub fn instability_warnings(&self) -> i32 {
        self.data.instability_warnings()
    }

    /// Puts the robot, at rest, at (x, y) with `heading`.
    fn place(&mut self, (x, y): (f64, f64), heading: f64) {
        self.data.reset();
        let q = self.robot.base.qpos_adr;
        let qpos = self.data.qpos_mut();
        qpos[q] = x;
        qpos[q + 1] = y;
        qpos[q + 2] = 0.0;
        qpos[q + 3] = (heading / 2.0).cos();
        qpos[q + 4] = 0.0;
        qpos[q + 5] = 0.0;
        qpos[q + 6] = (heading / 2.0).sin();
        self.data.qvel_mut().fill(0.0);
        self.data.forward();
    }

    /// Robot pose: x, y (m), heading (rad).
    pub fn pose(&self) -> (f64, f64, f64) {
        let q = &self.data.qpos()[self.robot.base.qpos_adr..];
        let (w, x, y, z) = (q[3], q[4], q[5], q[6]);
        let heading = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        (q[0], q[1], heading)
    }

    /// Distance each IR ray travels to an obstacle, m; `None` when it hits nothing.
    pub fn ray_distances(&self) -> [Option<f64>; NUM_PROXIMITY] {
        self.robot.rays.map(|s| {
            let d = self.data.sensor(s)[0];
            (d >= 0.0).then_some(d)
        })
    }

    /// Measured wheel speeds, rad/s, [left, right].
    pub fn wheel_speeds(&self) -> [f64; 2] {
        self.robot.wheels.map(|j| self.data.qvel()[j.qvel_adr])
    }

    /// Linear speed along the heading, m/s.
    pub fn linear_speed(&self) -> f64 {
        let v = &self.data.qvel()[self.robot.base.qvel_adr..];
        let (_, _, h) = self.pose();
        v[0] * h.cos() + v[1] * h.sin()
    }

    /// Commands the wheels (rad/s) and advances `steps` physics steps, then recomputes sensors
    /// for the final state.
    pub fn drive(&mut self, wheels: [f64; 2], steps: u64) {
        let ctrl = self.data.ctrl_mut();
        ctrl[self.robot.motors[0].0] = wheels[0];
        ctrl[self.robot.motors[1].0] = wheels[1];
        for _ in 0..steps {
            self.data.step();
        }
        self.physics_steps += steps;
        self.data.forward();
    }

    /// The `seq` of the next frame.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    /// Everything the next frame depends on: `seq`, the kidnapped flag, the walk on the graph,
    /// both random generators (seed, stream, position) and MuJoCo's state. A simulation of the
    /// same options that [`Simulation::restore`]s it makes the same frames from there, bit for
    /// bit, as this one would.
    pub fn save(&self, w: &mut StateWriter) {
        w.u64(STATE_TAG)
            .u64(self.seq)
            .u64(self.kidnapped as u64)
            .u64(self.physics_steps)
            .u64(self.follower.from() as u64)
            .u64(self.follower.target() as u64);
        save_rng(w, &self.control_rng);
        save_rng(w, &self.noise_rng);
        let state = self.data.state();
        w.u64(state.len() as u64);
        for v in state {
            w.f64(v);
        }
    }

    /// Continues from a [`Simulation::save`]d state; `false` (nothing changed) if it is not a
    /// state of this world's model and graph.
    pub fn restore(&mut self, r: &mut StateReader) -> bool {
        let mut parse = || -> Option<_> {
            (r.u64()? == STATE_TAG).then_some(())?;
            let (seq, kidnapped, steps) = (r.u64()?, r.u64()? != 0, r.u64()?);
            let (from, target) = (r.u64()? as usize, r.u64()? as usize);
            let points = self.opts.world.points.len();
            if from >= points || target >= points {
                return None;
            }
            let rngs = vec![restore_rng(r)?, restore_rng(r)?];
            let n = r.u64()? as usize;
            let mut state = Vec::with_capacity(n.min(1 << 20));
            for _ in 0..n {
                state.push(r.f64()?);
            }
            r.is_at_end().then_some(())?;
            Some((seq, kidnapped, steps, from, target, rngs, state))
        };
        let Some((seq, kidnapped, steps, from, target, mut rngs, state)) = parse() else {
            return false;
        };
        if self.data.set_state(&state).is_err() {
            return false;
        }
        self.noise_rng = rngs.pop().expect("two");
        self.control_rng = rngs.pop().expect("two");
        self.seq = seq;
        self.kidnapped = kidnapped;
        self.physics_steps = steps;
        self.follower = PathFollower::new(from, target);
        true
    }

    /// Continues at frame `seq`, later than the next one (a live run's restart: the slots in
    /// between went by while no simulator ran). The robot goes on from where it was; a
    /// kidnapping planned in the skipped frames happens now.
    pub fn skip_to(&mut self, seq: u64) {
        kidnap_skipped_now(&mut self.opts.kidnaps, self.seq, seq);
        self.seq = self.seq.max(seq);
    }

    /// Simulates one frame period and returns what the robot sensed at its end.
    pub fn step_frame(&mut self) -> SourceFrame {
        let seq = self.seq;
        if let Some(k) = self.opts.kidnaps.iter().find(|k| k.frame == seq).copied() {
            let p = world_point(self, k.point);
            self.follower
                .restart_at(&self.opts.world, k.point, &mut self.control_rng);
            let t = world_point(self, self.follower.target());
            self.place(p, (t.1 - p.1).atan2(t.0 - p.0));
            self.kidnapped = true;
        }
        let clearance = self
            .ray_distances()
            .iter()
            .flatten()
            .fold(f64::INFINITY, |a, &d| a.min(d));
        let (wheels, reached) = self.follower.control(
            &self.opts.world,
            self.pose(),
            clearance,
            &mut self.control_rng,
        );
        if reached {
            self.kidnapped = false;
        }
        self.drive(wheels, self.steps_per_frame);

        let stamp_ns = (seq + 1) * self.opts.frame_period_ns;
        let rays = self.ray_distances();
        let mut proximity = [0.0f32; NUM_PROXIMITY];
        for (p, d) in proximity.iter_mut().zip(rays) {
            *p = self.ir.proximity(d, &mut self.noise_rng);
        }
        let [l, r] = self.wheel_speeds();
        let (x, y, heading) = self.pose();
        let world = &self.opts.world;
        let label = |v: Option<usize>| v.map_or(NONE, |i| i as i32);
        let frame = SourceFrame {
            sensors: SensorFrame::new(seq, stamp_ns, &proximity, &[l as f32, r as f32]),
            truth: Some(Truth {
                seq,
                stamp_ns,
                x,
                y,
                heading,
                linear_speed: self.linear_speed(),
                event: label(world.event_at(x, y, heading)),
                location: world.nearest_point(x, y) as i32,
                room: label(world.room_at(x, y)),
                kidnapped: self.kidnapped as u8,
                reserved: [0; 3],
            }),
        };
        self.seq += 1;
        frame
    }
}

fn world_point(sim: &Simulation, i: usize) -> (f64, f64) {
    let p = &sim.opts.world.points[i];
    (p.x, p.y)
}

impl FrameSource for Simulation {
    type Error = SimError;

    fn start(&mut self) -> Result<(), SimError> {
        Ok(())
    }

    fn next(&mut self) -> Result<Option<SourceFrame>, SimError> {
        if self.opts.frames.is_some_and(|n| self.seq >= n) {
            return Ok(None);
        }
        Ok(Some(self.step_frame()))
    }

    fn stop(&mut self) -> Result<(), SimError> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::{wheel_speeds, WHEEL_RADIUS};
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
            noise: Noise::Relative(0.3),
            frame_period_ns: 32_000_000,
            seed,
            kidnaps: vec![],
            frames: None,
        }
    }

    /// p2 with one point moved to (x, y), written beside a temporary copy of its metadata.
    fn p2_with_point_3_at(dir: &Path, x: f64, y: f64) -> World {
        let worlds = Path::new(env!("CARGO_MANIFEST_DIR")).join("worlds");
        let text = std::fs::read_to_string(worlds.join("p2.toml")).unwrap();
        let mjcf = worlds.join("p2.xml").canonicalize().unwrap();
        let text = text
            .replace(
                "mjcf = \"p2.xml\"",
                &format!("mjcf = {:?}", mjcf.to_str().unwrap()),
            )
            .replace(
                "{ name = \"3\", x = -0.3000, y = 0.4650 }",
                &format!("{{ name = \"3\", x = {x:.4}, y = {y:.4} }}"),
            );
        let path = dir.join("moved.toml");
        std::fs::write(&path, text).unwrap();
        World::load(&path).unwrap()
    }

    #[test]
    fn a_point_outside_the_walls_or_too_near_one_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let with = |x, y| {
            let world = p2_with_point_3_at(dir.path(), x, y);
            SimOptions {
                world,
                ..options("p2", 1)
            }
        };
        // Outside the outer wall (its inner face at y = 0.60).
        let e = Simulation::new(with(-0.3, 0.75)).err().unwrap().to_string();
        assert!(
            e.contains("moved.toml")
                && e.contains("point \"3\"")
                && e.contains("outside the arena"),
            "{e}"
        );
        // Inside, 2 cm from the outer wall: the robot's body does not fit.
        let e = Simulation::new(with(-0.3, 0.58)).err().unwrap().to_string();
        assert!(
            e.contains("2.0 cm from a wall") && e.contains("cannot stand there"),
            "{e}"
        );
        // Where it was: accepted.
        assert!(Simulation::new(with(-0.3, 0.465)).is_ok());
    }

    #[test]
    fn a_point_inside_a_wide_obstacle_is_refused_naming_the_obstacle() {
        // Room 3's box grown to 16 cm a side: from its centre every ray leaves it 8 cm away,
        // farther than the robot's radius, so only the point-in-solid test can tell.
        let dir = tempfile::tempdir().unwrap();
        let worlds = Path::new(env!("CARGO_MANIFEST_DIR")).join("worlds");
        let xml = std::fs::read_to_string(worlds.join("p2.xml")).unwrap();
        let grown = r#"pos="-0.3000 -0.3750 0.0250" size="0.0800 0.0800 0.0250""#;
        let xml = xml.replace(
            r#"pos="-0.3000 -0.3750 0.0250" size="0.0300 0.0300 0.0250""#,
            grown,
        );
        assert!(xml.contains(grown));
        // MuJoCo resolves the robot's <include> beside the file.
        std::fs::copy(worlds.join("epuck.xml"), dir.path().join("epuck.xml")).unwrap();
        let mjcf = dir.path().join("wide.xml");
        std::fs::write(&mjcf, xml).unwrap();
        let mut world = p2_with_point_3_at(dir.path(), -0.3, -0.375);
        world.mjcf_path = mjcf;
        let e = Simulation::new(SimOptions {
            world,
            ..options("p2", 1)
        })
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains("point \"3\"")
                && e.contains("inside geom \"box_room3\"")
                && e.contains("wide.xml"),
            "{e}"
        );
    }

    #[test]
    fn commanded_wheel_speed_gives_the_expected_linear_speed() {
        let mut sim = Simulation::new(options("p2", 1)).unwrap();
        // Room 1 is open for 40 cm north of (-0.3, 0.1): drive there, facing north.
        for v in [0.0063, 0.0125, 0.03, 0.1] {
            sim.place((-0.3, 0.1), std::f64::consts::FRAC_PI_2);
            let w = wheel_speeds(v, 0.0);
            sim.drive(w, 250); // 0.5 s to reach speed
            let (_, y0, _) = sim.pose();
            sim.drive(w, 500); // 1 s at speed
            let (x1, y1, h1) = sim.pose();
            let measured = y1 - y0;
            assert!(
                (measured / v - 1.0).abs() < 0.03,
                "{v} m/s commanded, {measured} m/s measured"
            );
            assert!((x1 + 0.3).abs() < 0.002, "drifted sideways to {x1}");
            assert!((h1 - std::f64::consts::FRAC_PI_2).abs() < 0.02);
            let [l, r] = sim.wheel_speeds();
            assert!((l * WHEEL_RADIUS / v - 1.0).abs() < 0.03 && (r - l).abs() < 0.05 * l);
            assert!((sim.linear_speed() / v - 1.0).abs() < 0.03);
        }
        assert_eq!(sim.instability_warnings(), 0);
    }

    #[test]
    fn an_ir_sensor_facing_a_wall_reads_the_calibrated_value() {
        let mut opts = options("p2", 2);
        opts.noise = Noise::Relative(0.0);
        let mut sim = Simulation::new(opts).unwrap();
        let ir = IrModel::new(0.15, Noise::Relative(0.0));
        // Facing the east outer wall of room 2 (inner face x = 0.60) squarely. ps0 sits at
        // (30, -10) mm looking 17.2 degrees right, ps7 mirrors it: both see the wall along their
        // rays at (0.60 - 0.03 - x) / cos(17.2 deg).
        for x in [0.50, 0.54, 0.565] {
            sim.place((x, 0.30), 0.0);
            let d = sim.ray_distances();
            let expected = (0.60 - 0.030 - x) / 17.2f64.to_radians().cos();
            for i in [0, 7] {
                let got = d[i].unwrap();
                assert!(
                    (got - expected).abs() < 2e-4,
                    "ps{i} at x={x}: {got} vs {expected}"
                );
            }
            let (f, d) = sim.step_frame_without_control();
            let want = ir.raw(d[0]) / 4095.0;
            assert!(
                (f.ranges()[0] as f64 - want).abs() < 1e-6,
                "{} vs {want}",
                f.ranges()[0]
            );
            assert!(f.ranges()[0] > 0.0);
        }
        // With 30 % noise, readings scatter around the calibrated value by about 30 %.
        let mut sim = Simulation::new(options("p2", 3)).unwrap();
        sim.place((0.54, 0.30), 0.0);
        let clean = ir.raw(sim.ray_distances()[0]) / 4095.0;
        let n = 400;
        let xs: Vec<f64> = (0..n)
            .map(|_| sim.step_frame_without_control().0.ranges()[0] as f64)
            .collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let sd = (xs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        assert!((mean / clean - 1.0).abs() < 0.06, "mean {mean} vs {clean}");
        assert!(
            (sd / clean - 0.3).abs() < 0.05,
            "relative sd {}",
            sd / clean
        );
    }

    #[test]
    fn nothing_in_range_reads_zero() {
        let mut sim = Simulation::new(options("p2", 4)).unwrap();
        // Centre of room 1's open area, facing any way: every wall is farther than 15 cm.
        sim.place((-0.30, 0.30), 0.3);
        let (f, d) = sim.step_frame_without_control();
        assert_eq!(f.ranges(), [0.0; 8]);
        assert!(d.iter().all(|d| d.is_none_or(|d| d > 0.15)), "{d:?}");
    }

    #[test]
    fn labels_follow_the_pose() {
        let mut sim = Simulation::new(options("p1", 5)).unwrap();
        // At the north bump, eastbound: event 1, nearest point T-2, west room.
        sim.place((-0.26, 0.18), 0.0);
        let t = sim.step_frame().truth.unwrap();
        assert_eq!(t.event, 0);
        assert_eq!(sim.world().points[t.location as usize].name, "T-2");
        assert_eq!(t.room, 0);
        // Westbound there: no event.
        sim.place((-0.26, 0.18), std::f64::consts::PI);
        assert_eq!(sim.step_frame().truth.unwrap().event, NONE);
        // The middle of the top corridor: no event, point T0, east room.
        sim.place((0.0, 0.18), 0.0);
        let t = sim.step_frame().truth.unwrap();
        assert_eq!((t.event, t.room), (NONE, 1));
        assert_eq!(sim.world().points[t.location as usize].name, "T0");
    }

    #[test]
    fn frames_come_at_the_frame_period_and_the_robot_moves_along_its_path() {
        let mut opts = options("p2", 6);
        opts.frames = Some(1000);
        let mut sim = Simulation::new(opts).unwrap();
        let mut n = 0;
        let mut last = None;
        let mut visited = std::collections::BTreeSet::new();
        while let Some(f) = sim.next().unwrap() {
            assert_eq!(f.sensors.seq, n);
            assert_eq!(f.sensors.stamp_ns, (n + 1) * 32_000_000);
            let t = f.truth.unwrap();
            assert_eq!((t.seq, t.stamp_ns), (f.sensors.seq, f.sensors.stamp_ns));
            assert!(f.sensors.ranges().iter().all(|p| (0.0..=1.0).contains(p)));
            // 3 cm/s top speed, plus the velocity servo's overshoot when it speeds up.
            assert!(t.linear_speed <= 0.036, "{}", t.linear_speed);
            visited.insert(t.location);
            last = Some(t);
            n += 1;
        }
        assert_eq!(n, 1000);
        assert_eq!(sim.physics_steps(), 16_000);
        // 32 s at up to 3 cm/s: the robot has left point 1 and passed point 2.
        let t = last.unwrap();
        assert!(visited.len() >= 2, "{visited:?}");
        assert!(t.y > 0.25, "{t:?}");
        assert_eq!(sim.instability_warnings(), 0);
    }

    #[test]
    fn a_restored_simulation_makes_the_same_frames_bit_for_bit() {
        let mut opts = options("p2", 5);
        opts.kidnaps = vec![Kidnap {
            frame: 700,
            point: 3,
        }];
        let mut a = Simulation::new(opts.clone()).unwrap();
        let whole: Vec<SourceFrame> = (0..1000).map(|_| a.step_frame()).collect();
        let mut b = Simulation::new(opts.clone()).unwrap();
        let mut frames: Vec<SourceFrame> = (0..613).map(|_| b.step_frame()).collect();
        let mut w = StateWriter::new();
        b.save(&mut w);
        // A new process: a fresh simulation of the same options, given the saved state.
        let mut c = Simulation::new(opts.clone()).unwrap();
        assert!(c.restore(&mut StateReader::new(w.as_slice())));
        assert_eq!(c.next_seq(), 613);
        frames.extend((613..1000).map(|_| c.step_frame()));
        if let Some(i) = (0..1000).find(|&i| frames[i] != whole[i]) {
            panic!("frame {i} differs:\n{:?}\n{:?}", frames[i], whole[i]);
        }
        // Another world's state does not fit; nor one followed by more bytes.
        let mut other = Simulation::new(options("p1", 5)).unwrap();
        assert!(!other.restore(&mut StateReader::new(w.as_slice())));
        let mut longer = w.as_slice().to_vec();
        longer.extend_from_slice(&[0; 8]);
        assert!(!c.restore(&mut StateReader::new(&longer)));
        assert!(!c.restore(&mut StateReader::new(&w.as_slice()[..40])));
    }

    #[test]
    fn same_seed_same_frames_other_seed_other_frames() {
        let run = |seed| {
            let mut opts = options("p1", seed);
            opts.frames = Some(300);
            let mut sim = Simulation::new(opts).unwrap();
            let mut out = vec![];
            while let Some(f) = sim.next().unwrap() {
                out.push(f);
            }
            out
        };
        let (a, b, c) = (run(11), run(11), run(12));
        let bits = |v: &[SourceFrame]| -> Vec<u8> {
            v.iter()
                .flat_map(|f| {
                    let mut b = bytemuck::bytes_of(&f.sensors).to_vec();
                    b.extend_from_slice(bytemuck::bytes_of(&f.truth.unwrap()));
                    b
                })
                .collect()
        };
        assert_eq!(bits(&a), bits(&b));
        assert_ne!(bits(&a), bits(&c));
    }

    #[test]
    fn kidnapping_teleports_and_flags_until_the_next_point() {
        let mut opts = options("p2", 7);
        let target = opts.world.point_index("20").unwrap();
        opts.kidnaps = vec![Kidnap {
            frame: 50,
            point: target,
        }];
        opts.frames = Some(2000);
        let mut sim = Simulation::new(opts).unwrap();
        let mut frames = vec![];
        while let Some(f) = sim.next().unwrap() {
            frames.push(f.truth.unwrap());
        }
        assert!(frames[..50].iter().all(|t| t.kidnapped == 0));
        let k = frames[50];
        assert_eq!(k.kidnapped, 1);
        assert_eq!(sim.world().points[k.location as usize].name, "20");
        assert!(
            (k.x + 0.1125).abs() < 0.01 && (k.y + 0.30).abs() < 0.01,
            "{k:?}"
        );
        assert!(
            frames[49].y > 0.05,
            "before the kidnap the robot was in room 1"
        );
        let end = frames[50..]
            .iter()
            .position(|t| t.kidnapped == 0)
            .expect("flag ends")
            + 50;
        assert!(end > 51, "flag lasts until the next point");
        assert!(frames[end..].iter().all(|t| t.kidnapped == 0));
    }

    #[test]
    fn a_period_that_is_not_a_multiple_of_the_timestep_is_refused() {
        let mut opts = options("p1", 1);
        opts.frame_period_ns = 33_000_000;
        let e = Simulation::new(opts).err().unwrap().to_string();
        assert!(e.contains("frame-period") && e.contains("p1.xml"), "{e}");
    }

    impl Simulation {
        /// A frame with the wheels stopped, and the ray distances it was sensed from.
        fn step_frame_without_control(&mut self) -> (SensorFrame, [Option<f64>; NUM_PROXIMITY]) {
            self.drive([0.0, 0.0], 1);
            let rays = self.ray_distances();
            let mut proximity = [0.0f32; NUM_PROXIMITY];
            for (p, d) in proximity.iter_mut().zip(rays) {
                *p = self.ir.proximity(d, &mut self.noise_rng);
            }
            let frame = SensorFrame::new(0, 0, &proximity, &[0.0, 0.0]);
            (frame, rays)
        }
    }
}
