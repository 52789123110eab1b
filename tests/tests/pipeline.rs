//! The live pipeline with real processes: sim or replay → downsampler → reservoir → recorder,
//! the supervisor (`deploy/pipeline`), and bad inputs refused before anything streams.

mod util;

use echoloc_schemas::recording::Recording;
use echoloc_schemas::{topic, Prediction, SensorFrame, Task};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use util::*;

const LONG: Duration = Duration::from_secs(180);

/// The consumers of a lossless run, started downstream first: recorder (into `out`), reservoir
/// (`model`), downsampler (d_t 10, waiting for both). Returned upstream first, for
/// [`stop_in_order`].
fn start_consumers(prefix: &Prefix, out: &Path, model: &Path) -> Vec<Proc> {
    let recorder = start_recorder(prefix, out, &[]);
    let reservoir = stage(prefix, "reservoir", &["--model", model.to_str().unwrap()]);
    let downsampler = stage(
        prefix,
        "downsampler",
        &["--d-t", "10", "--min-subscribers", "2"],
    );
    vec![downsampler, reservoir, recorder]
}

/// `replay` of `recording`, unpaced, waiting for the downsampler and the recorder.
fn replay_unpaced(prefix: &Prefix, recording: &Path) -> Command {
    let mut cmd = Command::new(bin("replay"));
    cmd.arg("--iox-prefix")
        .arg(&prefix.0)
        .args(["--unpaced", "--min-subscribers", "2"])
        .arg(recording);
    cmd
}

/// Stops the stages upstream first (each drains into the next), then the recorder.
fn stop_in_order(procs: &mut [Proc]) {
    for p in procs.iter_mut() {
        p.signal(libc::SIGINT);
        let status = p.wait(Duration::from_secs(30));
        assert!(status.success(), "{} failed:\n{}", p.name, p.stderr());
    }
}

#[test]
fn live_predictions_from_the_simulator_equal_the_trainers_offline_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("e2e_sim");
    let out = dir.path().join("live.mcap");
    let mut procs = start_consumers(&prefix, &out, &model);
    let sim_cmd = sim(
        &prefix,
        &[
            "--world",
            "p2",
            "--frames",
            "3000",
            "--seed",
            "11",
            "--delivery",
            "lossless",
            "--min-subscribers",
            "2",
        ],
    );
    let (status, _, stderr) = run(sim_cmd, LONG);
    assert!(status.success(), "{stderr}");
    stop_in_order(&mut procs);
    assert!(
        procs[0].stdout().contains("3000 raw frames (0 gaps"),
        "{}",
        procs[0].stdout()
    );
    assert!(
        procs[1].stdout().contains("300 predictions"),
        "{}",
        procs[1].stdout()
    );
    assert_live_equals_offline(&model, &out, 3000);
}

#[test]
fn live_predictions_through_replay_equal_the_trainers_offline_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let (model, train) = model(dir.path());
    let prefix = Prefix::new("e2e_replay");
    let out = dir.path().join("replayed.mcap");
    let mut procs = start_consumers(&prefix, &out, &model);
    let cmd = replay_unpaced(&prefix, &train);
    // The truth topic has one subscriber (the recorder): wait for it alone there.
    let (status, stdout, stderr) = run(cmd, LONG);
    assert!(status.success(), "{stderr}");
    assert!(
        stdout.contains("2000 sensor frames and 2000 truth"),
        "{stdout}"
    );
    stop_in_order(&mut procs);
    assert_live_equals_offline(&model, &out, 2000);
    // The replayed raw stream is the recorded one, seq and bits.
    let a: Vec<SensorFrame> = Recording::open(&train)
        .unwrap()
        .read(&topic::sensors())
        .unwrap();
    let b: Vec<SensorFrame> = Recording::open(&out)
        .unwrap()
        .read(&topic::sensors())
        .unwrap();
    assert_eq!(a, b);
    let run_meta = Recording::open(&out).unwrap().metadata().unwrap();
    let run_meta = run_meta
        .iter()
        .find(|(n, _)| n == "run")
        .expect("run metadata")
        .1
        .clone();
    assert!(run_meta["source"].starts_with("replay:"), "{run_meta:?}");
    assert_eq!(run_meta["world"], "p2");
}

/// The SINAR model (17 distances and the steering command) through the same stages: live from
/// the simulator in e2-moving and through replay, the predictions equal the trainer's offline
/// ones, and its model is refused on an e-puck's stream, naming both robots.
#[test]
fn the_sinar_robot_streams_through_the_pipeline_as_the_trainer_predicts() {
    let dir = tempfile::tempdir().unwrap();
    let (model, train) = model_of(dir.path(), "e2-moving", 4000);
    let sinar_sim = |prefix: &Prefix, frames: &str| {
        sim(
            prefix,
            &[
                "--world",
                "e2-moving",
                "--frames",
                frames,
                "--seed",
                "11",
                "--delivery",
                "lossless",
                "--min-subscribers",
                "2",
            ],
        )
    };
    // Live from the simulator.
    let prefix = Prefix::new("sinar_sim");
    let out = dir.path().join("live.mcap");
    let mut procs = start_consumers(&prefix, &out, &model);
    let (status, _, stderr) = run(sinar_sim(&prefix, "3000"), LONG);
    assert!(status.success(), "{stderr}");
    stop_in_order(&mut procs);
    assert!(
        procs[1].stdout().contains("300 predictions"),
        "{}",
        procs[1].stdout()
    );
    assert_live_equals_offline(&model, &out, 3000);
    let rec = Recording::open(&out).unwrap();
    assert_eq!(rec.robot().unwrap(), echoloc_schemas::Robot::sinar());
    let ds: Vec<SensorFrame> = rec.read(&topic::downsampled(10)).unwrap();
    assert_eq!(ds[0].inputs().len(), 18);
    // Through replay of the training recording.
    let prefix = Prefix::new("sinar_replay");
    let out = dir.path().join("replayed.mcap");
    let mut procs = start_consumers(&prefix, &out, &model);
    let cmd = replay_unpaced(&prefix, &train);
    let (status, stdout, stderr) = run(cmd, LONG);
    assert!(status.success(), "{stderr}");
    assert!(
        stdout.contains("(and 4000 of the world's moving bodies)"),
        "{stdout}"
    );
    stop_in_order(&mut procs);
    assert_live_equals_offline(&model, &out, 4000);
    // The moving obstacles go through replay as recorded.
    let replayed: Vec<echoloc_schemas::Bodies> = Recording::open(&out)
        .unwrap()
        .read(&topic::bodies())
        .unwrap();
    let recorded = Recording::open(&train)
        .unwrap()
        .read(&topic::bodies())
        .unwrap();
    assert_eq!(recorded.len(), 4000);
    assert!(
        replayed == recorded,
        "replayed bodies differ from the recorded ones"
    );
    // The SINAR model on an e-puck's stream.
    let epuck = Prefix::new("sinar_on_epuck");
    let mut epuck_sim = stage(
        &epuck,
        "epuck-sim",
        &["--world", "p2", "--delivery", "live"],
    );
    let mut epuck_ds = stage(&epuck, "downsampler", &["--d-t", "10"]);
    let mut cmd = Command::new(bin("reservoir"));
    cmd.args(["--iox-prefix", &epuck.0, "--model", model.to_str().unwrap()]);
    let (status, _, stderr) = run(cmd, LONG);
    for p in [&mut epuck_ds, &mut epuck_sim] {
        p.signal(libc::SIGTERM);
        p.wait(LONG);
    }
    assert!(
        !status.success()
            && stderr.contains("the model is for robot sinar (17 range sensors d0..d16")
            && stderr.contains("comes from robot epuck (8 range sensors ps0..ps7"),
        "{stderr}"
    );
}

fn write_config(dir: &Path, prefix: &Prefix, model: &Path, extra: &str) -> PathBuf {
    let p = dir.join("pipeline.toml");
    std::fs::write(
        &p,
        format!(
            r#"prefix = "{prefix}"
run_dir = "run"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{rec}"]

[[service]]
name = "reservoir-locations"
bin = "reservoir"
task = "locations"
model = "{model}"

[[service]]
name = "downsampler-10"
bin = "downsampler"
args = ["--d-t", "10"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "4", "--frame-period-ms", "8"]
{extra}"#,
            prefix = prefix.name(),
            rec = dir.join("supervised.mcap").display(),
            model = model.display(),
        ),
    )
    .unwrap();
    p
}

fn state(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("run/state.json")).unwrap()).unwrap()
}

fn pid_of(dir: &Path, name: &str) -> Option<i32> {
    state(dir)["services"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .and_then(|s| s["pid"].as_i64())
        .map(|p| p as i32)
}

/// Predictions per second on `echoloc/prediction/locations`, as `pipeline status` samples it.
fn prediction_rate(dir: &Path, config: &str) -> f64 {
    let (_, stdout, _) = run(pipeline(dir, &["status", config, "--sample-s", "1"]), LONG);
    // The topic's line (its consumers name it too, in their own lines).
    stdout
        .lines()
        .find_map(|l| {
            let mut words = l.split_whitespace();
            (words.next() == Some("echoloc/prediction/locations"))
                .then(|| words.next()?.parse().ok())
                .flatten()
        })
        .unwrap_or_else(|| panic!("no prediction topic's rate in the status:\n{stdout}"))
}

/// The run's health and its locations accuracy as an independent Zenoh client
/// (`tests/zenoh_figures.py`) gets them from the predictions' exporter at `endpoint`.
fn figures(endpoint: &str, robot: &str) -> (serde_json::Value, serde_json::Value) {
    let mut cmd = Command::new(python());
    cmd.arg(root().join("tests/zenoh_figures.py")).args([
        endpoint,
        robot,
        "locations",
        "1",
        "10",
        "60",
    ]);
    let (st, out, err) = run(cmd, LONG);
    assert!(st.success(), "{err}");
    let docs: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let got = |key: &str| {
        docs.iter()
            .find(|d| d["via"] == "get" && d["key"] == format!("echoloc/{robot}/{key}"))
            .map(|d| d["doc"].clone())
            .unwrap_or_else(|| panic!("no answer on {key}: {out}"))
    };
    (got("health"), got("accuracy/locations"))
}

#[test]
fn the_supervisor_restarts_a_killed_stage_retrains_and_down_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let (model, train) = model(dir.path());
    let prefix = Prefix::new("supervised");
    // `retrain` learns from <root>/recordings: put the training run there.
    std::fs::create_dir_all(dir.path().join("recordings")).unwrap();
    std::fs::copy(&train, dir.path().join("recordings/train.mcap")).unwrap();
    let bootstrap = "\n[bootstrap]\nworld = \"p2\"\nframes = 2000\nrecording = \"recordings/train.mcap\"\nreservoirs = 1\n";
    // The predictions, their accuracy and the run's health for other machines.
    let exporter = r#"
[[service]]
name = "export-predictions"
bin = "zenoh-export"
args = ["--robot-id", "sup-1", "--prediction", "locations", "--listen", "tcp/127.0.0.1:0"]
"#;
    let config = write_config(
        dir.path(),
        &prefix,
        &model,
        &format!("{bootstrap}{exporter}"),
    );
    let c = config.to_str().unwrap();
    let (status, stdout, stderr) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("5 services healthy"), "{stdout}");
    let (_, logs, _) = run(
        pipeline(dir.path(), &["logs", "export-predictions", c]),
        LONG,
    );
    let endpoint = logs
        .lines()
        .find_map(|l| l.split("listening on ").nth(1))
        .map(|e| {
            e.split_whitespace()
                .next()
                .unwrap()
                .trim_matches('"')
                .to_string()
        })
        .unwrap_or_else(|| panic!("no endpoint in the exporter's log:\n{logs}"));
    // What a dashboard on another machine gets: every service healthy, by the supervisor's
    // word, and the accuracy scored against the simulator's truth.
    let (health, accuracy) = figures(&endpoint, "sup-1");
    assert_eq!(health["supervisor"], "running", "{health}");
    let services = health["run"]["services"].as_array().unwrap();
    let names: Vec<&str> = services
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "recorder",
            "reservoir-locations",
            "downsampler-10",
            "sim",
            "export-predictions"
        ]
    );
    assert!(services.iter().all(|s| s["state"] == "healthy"), "{health}");
    assert!(accuracy["scored"].as_u64().unwrap() >= 10, "{accuracy}");
    assert!(accuracy["accuracy"].as_f64().is_some(), "{accuracy}");

    // A second `up` of the same pipeline is refused before anything starts.
    let (status, _, stderr) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(
        !status.success() && stderr.contains("already running"),
        "{stderr}"
    );

    // Predictions flow (live, 125 raw frames/s → 12.5 predictions/s).
    let (status, stdout, _) = run(
        pipeline(dir.path(), &["status", c, "--sample-s", "1"]),
        LONG,
    );
    assert!(status.success());
    assert!(
        stdout.contains("healthy") && stdout.contains("echoloc/prediction/locations"),
        "{stdout}"
    );

    let predictions = || {
        sent(
            &prefix,
            "reservoir-locations",
            "echoloc/prediction/locations",
        )
    };
    for victim in ["downsampler-10", "reservoir-locations"] {
        let old = pid_of(dir.path(), victim).expect("running");
        send_signal(old, libc::SIGKILL);
        wait_until(
            &format!("{victim} restarted"),
            Duration::from_secs(30),
            || pid_of(dir.path(), victim).is_some_and(|p| p != old),
        );
    }
    // The stream resumes: predictions arrive again after the restarts.
    let before = predictions();
    wait_until("predictions after the restarts", LONG, || {
        predictions() >= before + 20
    });
    let hz = prediction_rate(dir.path(), c);
    assert!(hz > 0.0, "predictions after the restarts: {hz} Hz");
    // The health across the link counts the restarts.
    let (health, _) = figures(&endpoint, "sup-1");
    for s in health["run"]["services"].as_array().unwrap() {
        let killed =
            ["downsampler-10", "reservoir-locations"].contains(&s["name"].as_str().unwrap());
        assert_eq!(s["restarts"], u64::from(killed), "{health}");
    }
    let (_, logs, _) = run(
        pipeline(dir.path(), &["logs", "reservoir-locations", c]),
        LONG,
    );
    assert!(
        logs.contains("predicting echoloc/prediction/locations"),
        "{logs}"
    );

    // retrain: a new model from recordings/, loaded by the running service without a restart.
    let before = std::fs::read(&model).unwrap();
    let pid = pid_of(dir.path(), "reservoir-locations").unwrap();
    let (status, stdout, stderr) = run(pipeline(dir.path(), &["retrain", c]), LONG);
    assert!(status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("training on 1 recording(s)"), "{stdout}");
    assert_ne!(
        std::fs::read(&model).unwrap(),
        before,
        "a new model was written"
    );
    wait_until("the new model loaded", Duration::from_secs(20), || {
        let (_, logs, _) = run(
            pipeline(dir.path(), &["logs", "reservoir-locations", c]),
            LONG,
        );
        logs.contains("new model loaded")
    });
    assert_eq!(
        pid_of(dir.path(), "reservoir-locations"),
        Some(pid),
        "no restart"
    );
    let before = predictions();
    wait_until("predictions after the reload", LONG, || {
        predictions() >= before + 20
    });

    let pids: Vec<i32> = [
        "recorder",
        "reservoir-locations",
        "downsampler-10",
        "sim",
        "export-predictions",
    ]
    .iter()
    .filter_map(|n| pid_of(dir.path(), n))
    .collect();
    let supervisor = state(dir.path())["supervisor_pid"].as_i64().unwrap() as i32;
    let (status, stdout, stderr) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(status.success(), "{stdout}{stderr}");
    assert!(stdout.contains("stopped"), "{stdout}");
    for p in pids.iter().chain([&supervisor]) {
        assert!(
            !Path::new(&format!("/proc/{p}")).exists()
                || std::fs::read_to_string(format!("/proc/{p}/stat"))
                    .unwrap()
                    .contains(") Z"),
            "pid {p} still runs"
        );
    }
    assert!(!dir.path().join("run/state.json").exists());
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix.0))
        .map(|e| e.file_name())
        .collect();
    assert!(left.is_empty(), "shared memory left behind: {left:?}");

    // The recorder's file is valid, and every block and prediction since the first is in it or
    // counted missing (the killed stages resumed from their records and the topics' history).
    let path = dir.path().join("supervised.mcap");
    let rec = Recording::open(&path).unwrap();
    assert!(rec.is_complete());
    let segments = [path];
    let ds: Vec<SensorFrame> = rec.read(&topic::downsampled(10)).unwrap();
    let last = ds.last().unwrap().seq;
    let a = account(&segments, &topic::downsampled(10), 0..=last);
    assert!(a.uncounted.is_empty() && a.false_gaps.is_empty(), "{a:?}");
    let preds: Vec<Prediction> = rec.read(&topic::prediction(Task::Locations)).unwrap();
    let last = preds.last().unwrap().seq;
    let a = account(&segments, &topic::prediction(Task::Locations), 0..=last);
    assert!(a.uncounted.is_empty() && a.false_gaps.is_empty(), "{a:?}");
    // A block is predicted once: seqs only grow.
    assert!(preds.windows(2).all(|w| w[0].seq < w[1].seq));
    let (_, stdout, _) = run(pipeline(dir.path(), &["status", c]), LONG);
    assert!(stdout.contains("not running"), "{stdout}");
}

#[test]
fn bad_inputs_are_refused_before_anything_streams() {
    let dir = tempfile::tempdir().unwrap();
    let (model, train) = model(dir.path());
    let m = model.to_str().unwrap();
    let prefix = Prefix::new("badinputs");

    // A model for another d_t than the stream asked for.
    let mut cmd = Command::new(bin("reservoir"));
    cmd.args(["--iox-prefix", &prefix.0, "--model", m, "--d-t", "20"]);
    let (status, _, stderr) = run(cmd, LONG);
    assert!(
        !status.success() && stderr.contains("d_t = 10") && stderr.contains("ds20"),
        "{stderr}"
    );
    // A missing model.
    let mut cmd = Command::new(bin("reservoir"));
    cmd.args([
        "--iox-prefix",
        &prefix.0,
        "--model",
        "/nonexistent/m.safetensors",
    ]);
    let (status, _, stderr) = run(cmd, LONG);
    assert!(
        !status.success() && stderr.contains("/nonexistent/m.safetensors"),
        "{stderr}"
    );
    // A model of world p2 on a stream of world p1 (the world travels through the downsampler),
    // from the same robot (p1's own range is 5 cm: that robot would be refused first).
    let p1 = Prefix::new("otherworld");
    let mut p1_sim = stage(
        &p1,
        "epuck-sim",
        &[
            "--world",
            "p1",
            "--sensor-range",
            "0.15",
            "--delivery",
            "live",
        ],
    );
    let mut p1_ds = stage(&p1, "downsampler", &["--d-t", "10"]);
    let mut cmd = Command::new(bin("reservoir"));
    cmd.args(["--iox-prefix", &p1.0, "--model", m]);
    let (status, _, stderr) = run(cmd, LONG);
    for p in [&mut p1_ds, &mut p1_sim] {
        p.signal(libc::SIGTERM);
        p.wait(LONG);
    }
    assert!(
        !status.success() && stderr.contains("world 'p1'") && stderr.contains("world 'p2'"),
        "{stderr}"
    );
    // A model of the e-puck sensing to 15 cm on an e-puck sensing to 5 cm, in its own world:
    // another robot description (the robot travels through the downsampler too).
    let near = Prefix::new("otherrobot");
    let mut near_sim = stage(
        &near,
        "epuck-sim",
        &[
            "--world",
            "p2",
            "--sensor-range",
            "0.05",
            "--delivery",
            "live",
        ],
    );
    let mut near_ds = stage(&near, "downsampler", &["--d-t", "10"]);
    let mut cmd = Command::new(bin("reservoir"));
    cmd.args(["--iox-prefix", &near.0, "--model", m]);
    let (status, _, stderr) = run(cmd, LONG);
    for p in [&mut near_ds, &mut near_sim] {
        p.signal(libc::SIGTERM);
        p.wait(LONG);
    }
    assert!(
        !status.success()
            && stderr.contains(
                "the model is for robot epuck (8 range sensors ps0..ps7, proximity to 0.15 m"
            )
            && stderr
                .contains("comes from robot epuck (8 range sensors ps0..ps7, proximity to 0.05 m"),
        "{stderr}"
    );
    // A recording without sensor data given to replay.
    let empty = dir.path().join("truth-only.mcap");
    {
        let mut w = echoloc_schemas::recording::RecordingOptions::new()
            .create(&empty)
            .unwrap();
        w.write_robot(&echoloc_schemas::Robot::epuck(0.15).unwrap())
            .unwrap();
        let ch = w.channel(&topic::truth()).unwrap();
        w.write(ch, &echoloc_schemas::Truth::default()).unwrap();
        w.finish().unwrap();
    }
    let mut cmd = Command::new(bin("replay"));
    cmd.args(["--iox-prefix", &prefix.0]).arg(&empty);
    let (status, _, stderr) = run(cmd, LONG);
    assert!(
        !status.success() && stderr.contains("no messages on /echoloc/sensors"),
        "{stderr}"
    );

    // Configs: an unknown binary, an unknown key, a missing model without bootstrap.
    let config = write_config(
        dir.path(),
        &prefix,
        &model,
        "[[service]]\nname = \"x\"\nbin = \"nonsense\"\n",
    );
    let (status, _, stderr) = run(
        pipeline(dir.path(), &["up", config.to_str().unwrap()]),
        LONG,
    );
    assert!(
        !status.success() && stderr.contains("unknown variant `nonsense`"),
        "{stderr}"
    );
    let config = write_config(dir.path(), &prefix, &model, "colour = \"red\"\n");
    let (status, _, stderr) = run(
        pipeline(dir.path(), &["up", config.to_str().unwrap()]),
        LONG,
    );
    assert!(!status.success() && stderr.contains("colour"), "{stderr}");
    let config = write_config(
        dir.path(),
        &prefix,
        &dir.path().join("none.safetensors"),
        "",
    );
    let (status, _, stderr) = run(
        pipeline(dir.path(), &["up", config.to_str().unwrap()]),
        LONG,
    );
    assert!(
        !status.success() && stderr.contains("none.safetensors") && stderr.contains("bootstrap"),
        "{stderr}"
    );
    // An e-puck model for a simulator of the SINAR robot (world e2): refused before anything
    // starts, naming both robots and the service.
    let config = write_config(dir.path(), &prefix, &model, "");
    let text = std::fs::read_to_string(&config).unwrap();
    let sinar_sim = r#"args = ["--world", "e2", "--seed", "4"]"#;
    let text = text.replace(
        r#"args = ["--world", "p2", "--seed", "4", "--frame-period-ms", "8"]"#,
        sinar_sim,
    );
    assert!(text.contains(sinar_sim));
    std::fs::write(&config, &text).unwrap();
    let (status, _, stderr) = run(
        pipeline(dir.path(), &["up", config.to_str().unwrap()]),
        LONG,
    );
    assert!(
        !status.success()
            && stderr.contains("a model for robot epuck (8 range sensors")
            && stderr.contains("service 'sim' streams world e2 of robot sinar"),
        "{stderr}"
    );
    assert!(
        !dir.path().join("run/state.json").exists(),
        "nothing started"
    );
    // The same robot by name with another IR range: refused before anything starts too, as
    // the reservoir would refuse its stream.
    let near_sim = r#"args = ["--world", "p2", "--seed", "4", "--sensor-range", "0.05"]"#;
    std::fs::write(&config, text.replace(sinar_sim, near_sim)).unwrap();
    let (status, _, stderr) = run(
        pipeline(dir.path(), &["up", config.to_str().unwrap()]),
        LONG,
    );
    assert!(
        !status.success()
            && stderr.contains("proximity to 0.15 m")
            && stderr.contains("service 'sim' streams world p2 of robot epuck")
            && stderr.contains("proximity to 0.05 m"),
        "{stderr}"
    );
    assert!(!dir.path().join("run/state.json").exists());
    // A config file that is not there.
    let missing = dir.path().join("nothere.toml");
    let (status, _, stderr) = run(
        pipeline(dir.path(), &["up", missing.to_str().unwrap()]),
        LONG,
    );
    assert!(
        !status.success() && stderr.contains("nothere.toml") && stderr.contains("cannot read"),
        "{stderr}"
    );
    // A service name `logs` does not know.
    let (status, _, stderr) = run(
        pipeline(dir.path(), &["logs", "nobody", config.to_str().unwrap()]),
        LONG,
    );
    assert!(
        !status.success() && stderr.contains("no service 'nobody'"),
        "{stderr}"
    );

    // The prefix already taken by another run: refused, and nothing of ours left running.
    let mut other = Proc::spawn(sim(&prefix, &["--world", "p2", "--frames", "100000"]));
    other.wait_for("epuck-sim ready", Duration::from_secs(20));
    let config = write_config(dir.path(), &prefix, &model, "");
    let (status, _, stderr) = run(
        pipeline(dir.path(), &["up", config.to_str().unwrap()]),
        LONG,
    );
    assert!(
        !status.success() && stderr.contains("used by live processes"),
        "{stderr}"
    );
    assert!(!dir.path().join("run/state.json").exists());
    other.signal(libc::SIGINT);
    other.wait(Duration::from_secs(20));
    let _ = train;
}

/// A config whose model is missing, with a `[bootstrap]` long enough to be interrupted (40,000
/// frames: about half a minute of recording here); its recording in `<dir>/recordings`.
fn bootstrapping_config(dir: &Path, prefix: &Prefix) -> PathBuf {
    std::os::unix::fs::symlink(root().join("deploy"), dir.join("deploy")).unwrap();
    let bootstrap = "\n[bootstrap]\nworld = \"p2\"\nframes = 40000\nseed = 1\nrecording = \"recordings/train.mcap\"\nreservoirs = 1\n";
    write_config(dir, prefix, &dir.join("models/none.safetensors"), bootstrap)
}

/// Waits until `status` says `up` is recording the bootstrap's run; its record.
fn bootstrapping(dir: &Path, c: &str) -> echoloc_pipeline::bootstrap::Record {
    let mut said = String::new();
    wait_until("status: bootstrapping", LONG, || {
        let (st, out, _) = run(pipeline(dir, &["status", c]), LONG);
        said = out;
        st.code() == Some(1) && said.contains("bootstraps it: no model yet: recording")
    });
    assert!(said.contains("`down"), "{said}");
    let text = std::fs::read_to_string(dir.join("run/bootstrap.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// Whether a process of group `pgid` is alive.
fn group_alive(pgid: u32) -> bool {
    nix::sys::signal::killpg(nix::unistd::Pid::from_raw(pgid as i32), None).is_ok()
}

#[test]
fn a_bootstrap_belongs_to_its_run_and_an_interrupted_one_leaves_no_recording() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let prefix = Prefix::new("bootstrapint");
    let config = bootstrapping_config(d, &prefix);
    let c = config.to_str().unwrap();
    let rec = d.join("recordings/train.mcap");
    let up = |d: &Path| Proc::spawn(pipeline(d, &["up", c]));
    for stop in ["down", "SIGTERM", "SIGKILL"] {
        let mut u = up(d);
        let b = bootstrapping(d, c);
        let child = b.child.expect("the step's process");
        match stop {
            "down" => {
                let (st, out, err) = run(pipeline(d, &["down", c]), LONG);
                assert!(st.success(), "{out}{err}");
                assert!(
                    out.contains("stopped its bootstrap (no model yet: recording"),
                    "{out}"
                );
            }
            "SIGTERM" => u.signal(libc::SIGTERM),
            _ => u.signal(libc::SIGKILL),
        }
        let status = u.wait(LONG);
        assert!(!status.success(), "{stop}: up succeeded");
        if stop != "SIGKILL" {
            assert!(u.stderr().contains("interrupted"), "{stop}: {}", u.stderr());
        }
        // What it started stops with it, however it was stopped.
        wait_until(
            &format!("{stop}: the bootstrap's processes gone"),
            LONG,
            || !group_alive(child),
        );
        assert!(
            !rec.exists(),
            "{stop}: a recording cut short is at the path"
        );
        assert!(!d.join("run/bootstrap.json").exists() || stop == "SIGKILL");
        let (st, out, _) = run(pipeline(d, &["status", c]), LONG);
        assert_eq!(st.code(), Some(3), "{stop}: {out}");
    }
    // A recording cut short at the path (not one a bootstrap renamed: a crash of another
    // tool, a copy) is refused by name, never trained on.
    let short = d.join("short.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args(["--world", "p2", "--frames", "500", "--seed", "1", "--out"])
        .arg(&short);
    let (st, _, e) = run(cmd, LONG);
    assert!(st.success(), "{e}");
    std::fs::rename(&short, &rec).unwrap();
    let (st, out, err) = run(pipeline(d, &["up", c]), LONG);
    assert!(!st.success(), "{out}");
    assert!(
        err.contains("train.mcap: holds 500 frames and 500 truths, and [bootstrap] asks for 40000"),
        "{err}"
    );
    assert!(!d.join("models/none.safetensors").exists());
}

#[test]
fn a_corrupt_model_is_refused_at_reload_shown_by_status_and_a_failed_service_restarts_once_it_is_fixed(
) {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (good, _) = model(d);
    let model = d.join("served.safetensors");
    std::fs::copy(&good, &model).unwrap();
    let prefix = Prefix::new("corruptmodel");
    let config = write_config(d, &prefix, &model, "");
    let c = config.to_str().unwrap();
    let _down = DownOnDrop(d, c);
    let (st, out, err) = run(pipeline(d, &["up", c]), LONG);
    assert!(st.success(), "{out}{err}");
    let status = || run(pipeline(d, &["status", c]), LONG);
    let (_, out, _) = status();
    assert!(
        out.contains("model ") && out.contains("served.safetensors (fnv "),
        "{out}"
    );
    // Garbage, a flipped byte, a truncated file: each refused at reload, the good model kept.
    let bytes = std::fs::read(&good).unwrap();
    let mut flipped = bytes.clone();
    let at = flipped.len() / 2;
    flipped[at] ^= 0x40;
    let bad: [Vec<u8>; 3] = [
        b"not a model".to_vec(),
        flipped,
        bytes[..bytes.len() / 3].to_vec(),
    ];
    for (k, b) in bad.iter().enumerate() {
        let tmp = d.join("incoming.safetensors");
        std::fs::write(&tmp, b).unwrap();
        std::fs::rename(&tmp, &model).unwrap();
        let mut said = String::new();
        wait_until(&format!("bad model {k} refused"), LONG, || {
            let (st, out, _) = status();
            said = out;
            st.success() && said.contains(&format!("{} refused reloads", k + 1))
        });
        assert!(said.contains("the file on disk now was refused"), "{said}");
    }
    let predictions = || {
        sent(
            &prefix,
            "reservoir-locations",
            "echoloc/prediction/locations",
        )
    };
    let before = predictions();
    wait_until("predictions with the good model", LONG, || {
        predictions() >= before + 10
    });
    // A restart now fails on the file: a crash loop, then failed.
    let mut pid = None;
    wait_until("its pid", LONG, || {
        pid = supervised_pid(d, "reservoir-locations");
        pid.is_some()
    });
    send_signal(pid.unwrap() as i32, libc::SIGKILL);
    let mut said = String::new();
    wait_until("failed after the crash loop", LONG, || {
        let (_, out, _) = status();
        said = out;
        said.lines()
            .any(|l| l.contains("reservoir-locations") && l.contains("failed"))
    });
    let (st, out, err) = run(pipeline(d, &["restart", "downsampler-10", c]), LONG);
    assert!(!st.success() && err.contains("not failed"), "{out}{err}");
    // The good file back: `restart` brings the service back without stopping the run.
    std::fs::copy(&good, &model).unwrap();
    let (st, out, err) = run(pipeline(d, &["restart", "reservoir-locations", c]), LONG);
    assert!(st.success(), "{out}{err}");
    assert!(out.contains("reservoir-locations started again"), "{out}");
    wait_until("healthy again", LONG, || status().0.success());
    let before = predictions();
    wait_until("predictions again", LONG, || predictions() >= before + 10);
}

/// A service's pid as the run's supervisor recorded it (its state file, typed).
fn supervised_pid(dir: &Path, name: &str) -> Option<u32> {
    let text = std::fs::read_to_string(dir.join("run/state.json")).ok()?;
    let state: echoloc_pipeline::supervisor::State = serde_json::from_str(&text).ok()?;
    state
        .services
        .iter()
        .find(|s| s.name == name)
        .and_then(|s| s.pid)
}

/// A tmpfs of `size` mounted at `at` for the test (unmounted however the test ends): a disk
/// that fills.
struct SmallDisk(PathBuf);

impl SmallDisk {
    fn mount(at: &Path, size: &str) -> SmallDisk {
        std::fs::create_dir_all(at).unwrap();
        let (st, _, err) = run(
            {
                let mut c = Command::new("mount");
                c.args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
                    .arg(at);
                c
            },
            LONG,
        );
        assert!(
            st.success(),
            "cannot mount a {size} tmpfs at {} (the full-disk test needs root or \
             CAP_SYS_ADMIN): {err}",
            at.display()
        );
        SmallDisk(at.to_path_buf())
    }

    /// Writes a file of zeros until the disk is full; the file.
    fn fill(&self) -> PathBuf {
        use std::io::Write;
        let p = self.0.join("filler");
        let mut f = std::fs::File::create(&p).unwrap();
        let chunk = vec![0u8; 4096];
        while f.write_all(&chunk).is_ok() {}
        let _ = f.sync_all();
        p
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_said_by_name_waited_out_and_recording_resumes_in_a_new_segment() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let disk = SmallDisk::mount(&d.join("disk"), "4m");
    let prefix = Prefix::new("diskfull");
    let out = d.join("disk/rec.mcap");
    // The run's directory (state, logs) on the small disk too.
    let config = d.join("full.toml");
    std::fs::write(
        &config,
        format!(
            r#"prefix = "{}"
run_dir = "disk/run"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{}", "--topic", "echoloc/sensors"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "4", "--frame-period-ms", "8", "--delivery", "live"]
"#,
            prefix.name(),
            out.display()
        ),
    )
    .unwrap();
    let c = config.to_str().unwrap();
    let _down = DownOnDrop(d, c);
    let (st, so, se) = run(pipeline(d, &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let supervisor = || {
        let text = std::fs::read_to_string(d.join("disk/run/state.json")).unwrap();
        let s: echoloc_pipeline::supervisor::State = serde_json::from_str(&text).unwrap();
        s.supervisor_pid
    };
    let sup = supervisor();
    let status = || run(pipeline(d, &["status", c]), LONG);
    let filler = disk.fill();
    let mut said = String::new();
    wait_until("status: disk full", LONG, || {
        let (st, out, _) = status();
        said = out;
        !st.success()
            && said
                .lines()
                .any(|l| l.contains("recorder") && l.contains("disk full"))
            && said.contains("the supervisor cannot write the run's state")
    });
    assert!(said.contains("No space left on device"), "{said}");
    // Waited out: no crash loop into `failed`, however long it lasts.
    std::thread::sleep(Duration::from_secs(8));
    let (_, said, _) = status();
    assert!(!said.contains("failed"), "{said}");
    // Space again: the recorder writes again, in a new segment, and the state is written.
    std::fs::remove_file(&filler).unwrap();
    let freed = std::time::Instant::now();
    wait_until("healthy again", LONG, || status().0.success());
    eprintln!(
        "full disk: healthy again {:.1} s after space returned",
        freed.elapsed().as_secs_f64()
    );
    assert_eq!(supervisor(), sup, "the supervisor outlived the full disk");
    let (_, said, _) = status();
    assert!(!said.contains("cannot write the run's state"), "{said}");
    let segments = echoloc_schemas::recording::segments(&out);
    let (st, so, se) = run(pipeline(d, &["down", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let segments_after = echoloc_schemas::recording::segments(&out);
    assert!(segments.len() >= 2, "{segments:?}");
    // Every frame is in the recording or counted missing where the recorder was down.
    let frames = echoloc_schemas::recording::read_segments(&segments_after, &topic::sensors())
        .unwrap()
        .messages;
    let last = frames.last().unwrap().seq;
    let a = account(&segments_after, &topic::sensors(), frames[0].seq..=last);
    assert!(
        a.uncounted.is_empty(),
        "lost and uncounted: {:?}",
        a.uncounted
    );
    assert!(a.false_gaps.is_empty(), "{:?}", a.false_gaps);
    assert!(a.counted_missing > 0, "{a:?}");
}
