//! # echoloc-pipeline: starts, watches and stops a pipeline (binary `pipeline`, `deploy/pipeline`)
//!
//! `up` checks the config, trains the models that are missing (bootstrap), then starts a
//! detached supervisor and waits until every service runs. The supervisor starts the services
//! in config order with `ECHOLOC_IOX_PREFIX` set, logs each to `<run_dir>/logs/<name>.log`,
//! restarts a service that dies (backoff 0.5 s doubling to 10 s, reset after 30 s of uptime)
//! after removing its dead iceoryx2 resources (`try_cleanup_dead_nodes`), and keeps
//! `<run_dir>/state.json` current. `down` asks it to stop: services are stopped in reverse order
//! with SIGTERM (SIGKILL after 10 s), so the upstream ones drain into the downstream ones and
//! the recorder finishes its file last.

#![warn(missing_docs)]

pub mod config;
pub mod supervisor;

use std::path::PathBuf;
use std::time::Duration;

/// Errors of the pipeline tool.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The config is wrong.
    #[error("{path}: {message}")]
    Config {
        /// The config file.
        path: PathBuf,
        /// What is wrong and what is expected.
        message: String,
    },
    /// Something cannot start or run.
    #[error("{0}")]
    Run(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// Messages per second on every topic of `prefix` over `window`, from the advance of the
/// newest `seq` (the up to 16 history samples a new subscriber gets are older, so they do not
/// count).
pub fn rates(prefix: &str, window: Duration) -> Result<Vec<(String, f64)>, PipelineError> {
    use echoloc_schemas::bus::BusError;
    use echoloc_schemas::topic::AnyTopic;
    use echoloc_schemas::{Message, Topic};
    let err = |e: BusError| PipelineError::Run(e.to_string());
    let cfg = echoloc_schemas::bus::config(Some(prefix)).map_err(err)?;
    let node = echoloc_schemas::bus::node(&cfg, "pipeline-status").map_err(err)?;
    /// Drains and returns the newest seq seen so far.
    type Newest = Box<dyn Fn() -> Option<u64>>;
    fn newest<T: Message>(
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        t: &Topic<T>,
    ) -> Option<Newest> {
        let sub = t.open(node).ok()?.subscriber().ok()?;
        let max = std::cell::Cell::new(None::<u64>);
        Some(Box::new(move || {
            let _ = sub.drain(|m, _| {
                max.set(Some(max.get().map_or(m.seq(), |v| v.max(m.seq()))));
                Ok::<(), BusError>(())
            });
            max.get()
        }))
    }
    let mut topics = Vec::new();
    for name in supervisor::services_on_prefix(prefix)? {
        let n = match AnyTopic::parse(&name) {
            Some(AnyTopic::Sensors(t)) => newest(&node, &t),
            Some(AnyTopic::Truth(t)) => newest(&node, &t),
            Some(AnyTopic::Prediction(t)) => newest(&node, &t),
            Some(AnyTopic::WheelCommand(t)) => newest(&node, &t),
            None => None,
        };
        if let Some(n) = n {
            topics.push((name, n));
        }
    }
    // base: the newest seq at the start, or, for a topic silent until then, the one before its
    // first message in the window.
    let mut base: Vec<Option<u64>> = topics.iter().map(|(_, n)| n()).collect();
    let start = std::time::Instant::now();
    while start.elapsed() < window {
        for ((_, n), b) in topics.iter().zip(base.iter_mut()) {
            let now = n();
            if b.is_none() {
                *b = now.map(|s| s.saturating_sub(1));
            }
        }
        if node.wait(Duration::from_millis(10)).is_err() {
            break;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    Ok(topics
        .into_iter()
        .zip(base)
        .map(|((name, n), b)| {
            let advanced = match (b, n()) {
                (Some(b), Some(e)) => e.saturating_sub(b),
                _ => 0,
            };
            (name, advanced as f64 / secs)
        })
        .collect())
}

/// Finished recordings in `dir` with ground truth (of `world`, when given), sorted by name.
pub fn training_recordings(
    dir: &std::path::Path,
    world: Option<&str>,
) -> Result<Vec<PathBuf>, PipelineError> {
    use echoloc_schemas::recording::Recording;
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|source| PipelineError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    for e in entries.flatten() {
        let p = e.path();
        if p.extension().and_then(|x| x.to_str()) != Some("mcap") {
            continue;
        }
        let Ok(rec) = Recording::open(&p) else {
            tracing::warn!(path = %p.display(), "not a readable recording: skipped");
            continue;
        };
        let topics = rec.topics().unwrap_or_default();
        let has = |t: &str| topics.get(t).is_some_and(|n| *n > 0);
        if !rec.is_complete() || !has("/epuck/sensors") || !has("/epuck/truth") {
            continue;
        }
        let rec_world = rec.run_info().ok().and_then(|m| m.get("world").cloned());
        if let (Some(w), Some(rw)) = (world, &rec_world) {
            if rw != w {
                continue;
            }
        }
        out.push(p);
    }
    out.sort();
    Ok(out)
}
