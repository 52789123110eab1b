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

/// Messages per second on every topic of `prefix`, counted over `window`.
pub fn rates(prefix: &str, window: Duration) -> Result<Vec<(String, f64)>, PipelineError> {
    use echoloc_schemas::topic::AnyTopic;
    use echoloc_schemas::{Message, Topic};
    let err = |e: echoloc_schemas::bus::BusError| PipelineError::Run(e.to_string());
    let cfg = echoloc_schemas::bus::config(Some(prefix)).map_err(err)?;
    let node = echoloc_schemas::bus::node(&cfg, "pipeline-status").map_err(err)?;
    fn count<T: Message>(
        node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        t: &Topic<T>,
    ) -> Option<Box<dyn Fn() -> u64>> {
        let sub = t.open(node).ok()?.subscriber().ok()?;
        // History replays up to 16 old samples on connect: drop them before counting.
        let _ = sub.drain(|_, _| Ok::<(), echoloc_schemas::bus::BusError>(()));
        let seen = std::cell::Cell::new(0u64);
        Some(Box::new(move || {
            let _ = sub.drain(|_, _| {
                seen.set(seen.get() + 1);
                Ok::<(), echoloc_schemas::bus::BusError>(())
            });
            seen.get()
        }))
    }
    let mut counters = Vec::new();
    for name in supervisor::services_on_prefix(prefix)? {
        let c = match AnyTopic::parse(&name) {
            Some(AnyTopic::Sensors(t)) => count(&node, &t),
            Some(AnyTopic::Truth(t)) => count(&node, &t),
            Some(AnyTopic::Prediction(t)) => count(&node, &t),
            None => None,
        };
        if let Some(c) = c {
            counters.push((name, c));
        }
    }
    // History (up to 16 old samples per topic) arrives with a publisher's next send after we
    // connect: take it during a warm-up that is not counted.
    let warm = std::time::Instant::now();
    while warm.elapsed() < Duration::from_millis(300) {
        for (_, c) in &counters {
            c();
        }
        if node.wait(Duration::from_millis(10)).is_err() {
            break;
        }
    }
    let base: Vec<u64> = counters.iter().map(|(_, c)| c()).collect();
    let start = std::time::Instant::now();
    while start.elapsed() < window {
        for (_, c) in &counters {
            c();
        }
        if node.wait(Duration::from_millis(10)).is_err() {
            break;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    Ok(counters
        .into_iter()
        .zip(base)
        .map(|((n, c), b)| (n, (c() - b) as f64 / secs))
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
        let rec_world = rec
            .metadata()
            .ok()
            .and_then(|m| m.into_iter().find(|(n, _)| n == "run"))
            .and_then(|(_, m)| m.get("world").cloned());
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
