//! What makes two worlds one: their name and their content. A world given by name (`p2`) or by
//! the path of its metadata file (`path/to/h1.toml`) is the same world whenever its files are
//! the same, wherever they are; a world whose files changed under the same name is another.
//! A model's provenance names the world it was trained in with both ([`WorldId::provenance`]),
//! and every place that lets a model score a stream or a recording asks [`WorldId::check_model`].

use crate::bundle::WorldFile;
use crate::World;

/// Provenance key of the world's fingerprint (beside `world`, its name).
pub const FINGERPRINT_KEY: &str = "world_fingerprint";

/// A world's identity: its name, and the fingerprint of its files when they are at hand.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorldId {
    /// The name its metadata file gives it.
    pub name: String,
    /// [`fingerprint`] of its files; `None` where they are not at hand (a path on another
    /// machine, a model trained before models carried it).
    pub fingerprint: Option<u64>,
}

/// FNV-1a of a world's files: the metadata file's content, and every other file's name (the
/// name the metadata and MJCF refer to it by) and content. Where the files are, and the
/// metadata file's own name, do not count.
pub fn fingerprint(files: &[WorldFile]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for (i, f) in files.iter().enumerate() {
        if i > 0 {
            h = echoloc_schemas::shm::fnv1a_with(h, f.name.as_bytes());
        }
        h = echoloc_schemas::shm::fnv1a_with(h, &(f.data.len() as u64).to_le_bytes());
        h = echoloc_schemas::shm::fnv1a_with(h, &f.data);
    }
    h
}

impl WorldId {
    /// The identity of a loaded world (its files read again; without them, its name alone).
    pub fn of(world: &World) -> WorldId {
        WorldId {
            name: world.name.clone(),
            fingerprint: world.files().ok().map(|f| fingerprint(&f)),
        }
    }

    /// The identity of the world a reference names (a stream's `world` attribute: a built-in
    /// name or a metadata file's path), loaded where this machine has it; else the name the
    /// reference gives (a built-in's name, a path's file stem), without a fingerprint.
    pub fn of_reference(reference: &str) -> WorldId {
        match crate::load_reference(reference) {
            Ok(w) => WorldId::of(&w),
            Err(_) => WorldId {
                name: std::path::Path::new(reference)
                    .file_stem()
                    .map_or(reference.to_string(), |s| s.to_string_lossy().into_owned()),
                fingerprint: None,
            },
        }
    }

    /// The identity a model's provenance gives (`world`, `world_fingerprint`); `None` without
    /// a world.
    pub fn from_provenance(p: &std::collections::HashMap<String, String>) -> Option<WorldId> {
        Some(WorldId {
            name: p.get("world")?.clone(),
            fingerprint: p
                .get(FINGERPRINT_KEY)
                .and_then(|f| u64::from_str_radix(f, 16).ok()),
        })
    }

    /// The provenance entries that record it.
    pub fn provenance(&self) -> Vec<(String, String)> {
        let mut out = vec![("world".to_string(), self.name.clone())];
        if let Some(f) = self.fingerprint {
            out.push((FINGERPRINT_KEY.to_string(), format!("{f:016x}")));
        }
        out
    }

    /// Whether a stream or recording of this world may be scored by a model trained in
    /// `model`: the same name, and the same files where both fingerprints are known. The
    /// error says which differs, as "… world 'x' …" text for the caller's message.
    pub fn check_model(&self, model: &WorldId) -> Result<(), String> {
        if self.name != model.name {
            return Err(format!(
                "recorded in world '{}', but the model was trained in world '{}': use a \
                 recording of '{}', or a model of '{}'",
                self.name, model.name, model.name, self.name
            ));
        }
        match (self.fingerprint, model.fingerprint) {
            (Some(ours), Some(theirs)) if ours != theirs => Err(format!(
                "recorded in world '{}' whose files differ from those of the '{}' the model was \
                 trained in (fingerprint {ours:016x}, the model's {theirs:016x}): the world \
                 changed under the same name; train a model in these files, or record in the \
                 ones it was trained in",
                self.name, model.name
            )),
            _ => Ok(()),
        }
    }

    /// Whether two recordings are of one world: the same name, and the same files where both
    /// are known.
    pub fn same_world(&self, other: &WorldId) -> bool {
        self.name == other.name
            && match (self.fingerprint, other.fingerprint) {
                (Some(a), Some(b)) => a == b,
                _ => true,
            }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A copy of built-in `world`'s files in `into`, its metadata file's text edited by `edit`.
    fn copy_of(world: &str, into: &std::path::Path, edit: impl Fn(String) -> String) -> World {
        let files = crate::load_reference(world).unwrap().files().unwrap();
        for (i, f) in files.iter().enumerate() {
            let p = into.join(&f.name);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            if i == 0 {
                std::fs::write(&p, edit(String::from_utf8(f.data.clone()).unwrap())).unwrap();
            } else {
                std::fs::write(&p, &f.data).unwrap();
            }
        }
        World::load(into.join(&files[0].name)).unwrap()
    }

    #[test]
    fn a_world_is_its_name_and_its_files_wherever_they_are() {
        let dir = std::env::temp_dir().join(format!("echoloc-world-id-{}", std::process::id()));
        let builtin = WorldId::of_reference("p1");
        assert_eq!(builtin.name, "p1");
        assert!(builtin.fingerprint.is_some());
        // A copy elsewhere, by path: the same world.
        let copy = copy_of("p1", &dir.join("a"), |t| t);
        let by_path = WorldId::of_reference(copy.metadata_path.to_str().unwrap());
        assert_eq!(by_path, builtin);
        by_path.check_model(&builtin).unwrap();
        // A file changed under the same name: another world, said so.
        let edited = copy_of("p1", &dir.join("b"), |t| t + "\n# a wall moved\n");
        let changed = WorldId::of(&edited);
        assert_eq!(changed.name, "p1");
        assert_ne!(changed.fingerprint, builtin.fingerprint);
        let e = changed.check_model(&builtin).unwrap_err();
        assert!(e.contains("files differ") && e.contains("'p1'"), "{e}");
        assert!(!changed.same_world(&builtin));
        // Another name is another world; a model without a fingerprint is judged by name.
        let e = WorldId::of_reference("p2")
            .check_model(&builtin)
            .unwrap_err();
        assert!(e.contains("world 'p2'") && e.contains("world 'p1'"), "{e}");
        let old = WorldId {
            name: "p1".into(),
            fingerprint: None,
        };
        changed.check_model(&old).unwrap();
        // What the provenance keeps, it gives back.
        let p: std::collections::HashMap<_, _> = builtin.provenance().into_iter().collect();
        assert_eq!(WorldId::from_provenance(&p), Some(builtin));
        // A path this machine does not have: its file stem, no fingerprint.
        assert_eq!(
            WorldId::of_reference("/nowhere/h1.toml"),
            WorldId {
                name: "h1".into(),
                fingerprint: None
            }
        );
        let _ = std::fs::remove_dir_all(dir);
    }
}
