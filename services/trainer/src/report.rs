//! The training report: JSON for programs, markdown for people.

use crate::protocol::{Confusion, Prepared, ReservoirResult};
use crate::Settings;
use serde::Serialize;

/// Mean and standard deviation over reservoirs.
#[derive(Debug, Clone, Copy, Serialize, serde::Deserialize, PartialEq)]
pub struct MeanStd {
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
}

impl MeanStd {
    /// Of `xs`.
    pub fn of(xs: &[f64]) -> MeanStd {
        let n = xs.len().max(1) as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        MeanStd {
            mean,
            std: var.sqrt(),
        }
    }
}

/// Per class: its name, frames, and test performance pooled over reservoirs.
#[derive(Debug, Clone, Serialize)]
pub struct ClassReport {
    /// Class name ("none" for no event).
    pub name: String,
    /// Raw test frames of this class, summed over reservoirs.
    pub frames: u64,
    /// Fraction of them predicted right.
    pub performance: Option<f64>,
}

/// Everything a run of the protocol measured.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The settings used.
    pub settings: Settings,
    /// Recordings used, with raw frames and gaps.
    pub recordings: Vec<RecordingSummary>,
    /// Raw frames scored, downsampled blocks, frames past the last block (not scored).
    pub raw_frames: usize,
    /// Downsampled frames (reservoir steps).
    pub blocks: usize,
    /// Raw frames after each recording's last complete block, not scored.
    pub dropped_frames: usize,
    /// Train performance over reservoirs (fraction of raw frames right).
    pub train: MeanStd,
    /// Test performance over reservoirs.
    pub test: MeanStd,
    /// Per-class test performance, classes then "none".
    pub classes: Vec<ClassReport>,
    /// Test confusion summed over reservoirs: counts[true][predicted], none last.
    pub confusion: Confusion,
    /// Every reservoir's result.
    pub reservoirs: Vec<ReservoirResult>,
    /// λ and labelling of the final model, and how they were chosen.
    pub final_readout: crate::protocol::ChosenReadout,
    /// Wall time of the protocol, s.
    pub protocol_seconds: f64,
    /// Chance level: the share of the most frequent class.
    pub majority_baseline: f64,
}

/// The test confusion summed over `results`, and per class (then "none", if any frame is) its
/// test frames and performance.
pub fn pooled_classes(
    results: &[ReservoirResult],
    class_names: &[String],
) -> (Confusion, Vec<ClassReport>) {
    let mut confusion = results[0].confusion.clone();
    for r in &results[1..] {
        confusion.merge(&r.confusion);
    }
    let per = confusion.per_class();
    let mut classes: Vec<ClassReport> = class_names
        .iter()
        .chain(std::iter::once(&"none".to_string()))
        .enumerate()
        .map(|(i, name)| ClassReport {
            name: name.clone(),
            frames: confusion.counts[i].iter().sum(),
            performance: per[i],
        })
        .collect();
    if classes.last().is_some_and(|c| c.frames == 0) {
        classes.pop(); // no "none" frames in this task
    }
    (confusion, classes)
}

/// Chance level: the share of the most frequent label.
pub fn majority_share(labels: &[i32]) -> f64 {
    let mut counts = std::collections::HashMap::new();
    for l in labels {
        *counts.entry(*l).or_insert(0usize) += 1;
    }
    counts.values().max().copied().unwrap_or(0) as f64 / labels.len().max(1) as f64
}

/// One input recording.
#[derive(Debug, Clone, Serialize)]
pub struct RecordingSummary {
    /// The file.
    pub path: String,
    /// Raw frames.
    pub frames: usize,
    /// Sequence gaps found.
    pub gaps: u64,
    /// Its run metadata.
    pub run: std::collections::BTreeMap<String, String>,
}

impl Report {
    /// Assembles the report.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        settings: &Settings,
        recordings: Vec<RecordingSummary>,
        prepared: &Prepared,
        results: Vec<ReservoirResult>,
        final_readout: crate::protocol::ChosenReadout,
        class_names: &[String],
        protocol_seconds: f64,
    ) -> Report {
        let train: Vec<f64> = results.iter().map(|r| r.train).collect();
        let test: Vec<f64> = results.iter().map(|r| r.test).collect();
        let (confusion, classes) = pooled_classes(&results, class_names);
        let majority = majority_share(&prepared.raw_labels);
        Report {
            settings: settings.clone(),
            recordings,
            raw_frames: prepared.raw_labels.len(),
            blocks: prepared.block_labels.len(),
            dropped_frames: prepared.dropped_frames,
            train: MeanStd::of(&train),
            test: MeanStd::of(&test),
            classes,
            confusion,
            reservoirs: results,
            final_readout,
            protocol_seconds,
            majority_baseline: majority,
        }
    }

    /// The report as markdown.
    pub fn markdown(&self) -> String {
        let s = &self.settings;
        let pct = |x: f64| format!("{:.1} %", 100.0 * x);
        let mut m = String::new();
        m += &format!("# Training report: {}\n\n", s.task);
        m += "| | train | test |\n|---|---|---|\n";
        m += &format!(
            "| performance (mean ± std over {} reservoirs) | {} ± {:.1} | {} ± {:.1} |\n\n",
            s.reservoirs,
            pct(self.train.mean),
            100.0 * self.train.std,
            pct(self.test.mean),
            100.0 * self.test.std
        );
        m += &format!(
            "Chance level (the most frequent class): {}. Performance is the fraction of raw frames \
             whose upsampled prediction is right, {}-fold contiguous cross-validation.\n\n",
            pct(self.majority_baseline),
            s.folds
        );
        m += "## Data\n\n";
        for r in &self.recordings {
            m += &format!(
                "- `{}`: {} frames, {} gaps, world {}, seed {}\n",
                r.path,
                r.frames,
                r.gaps,
                r.run.get("world").map_or("?", |s| s.as_str()),
                r.run.get("seed").map_or("?", |s| s.as_str())
            );
        }
        m += &format!(
            "\n{} raw frames scored in {} blocks of d_t = {}; {} trailing frames not scored.\n\n",
            self.raw_frames, self.blocks, s.d_t, self.dropped_frames
        );
        m += "## Settings\n\n";
        m +=
            &format!(
            "n_r = {}, leak rates {:?}{}, spectral radius {}, W_in ∈ {{±{}, 0}}, bias scaling {}, \
             connectivity {}, W_res storage {:?}, readout {:?}, labels {:?}, λ grid {:?}, seeds {}…{}; final model \
             λ = {}, {} labels ({}).\n\n",
            s.reservoir.neurons,
            s.reservoir.leak_rates,
            if s.reservoir.band_rates.is_empty() {
                String::new()
            } else {
                format!(" with band-pass rates {:?}", s.reservoir.band_rates)
            },
            s.reservoir.spectral_radius,
            s.reservoir.input_scaling,
            s.reservoir.bias_scaling,
            s.reservoir.connectivity,
            s.reservoir.storage(),
            s.readout,
            s.labels,
            s.lambdas,
            s.seed,
            s.seed + s.reservoirs as u64 - 1,
            self.final_readout
                .lambda
                .map_or("-".into(), |l| format!("{l:e}")),
            if self.final_readout.fisher {
                "Fisher"
            } else {
                "plain ±1"
            },
            self.final_readout.how
        );
        m += "## Per class (test, pooled over reservoirs)\n\n| class | frames | performance |\n|---|---|---|\n";
        for c in &self.classes {
            m += &format!(
                "| {} | {} | {} |\n",
                c.name,
                c.frames,
                c.performance.map_or("-".into(), pct)
            );
        }
        m += "\n## Confusion (test frames, rows true, columns predicted, summed over reservoirs)\n\n";
        let n = self.confusion.counts.len();
        let names: Vec<String> = (0..n)
            .map(|i| {
                if i + 1 == n {
                    "none".into()
                } else {
                    self.classes
                        .get(i)
                        .map_or(i.to_string(), |c| c.name.clone())
                }
            })
            .collect();
        let short = |s: &str| s.split(':').next().unwrap_or(s).to_string();
        m += &format!(
            "| | {} |\n|---|{}\n",
            names
                .iter()
                .map(|s| short(s))
                .collect::<Vec<_>>()
                .join(" | "),
            "---|".repeat(n)
        );
        for (i, row) in self.confusion.counts.iter().enumerate() {
            m += &format!(
                "| {} | {} |\n",
                short(&names[i]),
                row.iter()
                    .map(|v| v.to_string())
                    .collect::<Vec<_>>()
                    .join(" | ")
            );
        }
        m += "\n## Per reservoir\n\n| seed | train | test | λ per fold (F: Fisher labels) |\n|---|---|---|---|\n";
        for r in &self.reservoirs {
            m += &format!(
                "| {} | {} | {} | {} |\n",
                r.seed,
                pct(r.train),
                pct(r.test),
                r.folds
                    .iter()
                    .map(|f| format!(
                        "{}{}",
                        f.lambda.map_or("-".into(), |l| format!("{l:e}")),
                        if f.fisher { "F" } else { "" }
                    ))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
        m += &format!("\nProtocol wall time: {:.1} s.\n", self.protocol_seconds);
        m
    }
}
