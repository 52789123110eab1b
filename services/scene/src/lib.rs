//! # echoloc-scene: the world as Foxglove draws it
//!
//! A world's static scene (the MJCF's walls and obstacles as MuJoCo compiles them, the
//! labelled points and the rooms and event regions of its metadata, with their names), its
//! moving bodies where the simulator says they are ([`bodies`]) and the robot's pose, as
//! `foxglove_msgs/msg/SceneUpdate` messages in ROS 2 CDR ([`foxglove`]). The recorder writes
//! them into every recording (so a recording opens in Foxglove with the map) and the live view
//! serves the same bytes: one home for what the world looks like. The same world
//! seen from above ([`plan`]) is what the results' map figures draw.
//!
//! All poses are in the frame [`FRAME`] (the world frame of the MJCF and of `Truth`, m).

pub mod bodies;
pub mod cdr;
pub mod foxglove;
pub mod plan;

use echoloc_mujoco::{GeomShape, Model};
use echoloc_world::World;
use foxglove::{Arrow, Color, Cube, Cylinder, Entity, Line, Pose, SceneUpdate, Sphere, Text};
use std::path::PathBuf;
use std::sync::Arc;

/// The frame every entity is in.
pub const FRAME: &str = "world";

/// The topic of the static scene (written once at the start of every recording segment).
pub const SCENE_TOPIC: &str = "/world/scene";

/// The topic of the robot's drawn pose (one update per `Truth` message).
pub const ROBOT_TOPIC: &str = "/world/robot";

/// Why a scene could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// MuJoCo could not compile the world's MJCF.
    #[error("the scene of world '{world}' ({}): {source}", mjcf.display())]
    Model {
        /// The world's name.
        world: String,
        /// Its MJCF.
        mjcf: PathBuf,
        /// MuJoCo's reason.
        #[source]
        source: echoloc_mujoco::Error,
    },
}

/// A world's static scene, and what of its MJCF it could not draw.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldScene {
    /// Entities `world/geoms`, `world/points`, `world/rooms` and (if it has any) `world/events`.
    pub update: SceneUpdate,
    /// Names of static geoms not drawn (meshes and height fields).
    pub not_drawn: Vec<String>,
}

const POINT_COLOR: Color = Color([0.95, 0.55, 0.1, 1.0]);
const ROOM_COLOR: Color = Color([0.2, 0.45, 0.85, 1.0]);
const EVENT_COLOR: Color = Color([0.55, 0.25, 0.75, 1.0]);
const ROBOT_COLOR: Color = Color([0.15, 0.6, 0.25, 1.0]);
/// Labels float above the walls (5 cm high in the worlds).
const LABEL_Z: f64 = 0.07;

/// The static scene of `world`, stamped `stamp_ns`.
pub fn world_scene(world: &World, stamp_ns: u64) -> Result<WorldScene, SceneError> {
    let model = Model::from_file(&world.mjcf_path)
        .map(Arc::new)
        .and_then(|m| m.static_geoms());
    let geoms = model.map_err(|source| SceneError::Model {
        world: world.name.clone(),
        mjcf: world.mjcf_path.clone(),
        source,
    })?;
    let entity = |id: &str| Entity {
        timestamp_ns: stamp_ns,
        frame_id: FRAME.into(),
        id: id.into(),
        metadata: vec![("world".into(), world.name.clone())],
        ..Entity::default()
    };

    let mut walls = entity("world/geoms");
    let mut not_drawn = Vec::new();
    for g in geoms {
        let pose = Pose {
            position: g.pos,
            orientation: g.quat,
        };
        let color = Color(g.rgba.map(f64::from));
        if g.shape == GeomShape::Plane {
            // The floor: a thin slab under z = 0, as large as MuJoCo draws it (0 = infinite:
            // 10 m).
            let half = |v: f64| if v > 0.0 { v } else { 5.0 };
            walls.cubes.push(Cube {
                pose: Pose {
                    position: [g.pos[0], g.pos[1], g.pos[2] - 0.0005],
                    orientation: g.quat,
                },
                size: [2.0 * half(g.size[0]), 2.0 * half(g.size[1]), 0.001],
                color,
            });
        } else if !draw_geom(&mut walls, g.shape, g.size, pose, color) {
            not_drawn.push(g.name);
        }
    }

    let mut points = entity("world/points");
    for p in &world.points {
        points.spheres.push(Sphere {
            pose: Pose::at([p.x, p.y, 0.002]),
            size: [0.012, 0.012, 0.004],
            color: POINT_COLOR,
        });
        points.texts.push(Text {
            pose: Pose::at([p.x, p.y, LABEL_Z]),
            font_size: 0.025,
            color: POINT_COLOR,
            text: p.name.clone(),
        });
    }
    for (i, p) in world.points.iter().enumerate() {
        for &j in p.neighbours.iter().filter(|&&j| j > i) {
            let q = &world.points[j];
            points.lines.push(Line {
                closed: false,
                thickness: 0.002,
                points: vec![[p.x, p.y, 0.001], [q.x, q.y, 0.001]],
                color: Color([0.95, 0.55, 0.1, 0.4]),
            });
        }
    }

    let region = |e: &mut Entity, name: &str, polygon: &[[f64; 2]], color: Color| {
        e.lines.push(Line {
            closed: true,
            thickness: 0.004,
            points: polygon.iter().map(|&[x, y]| [x, y, 0.003]).collect(),
            color,
        });
        let [cx, cy] = centre(polygon);
        e.texts.push(Text {
            pose: Pose::at([cx, cy, LABEL_Z + 0.03]),
            font_size: 0.04,
            color,
            text: name.to_string(),
        });
    };
    let mut rooms = entity("world/rooms");
    for r in &world.rooms {
        region(&mut rooms, &r.name, &r.polygon, ROOM_COLOR);
    }
    let mut update = SceneUpdate {
        entities: vec![walls, points, rooms],
    };
    if !world.events.is_empty() {
        let mut events = entity("world/events");
        for ev in &world.events {
            region(&mut events, &ev.name, &ev.polygon, EVENT_COLOR);
        }
        update.entities.push(events);
    }
    Ok(WorldScene { update, not_drawn })
}

/// Adds a geom of MuJoCo shape `shape` and size parameters `size` (m) at `pose` to `e`: a
/// box, a cylinder (a capsule as its cylinder with the caps' height added), a sphere or an
/// ellipsoid. `false` (nothing added) for a plane, a mesh or a height field.
pub(crate) fn draw_geom(
    e: &mut Entity,
    shape: GeomShape,
    size: [f64; 3],
    pose: Pose,
    color: Color,
) -> bool {
    let [a, b, c] = size;
    match shape {
        GeomShape::Box => e.cubes.push(Cube {
            pose,
            size: [2.0 * a, 2.0 * b, 2.0 * c],
            color,
        }),
        GeomShape::Cylinder => e.cylinders.push(Cylinder {
            pose,
            size: [2.0 * a, 2.0 * a, 2.0 * b],
            color,
        }),
        GeomShape::Capsule => e.cylinders.push(Cylinder {
            pose,
            size: [2.0 * a, 2.0 * a, 2.0 * (a + b)],
            color,
        }),
        GeomShape::Sphere => e.spheres.push(Sphere {
            pose,
            size: [2.0 * a; 3],
            color,
        }),
        GeomShape::Ellipsoid => e.spheres.push(Sphere {
            pose,
            size: [2.0 * a, 2.0 * b, 2.0 * c],
            color,
        }),
        GeomShape::Plane | GeomShape::Mesh | GeomShape::HeightField => return false,
    }
    true
}

/// The mean of a polygon's vertices, m: where its name is written.
pub fn centre(polygon: &[[f64; 2]]) -> [f64; 2] {
    let n = polygon.len().max(1) as f64;
    polygon
        .iter()
        .fold([0.0, 0.0], |[sx, sy], &[x, y]| [sx + x / n, sy + y / n])
}

/// The robot at (x, y) m, heading rad (from +x, counter-clockwise), as the e-puck's 7 cm body
/// with an arrow along its heading: entity `robot`.
pub fn robot(stamp_ns: u64, x: f64, y: f64, heading: f64) -> SceneUpdate {
    let mut e = Entity {
        timestamp_ns: stamp_ns,
        frame_id: FRAME.into(),
        id: "robot".into(),
        ..Entity::default()
    };
    e.cylinders.push(Cylinder {
        pose: Pose::planar(x, y, 0.025, heading),
        size: [0.07, 0.07, 0.05],
        color: Color([ROBOT_COLOR.0[0], ROBOT_COLOR.0[1], ROBOT_COLOR.0[2], 0.8]),
    });
    e.arrows.push(Arrow {
        pose: Pose::planar(x, y, 0.055, heading),
        shaft_length: 0.04,
        shaft_diameter: 0.008,
        head_length: 0.02,
        head_diameter: 0.02,
        color: Color([0.05, 0.3, 0.1, 1.0]),
    });
    SceneUpdate { entities: vec![e] }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn world(name: &str) -> World {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim/worlds");
        World::load(dir.join(format!("{name}.toml"))).unwrap()
    }

    #[test]
    fn the_p2_scene_has_its_walls_obstacles_points_and_rooms() {
        let w = world("p2");
        let s = world_scene(&w, 5).unwrap();
        assert!(s.not_drawn.is_empty());
        let ids: Vec<&str> = s.update.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["world/geoms", "world/points", "world/rooms"]);
        let geoms = &s.update.entities[0];
        // p2.xml: the floor, 4 outer walls, 6 inner wall pieces, the box in room 3 (cubes);
        // the pillar in room 2 (a cylinder). The robot's geoms move: not in it.
        assert_eq!(geoms.cubes.len(), 1 + 4 + 6 + 1);
        assert_eq!(geoms.cylinders.len(), 1);
        let north = &geoms.cubes[1];
        assert_eq!(north.pose.position, [0.0, 0.61, 0.025]);
        assert_eq!(north.size, [1.24, 0.02, 0.05]);
        let pillar = &geoms.cylinders[0];
        assert_eq!(pillar.size, [0.045, 0.045, 0.05]);
        let points = &s.update.entities[1];
        assert_eq!(points.texts.len(), w.points.len());
        assert_eq!(points.texts[6].text, w.points[6].name);
        let rooms = &s.update.entities[2];
        assert_eq!(rooms.lines.len(), w.rooms.len());
        assert_eq!(rooms.texts[0].text, w.rooms[0].name);
        assert!(geoms.timestamp_ns == 5 && geoms.frame_id == FRAME);
    }

    #[test]
    fn the_p1_scene_has_its_event_regions() {
        let w = world("p1");
        let s = world_scene(&w, 0).unwrap();
        let events = s.update.entities.iter().find(|e| e.id == "world/events");
        assert_eq!(events.unwrap().texts.len(), w.events.len());
    }

    #[test]
    fn a_world_whose_mjcf_is_broken_is_an_error_naming_it() {
        let mut w = world("p2");
        w.mjcf_path = "/nonexistent/p9.xml".into();
        let e = world_scene(&w, 0).unwrap_err().to_string();
        assert!(
            e.contains("world 'p2'") && e.contains("/nonexistent/p9.xml"),
            "{e}"
        );
    }

    /// The encoding field by field, against an independent CDR encoder of the message's
    /// definition (serde structs written from `SCHEMA`).
    #[test]
    fn the_encoding_matches_an_independent_cdr_encoder() {
        #[derive(serde::Serialize)]
        struct Time(i32, u32);
        #[derive(serde::Serialize)]
        struct P(f64, f64, f64);
        #[derive(serde::Serialize)]
        struct Q(f64, f64, f64, f64);
        #[derive(serde::Serialize)]
        struct PoseC(P, Q);
        #[derive(serde::Serialize)]
        struct C(f64, f64, f64, f64);
        #[derive(serde::Serialize)]
        struct ArrowC(PoseC, f64, f64, f64, f64, C);
        #[derive(serde::Serialize)]
        struct CubeC(PoseC, P, C);
        #[derive(serde::Serialize)]
        struct CylC(PoseC, P, f64, f64, C);
        #[derive(serde::Serialize)]
        struct LineC(u8, PoseC, f64, bool, Vec<P>, C, Vec<C>, Vec<u32>);
        #[derive(serde::Serialize)]
        struct TextC(PoseC, bool, f64, bool, C, String);
        #[derive(serde::Serialize)]
        #[allow(clippy::type_complexity)]
        struct EntityC(
            Time,
            String,
            String,
            Time,
            bool,
            Vec<(String, String)>,
            Vec<ArrowC>,
            Vec<CubeC>,
            Vec<CubeC>,
            Vec<CylC>,
            Vec<LineC>,
            Vec<()>,
            Vec<TextC>,
            Vec<()>,
        );
        #[derive(serde::Serialize)]
        struct UpdateC(Vec<()>, Vec<EntityC>);

        let pose = |x: f64| PoseC(P(x, 2.0, 3.0), Q(0.0, 0.0, 0.5, 0.75));
        let c = || C(0.1, 0.2, 0.3, 1.0);
        let theirs = UpdateC(
            vec![],
            vec![EntityC(
                Time(1, 500),
                "world".into(),
                "e".into(),
                Time(0, 0),
                true, // frame_locked
                vec![("k".into(), "v".into())],
                vec![ArrowC(pose(1.0), 0.1, 0.2, 0.3, 0.4, c())],
                vec![CubeC(pose(2.0), P(1.0, 1.0, 1.0), c())],
                vec![CubeC(pose(3.0), P(0.5, 0.5, 0.5), c())],
                vec![CylC(pose(4.0), P(1.0, 1.0, 2.0), 1.0, 1.0, c())],
                vec![LineC(
                    1,
                    PoseC(P(0.0, 0.0, 0.0), Q(0.0, 0.0, 0.0, 1.0)),
                    0.01,
                    false,
                    vec![P(1.0, 2.0, 3.0), P(4.0, 5.0, 6.0)],
                    c(),
                    vec![],
                    vec![],
                )],
                vec![],
                vec![TextC(pose(5.0), true, 0.02, false, c(), "L7".into())],
                vec![],
            )],
        );
        let expected = cdr_encoding::to_vec::<_, byteorder::LittleEndian>(&theirs).unwrap();
        let p = |x: f64| Pose {
            position: [x, 2.0, 3.0],
            orientation: [0.75, 0.0, 0.0, 0.5],
        };
        let color = Color([0.1, 0.2, 0.3, 1.0]);
        let ours = SceneUpdate {
            entities: vec![Entity {
                timestamp_ns: 1_000_000_500,
                frame_id: "world".into(),
                frame_locked: true,
                id: "e".into(),
                metadata: vec![("k".into(), "v".into())],
                arrows: vec![Arrow {
                    pose: p(1.0),
                    shaft_length: 0.1,
                    shaft_diameter: 0.2,
                    head_length: 0.3,
                    head_diameter: 0.4,
                    color,
                }],
                cubes: vec![Cube {
                    pose: p(2.0),
                    size: [1.0; 3],
                    color,
                }],
                spheres: vec![Sphere {
                    pose: p(3.0),
                    size: [0.5; 3],
                    color,
                }],
                cylinders: vec![Cylinder {
                    pose: p(4.0),
                    size: [1.0, 1.0, 2.0],
                    color,
                }],
                lines: vec![Line {
                    closed: true,
                    thickness: 0.01,
                    points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
                    color,
                }],
                texts: vec![Text {
                    pose: p(5.0),
                    font_size: 0.02,
                    color,
                    text: "L7".into(),
                }],
            }],
        }
        .encode();
        assert_eq!(&ours[..4], &[0, 1, 0, 0]);
        assert_eq!(&ours[4..], &expected[..]);
    }
}
