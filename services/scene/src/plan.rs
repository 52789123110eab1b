//! A world seen from above: the footprints of its walls and obstacles as MuJoCo compiles them,
//! and the paths its moving obstacles drive. What a map figure draws under the robot's path, from
//! the same compiled model as the Foxglove scene.

use crate::SceneError;
use echoloc_mujoco::{GeomShape, Model, StaticGeom};
use echoloc_world::World;
use std::sync::Arc;

/// The footprint of one static geom.
#[derive(Debug, Clone, PartialEq)]
pub struct Solid {
    /// The geom's name (`geom<index>` if it has none).
    pub name: String,
    /// Its outline on the floor, m, counter-clockwise: the convex hull of its solid projected
    /// onto the xy plane.
    pub outline: Vec<[f64; 2]>,
    /// Its colour, each 0..1.
    pub rgba: [f32; 4],
}

/// The path a moving obstacle drives, as the world's metadata gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct ObstaclePath {
    /// The obstacle's body.
    pub body: String,
    /// Its waypoints, m.
    pub path: Vec<[f64; 2]>,
    /// Whether it goes round (the last waypoint joins the first) rather than back and forth.
    pub closed: bool,
}

/// A world seen from above.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FloorPlan {
    /// Walls and fixed obstacles (the floor is not one).
    pub solids: Vec<Solid>,
    /// The moving obstacles' paths.
    pub moving: Vec<ObstaclePath>,
    /// Names of static geoms whose footprint this does not know: meshes, height fields, and
    /// planes other than a floor (an upright plane is an endless wall).
    pub not_drawn: Vec<String>,
}

/// Points along a circle's rim: enough that its hull is within 0.2 % of its radius.
const RIM: usize = 48;

/// The floor plan of `world`.
pub fn floor_plan(world: &World) -> Result<FloorPlan, SceneError> {
    let geoms = Model::from_file(&world.mjcf_path)
        .map(Arc::new)
        .and_then(|m| m.static_geoms())
        .map_err(|source| SceneError::Model {
            world: world.name.clone(),
            mjcf: world.mjcf_path.clone(),
            source,
        })?;
    let mut plan = FloorPlan {
        solids: Vec::new(),
        moving: world
            .obstacles
            .iter()
            .map(|o| ObstaclePath {
                body: o.body.clone(),
                path: o.path.clone(),
                closed: !o.back_and_forth,
            })
            .collect(),
        not_drawn: Vec::new(),
    };
    for g in geoms {
        match g.shape {
            // A floor: a plane facing up.
            GeomShape::Plane if rotate(g.quat, [0.0, 0.0, 1.0])[2] > 0.999 => {}
            GeomShape::Plane | GeomShape::Mesh | GeomShape::HeightField => {
                plan.not_drawn.push(g.name)
            }
            _ => plan.solids.push(Solid {
                outline: hull(&surface_points(&g)),
                name: g.name,
                rgba: g.rgba,
            }),
        }
    }
    Ok(plan)
}

/// Points of `g`'s surface (world frame, projected onto xy) whose convex hull is its footprint:
/// a box's corners, the rims of a cylinder's ends, the discs round a capsule's segment, an
/// ellipsoid's silhouette sampled over its surface.
fn surface_points(g: &StaticGeom) -> Vec<[f64; 2]> {
    let [a, b, c] = g.size;
    let at = |local: [f64; 3]| {
        let v = rotate(g.quat, local);
        [g.pos[0] + v[0], g.pos[1] + v[1]]
    };
    let rim = |k: usize| {
        let t = 2.0 * std::f64::consts::PI * k as f64 / RIM as f64;
        (t.cos(), t.sin())
    };
    match g.shape {
        GeomShape::Box => [-1.0, 1.0]
            .iter()
            .flat_map(|&i| [-1.0, 1.0].map(move |j| (i, j)))
            .flat_map(|(i, j)| [-1.0, 1.0].map(move |k| [i * a, j * b, k * c]))
            .map(at)
            .collect(),
        GeomShape::Cylinder => (0..RIM)
            .flat_map(|k| {
                let (x, y) = rim(k);
                [-b, b].map(|z| at([a * x, a * y, z]))
            })
            .collect(),
        // A capsule is its segment (half-length b along z) swept by a ball of radius a: seen from
        // above, the discs of radius a round the segment's projected ends.
        GeomShape::Capsule => [-b, b]
            .iter()
            .flat_map(|&z| {
                let [cx, cy] = at([0.0, 0.0, z]);
                (0..RIM).map(move |k| {
                    let (x, y) = rim(k);
                    [cx + a * x, cy + a * y]
                })
            })
            .collect(),
        GeomShape::Sphere => (0..RIM)
            .map(|k| {
                let (x, y) = rim(k);
                [g.pos[0] + a * x, g.pos[1] + a * y]
            })
            .collect(),
        GeomShape::Ellipsoid => (0..=RIM / 2)
            .flat_map(|i| {
                let phi = std::f64::consts::PI * i as f64 / (RIM / 2) as f64;
                (0..RIM).map(move |k| {
                    let (x, y) = rim(k);
                    [a * phi.sin() * x, b * phi.sin() * y, c * phi.cos()]
                })
            })
            .map(at)
            .collect(),
        GeomShape::Plane | GeomShape::Mesh | GeomShape::HeightField => Vec::new(),
    }
}

/// `v` rotated by the unit quaternion `q` (w, x, y, z).
fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [w, x, y, z] = q;
    // v + 2w(u × v) + 2u × (u × v), u = (x, y, z).
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let u = [x, y, z];
    let t = cross(u, v).map(|c| 2.0 * c);
    let ut = cross(u, t);
    [0, 1, 2].map(|i| v[i] + w * t[i] + ut[i])
}

/// The convex hull of `points`, counter-clockwise, without collinear points (Andrew's monotone
/// chain).
fn hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p = points.to_vec();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let turn = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut out: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for pass in [p.clone(), p.iter().rev().copied().collect()] {
        let start = out.len();
        for q in pass {
            while out.len() >= start + 2 && turn(out[out.len() - 2], out[out.len() - 1], q) <= 0.0 {
                out.pop();
            }
            out.push(q);
        }
        // Each chain's last point is the next one's first.
        out.pop();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn world(name: &str) -> World {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../sim/worlds");
        World::load(dir.join(format!("{name}.toml"))).unwrap()
    }

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9
    }

    #[test]
    fn the_hull_of_a_square_and_its_inside_is_the_square_counter_clockwise() {
        let pts = [
            [0.0, 0.0],
            [1.0, 1.0],
            [0.5, 0.5],
            [1.0, 0.0],
            [0.0, 1.0],
            [0.5, 0.0],
        ];
        assert_eq!(hull(&pts), [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]);
    }

    #[test]
    fn a_quarter_turn_about_z_takes_x_to_y() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let v = rotate([h, 0.0, 0.0, h], [1.0, 0.0, 0.0]);
        assert!(
            close([v[0], v[1]], [0.0, 1.0]) && v[2].abs() < 1e-12,
            "{v:?}"
        );
    }

    fn geom(shape: GeomShape, size: [f64; 3], quat: [f64; 4]) -> StaticGeom {
        StaticGeom {
            name: "g".into(),
            shape,
            size,
            pos: [1.0, 2.0, 0.5],
            quat,
            rgba: [0.5; 4],
        }
    }

    /// A quarter turn about z, and one about x.
    const QZ: [f64; 4] = [
        std::f64::consts::FRAC_1_SQRT_2,
        0.0,
        0.0,
        std::f64::consts::FRAC_1_SQRT_2,
    ];
    const QX: [f64; 4] = [
        std::f64::consts::FRAC_1_SQRT_2,
        std::f64::consts::FRAC_1_SQRT_2,
        0.0,
        0.0,
    ];

    #[test]
    fn a_box_turned_a_quarter_is_its_turned_rectangle() {
        // 0.4 by 0.1 m turned about z: 0.1 along x, 0.4 along y.
        let outline = hull(&surface_points(&geom(GeomShape::Box, [0.2, 0.05, 0.1], QZ)));
        assert_eq!(outline.len(), 4, "{outline:?}");
        for corner in [[0.95, 1.8], [1.05, 1.8], [1.05, 2.2], [0.95, 2.2]] {
            assert!(outline.iter().any(|&c| close(c, corner)), "{outline:?}");
        }
    }

    #[test]
    fn a_capsule_lying_down_is_a_stadium_and_standing_a_disc() {
        // Radius 0.1, half-length 0.3: lying along y (a quarter turn about x), it reaches
        // 0.4 m each way along y and 0.1 m along x.
        let lying = hull(&surface_points(&geom(
            GeomShape::Capsule,
            [0.1, 0.3, 0.0],
            QX,
        )));
        let (ys, xs): (Vec<f64>, Vec<f64>) = lying.iter().map(|&[x, y]| (y, x)).unzip();
        let span = |v: &[f64]| {
            let lo = v.iter().copied().fold(f64::MAX, f64::min);
            let hi = v.iter().copied().fold(f64::MIN, f64::max);
            (lo, hi)
        };
        let ((y0, y1), (x0, x1)) = (span(&ys), span(&xs));
        assert!(
            (y0 - 1.6).abs() < 1e-9 && (y1 - 2.4).abs() < 1e-9,
            "{y0} {y1}"
        );
        assert!(
            (x0 - 0.9).abs() < 1e-9 && (x1 - 1.1).abs() < 1e-9,
            "{x0} {x1}"
        );
        let standing = hull(&surface_points(&geom(
            GeomShape::Capsule,
            [0.1, 0.3, 0.0],
            [1.0, 0.0, 0.0, 0.0],
        )));
        for &[x, y] in &standing {
            assert!(((x - 1.0).hypot(y - 2.0) - 0.1).abs() < 1e-9);
        }
    }

    #[test]
    fn an_ellipsoid_is_its_widest_section() {
        let outline = hull(&surface_points(&geom(
            GeomShape::Ellipsoid,
            [0.3, 0.1, 0.2],
            QZ,
        )));
        // Turned a quarter about z: 0.1 m along x, 0.3 m along y.
        for &[x, y] in &outline {
            let r = ((x - 1.0) / 0.1).powi(2) + ((y - 2.0) / 0.3).powi(2);
            assert!((r - 1.0).abs() < 1e-6, "{x} {y}: {r}");
        }
        assert!(outline.iter().any(|&c| close(c, [1.0, 2.3])), "{outline:?}");
    }

    #[test]
    fn the_p2_plan_has_its_walls_box_and_pillar_but_not_the_floor() {
        let plan = floor_plan(&world("p2")).unwrap();
        assert!(plan.not_drawn.is_empty() && plan.moving.is_empty());
        // p2.xml: 4 outer walls, 6 inner wall pieces, the box in room 3, the pillar in room 2.
        assert_eq!(plan.solids.len(), 4 + 6 + 1 + 1);
        // The north wall: 1.24 m by 2 cm, centred at (0, 0.61).
        let north = &plan.solids[0].outline;
        assert_eq!(north.len(), 4, "{north:?}");
        for corner in [[-0.62, 0.60], [0.62, 0.60], [0.62, 0.62], [-0.62, 0.62]] {
            assert!(north.iter().any(|&c| close(c, corner)), "{north:?}");
        }
        // The pillar: a circle 4.5 cm across, every rim point at its radius.
        let pillar = plan.solids.iter().find(|s| s.name == "pillar_room2");
        let pillar = &pillar.unwrap().outline;
        assert!(pillar.len() >= RIM, "{pillar:?}");
        for &[x, y] in pillar {
            assert!(
                ((x - 0.39).hypot(y - 0.27) - 0.0225).abs() < 1e-9,
                "{x} {y}"
            );
        }
    }

    #[test]
    fn the_moving_obstacles_of_e2_moving_are_their_paths() {
        let w = world("e2-moving");
        let plan = floor_plan(&w).unwrap();
        assert_eq!(plan.moving.len(), w.obstacles.len());
        assert_eq!(plan.moving[0].path, w.obstacles[0].path);
        assert_eq!(plan.moving[0].closed, !w.obstacles[0].back_and_forth);
        // The obstacles move (mocap bodies): their geoms are not among the fixed solids, which
        // are as many as e2's.
        assert_eq!(
            plan.solids.len(),
            floor_plan(&world("e2")).unwrap().solids.len()
        );
    }

    #[test]
    fn a_world_whose_mjcf_is_broken_is_an_error_naming_it() {
        let mut w = world("p2");
        w.mjcf_path = "/nonexistent/p9.xml".into();
        let e = floor_plan(&w).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/p9.xml"), "{e}");
    }
}
