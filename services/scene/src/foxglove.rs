//! `foxglove_msgs/msg/SceneUpdate` (Foxglove's ROS 2 package, `ros_foxglove_msgs/ros2` in
//! github.com/foxglove/schemas), the part of it echoloc draws with, encoded as ROS 2 CDR. Every
//! field of the message is written (empty sequences for the primitives not used), so any ROS 2
//! reader decodes it with [`SCHEMA`].

use crate::cdr::Writer;

/// The schema name, as MCAP's `ros2msg` profile and Foxglove's WebSocket protocol name it.
pub const SCHEMA_NAME: &str = "foxglove_msgs/msg/SceneUpdate";

/// The `ros2msg` schema: the message definition followed by every type it uses, each after a
/// `MSG:` line (the concatenated form `ros2 bag` writes into MCAP).
pub const SCHEMA: &str = "\
foxglove_msgs/SceneEntityDeletion[] deletions
foxglove_msgs/SceneEntity[] entities
================================================================================
MSG: foxglove_msgs/SceneEntityDeletion
builtin_interfaces/Time timestamp
uint8 MATCHING_ID=0
uint8 ALL=1
uint8 type
string id
================================================================================
MSG: foxglove_msgs/SceneEntity
builtin_interfaces/Time timestamp
string frame_id
string id
builtin_interfaces/Duration lifetime
bool frame_locked
foxglove_msgs/KeyValuePair[] metadata
foxglove_msgs/ArrowPrimitive[] arrows
foxglove_msgs/CubePrimitive[] cubes
foxglove_msgs/SpherePrimitive[] spheres
foxglove_msgs/CylinderPrimitive[] cylinders
foxglove_msgs/LinePrimitive[] lines
foxglove_msgs/TriangleListPrimitive[] triangles
foxglove_msgs/TextPrimitive[] texts
foxglove_msgs/ModelPrimitive[] models
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: builtin_interfaces/Duration
int32 sec
uint32 nanosec
================================================================================
MSG: foxglove_msgs/KeyValuePair
string key
string value
================================================================================
MSG: foxglove_msgs/ArrowPrimitive
geometry_msgs/Pose pose
float64 shaft_length
float64 shaft_diameter
float64 head_length
float64 head_diameter
foxglove_msgs/Color color
================================================================================
MSG: foxglove_msgs/CubePrimitive
geometry_msgs/Pose pose
geometry_msgs/Vector3 size
foxglove_msgs/Color color
================================================================================
MSG: foxglove_msgs/SpherePrimitive
geometry_msgs/Pose pose
geometry_msgs/Vector3 size
foxglove_msgs/Color color
================================================================================
MSG: foxglove_msgs/CylinderPrimitive
geometry_msgs/Pose pose
geometry_msgs/Vector3 size
float64 bottom_scale
float64 top_scale
foxglove_msgs/Color color
================================================================================
MSG: foxglove_msgs/LinePrimitive
uint8 LINE_STRIP=0
uint8 LINE_LOOP=1
uint8 LINE_LIST=2
uint8 type
geometry_msgs/Pose pose
float64 thickness
bool scale_invariant
geometry_msgs/Point[] points
foxglove_msgs/Color color
foxglove_msgs/Color[] colors
uint32[] indices
================================================================================
MSG: foxglove_msgs/TriangleListPrimitive
geometry_msgs/Pose pose
geometry_msgs/Point[] points
foxglove_msgs/Color color
foxglove_msgs/Color[] colors
uint32[] indices
================================================================================
MSG: foxglove_msgs/TextPrimitive
geometry_msgs/Pose pose
bool billboard
float64 font_size
bool scale_invariant
foxglove_msgs/Color color
string text
================================================================================
MSG: foxglove_msgs/ModelPrimitive
geometry_msgs/Pose pose
geometry_msgs/Vector3 scale
foxglove_msgs/Color color
bool override_color
string url
string media_type
uint8[] data
================================================================================
MSG: foxglove_msgs/Color
float64 r
float64 g
float64 b
float64 a
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
";

/// RGBA, each 0..1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Color(pub [f64; 4]);

impl Color {
    fn write(&self, w: &mut Writer) {
        for v in self.0 {
            w.f64(v);
        }
    }
}

/// A position (m) and an orientation (unit quaternion w, x, y, z), in the entity's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// m.
    pub position: [f64; 3],
    /// (w, x, y, z), as MuJoCo orders it; written in ROS order (x, y, z, w).
    pub orientation: [f64; 4],
}

impl Pose {
    /// At `position`, not turned.
    pub fn at(position: [f64; 3]) -> Pose {
        Pose {
            position,
            orientation: [1.0, 0.0, 0.0, 0.0],
        }
    }

    /// At (x, y, z), turned by `yaw` rad about z.
    pub fn planar(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
        let (s, c) = (yaw / 2.0).sin_cos();
        Pose {
            position: [x, y, z],
            orientation: [c, 0.0, 0.0, s],
        }
    }

    fn write(&self, w: &mut Writer) {
        for v in self.position {
            w.f64(v);
        }
        let [qw, qx, qy, qz] = self.orientation;
        w.f64(qx).f64(qy).f64(qz).f64(qw);
    }
}

/// A box (`CubePrimitive`): `size` the full extents, m.
#[derive(Debug, Clone, PartialEq)]
pub struct Cube {
    /// Its centre.
    pub pose: Pose,
    /// Full extents, m.
    pub size: [f64; 3],
    /// Colour.
    pub color: Color,
}

/// A sphere or ellipsoid (`SpherePrimitive`): `size` the diameters, m.
#[derive(Debug, Clone, PartialEq)]
pub struct Sphere {
    /// Its centre.
    pub pose: Pose,
    /// Diameters, m.
    pub size: [f64; 3],
    /// Colour.
    pub color: Color,
}

/// A cylinder along z (`CylinderPrimitive`): `size` = diameter x, diameter y, height, m.
#[derive(Debug, Clone, PartialEq)]
pub struct Cylinder {
    /// Its centre.
    pub pose: Pose,
    /// Diameters and height, m.
    pub size: [f64; 3],
    /// Colour.
    pub color: Color,
}

/// A closed or open polyline (`LinePrimitive`).
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    /// Closed (`LINE_LOOP`) or open (`LINE_STRIP`).
    pub closed: bool,
    /// Width, m.
    pub thickness: f64,
    /// Vertices, m, in the entity's frame.
    pub points: Vec<[f64; 3]>,
    /// Colour.
    pub color: Color,
}

/// An arrow along its pose's x axis (`ArrowPrimitive`).
#[derive(Debug, Clone, PartialEq)]
pub struct Arrow {
    /// Its tail.
    pub pose: Pose,
    /// Shaft length, m.
    pub shaft_length: f64,
    /// Shaft diameter, m.
    pub shaft_diameter: f64,
    /// Head length, m.
    pub head_length: f64,
    /// Head diameter, m.
    pub head_diameter: f64,
    /// Colour.
    pub color: Color,
}

/// A label (`TextPrimitive`), always facing the viewer, `font_size` in m.
#[derive(Debug, Clone, PartialEq)]
pub struct Text {
    /// Where.
    pub pose: Pose,
    /// Height, m.
    pub font_size: f64,
    /// Colour.
    pub color: Color,
    /// What it says.
    pub text: String,
}

/// One thing drawn (`SceneEntity`); a later entity with the same `id` on the topic replaces it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Entity {
    /// When it holds, ns since the epoch of the stream's stamps.
    pub timestamp_ns: u64,
    /// The frame its poses are in.
    pub frame_id: String,
    /// Whether it follows its frame as the frame moves in the display's fixed frame (true), or
    /// stays where its frame was at `timestamp_ns` (false): true for a fleet's robot frames,
    /// placed by transforms that may come after the entity.
    pub frame_locked: bool,
    /// Its identity.
    pub id: String,
    /// Key-value annotations Foxglove shows on selection.
    pub metadata: Vec<(String, String)>,
    /// Arrows.
    pub arrows: Vec<Arrow>,
    /// Boxes.
    pub cubes: Vec<Cube>,
    /// Spheres.
    pub spheres: Vec<Sphere>,
    /// Cylinders.
    pub cylinders: Vec<Cylinder>,
    /// Lines.
    pub lines: Vec<Line>,
    /// Labels.
    pub texts: Vec<Text>,
}

/// A `SceneUpdate`: entities added or replaced (echoloc never deletes: it replaces).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SceneUpdate {
    /// The entities.
    pub entities: Vec<Entity>,
}

fn time(w: &mut Writer, ns: u64) {
    w.i32((ns / 1_000_000_000).min(i32::MAX as u64) as i32)
        .u32((ns % 1_000_000_000) as u32);
}

impl SceneUpdate {
    /// The message in ROS 2 CDR, with its encapsulation header.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer::new();
        w.len(0); // deletions
        w.len(self.entities.len());
        for e in &self.entities {
            time(&mut w, e.timestamp_ns);
            w.string(&e.frame_id).string(&e.id);
            time(&mut w, 0); // lifetime: until replaced
            w.bool(e.frame_locked);
            w.len(e.metadata.len());
            for (k, v) in &e.metadata {
                w.string(k).string(v);
            }
            w.len(e.arrows.len());
            for a in &e.arrows {
                a.pose.write(&mut w);
                w.f64(a.shaft_length)
                    .f64(a.shaft_diameter)
                    .f64(a.head_length)
                    .f64(a.head_diameter);
                a.color.write(&mut w);
            }
            w.len(e.cubes.len());
            for c in &e.cubes {
                c.pose.write(&mut w);
                for v in c.size {
                    w.f64(v);
                }
                c.color.write(&mut w);
            }
            w.len(e.spheres.len());
            for s in &e.spheres {
                s.pose.write(&mut w);
                for v in s.size {
                    w.f64(v);
                }
                s.color.write(&mut w);
            }
            w.len(e.cylinders.len());
            for c in &e.cylinders {
                c.pose.write(&mut w);
                for v in c.size {
                    w.f64(v);
                }
                w.f64(1.0).f64(1.0); // bottom_scale, top_scale: a straight cylinder
                c.color.write(&mut w);
            }
            w.len(e.lines.len());
            for l in &e.lines {
                w.u8(if l.closed { 1 } else { 0 });
                Pose::at([0.0; 3]).write(&mut w);
                w.f64(l.thickness).bool(false);
                w.len(l.points.len());
                for p in &l.points {
                    w.f64(p[0]).f64(p[1]).f64(p[2]);
                }
                l.color.write(&mut w);
                w.len(0).len(0); // colors, indices
            }
            w.len(0); // triangles
            w.len(e.texts.len());
            for t in &e.texts {
                t.pose.write(&mut w);
                w.bool(true).f64(t.font_size).bool(false);
                t.color.write(&mut w);
                w.string(&t.text);
            }
            w.len(0); // models
        }
        w.finish()
    }
}
