//! # echoloc-pipeline: starts, watches and stops a pipeline (binary `pipeline`, `deploy/pipeline`)
//!
//! `up` takes the prefix's lock ([`lock`]), checks the config, trains the models that are
//! missing (bootstrap), then starts a detached supervisor ([`supervisor`]) that inherits the
//! lock, and waits until every service is healthy ([`health`]), or stops it all and says which
//! service failed and why. The supervisor starts the services in config order with
//! `ECHOLOC_IOX_PREFIX` and `ECHOLOC_SERVICE` set and tells each publisher how many subscribers
//! the graph declares for it ([`graph`]); it logs each service to `<run_dir>/logs/<name>.log`,
//! restarts a service that dies, and keeps `<run_dir>/state.json` current. `down` asks it to
//! stop: services are stopped in reverse order with SIGTERM (SIGKILL after 10 s), so the
//! upstream ones drain into the downstream ones and the recorder finishes its file last.

#![warn(missing_docs)]

pub mod bootstrap;
pub mod config;
pub mod fleet;
pub mod graph;
pub mod health;
pub mod lock;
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

/// One topic's rate, from the progress of its publisher.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TopicRate {
    /// The topic.
    pub topic: String,
    /// The service publishing it.
    pub service: String,
    /// Messages per second over the window (sent in it).
    pub hz: f64,
    /// The last `seq` published.
    pub last_seq: Option<u64>,
}

/// What a service's progress record says beside its topics, one line each, for `status`: its
/// note (what it uses now, e.g. its model) and every counter that is not zero (what it
/// refused, say). Nothing for a service without a record.
pub fn record_lines(c: &config::Config, service: &str) -> Vec<String> {
    let Ok(cfg) = echoloc_schemas::bus::config(Some(&c.iox_prefix())) else {
        return Vec::new();
    };
    let Some(snap) = echoloc_schemas::progress::Reader::open(&cfg, service)
        .ok()
        .flatten()
        .and_then(|r| r.snapshot())
    else {
        return Vec::new();
    };
    snap.note
        .into_iter()
        .chain(
            snap.counters
                .into_iter()
                .filter(|(_, n)| *n > 0)
                .map(|(name, n)| format!("{n} {name}")),
        )
        .collect()
}

/// Messages per second on every topic the config's services publish, over `window`, from
/// each publisher's count of messages sent in its progress record (no subscriber is opened:
/// looking never slows a lossless run).
pub fn rates(c: &config::Config, window: Duration) -> Result<Vec<TopicRate>, PipelineError> {
    use echoloc_schemas::progress::{Direction, Reader};
    let cfg = echoloc_schemas::bus::config(Some(&c.iox_prefix()))
        .map_err(|e| PipelineError::Run(e.to_string()))?;
    let readers: Vec<(String, Reader)> = c
        .services
        .iter()
        .filter_map(|s| {
            Reader::open(&cfg, &s.name)
                .ok()
                .flatten()
                .map(|r| (s.name.clone(), r))
        })
        .collect();
    let outputs = |r: &Reader| -> Vec<(String, u64, Option<u64>)> {
        r.snapshot()
            .map(|s| {
                s.ports
                    .into_iter()
                    .filter(|p| p.direction == Direction::Output)
                    .map(|p| (p.topic, p.count, p.last_seq))
                    .collect()
            })
            .unwrap_or_default()
    };
    let before: Vec<_> = readers.iter().map(|(_, r)| outputs(r)).collect();
    let start = std::time::Instant::now();
    std::thread::sleep(window);
    let secs = start.elapsed().as_secs_f64().max(1e-9);
    let mut out = Vec::new();
    for ((service, r), before) in readers.iter().zip(before) {
        for (topic, count, last) in outputs(r) {
            let from = before
                .iter()
                .find(|(t, _, _)| *t == topic)
                .map_or(0, |(_, c, _)| *c);
            let advanced = count.saturating_sub(from);
            out.push(TopicRate {
                topic,
                service: service.clone(),
                hz: advanced as f64 / secs,
                last_seq: last,
            });
        }
    }
    out.sort_by(|a, b| a.topic.cmp(&b.topic));
    Ok(out)
}

/// Finished recordings in `dir` with ground truth (of `world` and from `robot`, when given),
/// sorted by name. A recording that does not say which robot its frames are from is skipped
/// with a warning: the trainer would refuse it.
pub fn training_recordings(
    dir: &std::path::Path,
    world: Option<&str>,
    robot: Option<&echoloc_schemas::Robot>,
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
        // A recording `deploy/record` did not finish (interrupted: not the run it was for).
        if p.file_name()
            .is_some_and(|n| n.to_string_lossy().contains(".partial."))
        {
            continue;
        }
        let Ok(rec) = Recording::open(&p) else {
            tracing::warn!(path = %p.display(), "not a readable recording: skipped");
            continue;
        };
        let topics = rec.topics().unwrap_or_default();
        let has = |t: &str| topics.get(t).is_some_and(|n| *n > 0);
        if !rec.is_complete() || !has("/echoloc/sensors") || !has("/echoloc/truth") {
            continue;
        }
        // A recording of the bootstrap's world, by name or by path.
        let rec_world = rec.run_info().ok().and_then(|m| m.get("world").cloned());
        if let (Some(w), Some(rw)) = (world, &rec_world) {
            let ours = echoloc_world::identity::WorldId::of_reference(rw);
            if !ours.same_world(&echoloc_world::identity::WorldId::of_reference(w)) {
                continue;
            }
        }
        match rec.robot() {
            Err(e) => {
                tracing::warn!("skipped: {e}");
                continue;
            }
            Ok(r) => {
                if let Some(d) = robot.and_then(|want| r.difference(want)) {
                    tracing::info!(path = %p.display(), "skipped: another robot's ({d})");
                    continue;
                }
            }
        }
        out.push(p);
    }
    out.sort();
    Ok(out)
}
