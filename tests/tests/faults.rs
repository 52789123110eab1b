//! The running pipeline under faults: a chaos run of SIGKILLs of every service kind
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

/// Stops a run whose test failed midway, so that its services do not outlive the test.
struct DownOnPanic<'a> {
    dir: &'a Path,
    config: String,
}

impl<'a> DownOnPanic<'a> {
    fn new(dir: &'a Path, config: &str) -> DownOnPanic<'a> {
        DownOnPanic {
            dir,
            config: config.to_string(),
        }
    }
}

impl Drop for DownOnPanic<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let _ = run(pipeline(self.dir, &["down", &self.config]), LONG);
        }
    }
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
        "sim" => out_count(prefix, "sim", "echoloc/sensors"),
        "downsampler-10" => out_count(prefix, victim, "echoloc/sensors/ds10"),
        "reservoir-locations" => out_count(prefix, victim, "echoloc/prediction/locations"),
        "recorder" => in_last(prefix, "recorder", "echoloc/sensors").unwrap_or(0),
        _ => 0,
    }
}

#[test]
fn chaos_kills_of_every_service_and_the_supervisor_lose_nothing_uncounted_in_a_lossless_run() {
    let dir = tempfile::tempdir().unwrap();
    // Band-pass neurons: a killed reservoir service's successor must resume both stages (x and
    // y) for its predictions to equal the offline ones.
    let (model, _) = model_with(dir.path(), "p2", 2000, &["--band-rates", "0.01,0.1,0"]);
    assert_eq!(
        echoloc_reservoir::model::Model::load(&model)
            .unwrap()
            .reservoir
            .band_rates()
            .len(),
        100
    );
    let prefix = Prefix::new("chaos");
    let frames: u64 = 24_000;
    let out = dir.path().join("chaos.mcap");
    let sim_args = format!(
        "\"--world\", \"p2\", \"--seed\", \"11\", \"--frames\", \"{frames}\", \"--delivery\", \"lossless\", \"--stall-timeout-s\", \"120\""
    );
    let config = lossless_config(dir.path(), &prefix, &model, &out, &sim_args);
    let c = config.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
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
        // A stage and a consumer of its output at once: the consumer's successor gets what it
        // had not taken from the stage's successor (its retained ring), not from the history.
        "downsampler-10+reservoir-locations",
        "sim+recorder",
    ];
    let mut restart_s: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    let mut every_pid = Vec::new();
    for (k, victim) in plan.iter().enumerate() {
        let milestone = (k as u64 + 1) * frames / (plan.len() as u64 + 2);
        wait_until(&format!("sim past frame {milestone}"), LONG, || {
            out_count(&prefix, "sim", "echoloc/sensors") > milestone
        });
        if *victim == "supervisor" {
            let pid = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
            every_pid.push(pid);
            send_signal(pid, libc::SIGKILL);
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
        if let Some((a, b)) = victim.split_once('+') {
            let old: Vec<i32> = [a, b]
                .iter()
                .map(|v| pid_of(dir.path(), v).expect("running"))
                .collect();
            every_pid.extend(&old);
            let marks: Vec<u64> = [a, b].iter().map(|v| progress_mark(&prefix, v)).collect();
            for p in &old {
                send_signal(*p, libc::SIGKILL);
            }
            for (i, v) in [a, b].iter().enumerate() {
                wait_until(&format!("{v} back"), LONG, || {
                    pid_of(dir.path(), v).is_some_and(|p| p != old[i])
                        && progress_mark(&prefix, v) > marks[i]
                });
            }
            continue;
        }
        let old = pid_of(dir.path(), victim).expect("running");
        every_pid.push(old);
        let mark = progress_mark(&prefix, victim);
        let t0 = Instant::now();
        send_signal(old, libc::SIGKILL);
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
        in_last(&prefix, "recorder", "echoloc/prediction/locations") == Some(frames / 10 - 1)
            && in_last(&prefix, "recorder", "echoloc/sensors") == Some(frames - 1)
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
    every_segment_names_the_robot(&segs);
    let sensors = account(&segs, &topic::sensors(), 0..=frames - 1);
    let truth = account(&segs, &topic::truth(), 0..=frames - 1);
    let blocks = account(&segs, &topic::downsampled(10), 0..=frames / 10 - 1);
    let preds = account(
        &segs,
        &topic::prediction(Task::Locations),
        0..=frames / 10 - 1,
    );
    let kills: usize = plan.iter().map(|v| v.split('+').count()).sum();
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

/// A live config: recorder, ds10, a simulator at 8 ms frames (125 Hz), on `prefix`.
fn live_config(dir: &Path, name: &str, prefix: &str, out: &Path, extra: &str) -> PathBuf {
    let p = dir.join(name);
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
name = "downsampler-10"
bin = "downsampler"
args = ["--d-t", "10"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "4", "--frame-period-ms", "8"]
{extra}"#,
            out = out.display(),
        ),
    )
    .unwrap();
    p
}

#[test]
fn two_ups_half_a_second_apart_one_runs_and_the_other_names_it() {
    let prefix = Prefix::new("twoups");
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let ca = live_config(
        a.path(),
        "p.toml",
        prefix.name(),
        &a.path().join("a.mcap"),
        "",
    );
    let cb = live_config(
        b.path(),
        "p.toml",
        prefix.name(),
        &b.path().join("b.mcap"),
        "",
    );
    // The same checkout twice, and another checkout with the same prefix, 0.5 s apart.
    let first = Proc::spawn(pipeline(a.path(), &["up", ca.to_str().unwrap()]));
    std::thread::sleep(Duration::from_millis(500));
    let (same, _, same_err) = run(pipeline(a.path(), &["up", ca.to_str().unwrap()]), LONG);
    let (other, _, other_err) = run(pipeline(b.path(), &["up", cb.to_str().unwrap()]), LONG);
    let mut first = first;
    assert!(first.wait(LONG).success(), "{}", first.stderr());
    assert!(
        !same.success() && same_err.contains("already running"),
        "{same_err}"
    );
    let run_a = a.path().join("run");
    assert!(
        !other.success()
            && other_err.contains(&format!("in use by the run in {}", run_a.display()))
            && other_err.contains("pid "),
        "{other_err}"
    );
    // The refused one started nothing and wrote nothing.
    assert!(!b.path().join("run/state.json").exists());
    assert!(!b.path().join("b.mcap").exists());
    let (st, _, e) = run(pipeline(a.path(), &["down", ca.to_str().unwrap()]), LONG);
    assert!(st.success(), "{e}");
}

#[test]
fn a_lossless_start_waits_for_every_declared_consumer_however_late_or_slow() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("in.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args(["--world", "p2", "--frames", "3000", "--seed", "5", "--out"])
        .arg(&rec);
    let (st, _, e) = run(cmd, LONG);
    assert!(st.success(), "{e}");
    // Three consumers of echoloc/sensors of unequal speed (a recorder with tiny chunks, two
    // downsamplers), started after the source, one by one, without a supervisor: the source
    // is told to wait for all three.
    let prefix = Prefix::new("lateconsumers");
    let out = dir.path().join("out.mcap");
    let mut replay = Proc::spawn({
        let mut c = Command::new(bin("replay"));
        c.arg("--iox-prefix")
            .arg(&prefix.0)
            .args([
                "--unpaced",
                "--min-subscribers",
                "3",
                "--min-truth-subscribers",
                "1",
            ])
            .arg(&rec);
        c
    });
    replay.wait_for("waiting for 3 subscriber(s)", LONG);
    let mut procs = Vec::new();
    for args in [
        vec!["downsampler", "--d-t", "10", "--min-subscribers", "1"],
        vec!["downsampler", "--d-t", "20", "--min-subscribers", "1"],
    ] {
        let mut c = Command::new(bin(args[0]));
        c.arg("--iox-prefix").arg(&prefix.0).args(&args[1..]);
        procs.push(Proc::spawn(c));
        std::thread::sleep(Duration::from_millis(300));
    }
    let mut recorder = start_recorder(&prefix, &out, &["--chunk-size", "1024"]);
    assert!(replay.wait(LONG).success(), "{}", replay.stderr());
    // Everything was taken: stop each once it consumed the last frame.
    for (p, name) in procs
        .iter_mut()
        .zip(["downsampler-ds10", "downsampler-ds20"])
    {
        wait_until(&format!("{name} caught up"), LONG, || {
            progress(&prefix, name).and_then(|s| {
                s.port(
                    echoloc_schemas::progress::Direction::Input,
                    "echoloc/sensors",
                )
                .and_then(|p| p.last_seq)
            }) == Some(2999)
        });
        p.signal(libc::SIGINT);
        assert!(p.wait(LONG).success(), "{}", p.stderr());
    }
    wait_until("the recorder caught up", LONG, || {
        progress(&prefix, "recorder").and_then(|s| {
            s.port(
                echoloc_schemas::progress::Direction::Input,
                "echoloc/sensors",
            )
            .and_then(|p| p.last_seq)
        }) == Some(2999)
    });
    recorder.signal(libc::SIGINT);
    assert!(recorder.wait(LONG).success(), "{}", recorder.stderr());
    assert!(
        procs[0]
            .stdout()
            .contains("3000 raw frames (0 gaps, 0 missing), 300 blocks"),
        "{}",
        procs[0].stdout()
    );
    assert!(
        procs[1]
            .stdout()
            .contains("3000 raw frames (0 gaps, 0 missing), 150 blocks"),
        "{}",
        procs[1].stdout()
    );
    let r = Recording::open(&out).unwrap();
    assert_eq!(r.read(&topic::sensors()).unwrap().len(), 3000);
    assert_eq!(r.read(&topic::truth()).unwrap().len(), 3000);
    let a = account(std::slice::from_ref(&out), &topic::sensors(), 0..=2999);
    assert_eq!((a.recorded, a.counted_missing), (3000, 0), "{a:?}");
}

/// e2-moving, lossless: the simulator and the recorder killed at once, then the recorder
/// alone; the moving obstacles of every frame are recorded all the same (the simulator's
/// successor re-sends what its retained ring holds, the recorder's successor writes its
/// journal), once each, and the frames with them.
#[test]
fn the_moving_obstacles_of_a_lossless_run_survive_kills_of_the_simulator_and_the_recorder() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("bodieskill");
    let out = dir.path().join("bodies.mcap");
    // The simulator and the recorder make about 28,000 frames a second: long enough to kill
    // them mid-run.
    let frames: u64 = 200_000;
    let c = dir.path().join("bodies.toml");
    std::fs::write(
        &c,
        format!(
            r#"prefix = "{}"
run_dir = "run"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{}"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "e2-moving", "--seed", "6", "--frames", "{frames}", "--delivery", "lossless", "--stall-timeout-s", "120"]
"#,
            prefix.name(),
            out.display()
        ),
    )
    .unwrap();
    let c = c.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    for (victims, at) in [
        (&["sim", "recorder"][..], frames / 4),
        (&["recorder"][..], frames / 2),
    ] {
        wait_until(&format!("sim past frame {at}"), LONG, || {
            out_count(&prefix, "sim", "echoloc/sensors") > at
        });
        let pids: Vec<i32> = victims
            .iter()
            .map(|v| pid_of(dir.path(), v).expect("running"))
            .collect();
        for p in &pids {
            send_signal(*p, libc::SIGKILL);
        }
        for (v, p) in victims.iter().zip(&pids) {
            wait_until(&format!("{v} back"), LONG, || {
                pid_of(dir.path(), v).is_some_and(|n| n != *p)
            });
        }
    }
    wait_until("every frame's bodies recorded", LONG, || {
        in_last(&prefix, "recorder", "echoloc/bodies") == Some(frames - 1)
            && in_last(&prefix, "recorder", "echoloc/sensors") == Some(frames - 1)
    });
    let (st, so, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let segs = segments(&out);
    assert!(segs.len() >= 3, "{segs:?}");
    for (name, a) in [
        ("bodies", account(&segs, &topic::bodies(), 0..=frames - 1)),
        ("sensors", account(&segs, &topic::sensors(), 0..=frames - 1)),
    ] {
        assert_eq!(
            (a.recorded, a.counted_missing, a.uncounted.len()),
            (frames, 0, 0),
            "{name}: {a:?}"
        );
    }
    let bodies = echoloc_schemas::recording::read_segments(&segs, &topic::bodies())
        .unwrap()
        .messages;
    assert!(bodies.iter().all(|b| b.count == 11));
    // Every segment draws its obstacles from its first bodies on, those its recorder wrote
    // from its predecessor's journal too.
    for p in &segs {
        let r = Recording::open(p).unwrap();
        let first = r.read(&topic::bodies()).unwrap()[0].stamp_ns;
        let drawn = r.log_times(echoloc_scene::bodies::BODIES_TOPIC).unwrap();
        assert_eq!(drawn.first(), Some(&first), "{}", p.display());
    }
}

#[test]
fn a_recorder_killed_twice_leaves_three_segments_none_truncated_everything_recorded_or_counted() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("recorder2x");
    let out = dir.path().join("live.mcap");
    let config = live_config(dir.path(), "p.toml", prefix.name(), &out, "");
    let c = config.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let mut sizes = Vec::new();
    for _ in 0..2 {
        let old = pid_of(dir.path(), "recorder").unwrap();
        let mark = in_last(&prefix, "recorder", "echoloc/sensors").unwrap_or(0);
        // Let it write at least one chunk's flush first.
        wait_until("recorder progress", LONG, || {
            in_last(&prefix, "recorder", "echoloc/sensors").unwrap_or(0) > mark + 200
        });
        let seg = segments(&out).pop().unwrap();
        send_signal(old, libc::SIGKILL);
        wait_until("recorder dead", LONG, || !alive(old));
        sizes.push((seg.clone(), std::fs::metadata(&seg).unwrap().len()));
        wait_until("recorder back", LONG, || {
            pid_of(dir.path(), "recorder").is_some_and(|p| p != old)
                && in_last(&prefix, "recorder", "echoloc/sensors").unwrap_or(0) > mark + 400
        });
    }
    let (st, so, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let segs = segments(&out);
    assert_eq!(segs.len(), 3, "{segs:?}");
    // Nothing was overwritten or truncated: a killed recorder's file only grew afterwards
    // (never: it is left as it was), and the next one wrote the next segment.
    for (p, size) in &sizes {
        assert!(
            std::fs::metadata(p).unwrap().len() >= *size,
            "{} shrank",
            p.display()
        );
    }
    every_segment_names_the_robot(&segs);
    for (i, p) in segs.iter().enumerate() {
        let r = Recording::open(p).unwrap();
        assert_eq!(r.is_complete(), i == 2, "{}", p.display());
        let md: Vec<_> = r.metadata().unwrap();
        let seg = md.iter().find(|(n, _)| n == "segment").unwrap();
        assert_eq!(seg.1["segment"], i.to_string());
        if i > 0 {
            assert_eq!(seg.1["resumed"], "true");
        }
    }
    let got = echoloc_schemas::recording::read_segments(&segs, &topic::sensors())
        .unwrap()
        .messages;
    let (first, last) = (got[0].seq, got.last().unwrap().seq);
    for t in [topic::sensors().name(), topic::truth().name()] {
        let a = if t == topic::sensors().name() {
            account(&segs, &topic::sensors(), first..=last)
        } else {
            account(&segs, &topic::truth(), first..=last)
        };
        assert!(
            a.uncounted.is_empty() && a.false_gaps.is_empty(),
            "{t}: {a:?}"
        );
        println!(
            "recorder killed twice: {t}: {} recorded, {} counted missing",
            a.recorded, a.counted_missing
        );
    }
}

#[test]
fn a_killed_supervisor_leaves_its_services_running_status_says_so_and_down_stops_them() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("supkill");
    let out = dir.path().join("live.mcap");
    let config = live_config(dir.path(), "p.toml", prefix.name(), &out, "");
    let c = config.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    let pids: Vec<i32> = ["recorder", "downsampler-10", "sim"]
        .iter()
        .map(|n| pid_of(dir.path(), n).unwrap())
        .collect();
    send_signal(sup, libc::SIGKILL);
    wait_until("the supervisor dead", LONG, || !alive(sup));
    // The data still flows; status never says "not running" while they live.
    let before = sent(&prefix, "sim", "echoloc/sensors");
    wait_until("frames after the supervisor died", LONG, || {
        sent(&prefix, "sim", "echoloc/sensors") > before + 50
    });
    let (st, so, _) = run(pipeline(dir.path(), &["status", c]), LONG);
    assert_eq!(st.code(), Some(1), "{so}");
    assert!(
        so.contains("is dead")
            && so.contains("3 of its services still run unsupervised")
            && !so.contains("not running"),
        "{so}"
    );
    let (st, so, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{so}{se}");
    assert!(so.contains("stopped 3 services"), "{so}");
    for p in &pids {
        assert!(!alive(*p), "pid {p} still runs");
    }
    assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
    // The recorder finished its file (SIGTERM from down), and up works again.
    assert!(Recording::open(&out).unwrap().is_complete());
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
}

#[test]
fn a_service_that_fails_at_start_makes_up_fail_naming_it_and_leaves_nothing_running() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("crashloop");
    let p = dir.path().join("replay.toml");
    std::fs::write(
        &p,
        format!(
            r#"prefix = "{}"
run_dir = "run"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{}"]

[[service]]
name = "replay"
bin = "replay"
args = ["{}"]
"#,
            prefix.name(),
            dir.path().join("out.mcap").display(),
            dir.path().join("missing.mcap").display()
        ),
    )
    .unwrap();
    let t0 = Instant::now();
    let (st, so, se) = run(pipeline(dir.path(), &["up", p.to_str().unwrap()]), LONG);
    assert!(!st.success(), "{so}{se}");
    assert!(
        se.contains("service 'replay' failed")
            && se.contains("missing.mcap")
            && se.contains("No such file"),
        "{se}"
    );
    assert!(
        t0.elapsed() < Duration::from_secs(60),
        "took {:?}",
        t0.elapsed()
    );
    assert!(!dir.path().join("run/state.json").exists());
    assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
    let (st, so, _) = run(pipeline(dir.path(), &["status", p.to_str().unwrap()]), LONG);
    assert_eq!(st.code(), Some(3), "{so}");
}

#[test]
fn a_service_that_keeps_failing_during_a_run_is_marked_failed_with_its_reason() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("runloop");
    let out = dir.path().join("live.mcap");
    let extra = format!(
        "\n[[service]]\nname = \"reservoir-locations\"\nbin = \"reservoir\"\ntask = \"locations\"\nmodel = \"{}\"\n",
        model.display()
    );
    let config = live_config(dir.path(), "p.toml", prefix.name(), &out, &extra);
    let c = config.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    // Its model is replaced by junk (the service refuses it and keeps the old one), then it
    // crashes: every restart fails to load the model.
    std::fs::write(&model, b"not a model").unwrap();
    let pid = pid_of(dir.path(), "reservoir-locations").unwrap();
    send_signal(pid, libc::SIGKILL);
    wait_until("marked failed", LONG, || {
        state(dir.path())["services"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s["name"] == "reservoir-locations" && s["status"] == "failed")
    });
    let (st, so, _) = run(
        pipeline(dir.path(), &["status", c, "--sample-s", "0"]),
        LONG,
    );
    assert_eq!(st.code(), Some(1), "{so}");
    let line = line_with(&so, "failed").unwrap_or_default().to_string();
    assert!(
        so.contains("failed 5 times in a row") && so.contains("locations.safetensors"),
        "{so}"
    );
    let _ = line;
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
}

#[test]
fn status_into_a_closed_pipe_ends_quietly() {
    use std::io::{BufRead, BufReader};
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("pipe");
    let config = live_config(
        dir.path(),
        "p.toml",
        prefix.name(),
        &dir.path().join("x.mcap"),
        "",
    );
    let c = config.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    // `status | head -1`: read one line, close the pipe.
    let mut child = pipeline(dir.path(), &["status", c, "--sample-s", "0.5"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(first.contains("supervisor pid"), "{first}");
    assert!(
        !err.contains("panicked") && out.status.code() != Some(101),
        "{err} {:?}",
        out.status
    );
    // The monitor's flags go through `pipeline monitor`.
    let json = dir.path().join("m.json");
    let (st, _, se) = run(
        pipeline(
            dir.path(),
            &[
                "monitor",
                c,
                "--duration-s",
                "1",
                "--interval-s",
                "0.5",
                "--json",
                json.to_str().unwrap(),
            ],
        ),
        LONG,
    );
    assert!(st.success(), "{se}");
    let f: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(f["sensors"].as_u64().unwrap() > 0, "{f}");
    // It says which robot the frames are from.
    assert!(
        f["robot"]
            .as_str()
            .unwrap()
            .starts_with("epuck (8 range sensors ps0..ps7, proximity to 0.15 m"),
        "{f}"
    );
    // The run's files are its user's only.
    use std::os::unix::fs::PermissionsExt;
    for name in prefix.shm_files() {
        let mode = std::fs::metadata(Path::new("/dev/shm").join(&name))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "{name}: {mode:o}");
    }
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    // A monitor of a run that is down says so rather than waiting for frames that cannot come.
    let (st, _, se) = run(
        pipeline(dir.path(), &["monitor", c, "--duration-s", "30"]),
        LONG,
    );
    assert_eq!(st.code(), Some(3), "{se}");
    assert!(se.contains("not running"), "{se}");
    let iox_root = std::fs::read_dir("/tmp/iceoryx2").map(|d| {
        d.flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix.0))
            .count()
    });
    assert_eq!(
        iox_root.unwrap_or(0),
        0,
        "event sockets left in /tmp/iceoryx2"
    );
}

#[test]
fn a_consumer_whose_service_is_replaced_under_it_reconnects() {
    // What iceoryx2 does when it takes a live service for a corrupted one:
    // the service's files go, and the restarted publisher creates a new one with the name.
    let prefix = Prefix::new("orphan");
    let mut ds = Proc::spawn({
        let mut c = Command::new(bin("downsampler"));
        c.arg("--iox-prefix")
            .arg(&prefix.0)
            .args(["--d-t", "10", "--min-subscribers", "0"]);
        c
    });
    let sim_args = [
        "--world",
        "p2",
        "--frame-period-ms",
        "8",
        "--min-subscribers",
        "1",
        "--min-truth-subscribers",
        "0",
    ];
    let mut s1 = Proc::spawn(sim(&prefix, &sim_args));
    wait_until("blocks", LONG, || {
        sent(&prefix, "downsampler-ds10", "echoloc/sensors/ds10") > 5
    });
    s1.signal(libc::SIGKILL);
    s1.wait(LONG);
    let mut removed = 0;
    for e in std::fs::read_dir("/tmp/iceoryx2/services")
        .unwrap()
        .flatten()
    {
        let name = e.file_name().to_string_lossy().into_owned();
        let text = std::fs::read_to_string(e.path()).unwrap_or_default();
        if name.starts_with(&prefix.0)
            && text.contains("service_name = \"echoloc/sensors\"")
            && text.contains("publish_subscribe")
        {
            std::fs::remove_file(e.path()).unwrap();
            removed += 1;
        }
    }
    assert_eq!(removed, 1, "the sensors service's static config");
    let before = sent(&prefix, "downsampler-ds10", "echoloc/sensors/ds10");
    let _s2 = Proc::spawn(sim(&prefix, &sim_args));
    wait_until("blocks from the new service", LONG, || {
        sent(&prefix, "downsampler-ds10", "echoloc/sensors/ds10") > before + 5
    });
    assert!(ds.stderr().contains("reconnected"), "{}", ds.stderr());
    ds.signal(libc::SIGINT);
    ds.wait(LONG);
}

/// The second round of attacks (a fresh helper's, after the first fixes): each case it found.
fn status_code(dir: &Path, c: &str) -> (Option<i32>, String) {
    let (st, so, se) = run(pipeline(dir, &["status", c, "--sample-s", "0"]), LONG);
    (st.code(), format!("{so}{se}"))
}

fn signal(pid: i32, sig: i32) {
    send_signal(pid, sig);
}

#[test]
fn two_configs_sharing_a_run_dir_are_refused_and_the_running_one_is_left_alone() {
    let dir = tempfile::tempdir().unwrap();
    let (pa, pb) = (Prefix::new("sharea"), Prefix::new("shareb"));
    let ca = live_config(
        dir.path(),
        "a.toml",
        pa.name(),
        &dir.path().join("a.mcap"),
        "",
    );
    let cb = live_config(
        dir.path(),
        "b.toml",
        pb.name(),
        &dir.path().join("b.mcap"),
        "",
    );
    let (ca, cb) = (ca.to_str().unwrap(), cb.to_str().unwrap());
    let (st, so, se) = run(pipeline(dir.path(), &["up", ca]), LONG);
    assert!(st.success(), "{so}{se}");
    let before: Vec<i32> = ["recorder", "downsampler-10", "sim"]
        .iter()
        .map(|n| pid_of(dir.path(), n).unwrap())
        .collect();
    let (st, _, se) = run(pipeline(dir.path(), &["up", cb]), LONG);
    assert!(
        !st.success() && se.contains("is in use by another run") && se.contains(pa.name()),
        "{se}"
    );
    let (code, text) = status_code(dir.path(), cb);
    assert_ne!(code, Some(0), "{text}");
    // The first run was not touched: same processes, healthy.
    for p in &before {
        assert!(alive(*p), "pid {p} of the first run was stopped");
    }
    let (code, text) = status_code(dir.path(), ca);
    assert_eq!(code, Some(0), "{text}");
    let (st, _, se) = run(pipeline(dir.path(), &["down", ca]), LONG);
    assert!(st.success(), "{se}");
}

#[test]
fn signals_that_are_not_a_stop_leave_the_supervisor_running_and_a_stopped_one_is_seen() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("sigcont");
    let config = live_config(
        dir.path(),
        "p.toml",
        prefix.name(),
        &dir.path().join("x.mcap"),
        "",
    );
    let c = config.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    // SIGCONT (and SIGURG, SIGTSTP-free signals iceoryx2 also catches) are not a stop.
    signal(sup, libc::SIGCONT);
    signal(sup, libc::SIGURG);
    signal(sup, libc::SIGHUP);
    signal(sup, libc::SIGALRM);
    let mark = sent(&prefix, "sim", "echoloc/sensors");
    wait_until("the run going on after SIGCONT", LONG, || {
        sent(&prefix, "sim", "echoloc/sensors") > mark + 100
    });
    assert!(alive(sup));
    let (code, text) = status_code(dir.path(), c);
    assert_eq!(code, Some(0), "{text}");

    // A stopped supervisor: status says its figures are stale and exits 1.
    signal(sup, libc::SIGSTOP);
    wait_until("status to see the supervisor not responding", LONG, || {
        let (code, text) = status_code(dir.path(), c);
        code == Some(1) && text.contains("not responding")
    });
    // SIGTERM while stopped, then SIGCONT: iceoryx2 alone would keep only the SIGCONT; the
    // supervisor must stop the run.
    let pids: Vec<i32> = ["recorder", "downsampler-10", "sim"]
        .iter()
        .map(|n| pid_of(dir.path(), n).unwrap())
        .collect();
    signal(sup, libc::SIGTERM);
    signal(sup, libc::SIGCONT);
    wait_until("the supervisor to stop on the SIGTERM", LONG, || {
        !alive(sup)
    });
    for p in &pids {
        assert!(!alive(*p), "pid {p} still runs");
    }
    assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
}

#[test]
fn down_stops_everything_even_if_the_supervisor_is_killed_while_stopping() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("downkill");
    // A recorder slow to stop keeps the supervisor busy stopping.
    let config = live_config(
        dir.path(),
        "p.toml",
        prefix.name(),
        &dir.path().join("x.mcap"),
        "",
    );
    let c = config.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    let pids: Vec<i32> = ["recorder", "downsampler-10", "sim"]
        .iter()
        .map(|n| pid_of(dir.path(), n).unwrap())
        .collect();
    let mut down = Proc::spawn(pipeline(dir.path(), &["down", c]));
    wait_until("the supervisor stopping", LONG, || {
        std::fs::read_to_string(dir.path().join("run/state.json"))
            .map(|t| t.contains("\"stopping\": true"))
            .unwrap_or(true)
    });
    signal(sup, libc::SIGKILL);
    let st = down.wait(LONG);
    assert!(st.success(), "{}", down.stderr());
    for p in &pids {
        assert!(!alive(*p), "pid {p} still runs after down said it stopped");
    }
    assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
}

#[test]
fn an_adopted_source_that_finishes_is_finished_not_a_crash() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("adoptfin");
    let p = dir.path().join("p.toml");
    let out = dir.path().join("x.mcap");
    std::fs::write(
        &p,
        format!(
            r#"prefix = "{}"
run_dir = "run"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{}"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "4", "--delivery", "lossless", "--frames", "3000"]
"#,
            prefix.name(),
            out.display()
        ),
    )
    .unwrap();
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    signal(sup, libc::SIGKILL);
    wait_until("the supervisor dead", LONG, || !alive(sup));
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success() && so.contains("adopted"), "{so}{se}");
    let sim_state = || {
        state(dir.path())["services"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == "sim")
            .cloned()
            .unwrap()
    };
    wait_until("the adopted simulator to finish", LONG, || {
        sim_state()["status"] != "running"
    });
    let s = sim_state();
    assert_eq!(s["status"], "finished", "{s}");
    assert_eq!(s["restarts"], 0, "{s}");
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let frames =
        echoloc_schemas::recording::read_segments(&segments(&out), &topic::sensors()).unwrap();
    assert_eq!(frames.messages.len(), 3000);
}

#[test]
fn down_after_the_recorder_died_for_good_writes_what_its_journal_held() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("journal");
    let p = dir.path().join("p.toml");
    let out = dir.path().join("x.mcap");
    // The recorder flushes only every 10 minutes: what it takes stays in its journal.
    std::fs::write(
        &p,
        format!(
            r#"prefix = "{}"
run_dir = "run"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{}", "--flush-interval-s", "600"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "4", "--delivery", "lossless", "--frames", "2000"]
"#,
            prefix.name(),
            out.display()
        ),
    )
    .unwrap();
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    wait_until("the recorder to take every frame", LONG, || {
        in_last(&prefix, "recorder", "echoloc/sensors") == Some(1999)
            && in_last(&prefix, "recorder", "echoloc/truth") == Some(1999)
    });
    // The supervisor, then the recorder, die: nobody restarts it.
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    let recorder = pid_of(dir.path(), "recorder").unwrap();
    signal(sup, libc::SIGKILL);
    wait_until("the supervisor dead", LONG, || !alive(sup));
    signal(recorder, libc::SIGKILL);
    wait_until("the recorder dead", LONG, || !alive(recorder));
    let (st, so, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let frames =
        echoloc_schemas::recording::read_segments(&segments(&out), &topic::sensors()).unwrap();
    let seqs: Vec<u64> = frames.messages.iter().map(|f| f.seq).collect();
    assert_eq!(seqs, (0..2000).collect::<Vec<u64>>());
    assert!(segments(&out).len() >= 2, "{:?}", segments(&out));
    // The segment `down` wrote from the journal alone says which robot its frames are from:
    // the run trains.
    every_segment_names_the_robot(&segments(&out));
    assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
}

/// Every segment holds the run's robot (the e-puck at p2's 15 cm), so the whole run reads as
/// training data.
fn every_segment_names_the_robot(segs: &[PathBuf]) {
    let epuck = echoloc_schemas::Robot::epuck(0.15).unwrap();
    for s in segs {
        let r = Recording::open(s).unwrap().robot();
        assert_eq!(r.as_ref().ok(), Some(&epuck), "{}: {r:?}", s.display());
    }
    echoloc_schemas::recording::read_robot_frames(segs, &topic::sensors()).unwrap();
}

/// A lossless source that gives up on a stopped consumer (exit 75) is restarted and waits for
/// it again, never publishing past it; killed meanwhile, its successor re-sends what the
/// consumer had not taken (the consumer never attached to it: before, that was lost when the
/// successor stalled and ended). When the consumer goes on, it misses nothing.
#[test]
fn a_lossless_source_that_stalls_on_a_stopped_consumer_waits_for_it_and_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("stall");
    let (p, out) = small_lossless(dir.path(), &prefix, 200_000, 2);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let ds = pid_of(dir.path(), "downsampler-10").unwrap();
    signal(ds, libc::SIGSTOP);
    let credit = echoloc_schemas::bus::LOSSLESS_CREDIT as u64;
    let taken = || in_last(&prefix, "downsampler-10", "echoloc/sensors").unwrap_or(0);
    let published = || out_last(&prefix, "sim", "echoloc/sensors").unwrap_or(0);
    wait_until("the source held back by the stopped consumer", LONG, || {
        published() >= taken() + credit
    });
    let sim = pid_of(dir.path(), "sim").unwrap();
    signal(sim, libc::SIGKILL);
    wait_until(
        "the simulator restarted twice: once killed, once stalled",
        LONG,
        || service_state(dir.path(), "sim")["restarts"].as_u64() >= Some(2),
    );
    wait_until("a stall shown as the reason of a restart", LONG, || {
        let s = service_state(dir.path(), "sim");
        s["last_exit"].to_string().contains("exit 75")
    });
    let s = service_state(dir.path(), "sim");
    assert_ne!(s["status"], "failed", "{s}");
    // Restarted to wait, it is held back from its first moment (its predecessor's wait goes
    // on), never healthy at 0 Hz between two stalls.
    let until = std::time::Instant::now() + Duration::from_secs(8);
    while std::time::Instant::now() < until {
        let h = service_state(dir.path(), "sim")["health"].clone();
        assert_ne!(h["state"], "healthy", "{h}");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        published() <= taken() + credit,
        "published past the stopped consumer: {} > {} + {credit}",
        published(),
        taken()
    );
    let (code, text) = status_code(dir.path(), c);
    assert_eq!(code, Some(1), "{text}");
    assert!(text.contains("stopped by a signal"), "{text}");
    signal(ds, libc::SIGCONT);
    let mark = published();
    wait_until("frames flowing again past the old mark", LONG, || {
        taken() > mark + 1000
    });
    let last = published();
    wait_until("the consumer to take everything", LONG, || taken() >= last);
    let g = progress(&prefix, "downsampler-10").unwrap();
    let port = g
        .port(
            echoloc_schemas::progress::Direction::Input,
            "echoloc/sensors",
        )
        .unwrap();
    assert_eq!(port.missing, 0, "{port:?}");
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    // Every frame up to the last one recorded, each once.
    let segs = segments(&out);
    let got = echoloc_schemas::recording::read_segments(&segs, &topic::sensors()).unwrap();
    let n = got.messages.iter().map(|m| m.seq).max().unwrap() + 1;
    assert!(n > mark + 1000, "{n}");
    assert_all_recorded(&segs, &topic::sensors(), n, "frames");
}

#[test]
fn the_stall_exit_code_follows_the_bus_error() {
    let e = echoloc_schemas::bus::BusError::Stalled {
        topic: "echoloc/sensors".into(),
        timeout: Duration::from_secs(2),
        reason: "x".into(),
    };
    assert!(e.to_string().contains(echoloc_cli::STALLED_MARK), "{e}");
}

#[test]
fn down_while_up_is_still_starting_stops_what_it_started() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("downup");
    let config = live_config(
        dir.path(),
        "p.toml",
        prefix.name(),
        &dir.path().join("x.mcap"),
        "",
    );
    let c = config.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let mut up = Proc::spawn(pipeline(dir.path(), &["up", c]));
    // As soon as the supervisor has started its first service.
    wait_until("the first service started", LONG, || {
        pid_of(dir.path(), "recorder").is_some()
    });
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    let (st, so, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{so}{se}");
    up.wait(LONG);
    assert!(!alive(sup));
    wait_until("no process left on the prefix", LONG, || {
        prefix.shm_files().is_empty()
    });
    let (code, text) = status_code(dir.path(), c);
    assert_eq!(code, Some(3), "{text}");
}

/// A lossless graph of recorder, ds10 and a simulator of `frames` frames on `prefix`.
fn small_lossless(dir: &Path, prefix: &Prefix, frames: u32, stall_s: u32) -> (PathBuf, PathBuf) {
    let p = dir.join("p.toml");
    let out = dir.join("x.mcap");
    std::fs::write(
        &p,
        format!(
            r#"prefix = "{}"
run_dir = "run"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{}"]

[[service]]
name = "downsampler-10"
bin = "downsampler"
args = ["--d-t", "10"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "4", "--delivery", "lossless", "--frames", "{frames}", "--stall-timeout-s", "{stall_s}"]
"#,
            prefix.name(),
            out.display()
        ),
    )
    .unwrap();
    (p, out)
}

fn service_state(dir: &Path, name: &str) -> serde_json::Value {
    state(dir)["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .cloned()
        .unwrap()
}

#[test]
fn an_adopted_lossless_source_that_stalls_is_restarted_and_waits_for_the_consumer_too() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("stalladopt");
    let (p, _) = small_lossless(dir.path(), &prefix, 200_000, 2);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    signal(sup, libc::SIGKILL);
    wait_until("the supervisor dead", LONG, || !alive(sup));
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success() && so.contains("adopted"), "{so}{se}");
    let ds = pid_of(dir.path(), "downsampler-10").unwrap();
    signal(ds, libc::SIGSTOP);
    wait_until(
        "the adopted simulator to give up and be restarted",
        LONG,
        || service_state(dir.path(), "sim")["restarts"].as_u64() >= Some(1),
    );
    let s = service_state(dir.path(), "sim");
    assert!(s["last_exit"].to_string().contains("Stalled"), "{s}");
    assert_ne!(s["status"], "failed", "{s}");
    let credit = echoloc_schemas::bus::LOSSLESS_CREDIT as u64;
    let taken = in_last(&prefix, "downsampler-10", "echoloc/sensors").unwrap_or(0);
    assert!(out_last(&prefix, "sim", "echoloc/sensors").unwrap_or(0) <= taken + credit);
    // Adopted again while the consumer is still stopped: `up` says the run is not well (exit
    // 1, not the stall code of the stage it quotes), that the simulator waits for a consumer
    // (not that it failed), and leaves the run running, supervised.
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    signal(sup, libc::SIGKILL);
    wait_until("the second supervisor dead", LONG, || !alive(sup));
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert_eq!(st.code(), Some(1), "{so}{se}");
    assert!(!se.contains("'sim' failed"), "{se}");
    assert!(se.contains("stopped by a signal"), "{se}");
    assert_ne!(service_state(dir.path(), "sim")["status"], "failed");
    signal(ds, libc::SIGCONT);
    continued_without_loss(dir.path(), &prefix, c);
}

#[test]
fn a_lossless_stage_stopped_from_outside_is_restarted_and_continues_its_stream() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("termsim");
    let (p, out) = small_lossless(dir.path(), &prefix, 6000, 30);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    for victim in ["sim", "downsampler-10", "recorder"] {
        let pid = pid_of(dir.path(), victim).unwrap();
        let mark = sent(&prefix, "sim", "echoloc/sensors");
        wait_until("frames flowing", LONG, || {
            sent(&prefix, "sim", "echoloc/sensors") > mark + 200
        });
        signal(pid, libc::SIGTERM);
        wait_until("the victim restarted", LONG, || {
            pid_of(dir.path(), victim).is_some_and(|p| p != pid)
        });
    }
    wait_until("the simulator to finish", LONG, || {
        service_state(dir.path(), "sim")["status"] == "finished"
    });
    wait_until("the blocks all made", LONG, || {
        in_last(&prefix, "recorder", "echoloc/sensors/ds10") == Some(599)
    });
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let segs = segments(&out);
    let frames = echoloc_schemas::recording::read_segments(&segs, &topic::sensors()).unwrap();
    let seqs: Vec<u64> = frames.messages.iter().map(|f| f.seq).collect();
    assert_eq!(
        not_in(&seqs, 6000),
        Vec::<u64>::new(),
        "frames not recorded"
    );
    // A recorder that ends cleanly leaves nothing for its successor to record again.
    assert_eq!(
        frames.duplicates, 0,
        "frames recorded twice across segments"
    );
    let blocks = echoloc_schemas::recording::read_segments(&segs, &topic::downsampled(10)).unwrap();
    let seqs: Vec<u64> = blocks.messages.iter().map(|f| f.seq).collect();
    assert_eq!(not_in(&seqs, 600), Vec::<u64>::new(), "blocks not recorded");
    assert_eq!(
        blocks.duplicates, 0,
        "blocks recorded twice across segments"
    );
    for s in &segs {
        let meta = Recording::open(s).unwrap().metadata().unwrap();
        assert!(
            !meta.iter().any(|(n, _)| n == "gap"),
            "{}: {meta:?}",
            s.display()
        );
    }
}

/// After SIGCONT of the stalled downsampler: the stream goes on past where it was held, and
/// the downsampler missed nothing; then `down`.
fn continued_without_loss(dir: &Path, prefix: &Prefix, c: &str) {
    let mark = out_last(prefix, "sim", "echoloc/sensors").unwrap_or(0);
    wait_until("the consumer to take frames past the mark", LONG, || {
        in_last(prefix, "downsampler-10", "echoloc/sensors").is_some_and(|t| t > mark + 1000)
    });
    let g = progress(prefix, "downsampler-10").unwrap();
    let port = g
        .port(
            echoloc_schemas::progress::Direction::Input,
            "echoloc/sensors",
        )
        .unwrap();
    assert_eq!(port.missing, 0, "{port:?}");
    let (st, _, se) = run(pipeline(dir, &["down", c]), LONG);
    assert!(st.success(), "{se}");
}

#[test]
fn kills_of_the_supervisor_with_a_consumer_then_adoption_lose_nothing_in_a_lossless_run() {
    supervisor_and_consumer_killed_then_adopted("adoptkill", Duration::ZERO);
}

/// The same kills with nobody supervising for a second: the source fills the dead
/// consumer's queue and blocks in a send before the adopting supervisor cleans the dead port.
#[test]
fn kills_of_the_supervisor_with_a_consumer_a_second_before_adoption_lose_nothing() {
    supervisor_and_consumer_killed_then_adopted("adoptlate", Duration::from_secs(1));
}

fn supervisor_and_consumer_killed_then_adopted(name: &str, unsupervised: Duration) {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new(name);
    let (p, out) = small_lossless(dir.path(), &prefix, 8000, 120);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    for victim in ["downsampler-10", "recorder", "downsampler-10"] {
        let mark = sent(&prefix, "sim", "echoloc/sensors");
        wait_until("frames flowing", LONG, || {
            sent(&prefix, "sim", "echoloc/sensors") > mark + 300
        });
        let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
        let pid = pid_of(dir.path(), victim).unwrap();
        signal(sup, libc::SIGKILL);
        signal(pid, libc::SIGKILL);
        wait_until("both dead", LONG, || !alive(sup) && !alive(pid));
        std::thread::sleep(unsupervised);
        let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
        assert!(st.success(), "{so}{se}");
    }
    wait_until("every block recorded", LONG, || {
        in_last(&prefix, "recorder", "echoloc/sensors/ds10") == Some(799)
    });
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let segs = segments(&out);
    let frames = echoloc_schemas::recording::read_segments(&segs, &topic::sensors()).unwrap();
    assert_eq!(frames.messages.len(), 8000);
    let blocks = echoloc_schemas::recording::read_segments(&segs, &topic::downsampled(10)).unwrap();
    let seqs: Vec<u64> = blocks.messages.iter().map(|f| f.seq).collect();
    assert_eq!(seqs, (0..800).collect::<Vec<u64>>());
    for s in &segs {
        let meta = Recording::open(s).unwrap().metadata().unwrap();
        assert!(
            !meta.iter().any(|(n, _)| n == "gap"),
            "{}: {meta:?}",
            s.display()
        );
    }
}

#[test]
fn a_recorder_that_crash_loops_leaves_every_published_frame_recorded_or_counted() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("recloop");
    let (p, out) = small_lossless(dir.path(), &prefix, 200_000, 3);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let mut last = 0;
    for _ in 0..5 {
        wait_until("a recorder to kill", LONG, || {
            pid_of(dir.path(), "recorder").is_some_and(|p| p != last && alive(p))
        });
        last = pid_of(dir.path(), "recorder").unwrap();
        signal(last, libc::SIGKILL);
    }
    wait_until("the recorder failed and the source stalled", LONG, || {
        service_state(dir.path(), "recorder")["status"] == "failed"
            && service_state(dir.path(), "sim")["status"] == "failed"
    });
    // Not restarted to wait for a consumer that will not come back, and it says why.
    let s = service_state(dir.path(), "sim");
    assert!(
        s["health"]
            .to_string()
            .contains("recorder, which failed for good"),
        "{s}"
    );
    // The last seq published (a count would also hold a frame a restarted simulator made
    // again from its predecessor's last checkpoint).
    let published = out_last(&prefix, "sim", "echoloc/sensors").unwrap() + 1;
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let segs = segments(&out);
    let frames = echoloc_schemas::recording::read_segments(&segs, &topic::sensors()).unwrap();
    let mut covered: Vec<u64> = frames.messages.iter().map(|f| f.seq).collect();
    for s in &segs {
        for (n, m) in Recording::open(s).unwrap().metadata().unwrap() {
            if n == "gap" && m["topic"] == "echoloc/sensors" {
                let first: u64 = m["first_missing"].parse().unwrap();
                let k: u64 = m["missing"].parse().unwrap();
                covered.extend(first..first + k);
            }
        }
    }
    covered.sort_unstable();
    assert_eq!(
        covered,
        (0..published).collect::<Vec<u64>>(),
        "recorded or counted, each once"
    );
}

/// A consumer that hangs until its queue is full and the source blocks on it, then is killed:
/// its successor takes up exactly where it stopped, with the supervisor alive throughout.
#[test]
fn a_consumer_killed_while_the_source_waits_on_its_full_queue_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("fullkill");
    let (p, out) = small_lossless(dir.path(), &prefix, 6000, 120);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    for victim in ["downsampler-10", "recorder"] {
        let mark = sent(&prefix, "sim", "echoloc/sensors");
        wait_until("frames flowing", LONG, || {
            sent(&prefix, "sim", "echoloc/sensors") > mark + 300
        });
        let pid = pid_of(dir.path(), victim).unwrap();
        signal(pid, libc::SIGSTOP);
        // The source is blocked once it has published a queue's worth past the consumer.
        wait_until("the source blocked on the stopped consumer", LONG, || {
            let taken = in_last(&prefix, victim, "echoloc/sensors").unwrap_or(0);
            sent(&prefix, "sim", "echoloc/sensors")
                >= taken + echoloc_schemas::bus::LOSSLESS_CREDIT as u64
        });
        std::thread::sleep(Duration::from_millis(200));
        signal(pid, libc::SIGKILL);
        wait_until("the victim restarted", LONG, || {
            pid_of(dir.path(), victim).is_some_and(|p| p != pid)
        });
    }
    wait_until("the blocks all made", LONG, || {
        in_last(&prefix, "recorder", "echoloc/sensors/ds10") == Some(599)
    });
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let segs = segments(&out);
    assert_all_recorded(&segs, &topic::sensors(), 6000, "frames");
    assert_all_recorded(&segs, &topic::downsampled(10), 600, "blocks");
}

/// Asserts that `segs`, read as one stream, hold every `seq` of `0..n` on `topic`, each once.
fn assert_all_recorded<T: echoloc_schemas::Message>(
    segs: &[PathBuf],
    topic: &echoloc_schemas::Topic<T>,
    n: u64,
    what: &str,
) {
    let got = echoloc_schemas::recording::read_segments(segs, topic).unwrap();
    let seqs: Vec<u64> = got.messages.iter().map(|m| m.seq()).collect();
    assert_eq!(not_in(&seqs, n), Vec::<u64>::new(), "{what} not recorded");
    assert_eq!(seqs.len() as u64, n, "{what}: each once");
}

/// The seqs of `0..n` that `seqs` lacks.
fn not_in(seqs: &[u64], n: u64) -> Vec<u64> {
    let have: std::collections::BTreeSet<u64> = seqs.iter().copied().collect();
    (0..n).filter(|s| !have.contains(s)).collect()
}

/// SIGCONT (after a SIGSTOP, or alone) wakes a service but stops nothing: not the recorder while
/// it records, not a stage waiting for its topics.
#[test]
fn sigcont_wakes_services_but_stops_none() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("sigcont");
    let (p, _) = small_lossless(dir.path(), &prefix, 200_000, 120);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let pids: Vec<i32> = ["recorder", "downsampler-10", "sim"]
        .iter()
        .map(|n| pid_of(dir.path(), n).unwrap())
        .collect();
    signal(pids[0], libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(500));
    for &pid in &pids {
        signal(pid, libc::SIGCONT);
    }
    let mark = sent(&prefix, "sim", "echoloc/sensors");
    wait_until("frames flowing after SIGCONT", LONG, || {
        sent(&prefix, "sim", "echoloc/sensors") > mark + 500
    });
    for (name, pid) in ["recorder", "downsampler-10", "sim"].iter().zip(&pids) {
        assert_eq!(pid_of(dir.path(), name), Some(*pid), "{name} was restarted");
        assert_eq!(service_state(dir.path(), name)["restarts"], 0, "{name}");
    }
    // A stage still waiting for its input topic (no publisher on this prefix) is not ended
    // by a SIGCONT either.
    let lone = Prefix::new("sigcontwait");
    let mut ds = Command::new(bin("downsampler"));
    ds.env("ECHOLOC_SERVICE", "lonely").args([
        "--d-t",
        "10",
        "--iox-prefix",
        &lone.0,
        "--connect-timeout-s",
        "60",
    ]);
    let mut ds = Proc::spawn(ds);
    wait_until("the downsampler's record", LONG, || {
        progress(&lone, "lonely").is_some()
    });
    let pid = progress(&lone, "lonely").unwrap().pid as i32;
    signal(pid, libc::SIGCONT);
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        alive(pid),
        "a SIGCONT ended the waiting downsampler: {}",
        ds.stderr()
    );
    signal(pid, libc::SIGTERM);
    ds.wait(LONG);
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
}

/// An adopting `up` after the supervisor and several services died at once: every dead one is
/// started again and counted a restart, and `up` succeeds.
#[test]
fn an_adopting_up_after_several_services_died_starts_them_and_counts_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("adoptmany");
    let (p, out) = small_lossless(dir.path(), &prefix, 6000, 120);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    wait_until("frames flowing", LONG, || {
        sent(&prefix, "sim", "echoloc/sensors") > 300
    });
    let sup = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    let victims: Vec<i32> = ["recorder", "downsampler-10"]
        .iter()
        .map(|n| pid_of(dir.path(), n).unwrap())
        .collect();
    signal(sup, libc::SIGKILL);
    for &v in &victims {
        signal(v, libc::SIGKILL);
    }
    wait_until("all dead", LONG, || {
        !alive(sup) && victims.iter().all(|&v| !alive(v))
    });
    std::thread::sleep(Duration::from_millis(500));
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    for name in ["recorder", "downsampler-10"] {
        let s = service_state(dir.path(), name);
        assert_eq!(s["restarts"], 1, "{name}: {s}");
        assert!(
            s["last_exit"].as_str().unwrap().contains("no supervisor"),
            "{s}"
        );
    }
    assert_eq!(service_state(dir.path(), "sim")["restarts"], 0);
    wait_until("every block recorded", LONG, || {
        in_last(&prefix, "recorder", "echoloc/sensors/ds10") == Some(599)
    });
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let segs = segments(&out);
    let frames = echoloc_schemas::recording::read_segments(&segs, &topic::sensors()).unwrap();
    let seqs: Vec<u64> = frames.messages.iter().map(|f| f.seq).collect();
    assert_eq!(not_in(&seqs, 6000), Vec::<u64>::new());
}

/// A recorder started by hand on the run's prefix (record "extra"), once it took frames; its pid.
fn extra_recorder(dir: &Path, prefix: &Prefix) -> (Proc, i32) {
    let mut cmd = Command::new(bin("recorder"));
    cmd.env("ECHOLOC_SERVICE", "extra")
        .arg("--out")
        .arg(dir.join("extra.mcap"))
        .arg("--iox-prefix")
        .arg(format!("{}_", prefix.name()));
    let extra = Proc::spawn(cmd);
    wait_until("the extra recorder took frames", LONG, || {
        in_last(prefix, "extra", "echoloc/sensors").is_some()
    });
    let pid = progress(prefix, "extra").unwrap().pid as i32;
    (extra, pid)
}

/// A lossless consumer the graph does not declare (started by hand) holds the source only while
/// it runs: killed, nobody restarts it, and the run goes on.
#[test]
fn a_consumer_outside_the_graph_that_dies_does_not_hold_the_source() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("adhoc");
    let (p, _) = small_lossless(dir.path(), &prefix, 200_000, 120);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let (mut extra, pid) = extra_recorder(dir.path(), &prefix);
    signal(pid, libc::SIGSTOP);
    // Held back by it while it is alive (stopped)...
    wait_until(
        "the source held back by the stopped extra recorder",
        LONG,
        || {
            let taken = in_last(&prefix, "extra", "echoloc/sensors").unwrap_or(0);
            sent(&prefix, "sim", "echoloc/sensors")
                >= taken + echoloc_schemas::bus::LOSSLESS_CREDIT as u64
        },
    );
    // `status` names it, although the config does not.
    wait_until(
        "the source shown held back by the extra recorder",
        LONG,
        || {
            let h = service_state(dir.path(), "sim")["health"].to_string();
            h.contains("held-back") && h.contains("'extra'") && h.contains("stopped by a signal")
        },
    );
    // ...and no more once it is dead.
    signal(pid, libc::SIGKILL);
    extra.wait(LONG);
    let mark = sent(&prefix, "sim", "echoloc/sensors");
    wait_until("frames flowing past the dead extra recorder", LONG, || {
        sent(&prefix, "sim", "echoloc/sensors") > mark + 1000
    });
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
}

/// A stage killed together with a consumer of its output, while that consumer lags (stopped
/// until the stage is held back by it): the successor of the consumer finds what it had not
/// taken although the stage that published it is gone, so nothing is lost and nothing is
/// recorded twice.
#[test]
fn a_stage_killed_together_with_its_lagging_consumer_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("pairkill");
    let (p, out) = small_lossless(dir.path(), &prefix, 20_000, 120);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let credit = echoloc_schemas::bus::LOSSLESS_CREDIT as u64;
    // (stage, its consumer that lags, the consumer's input the stage publishes)
    for (stage, consumer) in [
        ("sim", "recorder"),
        ("downsampler-10", "recorder"),
        ("sim", "downsampler-10"),
    ] {
        let mark = out_last(&prefix, "sim", "echoloc/sensors").unwrap_or(0);
        wait_until("frames flowing", LONG, || {
            out_last(&prefix, "sim", "echoloc/sensors").unwrap_or(0) > mark + 300
        });
        let (stage_pid, consumer_pid) = (
            pid_of(dir.path(), stage).unwrap(),
            pid_of(dir.path(), consumer).unwrap(),
        );
        signal(consumer_pid, libc::SIGSTOP);
        // The simulator is held back by the stopped consumer of its frames (directly, or
        // through the downsampler's blocks, which the recorder also consumes).
        wait_until("the source held back by the stopped consumer", LONG, || {
            let taken = in_last(&prefix, consumer, "echoloc/sensors").unwrap_or(0);
            out_last(&prefix, "sim", "echoloc/sensors").unwrap_or(0) >= taken + credit
        });
        if stage == "downsampler-10" {
            let taken = in_last(&prefix, consumer, "echoloc/sensors/ds10").unwrap_or(0);
            assert!(
                out_last(&prefix, stage, "echoloc/sensors/ds10").unwrap_or(0) > taken + 5,
                "the recorder lags the blocks"
            );
        }
        std::thread::sleep(Duration::from_millis(200));
        signal(stage_pid, libc::SIGKILL);
        signal(consumer_pid, libc::SIGKILL);
        wait_until("both restarted", LONG, || {
            pid_of(dir.path(), stage).is_some_and(|p| p != stage_pid)
                && pid_of(dir.path(), consumer).is_some_and(|p| p != consumer_pid)
        });
    }
    wait_until("the blocks all made", LONG, || {
        in_last(&prefix, "recorder", "echoloc/sensors/ds10") == Some(1999)
    });
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let segs = segments(&out);
    assert_all_recorded(&segs, &topic::sensors(), 20_000, "frames");
    let truth = echoloc_schemas::recording::read_segments(&segs, &topic::truth()).unwrap();
    assert_eq!(truth.messages.len(), 20_000, "truth each once");
    assert_all_recorded(&segs, &topic::downsampled(10), 2000, "blocks");
}

/// The last `seq` `service` published on `topic`, by its record.
fn out_last(prefix: &Prefix, service: &str, topic: &str) -> Option<u64> {
    progress(prefix, service)?
        .port(echoloc_schemas::progress::Direction::Output, topic)?
        .last_seq
}

/// An observer (viz) stopped by a signal in a lossless run: the stream goes on without it
/// (its queue is passed over once full, which it counts), and the consumers lose nothing.
#[test]
fn a_stopped_observer_never_holds_a_lossless_run() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("stoppedviz");
    let (p, out) = small_lossless(dir.path(), &prefix, 12_000, 20);
    let text = std::fs::read_to_string(&p).unwrap().replace(
        "[[service]]\nname = \"recorder\"",
        "[[service]]\nname = \"viz\"\nbin = \"viz\"\nargs = [\"--port\", \"0\", \"--world\", \"p2\"]\n\n[[service]]\nname = \"recorder\"",
    );
    assert!(text.contains("name = \"viz\""));
    std::fs::write(&p, text).unwrap();
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    // Once viz has subscribed (it finds the topics as they appear), stop it.
    let viz = pid_of(dir.path(), "viz").unwrap();
    wait_until("viz subscribed and frames flowing", LONG, || {
        let log = std::fs::read_to_string(dir.path().join("run/logs/viz.log")).unwrap_or_default();
        log.contains("topic=\"echoloc/sensors\"") && sent(&prefix, "sim", "echoloc/sensors") > 1000
    });
    signal(viz, libc::SIGSTOP);
    // Well past a queue's worth (512) and past the 20 s stall timeout: the source goes on.
    wait_until("the simulator finished with viz stopped", LONG, || {
        service_state(dir.path(), "sim")["status"] == "finished"
    });
    wait_until("the blocks all recorded", LONG, || {
        in_last(&prefix, "recorder", "echoloc/sensors/ds10") == Some(1199)
    });
    signal(viz, libc::SIGCONT);
    assert_eq!(pid_of(dir.path(), "viz"), Some(viz), "viz was restarted");
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let segs = segments(&out);
    let frames = echoloc_schemas::recording::read_segments(&segs, &topic::sensors()).unwrap();
    let seqs: Vec<u64> = frames.messages.iter().map(|f| f.seq).collect();
    assert_eq!(
        not_in(&seqs, 12_000),
        Vec::<u64>::new(),
        "frames not recorded"
    );
    let log = std::fs::read_to_string(dir.path().join("run/logs/sim.log")).unwrap();
    assert!(log.contains("it misses messages"), "{log}");
}

/// An adopting `up` whose run does not get healthy (the source stalls on a consumer stopped by
/// a signal) says so and fails, but leaves the run it did not start running, supervised: the
/// consumer, once continued, takes everything the source had published.
#[test]
fn an_adopting_up_that_fails_leaves_the_adopted_run_running() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("adoptfail");
    let (p, out) = small_lossless(dir.path(), &prefix, 200_000, 3);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    wait_until("frames flowing", LONG, || {
        sent(&prefix, "sim", "echoloc/sensors") > 500
    });
    let recorder = pid_of(dir.path(), "recorder").unwrap();
    signal(recorder, libc::SIGSTOP);
    let supervisor = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    signal(supervisor, libc::SIGKILL);
    wait_until("the supervisor dead", LONG, || !alive(supervisor));
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(!st.success(), "{so}{se}");
    assert!(se.contains("the adopted run goes on"), "{se}");
    assert!(alive(recorder), "up stopped the adopted recorder");
    signal(recorder, libc::SIGCONT);
    let last = out_last(&prefix, "sim", "echoloc/sensors").unwrap();
    wait_until(
        "the recorder took everything the source published",
        LONG,
        || in_last(&prefix, "recorder", "echoloc/sensors") == Some(last),
    );
    let (st, _, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{se}");
    let segs = segments(&out);
    let frames = echoloc_schemas::recording::read_segments(&segs, &topic::sensors()).unwrap();
    let seqs: Vec<u64> = frames.messages.iter().map(|f| f.seq).collect();
    assert_eq!(
        not_in(&seqs, last + 1),
        Vec::<u64>::new(),
        "frames not recorded"
    );
}

/// `down` while a consumer started by hand still runs on the prefix: the run's services stop,
/// the consumer keeps the shared memory it maps (removing it under a live process would cut it
/// off silently), and `down` says so with a non-zero exit; once it ends, `down` removes it all.
#[test]
fn down_leaves_a_live_hand_started_consumer_its_shared_memory_and_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = Prefix::new("downextra");
    let (p, _) = small_lossless(dir.path(), &prefix, 200_000, 120);
    let c = p.to_str().unwrap();
    let _down = DownOnPanic::new(dir.path(), c);
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let (mut extra, pid) = extra_recorder(dir.path(), &prefix);
    let (st, so, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(!st.success(), "{so}{se}");
    assert!(
        se.contains(&pid.to_string()) && se.contains("left alone"),
        "{se}"
    );
    assert!(alive(pid), "down stopped a process the run did not start");
    let record = echoloc_schemas::progress::record_path(
        &echoloc_schemas::bus::config(Some(&format!("{}_", prefix.name()))).unwrap(),
        "extra",
    );
    assert!(record.exists(), "its record was removed under it");
    signal(pid, libc::SIGTERM);
    extra.wait(LONG);
    let (st, so, se) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(st.success(), "{so}{se}");
    assert!(prefix.shm_files().is_empty(), "{:?}", prefix.shm_files());
}
