//! The hardware bridge against the fake e-puck2: fake robot → epuck-bridge → bus,
//! with dropped links, silence and malformed packets, and the whole hardware pipeline.

mod util;

use echoloc_epuck_bridge::calibration::Calibration;
use echoloc_epuck_bridge::fake::{self, Faults, Sent};
use echoloc_schemas::recording::Recording;
use echoloc_schemas::{topic, SensorFrame, Task};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use util::*;

const PERIOD_MS: u64 = 50;
const LONG: Duration = Duration::from_secs(120);

/// A calibration that differs per sensor, so that a mix-up of sensors would show.
fn calibration_file(dir: &Path) -> PathBuf {
    let p = dir.join("robot.toml");
    std::fs::write(
        &p,
        "distances-m = [0.005, 0.01, 0.02, 0.04, 0.06]\n\
         default = [3000, 1800, 600, 200, 40]\n\
         ps0 = [3500, 2000, 700, 250, 60]\n\
         ps5 = [2500, 1500, 500, 150, 20]\n",
    )
    .unwrap();
    p
}

/// Runs epuck-bridge on `link` (e.g. ["--wifi", addr]), recorded, until `done` holds for what
/// `robot` has answered (checked every 20 ms, at most [`LONG`]), then stops it with SIGINT;
/// returns the recorded frames, the recorder's metadata and the bridge's report fields. Ending
/// on a condition, not after a number of slots, keeps the test independent of the machine's
/// speed: a slow machine takes longer, and its missed slots are counted in the report.
fn bridge_run(
    test: &str,
    link: &[&str],
    robot: &fake::FakeRobot,
    done: impl Fn(&[Sent]) -> bool,
    extra: &[&str],
    calibration: &Path,
) -> (
    Vec<SensorFrame>,
    BTreeMap<String, String>,
    BTreeMap<String, u64>,
) {
    let prefix = Prefix::new(test);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bridge.mcap");
    let mut recorder = start_recorder(&prefix, &out, &["--topic", "echoloc/sensors"]);
    let mut cmd = Command::new(bin("epuck-bridge"));
    cmd.args(link)
        .args(["--frame-period-ms", &PERIOD_MS.to_string()])
        .args(["--min-subscribers", "1", "--iox-prefix", &prefix.0])
        .arg("--calibration")
        .arg(calibration)
        .args(extra);
    let mut bridge = Proc::spawn(cmd);
    wait_until(&format!("{test}: the robot's answers"), LONG, || {
        done(&robot.sent())
    });
    bridge.signal(libc::SIGINT);
    let status = bridge.wait(LONG);
    let (stdout, stderr) = (bridge.stdout(), bridge.stderr());
    assert!(status.success(), "epuck-bridge failed:\n{stderr}");
    recorder.signal(libc::SIGINT);
    assert!(
        recorder.wait(Duration::from_secs(30)).success(),
        "{}",
        recorder.stderr()
    );
    let rec = Recording::open(&out).unwrap();
    let frames = rec.read(&topic::sensors()).unwrap();
    let md: BTreeMap<_, _> = rec.metadata().unwrap().into_iter().collect();
    let report: BTreeMap<String, u64> = stdout
        .lines()
        .find_map(|l| l.strip_prefix("epuck-bridge done: "))
        .unwrap_or_else(|| panic!("no report in:\n{stdout}\n{stderr}"))
        .split_whitespace()
        .filter_map(|kv| kv.split_once('='))
        .map(|(k, v)| (k.to_string(), v.parse().unwrap()))
        .collect();
    // Every slot was published or counted missed, whatever the machine's speed.
    assert_eq!(
        report["published"] + report["missed"],
        report["slots"],
        "{report:?}"
    );
    assert_eq!(report["published"] as usize, frames.len(), "{report:?}");
    (
        frames,
        md.get("recorder").cloned().unwrap_or_default(),
        report,
    )
}

/// Every published frame is one the robot sent, in order, through the calibration: no frame is
/// made up, none reordered. Returns how many sent answers were not published.
fn assert_published_were_sent(frames: &[SensorFrame], sent: &[Sent], cal: &Calibration) -> usize {
    let expected = |s: &Sent| -> [f32; 8] {
        std::array::from_fn(|i| cal.proximity(i, s.reading.proximity[i]))
    };
    let mut next = 0;
    for (j, f) in frames.iter().enumerate() {
        let at = sent[next..]
            .iter()
            .position(|s| expected(s) == f.ranges())
            .unwrap_or_else(|| {
                panic!("frame {j} (seq {}) was never sent: {:?}", f.seq, f.ranges())
            });
        next += at + 1;
        assert!(f.actuators().iter().all(|w| w.is_finite()));
    }
    for w in frames.windows(2) {
        assert!(
            w[1].seq > w[0].seq,
            "seq goes back: {} then {}",
            w[0].seq,
            w[1].seq
        );
        assert!(w[1].stamp_ns > w[0].stamp_ns);
    }
    sent.len() - frames.len()
}

/// What one recorded bridge run against a fake robot gave.
struct Case {
    frames: Vec<SensorFrame>,
    recorder: BTreeMap<String, String>,
    report: BTreeMap<String, u64>,
    sent: Vec<Sent>,
}

/// Runs the bridge against a fake robot made by `start` (given the frame period), with the
/// per-sensor calibration, until `done` holds for the robot's answers; `flag` is `--wifi` or
/// `--serial`. Checks that every published frame was sent, and returns the rest.
fn case(
    test: &str,
    flag: &str,
    start: impl FnOnce(Duration) -> std::io::Result<fake::FakeRobot>,
    done: impl Fn(&[Sent]) -> bool,
    extra: &[&str],
) -> Case {
    let dir = tempfile::tempdir().unwrap();
    let cal_path = calibration_file(dir.path());
    let cal = Calibration::load(&cal_path, 0.15).unwrap();
    let robot = start(Duration::from_millis(PERIOD_MS)).unwrap();
    let address = robot.address.clone();
    let (frames, recorder, report) =
        bridge_run(test, &[flag, &address], &robot, done, extra, &cal_path);
    let sent = robot.stop();
    assert_published_were_sent(&frames, &sent, &cal);
    Case {
        frames,
        recorder,
        report,
        sent,
    }
}

fn wifi_with(
    seed: u64,
    faults: Faults,
) -> impl FnOnce(Duration) -> std::io::Result<fake::FakeRobot> {
    move |period| fake::wifi(0, seed, period, faults)
}

#[test]
fn fake_robot_frames_reach_the_bus_through_the_calibration() {
    let c = case(
        "wifi",
        "--wifi",
        wifi_with(3, Faults::default()),
        |sent| sent.len() >= 60,
        &[],
    );
    let (frames, report) = (&c.frames, &c.report);
    assert_eq!(report["connections"], 1, "{report:?}");
    assert_eq!(report["published"] as usize, frames.len());
    // Unpublished: the priming answer, answers that came too late (stale) or after a timeout,
    // and the answer to the final stop command.
    let unpublished = (c.sent.len() - frames.len()) as u64;
    assert!(unpublished >= report["primed"], "{unpublished} {report:?}");
    assert!(
        unpublished <= report["primed"] + report["short_or_stale"] + report["timeouts"] + 1,
        "{unpublished} {report:?}"
    );
    assert!(!frames.is_empty(), "{report:?}");
    // The explorer drives: the fake's encoders turned, and the bridge measured it.
    assert!(c.sent.iter().any(|s| s.command != (0, 0)));
    assert!(frames.iter().any(|f| f.actuators()[0].abs() > 0.1));
    assert!(c.recorder["echoloc/sensors"].starts_with(&format!("messages={}", frames.len())));
}

#[test]
fn a_dropped_connection_is_reopened_and_the_outage_is_a_gap() {
    let faults = Faults {
        drop_every: 25,
        ..Faults::default()
    };
    // Three connections served, and answers on the third.
    let c = case(
        "drop",
        "--wifi",
        wifi_with(4, faults),
        |sent| sent.iter().filter(|s| s.connection >= 3).count() >= 5,
        &[],
    );
    assert!(c.report["connections"] >= 3, "{:?}", c.report);
    assert!(c.report["drops"] >= 2, "{:?}", c.report);
    // Each reconnection costs at least the slot of the cut packet and the priming answer.
    let seqs: Vec<u64> = c.frames.iter().map(|f| f.seq).collect();
    let gaps = seqs.windows(2).filter(|w| w[1] > w[0] + 1).count();
    assert!(gaps >= 2, "{gaps} gaps in {seqs:?}");
    let line = &c.recorder["echoloc/sensors"];
    assert!(!line.contains("gaps=0 "), "the recorder saw no gap: {line}");
    assert!(c.sent.iter().map(|s| s.connection).max().unwrap() >= 3);
}

#[test]
fn a_silent_robot_is_reconnected() {
    let faults = Faults {
        silent_after: 15,
        silent_for: Duration::from_millis(1500),
        ..Faults::default()
    };
    // Until the robot has answered 20 times on a second connection (after the silence).
    let c = case(
        "silent",
        "--wifi",
        wifi_with(5, faults),
        |sent| sent.iter().filter(|s| s.connection >= 2).count() >= 20,
        &["--silence-s", "0.5"],
    );
    let report = &c.report;
    assert!(report["timeouts"] >= 5, "{report:?}");
    assert!(
        report["drops"] >= 1 && report["connections"] >= 2,
        "{report:?}"
    );
    // Frames flow again after the silence: the last one is past the silent slots.
    let silent_slots = 1500 / PERIOD_MS;
    assert!(
        c.frames.last().unwrap().seq > 15 + silent_slots,
        "{report:?}"
    );
}

#[test]
fn garbled_oversized_and_impossible_packets_are_counted_and_skipped() {
    let faults = Faults {
        garbage_every: 5,
        image_every: 7,
        implausible_every: 11,
        ..Faults::default()
    };
    let c = case(
        "garbled",
        "--wifi",
        wifi_with(6, faults),
        |sent| sent.len() >= 60,
        &[],
    );
    let report = &c.report;
    assert!(report["garbled_bytes"] > 0, "{report:?}");
    assert!(report["implausible"] > 0, "{report:?}");
    assert_eq!(report["connections"], 1, "{report:?}");
    assert!(!c.frames.is_empty(), "{report:?}");
}

#[test]
fn motor_steps_that_jump_beyond_what_a_wheel_turns_are_counted_and_never_published() {
    let faults = Faults {
        step_jump_every: 7,
        ..Faults::default()
    };
    let c = case(
        "step_jump",
        "--wifi",
        wifi_with(8, faults),
        |sent| sent.len() >= 60,
        &[],
    );
    let report = &c.report;
    let bound = echoloc_schemas::robot::EPUCK_MAX_WHEEL_SPEED as f32;
    for f in &c.frames {
        assert!(
            f.actuators().iter().all(|w| w.abs() <= bound),
            "frame {} has wheel speeds {:?}, beyond ±{bound} rad/s",
            f.seq,
            f.actuators()
        );
    }
    // The answers whose steps jumped, and those after them (back on the count): the two
    // differences the encoders cannot have made.
    let impossible: Vec<usize> = (1..c.sent.len())
        .filter(|&i| {
            let d = c.sent[i].reading.steps[0].wrapping_sub(c.sent[i - 1].reading.steps[0]);
            d.unsigned_abs() > 5000
        })
        .collect();
    assert!(impossible.len() >= 10, "{impossible:?}");
    let cal =
        Calibration::load(&calibration_file(tempfile::tempdir().unwrap().path()), 0.15).unwrap();
    for &i in &impossible {
        let p: [f32; 8] = std::array::from_fn(|k| cal.proximity(k, c.sent[i].reading.proximity[k]));
        assert!(
            !c.frames.iter().any(|f| f.ranges() == p),
            "answer {i}, whose steps the wheels cannot have made, was published"
        );
    }
    // Each one the bridge read is counted: not those of the last answers, sent as it stopped,
    // nor the two of a jumped answer the link dropped as stale or timed out (a slow machine).
    let counted = report["implausible_speeds"] as usize;
    let unread = 2 + 2 * (report["short_or_stale"] + report["timeouts"]) as usize;
    assert!(
        counted + unread >= impossible.len() && counted <= impossible.len(),
        "{counted} counted for {} impossible differences: {report:?}",
        impossible.len()
    );
    assert_eq!(
        report["implausible"], report["implausible_speeds"],
        "{report:?}"
    );
    assert_eq!(report["connections"], 1, "{report:?}");
}

#[test]
fn the_serial_link_speaks_sercom_and_skips_short_and_impossible_answers() {
    let faults = Faults {
        short_every: 6,
        implausible_every: 9,
        ..Faults::default()
    };
    let c = case(
        "serial",
        "--serial",
        |p| fake::sercom(7, p, faults),
        |sent| sent.len() >= 60,
        &[],
    );
    assert!(c.report["malformed"] > 0, "{:?}", c.report);
    assert!(!c.frames.is_empty(), "{:?}", c.report);
}

#[test]
fn the_wheels_follow_the_command_topic_and_stop_when_it_goes_quiet() {
    use echoloc_schemas::bus::{self, Delivery};
    use echoloc_schemas::WheelCommand;
    let dir = tempfile::tempdir().unwrap();
    let cal_path = calibration_file(dir.path());
    let robot = fake::wifi(0, 9, Duration::from_millis(PERIOD_MS), Faults::default()).unwrap();
    let prefix = Prefix::new("drive");
    let mut cmd = Command::new(bin("epuck-bridge"));
    cmd.args(["--wifi", &robot.address, "--frames", "80"])
        .args([
            "--frame-period-ms",
            &PERIOD_MS.to_string(),
            "--iox-prefix",
            &prefix.0,
        ])
        .args([
            "--drive",
            "topic",
            "--command-timeout-s",
            "0.3",
            "--calibration",
        ])
        .arg(&cal_path);
    let mut bridge = Proc::spawn(cmd);
    bridge.wait_for("epuck-bridge ready", Duration::from_secs(20));
    // A controller: 2 rad/s left, -1 rad/s right, every 50 ms for 1.5 s, then silence.
    let config = bus::config(Some(&prefix.0)).unwrap();
    let node = bus::node(&config, "controller").unwrap();
    let channel = topic::wheel_command()
        .publish(&node, Delivery::Live, &[], bus::Stream::new(0))
        .unwrap();
    let publisher = channel
        .publisher(bus::PublisherOptions::new(Duration::from_secs(1)))
        .unwrap();
    for seq in 0..30u64 {
        let c = WheelCommand {
            seq,
            stamp_ns: 0,
            wheel_speed: [2.0, -1.0],
        };
        publisher.send(&c).unwrap();
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = bridge.wait(LONG);
    assert!(status.success(), "{}", bridge.stderr());
    let sent = robot.stop();
    let commands: Vec<(i16, i16)> = sent.iter().map(|s| s.command).collect();
    // 2 rad/s = 318 steps/s, -1 rad/s = -159 steps/s.
    let driven = commands.iter().position(|c| *c == (318, -159));
    let driven = driven.unwrap_or_else(|| panic!("never drove as told: {commands:?}"));
    let stopped = commands[driven..].iter().position(|c| *c == (0, 0));
    let stopped =
        stopped.unwrap_or_else(|| panic!("never stopped after the commands: {commands:?}"));
    assert!(stopped > 5, "stopped too early: {commands:?}");
    assert!(
        commands[driven + stopped..].iter().all(|c| *c == (0, 0)),
        "{commands:?}"
    );
    assert!(bridge.stdout().contains("commands="), "{}", bridge.stdout());
}

#[test]
fn bad_bridge_inputs_get_clear_errors_and_an_absent_robot_no_crash() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "distances-m = [0.01, 0.02]\ndefault = [100, 900]\n").unwrap();
    let mut cmd = Command::new(bin("epuck-bridge"));
    cmd.args(["--wifi", "127.0.0.1:9", "--frames", "3", "--calibration"])
        .arg(&bad);
    let (status, _, stderr) = run(cmd, LONG);
    assert!(!status.success());
    assert!(
        stderr.contains("bad.toml") && stderr.contains("default"),
        "{stderr}"
    );
    let mut cmd = Command::new(bin("epuck-bridge"));
    let prefix = Prefix::new("baud");
    cmd.args(["--serial", "/dev/null", "--baud", "1234", "--frames", "3"])
        .args(["--iox-prefix", &prefix.0]);
    let (status, stdout, stderr) = run(cmd, LONG);
    // A bad baud rate is a connection failure that repeats, not a crash; nothing is published.
    assert!(status.success(), "{stderr}");
    assert!(stderr.contains("baud 1234"), "{stderr}");
    assert!(stdout.contains("published=0"), "{stdout}");
    // Nobody listening: the bridge retries with backoff, publishes nothing, exits cleanly.
    let prefix = Prefix::new("absent");
    let mut cmd = Command::new(bin("epuck-bridge"));
    cmd.args([
        "--wifi",
        "127.0.0.1:9",
        "--frames",
        "10",
        "--frame-period-ms",
        "20",
    ])
    .args(["--iox-prefix", &prefix.0]);
    let (status, stdout, stderr) = run(cmd, LONG);
    assert!(status.success(), "{stderr}");
    assert!(
        stdout.contains("published=0") && !stdout.contains("failed_connects=0"),
        "{stdout}"
    );
    let mut cmd = Command::new(bin("epuck-bridge"));
    cmd.args(["--frames", "3"]);
    let (status, _, stderr) = run(cmd, LONG);
    assert!(!status.success() && stderr.contains("--wifi"), "{stderr}");
}

/// A small model of `task` (d_t from the task's defaults) trained on a short simulated p2 run.
fn model(dir: &Path, rec: &Path, task: Task) -> PathBuf {
    let out = dir.join("models");
    let mut cmd = Command::new(bin("trainer"));
    cmd.args(["train", "--task", &task.to_string(), "--reservoirs", "1"])
        .args(["--neurons", "100", "--out-dir"])
        .arg(&out)
        .arg(rec);
    let (status, _, stderr) = run(cmd, LONG);
    assert!(status.success(), "{stderr}");
    out.join(format!("{task}.safetensors"))
}

#[test]
fn the_hardware_config_runs_the_whole_pipeline_against_the_fake_robot() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("train.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args(["--world", "p2", "--frames", "2000", "--seed", "3", "--out"])
        .arg(&rec);
    let (status, _, stderr) = run(cmd, LONG);
    assert!(status.success(), "{stderr}");
    let locations = model(dir.path(), &rec, Task::Locations);
    let rooms = model(dir.path(), &rec, Task::Rooms);

    let mut fake_cmd = Command::new(bin("fake-epuck"));
    fake_cmd.args(["--seed", "8"]);
    let mut robot = Proc::spawn(fake_cmd);
    robot.wait_for("fake-epuck: serving", Duration::from_secs(20));
    let addr = robot
        .stdout()
        .lines()
        .find(|l| l.starts_with("127.0.0.1:"))
        .unwrap()
        .to_string();

    // deploy/hardware.toml as it is, but for this test's prefix, folders, models and robot.
    let prefix = Prefix::new("hardware");
    let out = dir.path().join("hardware.mcap");
    let text = std::fs::read_to_string(root().join("deploy/hardware.toml")).unwrap();
    let mut config = format!("prefix = \"{}\"\n{text}", prefix.name());
    for (from, to) in [
        (
            "\"run/hardware\"",
            format!("\"{}\"", dir.path().join("run").display()),
        ),
        ("recordings/hardware-{time}.mcap", out.display().to_string()),
        (
            "models/locations.safetensors",
            locations.display().to_string(),
        ),
        ("models/rooms.safetensors", rooms.display().to_string()),
        ("192.168.1.42:1000", addr.clone()),
        ("\"--port\", \"8765\"", "\"--port\", \"0\"".to_string()),
    ] {
        assert!(config.contains(from), "deploy/hardware.toml has no {from}");
        config = config.replace(from, &to);
    }
    let config_path = dir.path().join("hardware.toml");
    std::fs::write(&config_path, &config).unwrap();
    let pipeline = |args: &[&str]| {
        let mut cmd = Command::new(bin("pipeline"));
        cmd.arg("--root")
            .arg(root())
            .arg("--bin-dir")
            .arg(bin("pipeline").parent().unwrap())
            .args(args)
            .arg(&config_path);
        cmd
    };
    let (status, stdout, stderr) = run(pipeline(&["up"]), LONG);
    assert!(status.success(), "up failed:\n{stdout}\n{stderr}");
    // 64 ms frames: a rooms prediction every 1.28 s; a few of each, then stop.
    for (service, topic) in [
        ("reservoir-locations", "echoloc/prediction/locations"),
        ("reservoir-rooms", "echoloc/prediction/rooms"),
    ] {
        wait_until(&format!("{service} publishes"), LONG, || {
            sent(&prefix, service, topic) >= 3
        });
    }
    // The live view without truth: the predictions on the map, unjudged, and no robot.
    let (st, so, se) = viz_client(viz_port(&dir.path().join("run"), LONG), 4, &[], LONG);
    assert!(st.success(), "viz_client.py: {se}");
    let got: serde_json::Value = serde_json::from_str(so.trim()).unwrap();
    let count = |t: &str| got["counts"][t].as_u64().unwrap_or(0);
    assert!(count("/echoloc/sensors") >= 20, "{got}");
    assert!(count("/world/prediction") >= 2, "{got}");
    assert!(count("/world/scene") >= 1, "{got}");
    for absent in ["/echoloc/truth", "/world/robot"] {
        assert_eq!(count(absent), 0, "{absent}: {got}");
    }
    let labels: Vec<&str> = got["texts"]["/world/prediction"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|s| s.as_str())
        .filter(|s| s.starts_with("locations: ") || s.starts_with("rooms: "))
        .collect();
    assert!(!labels.is_empty(), "{got}");
    for l in &labels {
        assert!(
            !l.contains("(right)") && !l.contains("(truth: "),
            "judged without truth: {l}"
        );
    }
    let (status, stdout, stderr) = run(pipeline(&["down"]), LONG);
    assert!(status.success(), "down failed:\n{stdout}\n{stderr}");
    robot.signal(libc::SIGTERM);
    robot.wait(Duration::from_secs(10));

    let r = Recording::open(&out).unwrap();
    assert!(r.is_complete());
    let topics = r.topics().unwrap();
    assert!(
        topics.get("/echoloc/sensors").is_some_and(|n| *n > 40),
        "{topics:?}"
    );
    assert!(!topics.contains_key("/echoloc/truth"), "{topics:?}");
    for task in [Task::Locations, Task::Rooms] {
        let p = r.read(&topic::prediction(task)).unwrap();
        assert!(
            p.len() >= 2,
            "{task}: {} predictions; topics {topics:?}",
            p.len()
        );
    }
    let md: BTreeMap<_, _> = r.metadata().unwrap().into_iter().collect();
    assert!(
        md["run"]["source"].starts_with("epuck-bridge:wifi:127.0.0.1:"),
        "{:?}",
        md["run"]
    );
}
