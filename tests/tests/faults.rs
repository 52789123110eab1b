//! The running pipeline under faults (issue 12): a chaos run of SIGKILLs of every service kind
//! and of the supervisor, and one regression test per case the operator's attacks found.

mod util;

use echoloc_schemas::recording::{segments, Recording};
use echoloc_schemas::{topic, Prediction, SensorFrame, Task, Truth};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use util::*;

const LONG: Duration = Duration::from_secs(180);

fn pipeline(root_dir: &Path, args: &[&str]) -> Command {
    let mut cmd = Command::new(bin("pipeline"));
    cmd.arg("--root")
        .arg(root_dir)
        .arg("--bin-dir")
        .arg(bin("pipeline").parent().unwrap())
        .args(args);
    cmd
}

fn state(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("run/state.json")).unwrap()).unwrap()
}

fn pid_of(dir: &Path, name: &str) -> Option<i32> {
    let text = std::fs::read_to_string(dir.join("run/state.json")).ok()?;
    let s: serde_json::Value = serde_json::from_str(&text).ok()?;
    s["services"]
        .as_array()?
        .iter()
        .find(|s| s["name"] == name)
        .and_then(|s| s["pid"].as_i64())
        .map(|p| p as i32)
}

fn alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| !s.contains(") Z"))
        .unwrap_or(false)
}

/// A config of the lossless graph: recorder, locations inference, ds10, a simulator.
fn lossless_config(dir: &Path, prefix: &Prefix, model: &Path, out: &Path, sim: &str) -> PathBuf {
    let p = dir.join("pipeline.toml");
    std::fs::write(
        &p,
        format!(
            r#"prefix = "{prefix}"
run_dir = "run"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{out}"]

[[service]]
name = "reservoir-locations"
bin = "reservoir"
task = "locations"
model = "{model}"
args = ["--stall-timeout-s", "120"]

[[service]]
name = "downsampler-10"
bin = "downsampler"
args = ["--d-t", "10", "--stall-timeout-s", "120"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = [{sim}]
"#,
            prefix = prefix.name(),
            out = out.display(),
            model = model.display(),
        ),
    )
    .unwrap();
    p
}

/// The published and consumed progress of each service, for waiting on conditions.
fn out_count(prefix: &Prefix, service: &str, topic: &str) -> u64 {
    sent(prefix, service, topic)
}

fn in_last(prefix: &Prefix, service: &str, topic: &str) -> Option<u64> {
    progress(prefix, service)?
        .port(echoloc_schemas::progress::Direction::Input, topic)?
        .last_seq
}

/// What each kind of service watched to tell it works again after a kill.
fn progress_mark(prefix: &Prefix, victim: &str) -> u64 {
    match victim {
        "sim" => out_count(prefix, "sim", "epuck/sensors"),
        "downsampler-10" => out_count(prefix, victim, "epuck/sensors/ds10"),
        "reservoir-locations" => out_count(prefix, victim, "epuck/prediction/locations"),
        "recorder" => in_last(prefix, "recorder", "epuck/sensors").unwrap_or(0),
        _ => 0,
    }
}

#[test]
fn chaos_kills_of_every_service_and_the_supervisor_lose_nothing_uncounted_in_a_lossless_run() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("chaos");
    let frames: u64 = 24_000;
    let out = dir.path().join("chaos.mcap");
    let sim_args = format!(
        "\"--world\", \"p2\", \"--seed\", \"11\", \"--frames\", \"{frames}\", \"--delivery\", \"lossless\", \"--stall-timeout-s\", \"120\""
    );
    let config = lossless_config(dir.path(), &prefix, &model, &out, &sim_args);
    let c = config.to_str().unwrap();
    let (status, stdout, stderr) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(status.success(), "{stdout}{stderr}");

    // Kills at milestones of the simulator's progress, every kind at least once, the recorder
    // and the simulator twice, the supervisor once (then `up` adopts the orphans).
    let plan = [
        "downsampler-10",
        "recorder",
        "reservoir-locations",
        "sim",
        "supervisor",
        "recorder",
        "downsampler-10",
        "sim",
        "reservoir-locations",
        "recorder",
    ];
    let mut restart_s: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    let mut every_pid = Vec::new();
    for (k, victim) in plan.iter().enumerate() {
        let milestone = (k as u64 + 1) * frames / (plan.len() as u64 + 2);
        wait_until(&format!("sim past frame {milestone}"), LONG, || {
            out_count(&prefix, "sim", "epuck/sensors") > milestone
        });
        if *victim == "supervisor" {
            let pid = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
            every_pid.push(pid);
            unsafe { libc::kill(pid, libc::SIGKILL) };
            wait_until("the supervisor dead", LONG, || !alive(pid));
            // Its services go on; status says so and fails; `up` adopts them.
            let (st, stdout, _) = run(
                pipeline(dir.path(), &["status", c, "--sample-s", "0"]),
                LONG,
            );
            assert_eq!(st.code(), Some(1), "{stdout}");
            assert!(stdout.contains("unsupervised"), "{stdout}");
            let (st, stdout, stderr) = run(pipeline(dir.path(), &["up", c]), LONG);
            assert!(st.success(), "{stdout}{stderr}");
            assert!(stdout.contains("4 adopted"), "{stdout}");
            continue;
        }
        let old = pid_of(dir.path(), victim).expect("running");
        every_pid.push(old);
        let mark = progress_mark(&prefix, victim);
        let t0 = Instant::now();
        unsafe { libc::kill(old, libc::SIGKILL) };
        wait_until(&format!("{victim} back"), LONG, || {
            pid_of(dir.path(), victim).is_some_and(|p| p != old)
                && progress(&prefix, victim)
                    .is_some_and(|s| Some(s.pid as i32) == pid_of(dir.path(), victim))
                && progress_mark(&prefix, victim) > mark
        });
        restart_s
            .entry(victim)
            .or_default()
            .push(t0.elapsed().as_secs_f64());
    }
    // The run completes: the simulator published every frame, and every consumer took all.
    wait_until("the simulator finished", LONG, || {
        progress(&prefix, "sim")
            .is_some_and(|s| s.phase == Some(echoloc_schemas::progress::Phase::Finished))
    });
    wait_until("the consumers caught up", LONG, || {
        in_last(&prefix, "recorder", "epuck/prediction/locations") == Some(frames / 10 - 1)
            && in_last(&prefix, "recorder", "epuck/sensors") == Some(frames - 1)
    });
    for name in ["recorder", "reservoir-locations", "downsampler-10", "sim"] {
        every_pid.push(pid_of(dir.path(), name).unwrap_or(0));
    }
    let supervisor = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    every_pid.push(supervisor);
    let (status, stdout, stderr) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(status.success(), "{stdout}{stderr}");

    // Nothing of the run is left: no process, no shared memory, no state.
    for p in every_pid.iter().filter(|p| **p > 0) {
        assert!(!alive(*p), "pid {p} still runs");
    }
    assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
    assert!(!dir.path().join("run/state.json").exists());

    // Every frame the simulator published is recorded or counted missing by the recorder.
    let segs = segments(&out);
    assert!(segs.len() >= 4, "one segment per recorder start: {segs:?}");
    let sensors = account(&segs, &topic::sensors(), 0..=frames - 1);
    let truth = account(&segs, &topic::truth(), 0..=frames - 1);
    let blocks = account(&segs, &topic::downsampled(10), 0..=frames / 10 - 1);
    let preds = account(
        &segs,
        &topic::prediction(Task::Locations),
        0..=frames / 10 - 1,
    );
    let kills = plan.len();
    println!(
        "chaos: {kills} SIGKILLs ({}); {frames} frames published; sensors {} recorded, {} counted missing, {} lost uncounted; truth {} / {} / {}; blocks {} / {} / {}; predictions {} / {} / {}; {} repeats across segments",
        plan.join(", "),
        sensors.recorded,
        sensors.counted_missing,
        sensors.uncounted.len(),
        truth.recorded,
        truth.counted_missing,
        truth.uncounted.len(),
        blocks.recorded,
        blocks.counted_missing,
        blocks.uncounted.len(),
        preds.recorded,
        preds.counted_missing,
        preds.uncounted.len(),
        sensors.duplicates + truth.duplicates + blocks.duplicates + preds.duplicates
    );
    for (kind, t) in &restart_s {
        let mut t = t.clone();
        t.sort_by(f64::total_cmp);
        println!(
            "chaos: {kind}: kill -> working again {:?} s",
            t.iter()
                .map(|x| (x * 100.0).round() / 100.0)
                .collect::<Vec<_>>()
        );
    }
    for (name, a) in [
        ("sensors", &sensors),
        ("truth", &truth),
        ("ds10", &blocks),
        ("predictions", &preds),
    ] {
        assert!(
            a.uncounted.is_empty(),
            "{name}: lost and uncounted {:?}",
            a.uncounted
        );
        assert!(
            a.false_gaps.is_empty(),
            "{name}: counted missing but recorded {:?}",
            a.false_gaps
        );
    }

    // Lossless and resumed, the stream is the one an uninterrupted run makes, bit for bit.
    let reference = dir.path().join("reference.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args([
        "--world",
        "p2",
        "--seed",
        "11",
        "--frames",
        &frames.to_string(),
        "--out",
    ])
    .arg(&reference);
    let (st, _, stderr) = run(cmd, LONG);
    assert!(st.success(), "{stderr}");
    let r = Recording::open(&reference).unwrap();
    let want: Vec<SensorFrame> = r.read(&topic::sensors()).unwrap();
    let want_truth: Vec<Truth> = r.read(&topic::truth()).unwrap();
    let got = echoloc_schemas::recording::read_segments(&segs, &topic::sensors())
        .unwrap()
        .messages;
    let got_truth = echoloc_schemas::recording::read_segments(&segs, &topic::truth())
        .unwrap()
        .messages;
    let by_seq = |v: &[SensorFrame]| v.iter().map(|f| (f.seq, *f)).collect::<BTreeMap<_, _>>();
    let want_s = by_seq(&want);
    for f in &got {
        assert_eq!(Some(f), want_s.get(&f.seq), "frame {}", f.seq);
    }
    let want_t: BTreeMap<_, _> = want_truth.iter().map(|t| (t.seq, *t)).collect();
    for t in &got_truth {
        assert_eq!(Some(t), want_t.get(&t.seq), "truth {}", t.seq);
    }

    // Predictions resumed and equal the trainer's offline ones of the recorded stream.
    let live: Vec<Prediction> =
        echoloc_schemas::recording::read_segments(&segs, &topic::prediction(Task::Locations))
            .unwrap()
            .messages;
    assert!(live.len() as u64 >= frames / 10 - preds.counted_missing);
    let offline = echoloc_trainer::eval_segments(&model, &segs).unwrap();
    let at: BTreeMap<u64, usize> = offline
        .frame_seqs
        .iter()
        .enumerate()
        .map(|(i, s)| (*s, i))
        .collect();
    for p in &live {
        let i = at[&p.frame_seq];
        assert_eq!(p.winner, offline.predictions[i], "block {}", p.seq);
        for (k, s) in offline.scores[i].iter().enumerate() {
            assert!(
                (p.scores[k] - s).abs() <= 1e-6 * (1.0 + s.abs()),
                "block {} class {k}: live {} offline {s}",
                p.seq,
                p.scores[k]
            );
        }
    }
}
