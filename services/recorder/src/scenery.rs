//! The world in the recording: its files as attachments (so the recording needs nothing else),
//! its static scene on `/world/scene`, its moving bodies on `/world/bodies` and the robot's pose
//! on `/world/robot` (so Foxglove shows the robot and the obstacles moving on the map), all as
//! `echoloc_scene` makes them.
//!
//! The world is the one `--world` names, else the one the stream's `world` attribute names
//! (the simulator's). The two must agree. A world that cannot be found or drawn is not a
//! reason to stop recording: the segment's `world` metadata says why it is not embedded.

use crate::RecorderError;
use echoloc_scene::bodies::{MovingBodies, BODIES_TOPIC};
use echoloc_scene::foxglove::{SCHEMA, SCHEMA_NAME};
use echoloc_scene::{ROBOT_TOPIC, SCENE_TOPIC};
use echoloc_schemas::recording::{ChannelId, RecordingWriter};
use echoloc_schemas::{Bodies, Truth};
use echoloc_world::World;
use std::collections::BTreeMap;

/// Attachment names are `world/<file>`; the metadata file is the first.
pub const ATTACHMENT_PREFIX: &str = "world/";

/// What of the world one segment holds.
#[derive(Default)]
pub struct Scenery {
    /// The world `--world` names.
    requested: Option<String>,
    /// The world's name once this segment has it (embedded or said why not).
    embedded: Option<String>,
    /// The reference (name or path) of the world embedded, once it is.
    reference: Option<String>,
    robot: Option<ChannelId>,
    robot_seq: u32,
    /// The embedded world's moving bodies (none until a world is embedded).
    moving: Option<MovingBodies>,
    bodies: Option<ChannelId>,
    bodies_seq: u32,
    /// Whether a bodies message of another world has been refused (and said).
    bodies_refused: bool,
}

/// Loads a world by name (built in) or metadata path.
fn load(reference: &str) -> Result<World, String> {
    echoloc_world::load_reference(reference).map_err(|e| e.to_string())
}

/// Whether the world `reference` names can be embedded (its files found and carried).
pub fn check(reference: &str) -> Result<(), String> {
    let world = load(reference)?;
    world.files().map_err(|e| e.to_string())?;
    Ok(())
}

fn media_type(name: &str) -> &'static str {
    match name.rsplit('.').next() {
        Some("toml") => "application/toml",
        Some("xml") => "application/xml",
        Some("stl") => "model/stl",
        Some("obj") => "model/obj",
        Some("png") => "image/png",
        _ => "application/octet-stream",
    }
}

impl Scenery {
    /// A segment's scenery, for the world `--world` names (if any).
    pub fn new(requested: Option<String>) -> Scenery {
        Scenery {
            requested,
            ..Scenery::default()
        }
    }

    /// Embeds the `--world` world now (the start of a segment).
    pub fn start(&mut self, w: &mut RecordingWriter) -> Result<(), RecorderError> {
        if let Some(r) = self.requested.clone() {
            self.embed(w, &r)?;
        }
        Ok(())
    }

    /// The stream names its world (the `world` attribute): embeds it if nothing is yet, and
    /// refuses one that is not the `--world` world.
    pub fn stream_world(
        &mut self,
        w: &mut RecordingWriter,
        reference: &str,
    ) -> Result<(), RecorderError> {
        if let Some(requested) = &self.requested {
            let name_of = |r: &str| load(r).map(|w| w.name).unwrap_or_else(|_| r.to_string());
            let (ours, theirs) = (name_of(requested), name_of(reference));
            if ours != theirs {
                return Err(RecorderError::WorldConflict {
                    flag: requested.clone(),
                    stream: reference.to_string(),
                });
            }
            return Ok(());
        }
        if self.embedded.is_none() {
            self.embed(w, reference)?;
        }
        Ok(())
    }

    fn embed(&mut self, w: &mut RecordingWriter, reference: &str) -> Result<(), RecorderError> {
        let mut meta = BTreeMap::from([("reference".to_string(), reference.to_string())]);
        match Self::write_world(w, reference) {
            Ok((world, names, not_drawn, moving)) => {
                match moving {
                    Ok(m) => self.moving = (!m.is_empty()).then_some(m),
                    // The raw bodies messages are recorded all the same.
                    Err(reason) => {
                        tracing::warn!(world = %world.name, "its moving bodies are not drawn: {reason}");
                        meta.insert("bodies_not_drawn".into(), reason);
                    }
                }
                meta.insert("name".into(), world.name.clone());
                meta.insert("embedded".into(), "true".into());
                meta.insert("metadata_file".into(), names[0].clone());
                meta.insert("files".into(), names.join(","));
                if !not_drawn.is_empty() {
                    meta.insert("not_drawn".into(), not_drawn.join(","));
                }
                tracing::info!(world = %world.name, files = names.len(), "embedded the world and its scene");
                self.embedded = Some(world.name);
                self.reference = Some(reference.to_string());
            }
            Err(reason) => {
                tracing::warn!(world = reference, "the world is not embedded: {reason}");
                meta.insert("embedded".into(), "false".into());
                meta.insert("reason".into(), reason);
                self.embedded = Some(reference.to_string());
            }
        }
        w.write_metadata("world", meta)?;
        Ok(())
    }

    #[allow(clippy::type_complexity)]
    fn write_world(
        w: &mut RecordingWriter,
        reference: &str,
    ) -> Result<
        (
            World,
            Vec<String>,
            Vec<String>,
            Result<MovingBodies, String>,
        ),
        String,
    > {
        let world = load(reference)?;
        let files = world.files().map_err(|e| e.to_string())?;
        let scene = echoloc_scene::world_scene(&world, 0).map_err(|e| e.to_string())?;
        let moving = MovingBodies::of(&world).map_err(|e| e.to_string());
        let mut names = Vec::new();
        for f in &files {
            let name = format!("{ATTACHMENT_PREFIX}{}", f.name);
            w.attach(&name, media_type(&f.name), &f.data, 0)
                .map_err(|e| e.to_string())?;
            names.push(name);
        }
        let ch = w
            .raw_channel(SCENE_TOPIC, SCHEMA_NAME, SCHEMA)
            .map_err(|e| e.to_string())?;
        w.write_raw(ch, 0, 0, &scene.update.encode())
            .map_err(|e| e.to_string())?;
        Ok((world, names, scene.not_drawn, moving))
    }

    /// The reference (name or path) of the world this segment embedded, if it did: what a
    /// successor embeds before it writes what its predecessor's journal held, so that those
    /// frames are drawn on their map too.
    pub fn reference(&self) -> Option<&str> {
        self.reference.as_deref()
    }

    /// Draws the robot where a `Truth` message says it is.
    pub fn truth(&mut self, w: &mut RecordingWriter, t: &Truth) -> Result<(), RecorderError> {
        let ch = match self.robot {
            Some(c) => c,
            None => {
                let c = w.raw_channel(ROBOT_TOPIC, SCHEMA_NAME, SCHEMA)?;
                self.robot = Some(c);
                c
            }
        };
        let update = echoloc_scene::robot(t.stamp_ns, t.x, t.y, t.heading);
        w.write_raw(ch, self.robot_seq, t.stamp_ns, &update.encode())?;
        self.robot_seq = self.robot_seq.wrapping_add(1);
        Ok(())
    }

    /// Draws the world's moving bodies where a `Bodies` message says they are, when one moved
    /// enough since its last drawing ([`MovingBodies::update`]). Nothing is drawn before the
    /// world is embedded, or for a world without moving bodies (the raw messages are recorded
    /// all the same).
    pub fn bodies(&mut self, w: &mut RecordingWriter, b: &Bodies) -> Result<(), RecorderError> {
        let Some(moving) = self.moving.as_mut() else {
            return Ok(());
        };
        let update = match moving.update(b, b.stamp_ns) {
            Ok(Some(u)) => u,
            Ok(None) => return Ok(()),
            Err(e) => {
                if !self.bodies_refused {
                    tracing::warn!("{e} (said once per segment; the messages are recorded)");
                    self.bodies_refused = true;
                }
                return Ok(());
            }
        };
        let ch = match self.bodies {
            Some(c) => c,
            None => {
                let c = w.raw_channel(BODIES_TOPIC, SCHEMA_NAME, SCHEMA)?;
                self.bodies = Some(c);
                c
            }
        };
        w.write_raw(ch, self.bodies_seq, b.stamp_ns, &update.encode())?;
        self.bodies_seq = self.bodies_seq.wrapping_add(1);
        Ok(())
    }
}
