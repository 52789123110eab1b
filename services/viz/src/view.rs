//! What the live view draws, as encoded messages, without a server (so it is tested as it is):
//! the world's static scene, the robot at each truth, and each prediction on the map in a
//! colour that says whether it is right (its last raw frame's truth), wrong, or unjudged (no
//! truth: a real robot).

use echoloc_scene::bodies::MovingBodies;
use echoloc_scene::foxglove::{Color, Cylinder, Entity, Line, Pose, SceneUpdate, Text};
use echoloc_scene::{centre, SceneError, FRAME};
use echoloc_schemas::{Bodies, Prediction, Task, Truth, NONE};
use echoloc_world::World;
use std::collections::{HashMap, VecDeque};

/// The topic of the prediction highlights (entities `prediction/<task>`).
pub const PREDICTION_TOPIC: &str = "/world/prediction";

/// Truth messages kept to judge predictions by (a prediction arrives a block after its frames).
const KEEP: usize = 4096;

/// Right: the prediction is the truth of its last raw frame.
pub const RIGHT: Color = Color([0.1, 0.75, 0.2, 1.0]);
/// Wrong.
pub const WRONG: Color = Color([0.9, 0.15, 0.1, 1.0]);
/// No truth to judge it by (a real robot, or its truth not seen).
pub const UNJUDGED: Color = Color([0.2, 0.5, 0.95, 1.0]);

/// How a prediction compares with the truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It is the truth.
    Right,
    /// It is not; the truth's class (or [`NONE`]).
    Wrong(i32),
    /// No truth for its last raw frame.
    Unjudged,
}

/// The live view's state: the world and the recent truth.
pub struct View {
    world: Option<World>,
    scene: Option<Vec<u8>>,
    /// The world's moving bodies (none without a world, or in a world without any).
    moving: Option<MovingBodies>,
    /// The moving bodies' last drawing, encoded (sent again with the map).
    bodies: Option<Vec<u8>>,
    /// Whether a bodies message of another world has been refused (and said).
    bodies_refused: bool,
    truth: HashMap<u64, Truth>,
    order: VecDeque<u64>,
    /// The frame everything is drawn in.
    frame: String,
    /// The name written over the robot (a fleet's robot id), if any.
    label: Option<String>,
}

impl View {
    /// The view of `world` (`None`: no map, only the bus topics), drawn in the frame
    /// [`FRAME`].
    pub fn new(world: Option<World>) -> Result<View, SceneError> {
        View::in_frame(world, FRAME, None)
    }

    /// The view of `world` drawn in `frame` (a fleet's robot's own, which a transform places
    /// in [`FRAME`]), with `label` written over the robot.
    pub fn in_frame(
        world: Option<World>,
        frame: &str,
        label: Option<String>,
    ) -> Result<View, SceneError> {
        let mut v = View {
            world: None,
            scene: None,
            moving: None,
            bodies: None,
            bodies_refused: false,
            truth: HashMap::new(),
            order: VecDeque::new(),
            frame: frame.to_string(),
            label,
        };
        if let Some(w) = &world {
            let mut update = echoloc_scene::world_scene(w, 0)?.update;
            v.place(&mut update);
            v.scene = Some(update.encode());
            v.moving = match MovingBodies::of(w) {
                Ok(m) => Some(m).filter(|m| !m.is_empty()),
                // The map without them, rather than no map.
                Err(e) => {
                    tracing::warn!("the world's moving bodies are not drawn: {e}");
                    None
                }
            };
        }
        v.world = world;
        Ok(v)
    }

    /// Puts `update`'s entities in the view's frame; outside [`FRAME`] they follow it (its
    /// transform may come after them).
    fn place(&self, update: &mut SceneUpdate) {
        for e in &mut update.entities {
            e.frame_id.clone_from(&self.frame);
            e.frame_locked = self.frame != FRAME;
        }
    }

    /// The world drawn, if any.
    pub fn world(&self) -> Option<&World> {
        self.world.as_ref()
    }

    /// The static scene (walls, obstacles, points, rooms, event regions), encoded.
    pub fn scene(&self) -> Option<&[u8]> {
        self.scene.as_deref()
    }

    /// A truth message: remembered to judge predictions by; the robot drawn there, encoded.
    pub fn truth(&mut self, t: &Truth, now_ns: u64) -> Vec<u8> {
        if self.truth.insert(t.seq, *t).is_none() {
            self.order.push_back(t.seq);
        }
        while self.order.len() > KEEP {
            let old = self.order.pop_front().expect("non-empty");
            self.truth.remove(&old);
        }
        let mut update = echoloc_scene::robot(now_ns, t.x, t.y, t.heading);
        if let Some(label) = &self.label {
            update.entities[0].texts.push(Text {
                pose: Pose::at([t.x, t.y, 0.12]),
                font_size: 0.04,
                color: Color([0.05, 0.3, 0.1, 1.0]),
                text: label.clone(),
            });
        }
        self.place(&mut update);
        update.encode()
    }

    /// A bodies message: the world's moving bodies drawn where it puts them, encoded, when one
    /// moved enough since they were last drawn ([`MovingBodies::update`]); `None` otherwise, or
    /// without a world that has moving bodies.
    pub fn bodies(&mut self, b: &Bodies, now_ns: u64) -> Option<Vec<u8>> {
        let mut update = match self.moving.as_mut()?.update(b, now_ns) {
            Ok(u) => u?,
            Err(e) => {
                if !self.bodies_refused {
                    tracing::warn!("{e} (said once)");
                    self.bodies_refused = true;
                }
                return None;
            }
        };
        self.place(&mut update);
        let bytes = update.encode();
        self.bodies = Some(bytes.clone());
        Some(bytes)
    }

    /// An empty drawing of the moving bodies, in the view's frame, encoded: what replaces the
    /// last world's bodies when this view's world is drawn (it may have none).
    pub fn bodies_cleared(&self, now_ns: u64) -> Vec<u8> {
        let mut update = SceneUpdate {
            entities: vec![Entity {
                timestamp_ns: now_ns,
                id: echoloc_scene::bodies::ENTITY.into(),
                ..Entity::default()
            }],
        };
        self.place(&mut update);
        update.encode()
    }

    /// The moving bodies' last drawing, encoded, if any.
    pub fn bodies_drawn(&self) -> Option<&[u8]> {
        self.bodies.as_deref()
    }

    /// How `p` compares with the truth of the last raw frame it covers.
    pub fn verdict(&self, task: Task, p: &Prediction) -> Verdict {
        let Some(t) = self.truth.get(&p.frame_seq) else {
            return Verdict::Unjudged;
        };
        let truth = t.label(task);
        if truth == p.winner {
            Verdict::Right
        } else {
            Verdict::Wrong(truth)
        }
    }

    /// The prediction on the map (entity `prediction/<task>`, which replaces the previous
    /// one), encoded; `None` without a world or for a task the prediction does not name.
    pub fn prediction(&self, p: &Prediction, now_ns: u64) -> Option<Vec<u8>> {
        let world = self.world.as_ref()?;
        let task = Task::from_wire(p.task)?;
        let verdict = self.verdict(task, p);
        let color = match verdict {
            Verdict::Right => RIGHT,
            Verdict::Wrong(_) => WRONG,
            Verdict::Unjudged => UNJUDGED,
        };
        let mut e = Entity {
            timestamp_ns: now_ns,
            frame_id: self.frame.clone(),
            frame_locked: self.frame != FRAME,
            id: format!("prediction/{}", task.name()),
            ..Entity::default()
        };
        let name_of = |class: i32| -> String {
            let i = usize::try_from(class).ok();
            let name = match task {
                Task::Locations => i.and_then(|i| world.points.get(i)).map(|x| x.name.clone()),
                Task::Rooms => i.and_then(|i| world.rooms.get(i)).map(|x| x.name.clone()),
                Task::Events => i.and_then(|i| world.events.get(i)).map(|x| x.name.clone()),
            };
            name.unwrap_or_else(|| {
                if class == NONE {
                    "none".into()
                } else {
                    format!("class {class}")
                }
            })
        };
        let said = match verdict {
            Verdict::Right => format!("{}: {} (right)", task.name(), name_of(p.winner)),
            Verdict::Wrong(t) => format!(
                "{}: {} (truth: {})",
                task.name(),
                name_of(p.winner),
                name_of(t)
            ),
            Verdict::Unjudged => format!("{}: {}", task.name(), name_of(p.winner)),
        };
        e.metadata = vec![
            ("seq".into(), p.seq.to_string()),
            ("frame_seq".into(), p.frame_seq.to_string()),
            ("prediction".into(), said.clone()),
        ];
        let class = usize::try_from(p.winner).ok();
        let outline = |e: &mut Entity, polygon: &[[f64; 2]], z: f64| {
            e.lines.push(Line {
                closed: true,
                thickness: 0.01,
                points: polygon.iter().map(|&[x, y]| [x, y, z]).collect(),
                color,
            });
            centre(polygon)
        };
        let at = match task {
            Task::Locations => class.and_then(|i| world.points.get(i)).map(|pt| {
                e.cylinders.push(Cylinder {
                    pose: Pose::at([pt.x, pt.y, 0.004]),
                    size: [0.06, 0.06, 0.008],
                    color: Color([color.0[0], color.0[1], color.0[2], 0.7]),
                });
                [pt.x, pt.y]
            }),
            Task::Rooms => class
                .and_then(|i| world.rooms.get(i))
                .map(|r| outline(&mut e, &r.polygon, 0.006)),
            Task::Events => class
                .and_then(|i| world.events.get(i))
                .map(|ev| outline(&mut e, &ev.polygon, 0.008)),
        };
        // An event not detected clears the highlight (an entity with nothing replaces it).
        if let Some([x, y]) = at {
            let lift = match task {
                Task::Locations => 0.1,
                Task::Rooms => 0.16,
                Task::Events => 0.2,
            };
            e.texts.push(Text {
                pose: Pose::at([x, y, lift]),
                font_size: 0.035,
                color,
                text: said,
            });
        }
        Some(SceneUpdate { entities: vec![e] }.encode())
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

    fn truth(seq: u64, w: &World, point: usize) -> Truth {
        let p = &w.points[point];
        Truth {
            seq,
            x: p.x,
            y: p.y,
            location: point as i32,
            room: w.room_at(p.x, p.y).map_or(NONE, |r| r as i32),
            event: NONE,
            ..Truth::default()
        }
    }

    fn prediction(task: Task, frame_seq: u64, winner: i32) -> Prediction {
        Prediction {
            seq: frame_seq / 10,
            frame_seq,
            task: task as u32,
            winner,
            frames_covered: 10,
            ..Prediction::default()
        }
    }

    /// The strings of a CDR buffer (4-byte length, bytes, NUL), for looking at what is drawn.
    fn texts(cdr: &[u8]) -> String {
        String::from_utf8_lossy(cdr).into_owned()
    }

    #[test]
    fn a_prediction_is_right_wrong_or_unjudged_by_its_last_frames_truth() {
        let w = world("p2");
        let mut v = View::new(Some(w.clone())).unwrap();
        let p = prediction(Task::Locations, 19, 3);
        assert_eq!(v.verdict(Task::Locations, &p), Verdict::Unjudged);
        v.truth(&truth(19, &w, 3), 0);
        assert_eq!(v.verdict(Task::Locations, &p), Verdict::Right);
        let wrong = prediction(Task::Locations, 19, 5);
        assert_eq!(v.verdict(Task::Locations, &wrong), Verdict::Wrong(3));
        // Only the last raw frame's truth judges it.
        v.truth(&truth(18, &w, 5), 0);
        assert_eq!(v.verdict(Task::Locations, &wrong), Verdict::Wrong(3));
    }

    #[test]
    fn a_location_is_drawn_at_its_point_with_its_name_and_the_truth_when_wrong() {
        let w = world("p2");
        let mut v = View::new(Some(w.clone())).unwrap();
        v.truth(&truth(9, &w, 2), 0);
        let right = v.prediction(&prediction(Task::Locations, 9, 2), 7).unwrap();
        assert!(texts(&right).contains(&format!("locations: {} (right)", w.points[2].name)));
        let wrong = v.prediction(&prediction(Task::Locations, 9, 4), 7).unwrap();
        let said = format!(
            "locations: {} (truth: {})",
            w.points[4].name, w.points[2].name
        );
        assert!(texts(&wrong).contains(&said), "{}", texts(&wrong));
        assert!(texts(&wrong).contains("prediction/locations"));
        // The marker is at the predicted point, in the wrong colour.
        let x = w.points[4].x.to_le_bytes();
        assert!(wrong.windows(8).any(|b| b == x));
        let red = WRONG.0[0].to_le_bytes();
        assert!(wrong.windows(8).any(|b| b == red));
        assert_ne!(right, wrong);
    }

    #[test]
    fn a_room_is_outlined_and_an_undetected_event_clears_the_highlight() {
        let w = world("p1");
        let v = View::new(Some(w.clone())).unwrap();
        let room = v.prediction(&prediction(Task::Rooms, 9, 0), 0).unwrap();
        assert!(texts(&room).contains(&format!("rooms: {}", w.rooms[0].name)));
        let event = v.prediction(&prediction(Task::Events, 9, 0), 0).unwrap();
        assert!(texts(&event).contains(&w.events[0].name));
        let none = v.prediction(&prediction(Task::Events, 9, NONE), 0).unwrap();
        assert!(texts(&none).contains("prediction/events"));
        assert!(!texts(&none).contains(&w.events[0].name));
        assert!(none.len() < event.len());
    }

    /// The CDR bytes of string `s` (its length with the NUL, then it), as a field holds it.
    fn cdr_string(s: &str) -> Vec<u8> {
        let mut b = ((s.len() + 1) as u32).to_le_bytes().to_vec();
        b.extend_from_slice(s.as_bytes());
        b.push(0);
        b
    }

    #[test]
    fn a_fleet_robot_is_drawn_in_its_own_frame_with_its_id_over_it() {
        let w = world("p2");
        let has = |b: &[u8], s: &str| b.windows(s.len() + 5).any(|x| x == cdr_string(s));
        let mut own = View::in_frame(Some(w.clone()), "epuck-2", Some("epuck-2".into())).unwrap();
        let robot = own.truth(&truth(9, &w, 2), 0);
        let highlight = own
            .prediction(&prediction(Task::Locations, 9, 2), 0)
            .unwrap();
        for b in [own.scene().unwrap(), &robot, &highlight] {
            assert!(has(b, "epuck-2"), "{}", texts(b));
        }
        // The robot, the highlight and the map are in no other frame.
        assert!(!has(&robot, FRAME) && !has(&highlight, FRAME));
        // Drawn alone, the same robot is in the world's frame, unlabelled.
        let mut alone = View::new(Some(w.clone())).unwrap();
        let robot = alone.truth(&truth(9, &w, 2), 0);
        assert!(has(&robot, FRAME) && !has(&robot, "epuck-2"));
    }

    #[test]
    fn the_moving_obstacles_are_drawn_in_the_views_frame_and_kept_for_late_clients() {
        let w = world("e2-moving");
        let has = |b: &[u8], s: &str| b.windows(s.len() + 5).any(|x| x == cdr_string(s));
        let mut b = Bodies {
            seq: 4,
            count: 11,
            ..Bodies::default()
        };
        b.present[..11].fill(1);
        let mut own = View::in_frame(Some(w.clone()), "sinar-1", None).unwrap();
        assert!(own.bodies_drawn().is_none());
        let drawn = own.bodies(&b, 7).expect("the first message is drawn");
        assert!(has(&drawn, "sinar-1") && has(&drawn, "world/bodies"));
        assert_eq!(own.bodies_drawn(), Some(&drawn[..]));
        // The same poses again: nothing new to draw.
        assert!(own.bodies(&b, 8).is_none());
        // A new view clears what the last one drew, in its frame.
        let cleared = own.bodies_cleared(9);
        assert!(has(&cleared, "sinar-1") && has(&cleared, "world/bodies"));
        assert!(!has(&cleared, "world"), "an empty entity: no metadata");
        // A world without moving bodies draws none.
        let mut p2 = View::new(Some(world("p2"))).unwrap();
        assert!(p2.bodies(&b, 7).is_none());
    }

    #[test]
    fn without_a_world_there_is_no_map_and_no_highlight() {
        let v = View::new(None).unwrap();
        assert!(v.scene().is_none());
        assert!(v.prediction(&prediction(Task::Rooms, 9, 0), 0).is_none());
    }

    #[test]
    fn a_class_the_world_does_not_have_is_named_as_a_number() {
        let w = world("p2");
        let v = View::new(Some(w)).unwrap();
        let p = v
            .prediction(&prediction(Task::Locations, 9, 999), 0)
            .unwrap();
        assert!(texts(&p).contains("prediction/locations"));
        assert!(texts(&p).contains("locations: class 999"), "{}", texts(&p));
    }
}
