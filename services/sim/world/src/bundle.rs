//! A world as files that travel with a recording: its metadata file, its MJCF and every file the
//! MJCF names (`<include file=…>`, meshes, textures), under names relative to the metadata
//! file's folder, and the way back ([`unpack`]) on a machine that has none of them.

use crate::{World, WorldError};
use std::path::{Component, Path, PathBuf};

/// One file of a world: its name relative to the world's folder (`p2.toml`, `p2.xml`,
/// `epuck.xml`), and its bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorldFile {
    /// Relative to the metadata file's folder, `/`-separated, never `..`.
    pub name: String,
    /// Its content.
    pub data: Vec<u8>,
}

/// The values of every `file="…"` attribute in MJCF text (a plain scan: MJCF names other files
/// only there), and whether it sets `meshdir`, `texturedir` or `assetdir`, which move them.
fn named_files(xml: &str) -> (Vec<String>, Option<&'static str>) {
    let mut out = Vec::new();
    let mut rest = xml;
    while let Some(i) = rest.find("file") {
        let before = rest[..i].chars().last();
        let after = &rest[i + 4..];
        rest = after;
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let after = after.trim_start();
        let Some(after) = after.strip_prefix('=') else {
            continue;
        };
        let after = after.trim_start();
        let Some(q) = after.chars().next().filter(|c| *c == '"' || *c == '\'') else {
            continue;
        };
        if let Some(end) = after[1..].find(q) {
            out.push(after[1..1 + end].to_string());
        }
    }
    let moved = ["meshdir", "texturedir", "assetdir"]
        .into_iter()
        .find(|k| xml.contains(k));
    (out, moved)
}

fn relative_name(file: &Path) -> Option<String> {
    let mut parts = Vec::new();
    for c in file.components() {
        match c {
            Component::Normal(p) => parts.push(p.to_str()?.to_string()),
            Component::CurDir => {}
            _ => return None,
        }
    }
    (!parts.is_empty()).then(|| parts.join("/"))
}

impl World {
    /// The world's files: the metadata file first, then the MJCF and what it names (each once).
    /// A file outside the world's folder, or an MJCF that moves its assets with `meshdir` /
    /// `texturedir` / `assetdir`, is refused (it could not be unpacked where MuJoCo looks).
    pub fn files(&self) -> Result<Vec<WorldFile>, WorldError> {
        let base = self
            .metadata_path
            .parent()
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let invalid = |field: &str, message: String| WorldError::Invalid {
            path: self.metadata_path.clone(),
            field: field.to_string(),
            message,
        };
        let read = |path: &Path| {
            std::fs::read(path).map_err(|source| WorldError::Io {
                path: path.to_path_buf(),
                source,
            })
        };
        let meta_name = self
            .metadata_path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("world.toml")
            .to_string();
        let mut out = vec![WorldFile {
            name: meta_name,
            data: read(&self.metadata_path)?,
        }];
        let mjcf_rel = self
            .mjcf_path
            .strip_prefix(&base)
            .unwrap_or(&self.mjcf_path);
        let Some(mjcf_name) = relative_name(mjcf_rel) else {
            return Err(invalid(
                "mjcf",
                format!(
                    "{} is outside the world's folder {}: a recording cannot carry it",
                    self.mjcf_path.display(),
                    base.display()
                ),
            ));
        };
        // MuJoCo resolves every file an MJCF names against the main MJCF's folder.
        let mjcf_dir = Path::new(&mjcf_name)
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let mut queue = vec![mjcf_name];
        while let Some(name) = queue.pop() {
            if out.iter().any(|f| f.name == name) {
                continue;
            }
            let data = read(&base.join(&name))?;
            if name.ends_with(".xml") {
                let text = String::from_utf8_lossy(&data);
                let (files, moved) = named_files(&text);
                if let Some(key) = moved {
                    return Err(invalid(
                        "mjcf",
                        format!("{name} sets {key}: a recording cannot carry a world whose assets are moved"),
                    ));
                }
                for f in files {
                    let Some(rel) = relative_name(&mjcf_dir.join(&f)) else {
                        return Err(invalid(
                            "mjcf",
                            format!("{name} names {f}, outside the world's folder: a recording cannot carry it"),
                        ));
                    };
                    queue.push(rel);
                }
            }
            out.push(WorldFile { name, data });
        }
        Ok(out)
    }
}

/// Writes a world's files into `dir` and loads it from there: `files[0]` is its metadata
/// file (as [`World::files`] orders them). A name that is absolute or climbs out with `..` is
/// refused.
pub fn unpack(files: &[WorldFile], dir: &Path) -> Result<World, WorldError> {
    let Some(first) = files.first() else {
        return Err(WorldError::Invalid {
            path: dir.to_path_buf(),
            field: "files".into(),
            message: "no files: expected the world's metadata file first".into(),
        });
    };
    for f in files {
        let Some(rel) = relative_name(Path::new(&f.name)) else {
            return Err(WorldError::Invalid {
                path: dir.to_path_buf(),
                field: "files".into(),
                message: format!("{:?} is not a plain relative name", f.name),
            });
        };
        let path: PathBuf = dir.join(rel);
        let io = |source| WorldError::Io {
            path: path.clone(),
            source,
        };
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        // Written aside and renamed: another process unpacking the same world at once never
        // reads a half-written file.
        let aside = path.with_extension(format!("part{}", std::process::id()));
        std::fs::write(&aside, &f.data).map_err(io)?;
        std::fs::rename(&aside, &path).map_err(io)?;
    }
    World::load(dir.join(&first.name))
}

/// The world of a recording, and where it came from.
#[derive(Debug, Clone)]
pub struct RecordedWorld {
    /// The world.
    pub world: World,
    /// `embedded` (unpacked from the recording), `--world` or `named` (the run metadata's
    /// reference, found on this machine).
    pub source: &'static str,
}

/// Why a recording's world cannot be had.
#[derive(Debug, thiserror::Error)]
pub enum RecordedWorldError {
    /// Reading the recording failed.
    #[error(transparent)]
    Recording(#[from] echoloc_schemas::recording::RecordingError),
    /// Loading a world failed.
    #[error(transparent)]
    World(#[from] WorldError),
    /// The recording names no world and carries none.
    #[error("{}: the recording carries no world and its run metadata names none: pass --world NAME|PATH", path.display())]
    None {
        /// The recording.
        path: PathBuf,
    },
    /// The world it names is neither carried nor on this machine.
    #[error("{}: recorded in world '{reference}', which it does not carry (recorded before worlds were embedded, or by a recorder that could not read it) and which is not on this machine ({source}): pass --world PATH to its metadata .toml", path.display())]
    NotFound {
        /// The recording.
        path: PathBuf,
        /// The run metadata's `world`.
        reference: String,
        /// Why it was not found.
        source: Box<WorldError>,
    },
    /// `--world` is another world than the one the recording carries.
    #[error("{}: the recording carries world '{embedded}', --world {flag} is world '{given}'{what}: they disagree; leave out --world to use the recording's", path.display())]
    Disagree {
        /// The recording.
        path: PathBuf,
        /// The carried world's name.
        embedded: String,
        /// `--world`.
        flag: String,
        /// Its world's name.
        given: String,
        /// What differs, if the names agree.
        what: String,
    },
}

/// What of the labelling two worlds do not share (points with the graph, rooms, events), as
/// " (its … differ)", or `None` when they label alike.
pub fn differences(a: &World, b: &World) -> Option<String> {
    let mut d = Vec::new();
    if a.points != b.points {
        d.push("points");
    }
    if a.rooms != b.rooms {
        d.push("rooms");
    }
    if a.events != b.events {
        d.push("events");
    }
    (!d.is_empty()).then(|| format!(" (its {} differ)", d.join(", ")))
}

/// The world a recording was made in: the one it carries (`world/…` attachments, written by
/// the recorder) unpacked into a folder of the temporary directory named by their content,
/// else `--world` (`flag`), else the world its run metadata names, if this machine has it.
/// `flag` and a carried world must agree (name, points, rooms, events).
pub fn recorded_world(
    rec: &echoloc_schemas::recording::Recording,
    flag: Option<&str>,
) -> Result<RecordedWorld, RecordedWorldError> {
    let path = rec.path().to_path_buf();
    let dir = crate::default_worlds_dir();
    let meta = rec.metadata()?;
    let carried: Option<&std::collections::BTreeMap<String, String>> = meta
        .iter()
        .find(|(n, m)| n == "world" && m.get("embedded").is_some_and(|v| v == "true"))
        .map(|(_, m)| m);
    let embedded = match carried {
        None => None,
        Some(m) => {
            let first = m.get("metadata_file").cloned().unwrap_or_default();
            let mut files: Vec<WorldFile> = rec
                .attachments()?
                .into_iter()
                .filter_map(|a| {
                    let name = a.name.strip_prefix("world/")?.to_string();
                    Some(WorldFile { name, data: a.data })
                })
                .collect();
            // The metadata file first, each name once (a later segment repeats them).
            let mut seen = std::collections::BTreeSet::new();
            files.retain(|f| seen.insert(f.name.clone()));
            let first = first.strip_prefix("world/").unwrap_or(&first).to_string();
            match files.iter().position(|f| f.name == first) {
                Some(i) => {
                    let f = files.remove(i);
                    files.insert(0, f);
                    let mut h = 0xcbf2_9ce4_8422_2325u64;
                    for f in &files {
                        h = echoloc_schemas::shm::fnv1a_with(h, f.name.as_bytes());
                        h = echoloc_schemas::shm::fnv1a_with(h, &f.data);
                    }
                    let into = std::env::temp_dir().join(format!("echoloc-world-{h:016x}"));
                    Some(unpack(&files, &into)?)
                }
                None => None,
            }
        }
    };
    match (embedded, flag) {
        (Some(e), None) => Ok(RecordedWorld {
            world: e,
            source: "embedded",
        }),
        (e, Some(flag)) => {
            let given = World::load(crate::resolve(flag, &dir)?)?;
            if let Some(e) = e {
                let what = differences(&e, &given);
                if e.name != given.name || what.is_some() {
                    return Err(RecordedWorldError::Disagree {
                        path,
                        embedded: e.name,
                        flag: flag.to_string(),
                        given: given.name,
                        what: what.unwrap_or_default(),
                    });
                }
            }
            Ok(RecordedWorld {
                world: given,
                source: "--world",
            })
        }
        (None, None) => {
            let reference = rec
                .run_info()?
                .get("world")
                .cloned()
                .ok_or(RecordedWorldError::None { path: path.clone() })?;
            let world = crate::resolve(&reference, &dir)
                .and_then(World::load)
                .map_err(|source| RecordedWorldError::NotFound {
                    path,
                    reference,
                    source: Box::new(source),
                })?;
            Ok(RecordedWorld {
                world,
                source: "named",
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_every_file_attribute_and_only_those() {
        let (f, moved) = named_files(
            r#"<include file="epuck.xml"/><mesh name="m" file='parts/m.stl'/><x profile="a"/>"#,
        );
        assert_eq!(f, ["epuck.xml", "parts/m.stl"]);
        assert_eq!(moved, None);
        assert_eq!(named_files(r#"<compiler meshdir="m"/>"#).1, Some("meshdir"));
    }

    #[test]
    fn a_built_in_world_packs_and_unpacks_where_its_files_are_not() {
        let w = World::load(crate::default_worlds_dir().join("p2.toml")).unwrap();
        let files = w.files().unwrap();
        let names: Vec<&str> = files.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["p2.toml", "p2.xml", "epuck.xml"]);
        let dir = tempfile_dir("unpack");
        let back = unpack(&files, &dir).unwrap();
        assert_eq!(back.points, w.points);
        assert_eq!(back.rooms, w.rooms);
        assert_eq!(back.name, "p2");
        assert_eq!(back.mjcf_path, dir.join("p2.xml"));
        assert_eq!(std::fs::read(dir.join("epuck.xml")).unwrap(), files[2].data);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn files_outside_the_folder_are_refused_in_both_directions() {
        let dir = tempfile_dir("outside");
        std::fs::create_dir_all(dir.join("w")).unwrap();
        let p2 = crate::default_worlds_dir().join("p2.toml");
        let text = std::fs::read_to_string(&p2)
            .unwrap()
            .replace("mjcf = \"p2.xml\"", "mjcf = \"../p2.xml\"");
        std::fs::write(dir.join("w/mine.toml"), text).unwrap();
        std::fs::copy(
            crate::default_worlds_dir().join("p2.xml"),
            dir.join("p2.xml"),
        )
        .unwrap();
        let w = World::load(dir.join("w/mine.toml")).unwrap();
        let e = w.files().unwrap_err().to_string();
        assert!(e.contains("outside the world's folder"), "{e}");
        let bad = [WorldFile {
            name: "../evil.toml".into(),
            data: vec![],
        }];
        let e = unpack(&bad, &dir).unwrap_err().to_string();
        assert!(e.contains("not a plain relative name"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn tempfile_dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("echoloc-world-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }
}
