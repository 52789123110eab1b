//! The pipeline as a graph: which topics each service consumes and publishes. The supervisor
//! knows it, so it tells each publisher how many subscribers to wait for (lossless is lossless
//! from the first frame, and through a consumer's restart), and it judges health by comparing
//! each consumer's progress with its producer's.

use crate::config::{Bin, Config};
use crate::PipelineError;
use echoloc_schemas::{topic, Task};

/// One service's place in the graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    /// Topics it subscribes to.
    pub inputs: Vec<String>,
    /// Topics it publishes.
    pub outputs: Vec<String>,
    /// An observer (the monitor): never waited for, never judged by its inputs.
    pub observer: bool,
    /// Input `seq`s per output `seq` (a downsampler's d_t; 1 for a reservoir, whose prediction
    /// has its block's seq).
    pub ratio: u64,
}

/// The whole graph, in the config's service order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Graph {
    /// Per service.
    pub nodes: Vec<Node>,
    /// The services' names, in the same order.
    pub names: Vec<String>,
}

/// What a Zenoh bridge service carries: the prediction topics of its `--prediction` tasks, or
/// a robot's raw stream: sensors, and truth unless `--no-truth` (also what a simulator or
/// replay publishes).
fn raw_stream(s: &crate::config::Service) -> Vec<String> {
    let predictions: Vec<String> = s
        .args
        .iter()
        .enumerate()
        .filter(|(_, a)| *a == "--prediction")
        .filter_map(|(i, _)| s.args.get(i + 1))
        .map(String::as_str)
        .chain(
            s.args
                .iter()
                .filter_map(|a| a.strip_prefix("--prediction=")),
        )
        .filter_map(|t| t.parse::<Task>().ok())
        .map(|t| topic::prediction(t).name().to_string())
        .collect();
    if !predictions.is_empty() {
        return predictions;
    }
    if s.has("--no-truth") {
        vec![topic::sensors().name().into()]
    } else {
        vec![topic::sensors().name().into(), topic::truth().name().into()]
    }
}

impl Graph {
    /// The graph of a config. A reservoir's input is the downsampled stream of its model's
    /// d_t (`--d-t` in its args, else read from the model file, which must exist).
    pub fn of(c: &Config) -> Result<Graph, PipelineError> {
        let mut nodes = Vec::new();
        for s in &c.services {
            let bad = |message: String| PipelineError::Config {
                path: c.path.clone(),
                message: format!("service '{}': {message}", s.name),
            };
            let node = match s.bin {
                // A source of a robot's raw stream; the importer's is a remote robot's (its
                // truth unless the remote has none, which the importer checks).
                Bin::EpuckSim | Bin::Replay | Bin::ZenohImport => Node {
                    inputs: vec![],
                    outputs: raw_stream(s),
                    observer: false,
                    ratio: 1,
                },
                Bin::EpuckBridge => Node {
                    inputs: vec![],
                    outputs: vec![topic::sensors().name().into()],
                    observer: false,
                    ratio: 1,
                },
                // A consumer of the raw stream, like the recorder: a lossless source waits for
                // it, and for its successor.
                Bin::ZenohExport => Node {
                    inputs: raw_stream(s),
                    outputs: vec![],
                    observer: false,
                    ratio: 1,
                },
                Bin::Downsampler => {
                    let d_t: u32 = s
                        .arg("--d-t")
                        .and_then(|d| d.parse().ok())
                        .ok_or_else(|| bad("needs `--d-t N`".into()))?;
                    Node {
                        inputs: vec![topic::sensors().name().into()],
                        outputs: vec![topic::downsampled(d_t).name().into()],
                        observer: false,
                        ratio: d_t as u64,
                    }
                }
                Bin::Reservoir => {
                    let r = s.reservoir().ok_or_else(|| {
                        bad("a reservoir service needs `task` and `model`".into())
                    })?;
                    let task: Task = r.task;
                    let d_t = match s.arg("--d-t") {
                        Some(d) => d
                            .parse()
                            .map_err(|_| bad(format!("--d-t {d}: not a number")))?,
                        None => {
                            let path = c.resolve(r.model);
                            echoloc_reservoir::service::load_model(&path, None, None)
                                .map_err(|e| bad(e.to_string()))?
                                .d_t
                        }
                    };
                    Node {
                        inputs: vec![topic::downsampled(d_t).name().into()],
                        outputs: vec![topic::prediction(task).name().into()],
                        observer: false,
                        ratio: 1,
                    }
                }
                Bin::Recorder | Bin::Monitor | Bin::Viz => Node {
                    inputs: vec![],
                    outputs: vec![],
                    observer: matches!(s.bin, Bin::Monitor | Bin::Viz),
                    ratio: 1,
                },
            };
            nodes.push(node);
        }
        // The recorder records what the others publish (or the `--topic`s it is given); the
        // monitor watches sensors, truth and predictions.
        let published: Vec<String> = nodes.iter().flat_map(|n| n.outputs.clone()).collect();
        for (s, node) in c.services.iter().zip(nodes.iter_mut()) {
            match s.bin {
                Bin::Recorder => {
                    let chosen: Vec<&str> = s
                        .args
                        .iter()
                        .enumerate()
                        .filter(|(_, a)| *a == "--topic")
                        .filter_map(|(i, _)| s.args.get(i + 1).map(String::as_str))
                        .chain(s.args.iter().filter_map(|a| a.strip_prefix("--topic=")))
                        .collect();
                    node.inputs = published
                        .iter()
                        .filter(|t| chosen.is_empty() || chosen.contains(&t.as_str()))
                        .cloned()
                        .collect();
                }
                Bin::Monitor | Bin::Viz => {
                    node.inputs = published
                        .iter()
                        .filter(|t| {
                            *t == topic::sensors().name()
                                || *t == topic::truth().name()
                                || t.starts_with("echoloc/prediction/")
                        })
                        .cloned()
                        .collect();
                }
                _ => {}
            }
        }
        let names = c.services.iter().map(|s| s.name.clone()).collect();
        Ok(Graph { nodes, names })
    }

    /// Services that must receive every message of `topic` (observers are not counted).
    pub fn consumers(&self, topic: &str) -> usize {
        self.nodes
            .iter()
            .filter(|n| !n.observer && n.inputs.iter().any(|t| t == topic))
            .count()
    }

    /// The names of the services that must receive every message of service `i`'s outputs, as
    /// the supervisor passes them in [`echoloc_schemas::progress::DECLARED_CONSUMERS_ENV`]:
    /// `topic=name,name;topic=name`.
    pub fn declared_consumers(&self, i: usize) -> String {
        self.nodes[i]
            .outputs
            .iter()
            .map(|t| {
                let names: Vec<&str> = self
                    .nodes
                    .iter()
                    .zip(&self.names)
                    .filter(|(n, _)| !n.observer && n.inputs.iter().any(|x| x == t))
                    .map(|(_, name)| name.as_str())
                    .collect();
                format!("{t}={}", names.join(","))
            })
            .collect::<Vec<_>>()
            .join(";")
    }

    /// The services (not observers) that consume an output of service `i`.
    pub fn consumers_of(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        let outputs = &self.nodes[i].outputs;
        self.nodes.iter().enumerate().filter_map(move |(j, n)| {
            (j != i && !n.observer && n.inputs.iter().any(|t| outputs.contains(t))).then_some(j)
        })
    }

    /// The service that publishes `topic`.
    pub fn producer(&self, topic: &str) -> Option<usize> {
        self.nodes
            .iter()
            .position(|n| n.outputs.iter().any(|t| t == topic))
    }

    /// The bus flags the supervisor gives service `i`: how many subscribers each of its
    /// outputs waits for (the graph's consumers of it).
    pub fn bus_args(&self, c: &Config, i: usize) -> Vec<String> {
        let node = &self.nodes[i];
        let n = |t: &str| self.consumers(t).to_string();
        match c.services[i].bin {
            Bin::EpuckSim | Bin::Replay => {
                let mut a = vec!["--min-subscribers".into(), n(topic::sensors().name())];
                a.push("--min-truth-subscribers".into());
                a.push(n(topic::truth().name()));
                a
            }
            Bin::ZenohImport if node.outputs[0] != topic::sensors().name() => {
                // Predictions: each task's topic has the same consumers (a recorder, …).
                vec!["--min-subscribers".into(), n(&node.outputs[0])]
            }
            Bin::ZenohImport => {
                let mut a = vec!["--min-subscribers".into(), n(topic::sensors().name())];
                if node.outputs.len() > 1 {
                    a.push("--min-truth-subscribers".into());
                    a.push(n(topic::truth().name()));
                }
                a
            }
            Bin::EpuckBridge | Bin::Downsampler | Bin::Reservoir => {
                vec!["--min-subscribers".into(), n(&node.outputs[0])]
            }
            Bin::Recorder | Bin::Monitor | Bin::Viz | Bin::ZenohExport => vec![],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn config(services: &str) -> Config {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, format!("run_dir = \"run\"\n{services}")).unwrap();
        Config::load(&p, dir.path()).unwrap()
    }

    #[test]
    fn a_bridged_run_waits_for_the_exporter_and_the_importer_for_its_consumers() {
        // Machine A: the simulator and its exporter; machine B: the importer as the source.
        let a = config(
            r#"
[[service]]
name = "export"
bin = "zenoh-export"
args = ["--robot-id", "epuck-1"]
[[service]]
name = "sim"
bin = "epuck-sim"
"#,
        );
        let g = Graph::of(&a).unwrap();
        assert_eq!(g.consumers("echoloc/sensors"), 1);
        assert_eq!(g.consumers("echoloc/truth"), 1);
        assert_eq!(
            g.declared_consumers(1),
            "echoloc/sensors=export;echoloc/truth=export"
        );
        assert!(g.bus_args(&a, 0).is_empty());
        let (bin, args) = a.command(&a.services[0], Path::new("/bin"), 0);
        assert_eq!(bin, Path::new("/bin/zenoh-bridge"));
        assert_eq!(args, ["export", "--robot-id", "epuck-1"]);
        let b = config(
            r#"
[[service]]
name = "recorder"
bin = "recorder"
[[service]]
name = "ds10"
bin = "downsampler"
args = ["--d-t", "10"]
[[service]]
name = "import"
bin = "zenoh-import"
args = ["--robot-id", "epuck-1"]
"#,
        );
        let g = Graph::of(&b).unwrap();
        assert_eq!(g.producer("echoloc/truth"), Some(2));
        assert_eq!(
            g.bus_args(&b, 2),
            ["--min-subscribers", "2", "--min-truth-subscribers", "1"]
        );
        let hardware = config(
            r#"
[[service]]
name = "ds10"
bin = "downsampler"
args = ["--d-t", "10"]
[[service]]
name = "import"
bin = "zenoh-import"
args = ["--robot-id", "epuck-1", "--no-truth"]
"#,
        );
        let g = Graph::of(&hardware).unwrap();
        assert_eq!(g.producer("echoloc/truth"), None);
        assert_eq!(g.bus_args(&hardware, 1), ["--min-subscribers", "1"]);
    }

    #[test]
    fn every_publisher_waits_for_the_consumers_the_config_declares() {
        let c = config(
            r#"
[[service]]
name = "recorder"
bin = "recorder"
[[service]]
name = "monitor"
bin = "monitor"
[[service]]
name = "rooms"
bin = "reservoir"
task = "rooms"
model = "none.safetensors"
args = ["--d-t", "20"]
[[service]]
name = "ds10"
bin = "downsampler"
args = ["--d-t", "10"]
[[service]]
name = "ds20"
bin = "downsampler"
args = ["--d-t=20"]
[[service]]
name = "sim"
bin = "epuck-sim"
"#,
        );
        let g = Graph::of(&c).unwrap();
        // sensors: two downsamplers and the recorder (the monitor is an observer)
        assert_eq!(g.consumers("echoloc/sensors"), 3);
        assert_eq!(g.consumers("echoloc/truth"), 1);
        assert_eq!(g.consumers("echoloc/sensors/ds10"), 1, "the recorder only");
        assert_eq!(g.consumers("echoloc/sensors/ds20"), 2);
        assert_eq!(g.consumers("echoloc/prediction/rooms"), 1);
        assert_eq!(
            g.bus_args(&c, 5),
            ["--min-subscribers", "3", "--min-truth-subscribers", "1"]
        );
        assert_eq!(g.bus_args(&c, 4), ["--min-subscribers", "2"]);
        assert_eq!(g.bus_args(&c, 2), ["--min-subscribers", "1"]);
        assert!(g.bus_args(&c, 0).is_empty());
        assert_eq!(g.producer("echoloc/sensors/ds20"), Some(4));
        assert_eq!(g.nodes[3].ratio, 10);
        assert_eq!(g.nodes[1].inputs.len(), 3, "sensors, truth, prediction");
    }

    #[test]
    fn a_recorder_given_topics_consumes_only_those() {
        let c = config(
            r#"
[[service]]
name = "recorder"
bin = "recorder"
args = ["--topic", "echoloc/sensors", "--out", "x.mcap"]
[[service]]
name = "replay"
bin = "replay"
args = ["r.mcap", "--no-truth"]
"#,
        );
        let g = Graph::of(&c).unwrap();
        assert_eq!(g.nodes[0].inputs, ["echoloc/sensors"]);
        assert_eq!(g.nodes[1].outputs, ["echoloc/sensors"]);
        assert_eq!(
            g.bus_args(&c, 1),
            ["--min-subscribers", "1", "--min-truth-subscribers", "0"]
        );
    }
}
