//! `reproduce page`: the results page (`docs/results.md`) from what one run of
//! `deploy/reproduce` measured: `reproduce run`'s experiments, the ReservoirPy reference's
//! results and the kidnapping recording. Every number on the page comes from those files; the
//! paper's come from its tables ([`crate::experiments::paper_row`]).

use crate::experiments::{paper_row, ExperimentResult, Mode, Reproduction};
use crate::kidnap::KidnapReport;
use echoloc_schemas::Task;
use echoloc_trainer::report::MeanStd;
use echoloc_trainer::TrainError;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

/// ReservoirPy's result for one row (`deploy/reservoirpy_reference.py`).
#[derive(Debug, Clone, Deserialize)]
pub struct ReferenceRow {
    /// Train performance over its reservoirs.
    pub train: MeanStd,
    /// Test performance over its reservoirs.
    pub test: MeanStd,
    /// Reservoirs.
    pub reservoirs: usize,
    /// Wall time of the whole reference run, s: its rows' reservoirs share its processes (files
    /// from before it ran them together hold the row's own).
    pub seconds: f64,
}

/// The reference script's output.
#[derive(Debug, Clone, Deserialize)]
pub struct Reference {
    /// Package versions (reservoirpy, numpy, python).
    pub versions: BTreeMap<String, String>,
    /// Per experiment id.
    pub rows: BTreeMap<String, ReferenceRow>,
}

impl Reference {
    /// Reads the reference script's JSON.
    pub fn load(path: &Path) -> Result<Reference, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|source| TrainError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| TrainError::Data {
            path: path.to_path_buf(),
            message: format!("not a reservoirpy_reference.py output: {e}"),
        })
    }
}

/// What the page is made from, besides the experiments.
pub struct PageInputs<'a> {
    /// ReservoirPy's rows, if the reference ran.
    pub reference: Option<&'a Reference>,
    /// The kidnapping analysis, if the kidnapping run ran.
    pub kidnap: Option<&'a KidnapReport>,
    /// Names of the location classes (for the kidnapping table).
    pub location_names: &'a [String],
    /// The SINAR robot's kidnapping run in e2 and its location names, if it ran.
    pub sinar_kidnap: Option<(&'a KidnapReport, &'a [String])>,
    /// The command that made the run.
    pub command: &'a str,
    /// Software versions (name → version) beyond the trainer's.
    pub software: &'a BTreeMap<String, String>,
    /// Wall time of the whole run (recording included), s.
    pub total_seconds: Option<f64>,
    /// Wall time of each step of the run (name, s), in order.
    pub steps: &'a [(String, f64)],
    /// Link prefix of the figures, relative to the page.
    pub figures: &'a str,
}

/// `path` relative to the working directory when it lies inside it (the repository root, where
/// deploy/reproduce runs), so that the page reads the same on every machine.
fn shown(path: &str) -> String {
    std::env::current_dir()
        .ok()
        .and_then(|cwd| {
            Path::new(path)
                .strip_prefix(&cwd)
                .ok()
                .map(|p| p.display().to_string())
        })
        .unwrap_or_else(|| path.to_string())
}

fn pct(x: f64) -> String {
    format!("{:.1} %", 100.0 * x)
}

fn pm(m: &MeanStd) -> String {
    format!("{:.1} ± {:.1} %", 100.0 * m.mean, 100.0 * m.std)
}

fn row_of(e: &ExperimentResult, name: &str, classes: usize) -> String {
    let mut s = format!(
        "| {name} | {} | {} | {} |",
        e.frames,
        pm(&e.train),
        pm(&e.test)
    );
    for c in e.per_class.iter().take(classes) {
        let _ = write!(s, " {} |", c.2.map_or("-".into(), pct));
    }
    s
}

/// Where each row stands against the paper's test figure.
fn verdict(e: &ExperimentResult) -> String {
    match paper_row(&e.id) {
        Some(p) => format!(
            "{}: {} {}",
            e.id,
            pct(e.test.mean),
            against(e.test.mean, p.test)
        ),
        None => String::new(),
    }
}

/// " W_res was stored as int8." for the rows with a reservoir (nothing for runs from before the
/// storage was recorded).
fn storage_sentence(experiments: &[ExperimentResult]) -> String {
    let mut kinds: Vec<&str> = experiments
        .iter()
        .filter(|e| e.neurons > 0 && !e.storage.is_empty())
        .map(|e| e.storage.as_str())
        .collect();
    kinds.sort_unstable();
    kinds.dedup();
    if kinds.is_empty() {
        String::new()
    } else {
        format!(
            " W_res was stored as {} (`trainer --precision`; see the README).",
            kinds.join(" and ")
        )
    }
}

/// The rows that must be far above chance for a `--check` (the main rows, the SINAR rows
/// with the leak rate whose recordings were given, and each run of the rows over held-out
/// runs), and how far: the test performance must remove at least
/// half of the errors the majority class makes.
pub fn check(r: &Reproduction) -> Result<(), String> {
    let mut failures = Vec::new();
    let sinar = &r.datasets.sinar;
    let required = ["events", "locations", "locations-one-leak", "rooms"]
        .into_iter()
        .chain(sinar.e1.is_some().then_some("sinar-events"))
        .chain(sinar.e2.is_some().then_some("sinar-e2"))
        .chain(sinar.e2_moving.is_some().then_some("sinar-e2-moving"))
        .chain(sinar.e3.is_some().then_some("sinar-e3"));
    // Every run of every row over held-out runs, too.
    let runs = r
        .over_runs
        .iter()
        .flat_map(|o| o.runs.iter().map(String::as_str));
    for id in required.chain(runs) {
        let Some(e) = r.get(id) else {
            failures.push(format!("{id}: not run"));
            continue;
        };
        let needed = e.chance + 0.5 * (1.0 - e.chance);
        if e.test.mean < needed {
            failures.push(format!(
                "{id}: test {} is not far above chance {} (needed {})",
                pct(e.test.mean),
                pct(e.chance),
                pct(needed)
            ));
        }
    }
    for task in ["locations", "rooms"] {
        if let (Some(with), Some(without)) = (r.get(task), r.get(&format!("{task}-no-reservoir"))) {
            if with.test.mean <= without.test.mean {
                failures.push(format!(
                    "{task}: the reservoir ({}) does not beat the same readout without it ({})",
                    pct(with.test.mean),
                    pct(without.test.mean)
                ));
            }
        }
    }
    if failures.is_empty() {
        Ok(())
    } else {
        Err(failures.join("; "))
    }
}

/// The page as markdown.
pub fn markdown(r: &Reproduction, inp: &PageInputs) -> String {
    let mut m = String::new();
    for section in [
        setup, table3, table5, table6, sinar, fig5, kidnapping, held_maps, extra_rows, over_runs,
        summary, timing,
    ] {
        section(&mut m, r, inp);
    }
    m
}

/// A figure's link.
fn fig(inp: &PageInputs, name: &str) -> String {
    format!("{}{name}", inp.figures)
}

/// A table's rows: ours (`row_of`), then ReservoirPy's, whose ids are "<id>" (its Reservoir
/// node) or "<id>@paper-equation". Rows not run are left out.
fn rows(
    m: &mut String,
    r: &Reproduction,
    inp: &PageInputs,
    ours: &[(&str, &str)],
    theirs: &[(&str, &str)],
    classes: usize,
) {
    for (id, label) in ours {
        if let Some(x) = r.get(id) {
            *m += &row_of(x, label, classes);
            *m += "\n";
        }
    }
    for (id, label) in theirs {
        let Some(rr) = inp.reference.and_then(|rf| rf.rows.get(*id)) else {
            continue;
        };
        let Some(e) = r.get(id.split('@').next().unwrap_or(id)) else {
            continue;
        };
        let _ = writeln!(
            m,
            "| {label} | {} | {} | {} |{}",
            e.frames,
            pm(&rr.train),
            pm(&rr.test),
            " - |".repeat(classes)
        );
    }
}

/// The title, what made the page, the recordings, the protocol and the software.
fn setup(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    let _ = writeln!(
        m,
        "# Reproducing Antonelo, Schrauwen & Stroobandt (2008) on echoloc's MuJoCo worlds\n"
    );
    let _ = writeln!(
        m,
        "Written by `{}` ({} mode). Every figure on this page was measured by that run; the \
         paper's are from its Tables 3, 5 and 6. The experiments took {:.0} s{}.\n",
        inp.command,
        match r.plan.mode {
            Mode::Quick => "quick",
            Mode::Full => "full",
        },
        r.seconds,
        inp.total_seconds
            .map_or(String::new(), |t| format!(", the whole run {t:.0} s"))
    );
    *m += "## Setup\n\n";
    *m += "| recording | world | seed | frames | frame period | sensor range | sensor noise |\n|---|---|---|---|---|---|---|\n";
    for (path, (run, frames)) in &r.recordings {
        let g = |k: &str| run.get(k).cloned().unwrap_or_else(|| "?".into());
        let period = run
            .get("frame_period_ns")
            .and_then(|v| v.parse::<f64>().ok())
            .map_or("?".into(), |ns| format!("{} ms", ns / 1e6));
        let _ = writeln!(
            m,
            "| `{}` | {} | {} | {frames} | {period} | {} m | {} |",
            shown(path),
            g("world"),
            g("seed"),
            g("sensor_range_m"),
            g("noise")
        );
    }
    let _ = writeln!(
        m,
        "\nProtocol (`trainer`'s, the same for every row): {} random reservoirs per row (seeds \
         {}…{}), the reservoir run once over the recording from x = 0, contiguous folds (the \
         e-puck's events 8, locations 7, rooms 5; the SINAR rows': events 7, locations 3 with \
         plain least squares, no λ), for each test fold λ ∈ {{1e-5 … 1e4}} and the labelling \
         (Fisher, eq. 5, or plain ±1) chosen on the next fold after training on the rest, \
         predictions upsampled to raw frames and scored against every raw frame's label. The \
         test folds never pick anything. Mean ± std over the reservoirs.{}\n",
        r.plan.reservoirs,
        r.plan.seed,
        r.plan.seed + r.plan.reservoirs as u64 - 1,
        storage_sentence(&r.experiments)
    );
    let mut sw: Vec<String> = vec![format!("echoloc {}", r.version)];
    sw.extend(inp.software.iter().map(|(k, v)| format!("{k} {v}")));
    if let Some(rf) = inp.reference {
        sw.extend(rf.versions.iter().map(|(k, v)| format!("{k} {v}")));
    }
    let _ = writeln!(m, "Software: {}.\n", sw.join(", "));
}

/// The head of a table with one column per class after raw frames, train and test.
fn per_class_head(m: &mut String, columns: &[String]) {
    let _ = writeln!(
        m,
        "| | raw frames | train | test | {} |\n|---|---|---|---|{}",
        columns.join(" | "),
        "---|".repeat(columns.len())
    );
}

/// The paper's row `id` of such a table (`frames` as the paper gives them); `missing`
/// trailing class cells the paper has no figure for.
fn paper_per_class_row(m: &mut String, id: &str, frames: &str, missing: usize) {
    if let Some(p) = paper_row(id) {
        let cells: Vec<String> = p.per_class.iter().map(|x| pct(*x)).collect();
        let who = if id.starts_with("sinar-") {
            "paper (SINAR simulator)"
        } else {
            "paper (Webots e-puck)"
        };
        let _ = writeln!(
            m,
            "| {who} | {frames} | {} | {} | {} |{}",
            pct(p.train),
            pct(p.test),
            cells.join(" | "),
            " - |".repeat(missing)
        );
    }
}

/// Table 3: events.
fn table3(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    *m += "## Table 3: events (world p1)\n\n";
    if let Some(e) = r.get("events") {
        let names: Vec<String> = e
            .per_class
            .iter()
            .map(|c| c.0.split(':').next().unwrap_or(&c.0).to_string())
            .collect();
        let columns: Vec<String> = names.iter().map(|n| format!("event {n}")).collect();
        per_class_head(m, &columns);
        paper_per_class_row(m, "events", "120 K", 1);
        let n = names.len();
        rows(
            m,
            r,
            inp,
            &[
                ("events", "**echoloc**"),
                (
                    "events-pools",
                    "3 pools α = 0.05, 0.8, 1 instead of α = 0.8",
                ),
                ("events-no-reservoir", "no reservoir (inputs only)"),
                ("events-no-wheels", "distance sensors only"),
                ("events-fisher", "Fisher labels always"),
                ("events-32ms", "32 ms frames"),
            ],
            &[
                (
                    "events",
                    "ReservoirPy node (leak outside tanh), same data and readout",
                ),
                (
                    "events@paper-equation",
                    "ReservoirPy's weights, the paper's equation",
                ),
            ],
            n,
        );
        let _ = writeln!(
            m,
            "\nChance (always \"none\"): {}. {}.\n",
            pct(e.chance),
            verdict(e)
        );
        let _ = writeln!(
            m,
            "Folds that chose Fisher labels on validation: {} of {}.\n",
            e.fisher_folds.0, e.fisher_folds.1
        );
        let _ = writeln!(
            m,
            "![events timeline]({})\n",
            fig(inp, "events-timeline.png")
        );
    }
}

/// Table 5: locations.
fn table5(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    *m += "## Table 5: locations (world p2, 30 points)\n\n";
    *m += "| | raw frames | train | test |\n|---|---|---|---|\n";
    if let Some(p) = paper_row("locations-one-leak") {
        let _ = writeln!(
            m,
            "| paper, one leak rate (\"no\") | 40 K | {} | {} ± {:.1} % |",
            pct(p.train),
            pct(p.test),
            100.0 * p.test_std.unwrap_or(0.0)
        );
    }
    if let Some(p) = paper_row("locations") {
        let _ = writeln!(
            m,
            "| paper, 3 pools (\"yes(3)\") | 40 K | {} | {} ± {:.1} % |",
            pct(p.train),
            pct(p.test),
            100.0 * p.test_std.unwrap_or(0.0)
        );
    }
    rows(
        m,
        r,
        inp,
        &[
            ("locations-one-leak", "**echoloc, one leak rate α = 1**"),
            ("locations", "**echoloc, 3 pools α = 0.05, 0.8, 1**"),
            ("locations-no-reservoir", "no reservoir (inputs only)"),
            ("locations-no-wheels", "3 pools, distance sensors only"),
            ("locations-32ms", "3 pools, 32 ms frames"),
            (
                "locations-long",
                "3 pools, twice the frames (same run continued)",
            ),
        ],
        &[
            ("locations-one-leak", "ReservoirPy node, one leak rate"),
            (
                "locations-one-leak@paper-equation",
                "ReservoirPy's weights, paper's equation, one leak rate",
            ),
            ("locations", "ReservoirPy node (leak outside tanh), 3 pools"),
            (
                "locations@paper-equation",
                "ReservoirPy's weights, paper's equation, 3 pools",
            ),
        ],
        0,
    );
    if let (Some(one), Some(three)) = (r.get("locations-one-leak"), r.get("locations")) {
        let _ = writeln!(
            m,
            "\nChance (the most visited point): {}. {}. {}. The 3 pools gain {:.1} points over \
             one leak rate (the paper: 6.2).\n",
            pct(three.chance),
            verdict(one),
            verdict(three),
            100.0 * (three.test.mean - one.test.mean)
        );
        let _ = writeln!(
            m,
            "![locations timeline]({})\n\n![locations occupancy]({})\n",
            fig(inp, "locations-timeline.png"),
            fig(inp, "locations-occupancy.png")
        );
    }
}

/// Table 6: rooms.
fn table6(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    *m += "## Table 6: rooms (world p2, 4 rooms)\n\n";
    if let Some(e) = r.get("rooms") {
        let n = e.per_class.len();
        let columns: Vec<String> = e
            .per_class
            .iter()
            .map(|c| format!("room {}", c.0))
            .collect();
        per_class_head(m, &columns);
        paper_per_class_row(m, "rooms", "39 K", 0);
        rows(
            m,
            r,
            inp,
            &[
                ("rooms", "**echoloc**"),
                ("rooms-one-leak", "one leak rate α = 1"),
                ("rooms-no-reservoir", "no reservoir (inputs only)"),
                ("rooms-no-wheels", "distance sensors only"),
                ("rooms-32ms", "32 ms frames"),
                ("rooms-long", "twice the frames (same run continued)"),
            ],
            &[
                (
                    "rooms",
                    "ReservoirPy node (leak outside tanh), same data and readout",
                ),
                (
                    "rooms@paper-equation",
                    "ReservoirPy's weights, the paper's equation",
                ),
            ],
            n,
        );
        let _ = writeln!(
            m,
            "\nChance (the most visited room): {}. {}.\n",
            pct(e.chance),
            verdict(e)
        );
        let _ = writeln!(m, "![rooms timeline]({})\n", fig(inp, "rooms-timeline.png"));
    }
}

/// The SINAR robot's rows of Tables 3 and 5, beside the paper's, and its Fig. 7 occupancy
/// grids.
fn sinar(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    const ROWS: [(&str, &str, &str); 8] = [
        ("sinar-events", "events (experiment 1)", "E1 / e1, α = 0.6"),
        ("sinar-events-no-leak", "events", "E1 / e1, α = 1"),
        (
            "sinar-e2-no-leak",
            "locations (experiment 3)",
            "E2 / e2, no leak (α = 1)",
        ),
        ("sinar-e2", "locations (experiment 3)", "E2 / e2, α = 0.6"),
        (
            "sinar-e2-moving-no-leak",
            "locations (experiment 4)",
            "E2 moving / e2-moving, no leak",
        ),
        (
            "sinar-e2-moving",
            "locations (experiment 4)",
            "E2 moving / e2-moving, α = 0.6",
        ),
        (
            "sinar-e3-no-leak",
            "locations (experiment 5)",
            "E3 / e3, no leak",
        ),
        ("sinar-e3", "locations (experiment 5)", "E3 / e3, α = 0.6"),
    ];
    if !ROWS.iter().any(|(id, ..)| r.get(id).is_some()) {
        return;
    }
    *m += "## The SINAR robot: Table 3's events row and Table 5's locations rows

";
    *m += "The paper's second robot: 17 distance sensors over its front (300 d.u., noise N(0, 60) \
           d.u.) and one steering command, driving 0.28 d.u. per iteration, in the worlds e1, e2, \
           e2-moving and e3 (`services/sim/worlds/README.md`: 1 d.u. = 1 mm, 10 ms iterations, \
           a robot 4 cm across in mazes of 12.5 cm cells without loops, and why). The settings \
           are the paper's SINAR column of Tables 2 and 4 (events: d_t 20, 7 folds, W_in ±0.2, \
           ridge; locations: d_t 50, 3 folds, W_in ±0.1, least squares; n_r 800), with the \
           leak rate α = 0.6 and without it (α = 1: Table 5's \"no\", resampling only).\n\n";
    *m += "| task | world (paper / echoloc), leak | raw frames | paper train | paper test | \
           echoloc train | echoloc test | chance |\n|---|---|---|---|---|---|---|---|\n";
    for (id, task, world) in ROWS {
        let Some(e) = r.get(id) else { continue };
        let (ptrain, ptest) = match paper_row(id) {
            Some(p) => (
                pct(p.train),
                match p.test_std {
                    Some(s) => format!("{:.1} ± {:.1} %", 100.0 * p.test, 100.0 * s),
                    None => pct(p.test),
                },
            ),
            None => ("-".into(), "-".into()),
        };
        let _ = writeln!(
            m,
            "| {task} | {world} | {} | {ptrain} | {ptest} | {} | **{}** | {} |",
            e.frames,
            pm(&e.train),
            pm(&e.test),
            pct(e.chance)
        );
    }
    let verdicts: Vec<String> = ROWS
        .iter()
        .filter_map(|(id, ..)| r.get(id))
        .map(verdict)
        .filter(|v| !v.is_empty())
        .collect();
    if !verdicts.is_empty() {
        let _ = writeln!(m, "\n{}.\n", verdicts.join(". "));
    }
    if let Some(e) = r.get("sinar-events") {
        let n = e.per_class.len();
        let columns: Vec<String> = e
            .per_class
            .iter()
            .map(|c| format!("event {}", c.0.split(':').next().unwrap_or(&c.0)))
            .collect();
        *m += "Per event (test):\n\n";
        per_class_head(m, &columns);
        paper_per_class_row(m, "sinar-events", "126 K", 1);
        rows(
            m,
            r,
            inp,
            &[("sinar-events", "**echoloc**, α = 0.6")],
            &[],
            n,
        );
        let _ = writeln!(
            m,
            "\n![SINAR events timeline]({})\n",
            fig(inp, "sinar-events-timeline.png")
        );
    }
    for (id, name) in [
        ("sinar-e2", "e2"),
        ("sinar-e2-moving", "e2-moving"),
        ("sinar-e3", "e3"),
    ] {
        if r.get(id).is_some() {
            let _ = writeln!(
                m,
                "![SINAR locations occupancy in {name} (Fig. 7)]({})\n",
                fig(inp, &format!("{id}-occupancy.png"))
            );
        }
    }
}

/// Fig. 5: the d_t × n_r sweep.
fn fig5(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    *m += "## Fig. 5: events, test performance over d_t and reservoir size\n\n";
    let sweep = crate::experiments::sweep_points(r);
    let mut sizes: Vec<usize> = sweep.iter().map(|p| p.0).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut dts: Vec<u32> = sweep.iter().map(|p| p.1).collect();
    dts.sort_unstable();
    dts.dedup();
    let _ = writeln!(
        m,
        "| d_t | {} |\n|---|{}",
        sizes
            .iter()
            .map(|n| format!("n_r = {n}"))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(sizes.len())
    );
    for d in &dts {
        let cells: Vec<String> = sizes
            .iter()
            .map(|n| {
                sweep
                    .iter()
                    .find(|p| p.0 == *n && p.1 == *d)
                    .map_or("-".into(), |p| {
                        format!("{:.1} ± {:.1} %", 100.0 * p.2, 100.0 * p.3)
                    })
            })
            .collect();
        let _ = writeln!(m, "| {d} | {} |", cells.join(" | "));
    }
    if let Some(best) = sweep.iter().max_by(|a, b| a.2.total_cmp(&b.2)) {
        let _ = writeln!(
            m,
            "\nBest: d_t = {}, n_r = {} ({}); the paper found d_t = 15 best, performance \
             falling beyond d_t = 30, and larger reservoirs better. (Read as a test-fold sweep, \
             as the paper's figure is; no other row's settings were taken from it.)\n",
            best.1,
            best.0,
            pct(best.2)
        );
    }
    let _ = writeln!(m, "![Fig. 5]({})\n", fig(inp, "fig5-dt-size.png"));
}

/// Fig. 11: the kidnapping runs, the e-puck's in p2 and the SINAR robot's in e2 (the paper's).
fn kidnapping(m: &mut String, _r: &Reproduction, inp: &PageInputs) {
    *m += "## Kidnapping (Fig. 11), through the live pipeline\n\n";
    match inp.kidnap {
        None => *m += "Not run.\n\n",
        Some(k) => kidnap_run(
            m,
            inp,
            k,
            inp.location_names,
            "the locations model above, trained on all of the localisation recording",
            "kidnapping.png",
        ),
    }
    if let Some((k, names)) = inp.sinar_kidnap {
        *m += "### The SINAR robot in e2\n\n";
        *m +=
            "The paper kidnaps its SINAR robot in E2 at steps 9551 (to location 20) and 18730 (to \
               location 46) and finds it again after it has passed 2 and 4 locations. The same \
               frames and points here:\n\n";
        kidnap_run(
            m,
            inp,
            k,
            names,
            "the sinar-e2 model above, α = 0.6, trained on all of the e2 recording",
            "sinar-kidnapping.png",
        );
    }
}

/// One kidnapping run's description, table and figure.
fn kidnap_run(
    m: &mut String,
    inp: &PageInputs,
    k: &KidnapReport,
    location_names: &[String],
    model: &str,
    figure: &str,
) {
    let name = |c: i32| {
        location_names
            .get(c as usize)
            .cloned()
            .unwrap_or_else(|| c.to_string())
    };
    let g = |key: &str| k.run.get(key).cloned().unwrap_or_else(|| "?".into());
    let _ = writeln!(
        m,
        "`{}` (world {}, seed {}, {} delivery, kidnappings FRAME:POINT {}): epuck-sim → \
                 downsampler → reservoir ({model}) → recorder, the robot teleported at each \
                 frame below. {} raw frames, {} predictions, {} right overall. Recovered = the \
                 first of {} consecutive right predictions; points passed = labelled points the \
                 robot reached before it; windows of {} raw frames on each side.\n",
        shown(&k.recording),
        g("world"),
        g("seed"),
        g("delivery"),
        g("kidnap"),
        k.frames,
        k.predictions,
        pct(k.right_overall),
        crate::kidnap::RECOVERED_AFTER,
        k.window
    );
    *m += "| frame | from point | to point | right before | right again after (raw frames) | points passed | right after |\n|---|---|---|---|---|---|---|\n";
    for e in &k.kidnappings {
        let _ = writeln!(
            m,
            "| {} | {} | {} | {} | {} | {} | {} |",
            e.frame,
            name(e.from),
            name(e.to),
            pct(e.right_before),
            e.recovered_after_frames
                .map_or("not within the window".into(), |f| f.to_string()),
            e.points_passed.map_or("-".into(), |p| p.to_string()),
            pct(e.right_after)
        );
    }
    let rec: Vec<u64> = k
        .kidnappings
        .iter()
        .filter_map(|e| e.recovered_after_frames)
        .collect();
    if !rec.is_empty() {
        let mut sorted = rec.clone();
        sorted.sort_unstable();
        let _ = writeln!(
            m,
            "\n{} of {} kidnappings recovered; median {} raw frames.",
            rec.len(),
            k.kidnappings.len(),
            sorted[sorted.len() / 2]
        );
    }
    let _ = writeln!(m, "\n![kidnapping]({})\n", fig(inp, figure));
}

/// What the extra rows measure, as differences of test means, and what the driving-distance rows imply.
fn extra_rows(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    *m += "## What the extra rows say (test, percentage points)\n\n";
    let delta = |a: &str, b: &str| -> Option<f64> {
        Some(100.0 * (r.get(a)?.test.mean - r.get(b)?.test.mean))
    };
    let reference_delta = |a: &str, b: &str| -> Option<f64> {
        let rows = &inp.reference?.rows;
        Some(100.0 * (rows.get(a)?.test.mean - rows.get(b)?.test.mean))
    };
    for task in ["events", "locations", "rooms"] {
        let mut parts = Vec::new();
        let mut say = |what: &str, d: Option<f64>| {
            if let Some(d) = d {
                parts.push(format!("{what} {d:+.1}"));
            }
        };
        say(
            "the reservoir over no reservoir",
            delta(task, &format!("{task}-no-reservoir")),
        );
        say(
            "wheel speeds over distance sensors only",
            delta(task, &format!("{task}-no-wheels")),
        );
        say(
            "64 ms over 32 ms frames",
            delta(task, &format!("{task}-32ms")),
        );
        say(
            "twice the frames over the paper's",
            delta(&format!("{task}-long"), task),
        );
        if task == "events" {
            say(
                "labels chosen on validation over Fisher always",
                delta(task, "events-fisher"),
            );
            say(
                "3 pools over the paper's one leak rate",
                delta("events-pools", task),
            );
        } else {
            say(
                "3 pools over one leak rate",
                delta(task, &format!("{task}-one-leak")),
            );
        }
        say(
            "echoloc over the ReservoirPy node",
            inp.reference.and_then(|rf| {
                Some(100.0 * (r.get(task)?.test.mean - rf.rows.get(task)?.test.mean))
            }),
        );
        say(
            "the paper's equation over ReservoirPy's (same weights)",
            reference_delta(&format!("{task}@paper-equation"), task),
        );
        if !parts.is_empty() {
            let _ = writeln!(m, "- {task}: {}.", parts.join("; "));
        }
    }
    *m += "\n";

    // What the driving-distance rows imply, said only when this run's numbers show it.
    let short = |id: &str| {
        r.get(id)
            .zip(paper_row(id))
            .is_some_and(|(e, p)| e.test.mean < p.test)
    };
    let driving = ["locations", "rooms"].iter().all(|t| {
        delta(&format!("{t}-long"), t).is_some_and(|d| d > 0.0)
            && delta(t, &format!("{t}-32ms")).is_some_and(|d| d > 0.0)
    });
    if (short("locations") || short("rooms")) && driving {
        *m += "Reading these rows: for locations and rooms, how far the robot drives in the \
              recording decides most of the result. The same number of frames at 32 ms (half \
              the driving) does worse, and the same run continued to twice the frames does \
              better than the paper's figures. So where a row falls short at the paper's \
              frame count, the training folds have seen too few passages: p2's path graph \
              branches in every room, each test fold holds sequences of branch choices the \
              training folds saw rarely, and train performance stays far above test.\n\n";
    }
}

/// The maps the localisation rows' reservoirs hold ([`crate::map`]).
fn held_maps(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    let maps: Vec<(&ExperimentResult, &crate::map::HeldMap)> = r
        .experiments
        .iter()
        .filter_map(|e| e.map.as_ref().map(|h| (e, h)))
        .collect();
    if maps.is_empty() {
        return;
    }
    *m += "## The map the reservoir holds (section 6: the localisation system run backwards)\n\n";
    *m += "The paper's section 6 runs a trained localisation system backwards, locations in and \
           sensor readings out, to read the map its reservoir holds. Here the backwards system is \
           a reservoir of the row's settings and draws, fed the location code of each block, with \
           a ridge readout to the range sensors. It is fitted on the true locations of every fold \
           but the last (λ chosen on the fold before it), then driven through the last fold by \
           what the forward system believed there: the cross-validated predictions of the row's \
           first reservoir, whose readout never saw that fold. R² is against the training \
           blocks' mean sensing: 0 is knowing nothing of where the robot is.\n\n";
    for (e, h) in maps {
        let mut worst: Vec<(&str, f64)> = h
            .points
            .iter()
            .filter(|p| p.blocks > 0)
            .map(|p| {
                let d = p
                    .expected
                    .iter()
                    .zip(&p.measured)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                (p.name.as_str(), d)
            })
            .collect();
        worst.sort_by(|a, b| b.1.total_cmp(&a.1));
        let absent = h.points.iter().filter(|p| p.blocks == 0).count();
        let _ = writeln!(
            m,
            "**{}**: fitted on {} blocks (λ = {:e}), driven through the last fold's {} blocks \
             by a belief that was right at {} of them. It explains R² = {:.2} of each block's \
             sensing ({:.2} driven by the true locations) and R² = {:.2} of the mean sensing at \
             each point ({} of {} points are in the last fold{}). Furthest from what was measured \
             (largest difference on one sensor): {}.\n",
            e.id,
            h.train_blocks,
            h.lambda,
            h.test_blocks,
            pct(h.belief_right),
            h.r2_blocks,
            h.r2_blocks_from_truth,
            h.r2_points,
            h.points.len() - absent,
            h.points.len(),
            if absent > 0 {
                "; the others have no bars"
            } else {
                ""
            },
            worst
                .iter()
                .take(3)
                .map(|(n, d)| format!("point {n} by {d:.2}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let _ = writeln!(
            m,
            "![{} map]({})\n",
            e.id,
            fig(inp, &format!("{}-map.png", e.id))
        );
    }
}

/// "≥ the paper's 85.1 % (+1.2 points)" or "< … (−…)".
fn against(test: f64, paper: f64) -> String {
    // As shown: to the tenth of a point, so that "85.1 %" is never "< the paper's 85.1 %".
    let diff = tenths(test) - tenths(paper);
    if diff >= 0 {
        format!(
            "≥ the paper's {} (+{:.1} points)",
            pct(paper),
            diff as f64 / 10.0
        )
    } else {
        format!(
            "< the paper's {} (−{:.1} points)",
            pct(paper),
            -diff as f64 / 10.0
        )
    }
}

/// A fraction in tenths of a percentage point, as the page shows it.
fn tenths(x: f64) -> i64 {
    (1000.0 * x).round() as i64
}

/// The main rows, and the development search's, over the held-out recordings.
fn over_runs(m: &mut String, r: &Reproduction, _inp: &PageInputs) {
    if r.over_runs.is_empty() {
        return;
    }
    // Per world: how many held-out runs, of how many frames each.
    let world = |task: Task| {
        let o = r.over_runs.iter().find(|o| o.task == task)?;
        let frames: Vec<usize> = o
            .runs
            .iter()
            .filter_map(|id| r.get(id))
            .filter_map(|e| r.recordings.get(&e.recording).map(|(_, n)| *n))
            .collect();
        let (lo, hi) = (frames.iter().min()?, frames.iter().max()?);
        let size = if lo == hi {
            format!("{lo} frames")
        } else {
            format!("{lo}–{hi} frames")
        };
        Some(format!(
            "{} {} recordings ({size} each, seeds {})",
            o.runs.len(),
            if task == Task::Events { "p1" } else { "p2" },
            o.recordings
                .iter()
                .map(|(_, seed)| seed.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    };
    let worlds: Vec<String> = [Task::Events, Task::Locations]
        .into_iter()
        .filter_map(world)
        .collect();
    let dev = &r.datasets.runs.development_seeds;
    *m += "## Over held-out runs\n\n";
    let _ = writeln!(
        m,
        "One recording is one random walk, and the walk the robot happened to drive moves a row \
         by more than the spread over reservoirs. So the main rows are run again, {} reservoirs \
         each, on held-out recordings, none of which chose anything: {}. Beside each main row is the same task \
         with the setting `deploy/develop` chose on development recordings ({}; its search is \
         `docs/development.md`). \"Over runs\" is the mean ± std over every recording × \
         reservoir; \"between runs\" the mean ± std of the recordings' own means (population \
         stds, as everywhere on this page: over 5 runs about 11 % below a sample std).\n",
        r.plan.reservoirs,
        worlds.join(" and "),
        if dev.is_empty() {
            "no development search was given".to_string()
        } else {
            format!(
                "seeds {}",
                dev.iter()
                    .map(u64::to_string)
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }
    );
    *m += "| row | paper | seed 1 (above) | over runs: train | over runs: test | between runs | \
           per recording (seed: test) | at or above the paper |\n\
           |---|---|---|---|---|---|---|---|\n";
    for o in &r.over_runs {
        let paper = paper_row(&o.paper);
        let seed1 = r.get(&o.id).map_or("-".to_string(), |e| pct(e.test.mean));
        let per: Vec<String> = o
            .recordings
            .iter()
            .zip(&o.run_means)
            .map(|((name, seed), t)| {
                let who = if seed.is_empty() { name } else { seed };
                format!("{who}: {:.1}", 100.0 * t)
            })
            .collect();
        let holds = paper.as_ref().map_or("-".to_string(), |p| {
            let n = o
                .run_means
                .iter()
                .filter(|&&t| tenths(t) >= tenths(p.test))
                .count();
            format!("{n} of {} runs", o.run_means.len())
        });
        let _ = writeln!(
            m,
            "| {} | {} | {seed1} | {} | {} | {} | {} | {holds} |",
            o.label,
            paper.as_ref().map_or("-".to_string(), |p| pct(p.test)),
            pm(&o.train),
            pm(&o.test),
            pm(&o.between_runs),
            per.join(", "),
        );
    }
    *m += "\n";
}

/// The main rows against the paper's targets.
fn summary(m: &mut String, r: &Reproduction, _inp: &PageInputs) {
    *m += "## Against the paper's targets\n\n";
    for id in ["events", "locations-one-leak", "locations", "rooms"] {
        if let Some(e) = r.get(id) {
            let _ = writeln!(m, "- {}", verdict(e));
        }
    }
    for o in &r.over_runs {
        if let Some(p) = paper_row(&o.paper) {
            let _ = writeln!(
                m,
                "- {} over {} held-out runs: {} {}",
                o.id,
                o.runs.len(),
                pct(o.test.mean),
                against(o.test.mean, p.test)
            );
        }
    }
    if let (Some(one), Some(three)) = (r.get("locations-one-leak"), r.get("locations")) {
        let gain = 100.0 * (three.test.mean - one.test.mean);
        let _ = writeln!(
            m,
            "- pools vs one leak rate: +{gain:.1} points ({} the paper's 6 points)",
            if gain >= 6.0 { "≥" } else { "<" }
        );
    }
}

/// Where the run's time went: its steps, and the experiments' phases and slowest rows.
fn timing(m: &mut String, r: &Reproduction, inp: &PageInputs) {
    *m += "\n## Where the time goes\n\n";
    if !inp.steps.is_empty() {
        *m += "| step | wall time |\n|---|---|\n";
        for (name, s) in inp.steps {
            let _ = writeln!(m, "| {name} | {s:.0} s |");
        }
        if let Some(t) = inp.total_seconds {
            let _ = writeln!(m, "| **the whole run** | **{t:.0} s** |");
        }
        *m += "\n";
    }
    let phases = echoloc_trainer::protocol::Phases::total(r.experiments.iter().map(|e| e.phases));
    let busy = phases.build + phases.run + phases.gram + phases.fits;
    let share = |s: f64| if busy > 0.0 { 100.0 * s / busy } else { 0.0 };
    let _ = writeln!(
        m,
        "The experiments took {:.0} s of wall time and {busy:.0} s on the trainer's threads (one \
         per core): building the reservoirs {:.0} s ({:.0} %), running them {:.0} s ({:.0} %), \
         the design matrices and Gram statistics {:.0} s ({:.0} %), the fits of every fold and \
         λ with their scores {:.0} s ({:.0} %).",
        r.seconds,
        phases.build,
        share(phases.build),
        phases.run,
        share(phases.run),
        phases.gram,
        share(phases.gram),
        phases.fits,
        share(phases.fits)
    );
    let shared: Vec<String> = r
        .experiments
        .iter()
        .filter_map(|e| e.same_as.as_ref().map(|s| format!("{} (= {s})", e.id)))
        .collect();
    if !shared.is_empty() {
        let _ = writeln!(
            m,
            "Rows with the settings and recording of an earlier row take its results instead of \
             computing them again: {}.",
            shared.join(", ")
        );
    }
    let mut slow: Vec<&ExperimentResult> = r.experiments.iter().collect();
    slow.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    let _ = writeln!(
        m,
        "\nThe slowest rows: {}.",
        slow.iter()
            .take(5)
            .map(|e| format!("{} {:.0} s", e.id, e.seconds))
            .collect::<Vec<_>>()
            .join(", ")
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiments::{Datasets, Plan};
    use echoloc_schemas::Task;

    fn result(id: &str, task: Task, test: f64, chance: f64) -> ExperimentResult {
        ExperimentResult {
            id: id.into(),
            label: id.into(),
            task,
            recording: "r.mcap".into(),
            frames: 1000,
            d_t: 10,
            neurons: 800,
            leak_rates: vec![1.0],
            band_rates: Vec::new(),
            storage: "int8".into(),
            folds: 7,
            reservoirs: 3,
            train: MeanStd {
                mean: 0.99,
                std: 0.0,
            },
            test: MeanStd {
                mean: test,
                std: 0.01,
            },
            chance,
            per_class: vec![("1".into(), 500, Some(0.9)), ("2".into(), 500, Some(0.8))],
            fisher_folds: (1, 21),
            seconds: 1.0,
            same_as: None,
            phases: Default::default(),
            map: None,
        }
    }

    fn reproduction(rows: Vec<ExperimentResult>) -> Reproduction {
        Reproduction {
            plan: Plan::of(Mode::Quick),
            datasets: Datasets {
                events: "p1.mcap".into(),
                localisation: "p2.mcap".into(),
                events_32ms: None,
                localisation_32ms: None,
                localisation_long: None,
                sinar: Default::default(),
                runs: Default::default(),
            },
            recordings: BTreeMap::new(),
            experiments: rows,
            over_runs: Vec::new(),
            seconds: 10.0,
            version: "0".into(),
        }
    }

    #[test]
    fn the_check_wants_half_of_chances_errors_removed_and_memory_to_help() {
        let good = vec![
            result("events", Task::Events, 0.93, 0.84),
            result("locations", Task::Locations, 0.80, 0.06),
            result("locations-one-leak", Task::Locations, 0.70, 0.06),
            result("locations-no-reservoir", Task::Locations, 0.40, 0.06),
            result("rooms", Task::Rooms, 0.90, 0.35),
        ];
        assert_eq!(check(&reproduction(good.clone())), Ok(()));
        let mut weak = good.clone();
        weak[0].test.mean = 0.91; // needs 0.92
        let e = check(&reproduction(weak)).unwrap_err();
        assert!(e.contains("events") && e.contains("92.0 %"), "{e}");
        let mut no_memory = good;
        no_memory[3].test.mean = 0.85;
        let e = check(&reproduction(no_memory)).unwrap_err();
        assert!(e.contains("does not beat"), "{e}");
        let e = check(&reproduction(vec![])).unwrap_err();
        assert!(e.contains("rooms: not run"), "{e}");
    }

    #[test]
    fn the_page_sets_each_row_beside_the_paper() {
        let r = reproduction(vec![
            result("events", Task::Events, 0.95, 0.84),
            result("locations", Task::Locations, 0.80, 0.06),
            result("locations-one-leak", Task::Locations, 0.70, 0.06),
            result("events-pools", Task::Events, 0.99, 0.84),
        ]);
        let software = BTreeMap::from([("MuJoCo".to_string(), "2.2.2".to_string())]);
        let page = markdown(
            &r,
            &PageInputs {
                reference: None,
                kidnap: None,
                sinar_kidnap: None,
                location_names: &[],
                command: "deploy/reproduce --quick",
                software: &software,
                total_seconds: Some(60.0),
                steps: &[],
                figures: "results/",
            },
        );
        assert!(
            page.contains("| paper (Webots e-puck) | 120 K | 93.2 % | 92.3 %"),
            "{page}"
        );
        assert!(
            page.contains("events: 95.0 % ≥ the paper's 92.3 % (+2.7 points)"),
            "{page}"
        );
        assert!(
            page.contains("locations: 80.0 % < the paper's 85.1 % (−5.1 points)"),
            "{page}"
        );
        assert!(
            page.contains("+10.0 points (≥ the paper's 6 points)"),
            "{page}"
        );
        assert!(page.contains("](results/fig5-dt-size.png)"), "{page}");
        assert!(
            page.contains("MuJoCo 2.2.2") && page.contains("whole run 60 s"),
            "{page}"
        );
        assert!(page.contains("W_res was stored as int8"), "{page}");
        assert!(
            page.contains("| 3 pools α = 0.05, 0.8, 1 instead of α = 0.8 | 1000 | 99.0 ± 0.0 % | 99.0 ± 1.0 %"),
            "{page}"
        );
        assert!(
            page.contains("3 pools over the paper's one leak rate +4.0"),
            "{page}"
        );
    }

    #[test]
    fn the_page_says_where_the_time_went() {
        let mut events = result("events", Task::Events, 0.95, 0.84);
        events.seconds = 40.0;
        events.phases = echoloc_trainer::protocol::Phases {
            build: 1.0,
            run: 20.0,
            gram: 9.0,
            fits: 50.0,
        };
        let mut sweep = result("sweep-dt15-n800", Task::Events, 0.95, 0.84);
        sweep.same_as = Some("events".into());
        let r = reproduction(vec![events, sweep]);
        let software = BTreeMap::new();
        let steps = [
            ("recordings".to_string(), 120.0),
            ("experiments".to_string(), 41.4),
        ];
        let page = markdown(
            &r,
            &PageInputs {
                reference: None,
                kidnap: None,
                sinar_kidnap: None,
                location_names: &[],
                command: "deploy/reproduce",
                software: &software,
                total_seconds: Some(170.0),
                steps: &steps,
                figures: "results/",
            },
        );
        for want in [
            "| recordings | 120 s |\n| experiments | 41 s |\n| **the whole run** | **170 s** |",
            "80 s on the trainer's threads",
            "running them 20 s (25 %)",
            "with their scores 50 s (62 %)",
            "sweep-dt15-n800 (= events)",
            "The slowest rows: events 40 s, sweep-dt15-n800 1 s.",
        ] {
            assert!(page.contains(want), "{want:?} not in {page}");
        }
    }

    #[test]
    fn the_check_wants_every_given_sinar_recordings_row_far_above_chance() {
        let main = || {
            vec![
                result("events", Task::Events, 0.95, 0.84),
                result("locations", Task::Locations, 0.80, 0.06),
                result("locations-one-leak", Task::Locations, 0.70, 0.06),
                result("rooms", Task::Rooms, 0.90, 0.3),
            ]
        };
        let mut r = reproduction(main());
        assert_eq!(check(&r), Ok(()));
        r.datasets.sinar.e2 = Some("e2.mcap".into());
        assert_eq!(check(&r), Err("sinar-e2: not run".into()));
        let mut rows = main();
        rows.push(result("sinar-e2", Task::Locations, 0.40, 0.03));
        r.experiments = rows;
        let e = check(&r).unwrap_err();
        assert!(
            e.contains("sinar-e2: test 40.0 % is not far above chance 3.0 %"),
            "{e}"
        );
        r.experiments.last_mut().unwrap().test.mean = 0.9;
        assert_eq!(check(&r), Ok(()));
    }

    #[test]
    fn the_sinar_rows_stand_beside_the_papers_and_only_when_run() {
        let inputs = |software| PageInputs {
            reference: None,
            kidnap: None,
            sinar_kidnap: None,
            location_names: &[],
            command: "deploy/reproduce",
            software,
            total_seconds: None,
            steps: &[],
            figures: "results/",
        };
        let software = BTreeMap::new();
        let without = markdown(
            &reproduction(vec![result("events", Task::Events, 0.95, 0.84)]),
            &inputs(&software),
        );
        assert!(!without.contains("## The SINAR robot"), "{without}");
        let r = reproduction(vec![
            result("sinar-events", Task::Events, 0.96, 0.83),
            result("sinar-e2-no-leak", Task::Locations, 0.866, 0.03),
            result("sinar-e2", Task::Locations, 0.929, 0.03),
        ]);
        let page = markdown(&r, &inputs(&software));
        for want in [
            "| locations (experiment 3) | E2 / e2, α = 0.6 | 1000 | 94.3 % | 90.7 ± 0.1 % | 99.0 ± 0.0 % | **92.9 ± 1.0 %** | 3.0 % |",
            "sinar-e2-no-leak: 86.6 % < the paper's 89.2 % (−2.6 points)",
            "| paper (SINAR simulator) | 126 K | 94.7 % | 93.2 % | 95.5 %",
            "](results/sinar-e2-occupancy.png)",
        ] {
            assert!(page.contains(want), "{want:?} not in {page}");
        }
        assert!(!page.contains("sinar-e3-occupancy"), "{page}");
    }

    #[test]
    fn the_rows_over_runs_are_set_beside_the_paper_run_by_run() {
        use crate::experiments::OverRuns;
        let mut rows = vec![result("locations", Task::Locations, 0.80, 0.06)];
        let mut recordings = BTreeMap::new();
        for (seed, t) in [(101, 0.84), (102, 0.88)] {
            let mut e = result(&format!("locations@p2-s{seed}"), Task::Locations, t, 0.06);
            e.recording = format!("r/p2-s{seed}.mcap");
            recordings.insert(e.recording.clone(), (BTreeMap::new(), 40000));
            rows.push(e);
        }
        let mut r = reproduction(rows);
        r.recordings = recordings;
        r.datasets.runs.development_seeds = vec![1, 3, 4, 5];
        r.over_runs.push(OverRuns {
            id: "locations".into(),
            label: "locations, 3 pools".into(),
            task: Task::Locations,
            paper: "locations".into(),
            runs: vec!["locations@p2-s101".into(), "locations@p2-s102".into()],
            recordings: vec![
                ("p2-s101".into(), "101".into()),
                ("p2-s102".into(), "102".into()),
            ],
            train: MeanStd {
                mean: 0.97,
                std: 0.01,
            },
            test: MeanStd {
                mean: 0.86,
                std: 0.021,
            },
            run_means: vec![0.84, 0.88],
            between_runs: MeanStd {
                mean: 0.86,
                std: 0.02,
            },
        });
        let software = BTreeMap::new();
        let page = markdown(
            &r,
            &PageInputs {
                reference: None,
                kidnap: None,
                sinar_kidnap: None,
                location_names: &[],
                command: "deploy/reproduce",
                software: &software,
                total_seconds: None,
                steps: &[],
                figures: "results/",
            },
        );
        for want in [
            "3 reservoirs each, on held-out recordings, none of which chose anything: 2 p2 recordings (40000 frames each, seeds 101, 102).",
            "development recordings (seeds 1, 3, 4, 5;",
            "| locations, 3 pools | 85.1 % | 80.0 % | 97.0 ± 1.0 % | 86.0 ± 2.1 % | 86.0 ± 2.0 % | 101: 84.0, 102: 88.0 | 1 of 2 runs |",
            "- locations over 2 held-out runs: 86.0 % ≥ the paper's 85.1 % (+0.9 points)",
        ] {
            assert!(page.contains(want), "{want:?} not in {page}");
        }
        // A held-out run far from chance fails the check like a main row.
        r.experiments[2].test.mean = 0.3;
        let e = check(&r).unwrap_err();
        assert!(e.contains("locations@p2-s102"), "{e}");
    }

    #[test]
    fn a_row_is_held_against_the_paper_as_the_page_shows_both() {
        assert_eq!(
            against(0.85096, 0.851),
            "≥ the paper's 85.1 % (+0.0 points)"
        );
        assert_eq!(
            against(0.85049, 0.851),
            "< the paper's 85.1 % (−0.1 points)"
        );
        assert_eq!(against(0.8634, 0.851), "≥ the paper's 85.1 % (+1.2 points)");
    }
}
