//! Settings from a TOML file with flags over it, for every binary that takes `--config`.
//!
//! A binary's raw settings are one struct that clap parses as flags and serde reads from the
//! file (every key optional, kebab-case in both). The file is read into that struct (so an
//! unknown key or a wrong type is refused, naming the file), both are turned into TOML tables
//! without their unset keys, the flags' keys replace the file's, and the result is read back.
//! A new setting is one field; nothing lists the fields a second time.

use serde::de::DeserializeOwned;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Why the layered settings cannot be had.
#[derive(Debug, thiserror::Error)]
pub enum LayerError {
    /// The config file cannot be read or is not the settings.
    #[error("{}: {message}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The flags cannot be put over the file: a value TOML cannot hold (a number beyond
    /// i64, a path that is not UTF-8).
    #[error(
        "{}: the flags cannot be combined with this config file: {message} (TOML holds no \
         integer beyond 9223372036854775807 and no path that is not UTF-8)",
        path.display()
    )]
    Merge {
        /// The config file.
        path: PathBuf,
        /// What TOML said.
        message: String,
    },
}

/// Reads `path` as the settings `T`.
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T, LayerError> {
    let err = |message: String| LayerError::File {
        path: path.to_path_buf(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    toml::from_str(&text).map_err(|e| err(e.to_string().trim_end().to_string()))
}

/// `flags` over the settings in `file` (if any): each key set in `flags` replaces the file's.
/// `T` must serialise an unset key as nothing (an `Option` that is `None`, or a field with
/// `skip_serializing_if`), so that an unset flag does not hide the file's value. Without a
/// file the flags are the settings as they are.
pub fn layered<T: Serialize + DeserializeOwned + Clone>(
    file: Option<&Path>,
    flags: &T,
) -> Result<T, LayerError> {
    let Some(path) = file else {
        return Ok(flags.clone());
    };
    let merge = |e: &dyn std::fmt::Display| LayerError::Merge {
        path: path.to_path_buf(),
        message: e.to_string().trim_end().to_string(),
    };
    let table = |settings: &T| toml::Table::try_from(settings).map_err(|e| merge(&e));
    let mut merged = table(&load::<T>(path)?)?;
    merged.extend(table(flags)?);
    toml::Value::Table(merged)
        .try_into()
        .map_err(|e: toml::de::Error| merge(&e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "kebab-case")]
    struct Raw {
        name: Option<String>,
        rate_hz: Option<f64>,
        steps: Option<u64>,
        grid: Option<Vec<f64>>,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        marks: Vec<String>,
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        quiet: bool,
    }

    fn file(text: &str) -> tempfile::NamedTempFile {
        let f = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(f.path(), text).unwrap();
        f
    }

    #[test]
    fn flags_replace_the_files_keys_and_leave_the_rest() {
        let f = file(
            "name = \"file\"\nrate-hz = 0.1\ngrid = [1.0, 2.0]\nmarks = [\"a\"]\nquiet = true\n",
        );
        let flags = Raw {
            rate_hz: Some(1e-17),
            steps: Some(u64::MAX >> 1),
            ..Raw::default()
        };
        let got: Raw = layered(Some(f.path()), &flags).unwrap();
        assert_eq!(
            got,
            Raw {
                name: Some("file".into()),
                rate_hz: Some(1e-17),
                steps: Some(u64::MAX >> 1),
                grid: Some(vec![1.0, 2.0]),
                marks: vec!["a".into()],
                quiet: true,
            }
        );
        let flags = Raw {
            marks: vec!["b".into(), "c".into()],
            grid: Some(vec![]),
            ..Raw::default()
        };
        let got: Raw = layered(Some(f.path()), &flags).unwrap();
        assert_eq!(got.marks, ["b", "c"]);
        assert_eq!(got.grid, Some(vec![]));
        assert_eq!(got.name.as_deref(), Some("file"));
    }

    #[test]
    fn without_a_file_the_flags_are_the_settings() {
        let flags = Raw {
            name: Some("x".into()),
            rate_hz: Some(f64::NAN),
            ..Raw::default()
        };
        let got: Raw = layered(None, &flags).unwrap();
        assert_eq!(got.name.as_deref(), Some("x"));
        assert!(got.rate_hz.unwrap().is_nan());
        assert_eq!(
            layered::<Raw>(None, &Raw::default()).unwrap(),
            Raw::default()
        );
        // Without a file, any u64: nothing goes through TOML.
        let big = Raw {
            steps: Some(u64::MAX),
            ..Raw::default()
        };
        assert_eq!(layered(None, &big).unwrap().steps, Some(u64::MAX));
    }

    #[test]
    fn a_flag_toml_cannot_hold_over_a_file_is_an_error_naming_the_file() {
        let f = file("name = \"file\"\n");
        let big = Raw {
            steps: Some(u64::MAX),
            ..Raw::default()
        };
        let e = layered(Some(f.path()), &big).unwrap_err().to_string();
        assert!(
            e.starts_with(&f.path().display().to_string()) && e.contains("9223372036854775807"),
            "{e}"
        );
    }

    #[test]
    fn a_bad_file_is_refused_naming_it_and_the_key() {
        for (text, needle) in [
            ("nmae = \"x\"\n", "nmae"),
            ("steps = \"ten\"\n", "steps"),
            ("steps = -1\n", "steps"),
            ("name = \n", "name"),
        ] {
            let f = file(text);
            let e = layered::<Raw>(Some(f.path()), &Raw::default()).unwrap_err();
            let s = e.to_string();
            assert!(
                s.starts_with(&f.path().display().to_string()) && s.contains(needle),
                "{text:?}: {s}"
            );
        }
        let e = layered::<Raw>(
            Some(Path::new("/nonexistent/echoloc.toml")),
            &Raw::default(),
        )
        .unwrap_err();
        assert!(
            e.to_string().starts_with("/nonexistent/echoloc.toml: "),
            "{e}"
        );
    }
}
