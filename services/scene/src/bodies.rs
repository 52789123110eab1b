//! The world's moving bodies (its moving and blinking obstacles and its targets) as Foxglove
//! draws them: each body's geoms from the MJCF, where an `echoloc/bodies` message puts them.
//! The recorder and the live view draw the same bytes from the same messages.
//!
//! A body is drawn again when it has moved [`REDRAW_MOVE_M`] or turned [`REDRAW_TURN_RAD`]
//! since it was last drawn, or appeared or gone: the SINAR worlds' obstacles move 0.05 mm per
//! 10 ms iteration, and a drawing per iteration would be most of a recording. The raw
//! `echoloc/bodies` messages beside the drawing keep every iteration's poses exactly.

use crate::foxglove::{Color, Entity, Pose, SceneUpdate};
use crate::{draw_geom, SceneError, FRAME};
use echoloc_mujoco::{GeomShape, Model};
use echoloc_schemas::Bodies;
use echoloc_world::World;

/// The topic of the moving bodies' drawing (entity [`ENTITY`]).
pub const BODIES_TOPIC: &str = "/world/bodies";

/// The id of the entity that draws every moving body.
pub const ENTITY: &str = "world/bodies";

/// A body is drawn again once it is this far from where it was last drawn, m (a tenth of the
/// SINAR worlds' 2 cm obstacles).
pub const REDRAW_MOVE_M: f64 = 0.002;

/// A body is drawn again once it has turned this much since it was last drawn, rad (1.15°).
pub const REDRAW_TURN_RAD: f64 = 0.02;

/// One geom of a moving body, in the body's frame.
#[derive(Debug, Clone, PartialEq)]
struct BodyGeom {
    shape: GeomShape,
    size: [f64; 3],
    pos: [f64; 3],
    quat: [f64; 4],
    color: Color,
}

/// A moving body: its name, its height in the MJCF (the messages give x, y and yaw) and geoms.
#[derive(Debug, Clone, PartialEq)]
struct Body {
    name: String,
    z: f64,
    geoms: Vec<BodyGeom>,
}

/// How a world's moving bodies are drawn, and what was drawn last.
#[derive(Debug, Clone, PartialEq)]
pub struct MovingBodies {
    world: String,
    bodies: Vec<Body>,
    drawn: Option<Bodies>,
}

/// `q` (w, x, y, z) turned first by `yaw` about z: a body's yaw applied to its geom's
/// orientation in the body frame.
fn yawed(yaw: f64, q: [f64; 4]) -> [f64; 4] {
    let (s, c) = (yaw / 2.0).sin_cos();
    let [w, x, y, z] = q;
    [c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w]
}

impl MovingBodies {
    /// The moving bodies of `world`, in the order of `echoloc/bodies`, each with its geoms as
    /// MuJoCo compiles them.
    pub fn of(world: &World) -> Result<MovingBodies, SceneError> {
        let err = |source| SceneError::Model {
            world: world.name.clone(),
            mjcf: world.mjcf_path.clone(),
            source,
        };
        let mut bodies = Vec::new();
        if world.moving_bodies().next().is_some() {
            let model = Model::from_file(&world.mjcf_path).map_err(err)?;
            for name in world.moving_bodies() {
                let b = model.mocap_body(name).map_err(err)?;
                let geoms = b
                    .geoms
                    .iter()
                    .map(|g| BodyGeom {
                        shape: g.shape,
                        size: g.size,
                        pos: g.pos,
                        quat: g.quat,
                        color: Color(model.geom_rgba(g.id).map(f64::from)),
                    })
                    .collect();
                bodies.push(Body {
                    name: name.to_string(),
                    z: b.pos[2],
                    geoms,
                });
            }
        }
        Ok(MovingBodies {
            world: world.name.clone(),
            bodies,
            drawn: None,
        })
    }

    /// Whether the world has no moving bodies.
    pub fn is_empty(&self) -> bool {
        self.bodies.is_empty()
    }

    /// The drawing of `b` if it differs from the last one drawn (a body moved or turned past
    /// the thresholds, appeared or went), stamped `stamp_ns`; `None` when nothing changed
    /// enough. An error for a message that is not of this world (another count of bodies).
    pub fn update(&mut self, b: &Bodies, stamp_ns: u64) -> Result<Option<SceneUpdate>, String> {
        if b.count as usize != self.bodies.len() {
            return Err(format!(
                "a bodies message (seq {}) of {} bodies, but world '{}' has {} moving bodies: not drawn",
                b.seq,
                b.count,
                self.world,
                self.bodies.len()
            ));
        }
        let changed = match &self.drawn {
            None => true,
            Some(d) => (0..self.bodies.len()).any(|i| {
                let moved = f64::from(b.x[i] - d.x[i]).hypot(f64::from(b.y[i] - d.y[i]));
                let turned = f64::from(b.yaw[i] - d.yaw[i]).abs();
                b.present[i] != d.present[i] || moved >= REDRAW_MOVE_M || turned >= REDRAW_TURN_RAD
            }),
        };
        if !changed {
            return Ok(None);
        }
        self.drawn = Some(*b);
        Ok(Some(self.draw(b, stamp_ns)))
    }

    /// The drawing of `b`: entity `world/bodies`, every body there now at its pose (one gone
    /// is not drawn), stamped `stamp_ns`.
    pub fn draw(&self, b: &Bodies, stamp_ns: u64) -> SceneUpdate {
        let mut e = Entity {
            timestamp_ns: stamp_ns,
            frame_id: FRAME.into(),
            id: ENTITY.into(),
            metadata: vec![("world".into(), self.world.clone())],
            ..Entity::default()
        };
        let n = self.bodies.len().min(b.count as usize);
        for (i, body) in self.bodies.iter().enumerate().take(n) {
            if b.present[i] == 0 {
                continue;
            }
            let (x, y, yaw) = (f64::from(b.x[i]), f64::from(b.y[i]), f64::from(b.yaw[i]));
            let (s, c) = yaw.sin_cos();
            for g in &body.geoms {
                let [gx, gy, gz] = g.pos;
                let pose = Pose {
                    position: [x + c * gx - s * gy, y + s * gx + c * gy, body.z + gz],
                    orientation: yawed(yaw, g.quat),
                };
                draw_geom(&mut e, g.shape, g.size, pose, g.color);
            }
        }
        SceneUpdate { entities: vec![e] }
    }

    /// The names of the bodies, in message order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.bodies.iter().map(|b| b.name.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn world(name: &str) -> World {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim/worlds");
        World::load(dir.join(format!("{name}.toml"))).unwrap()
    }

    fn bodies_of(w: &World) -> Bodies {
        let mut b = Bodies {
            count: w.moving_bodies().count() as u32,
            ..Bodies::default()
        };
        for i in 0..b.count as usize {
            (b.x[i], b.y[i]) = (0.01 * i as f32, -0.2);
            b.present[i] = 1;
        }
        b
    }

    #[test]
    fn the_obstacles_of_e2_moving_are_drawn_where_the_message_puts_them() {
        let w = world("e2-moving");
        let mut m = MovingBodies::of(&w).unwrap();
        assert_eq!(m.names().count(), 11);
        assert_eq!(m.names().next(), Some("mover1"));
        let b = bodies_of(&w);
        let u = m
            .update(&b, 5)
            .unwrap()
            .expect("the first message is drawn");
        let e = &u.entities[0];
        assert_eq!((e.id.as_str(), e.timestamp_ns), ("world/bodies", 5));
        assert_eq!(e.cylinders.len(), 11);
        for (i, c) in e.cylinders.iter().enumerate() {
            assert!((c.pose.position[0] - 0.01 * i as f64).abs() < 1e-6);
            assert!((c.pose.position[1] + 0.2).abs() < 1e-6);
            // 2 cm across, at the height the MJCF gives them.
            assert!((c.size[0] - 0.02).abs() < 1e-9, "{:?}", c.size);
        }
    }

    #[test]
    fn a_body_is_drawn_again_only_once_it_moved_turned_or_came_or_went() {
        let w = world("e2-moving");
        let mut m = MovingBodies::of(&w).unwrap();
        let mut b = bodies_of(&w);
        assert!(m.update(&b, 0).unwrap().is_some());
        b.x[3] += 0.001;
        assert!(m.update(&b, 1).unwrap().is_none(), "1 mm is not enough");
        b.x[3] += 0.0011;
        assert!(
            m.update(&b, 2).unwrap().is_some(),
            "2.1 mm from the last drawing"
        );
        b.yaw[0] += 0.03;
        assert!(m.update(&b, 3).unwrap().is_some(), "turned");
        b.present[5] = 0;
        let u = m.update(&b, 4).unwrap().expect("one went");
        assert_eq!(
            u.entities[0].cylinders.len(),
            10,
            "a body gone is not drawn"
        );
        // Another world's message (another count) is not drawn as this world's: it says so.
        b.count = 3;
        let e = m.update(&b, 5).unwrap_err();
        assert!(
            e.contains("of 3 bodies") && e.contains("'e2-moving' has 11"),
            "{e}"
        );
    }

    #[test]
    fn the_blinker_and_the_targets_of_e1_are_drawn_only_while_they_are_there() {
        let w = world("e1");
        let mut m = MovingBodies::of(&w).unwrap();
        assert_eq!(
            m.names().collect::<Vec<_>>(),
            ["blinker", "target_east", "target_west"]
        );
        let mut b = bodies_of(&w);
        b.present = [0; echoloc_schemas::MAX_BODIES];
        b.present[1] = 1;
        let e = &m.update(&b, 0).unwrap().unwrap().entities[0];
        let drawn = e.cubes.len() + e.cylinders.len() + e.spheres.len();
        assert_eq!(drawn, 1, "only the target put out");
    }

    #[test]
    fn a_world_without_moving_bodies_has_nothing_to_draw() {
        for name in ["p2", "e2", "e3"] {
            assert!(MovingBodies::of(&world(name)).unwrap().is_empty(), "{name}");
        }
    }

    #[test]
    fn a_yaw_turns_a_geoms_orientation_about_z() {
        let q = yawed(std::f64::consts::FRAC_PI_2, [1.0, 0.0, 0.0, 0.0]);
        let h = std::f64::consts::FRAC_PI_4;
        let want = [h.cos(), 0.0, 0.0, h.sin()];
        for (a, b) in q.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{q:?}");
        }
    }
}
