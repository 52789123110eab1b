//! Multi-process tests of the foundation: `deploy/record`, `epuck-sim` and `recorder` as real
//! processes on their own iceoryx2 prefixes.

mod util;

use echoloc_schemas::bus::{self, Delivery};
use echoloc_schemas::recording::Recording;
use echoloc_schemas::{topic, Prediction, SensorFrame, Task, Truth};
use echoloc_sim::{RawConfig, Settings};
use std::process::Command;
use std::time::Duration;
use util::*;

const MINUTE: Duration = Duration::from_secs(60);

fn frames_of(
    world: &str,
    seed: u64,
    frames: u64,
    kidnap: &[&str],
) -> (Vec<SensorFrame>, Vec<Truth>) {
    let (s, t, _) = frames_and_bodies_of(world, seed, frames, kidnap);
    (s, t)
}

/// The frames, truth and moving bodies the simulator makes in this process.
fn frames_and_bodies_of(
    world: &str,
    seed: u64,
    frames: u64,
    kidnap: &[&str],
) -> (Vec<SensorFrame>, Vec<Truth>, Vec<echoloc_schemas::Bodies>) {
    let settings = Settings::from_raw(RawConfig {
        world: Some(world.into()),
        seed: Some(seed),
        frames: Some(frames),
        kidnap: kidnap.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    })
    .unwrap();
    let mut sim = echoloc_sim::simulator(settings.sim).unwrap();
    let (mut s, mut t, mut b) = (vec![], vec![], vec![]);
    while sim.next_seq() < frames {
        let f = sim.step_frame();
        s.push(f.sensors);
        t.push(f.truth.unwrap());
        b.extend(sim.bodies(&f.sensors));
    }
    (s, t, b)
}

/// The e-puck's frames mean what they meant before frames carried any robot (the 8 proximities
/// and 2 wheel speeds were `proximity[8]` and `wheel_speed[2]`): the golden file holds the first
/// frames of p2 with seed 3 as echoloc wrote them then (see tests/golden/README.md), and the
/// simulator makes the same values now, bit for bit, in the same places.
#[test]
fn the_epucks_frames_are_the_ones_made_before_the_robot_description() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("golden/epuck-p2-seed3-before-robots.json");
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let golden = golden["frames"].as_array().unwrap();
    assert!(golden.len() >= 100);
    let (sensors, truth) = frames_of("p2", 3, golden.len() as u64, &[]);
    // Floats are decimal strings that read back exactly (see the README); each f32 was
    // written as the f64 of the same value.
    let f64_of = |v: &serde_json::Value| v.as_str().unwrap().parse::<f64>().unwrap();
    let f32s = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| f64_of(x) as f32)
            .collect()
    };
    for (g, (s, t)) in golden.iter().zip(sensors.iter().zip(&truth)) {
        assert_eq!(s.seq, g["seq"].as_u64().unwrap());
        assert_eq!(s.stamp_ns, g["stamp_ns"].as_u64().unwrap());
        assert_eq!((s.num_ranges, s.num_actuators), (8, 2));
        assert_eq!(s.ranges(), f32s(&g["proximity"]), "seq {}", s.seq);
        assert_eq!(s.actuators(), f32s(&g["wheel_speed"]), "seq {}", s.seq);
        assert_eq!(t.x, f64_of(&g["x"]), "seq {}", s.seq);
        assert_eq!(t.y, f64_of(&g["y"]), "seq {}", s.seq);
        assert_eq!(t.location, g["location"].as_i64().unwrap() as i32);
    }
}

#[test]
fn deploy_record_writes_every_frame_as_published_without_gaps() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p2.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args([
        "--world", "p2", "--frames", "1500", "--seed", "3", "--kidnap", "700:20",
    ])
    .arg("--out")
    .arg(&out);
    let (status, stdout, stderr) = run(cmd, MINUTE);
    assert!(status.success(), "deploy/record failed:\n{stderr}");
    assert!(
        stdout.contains("echoloc/sensors: 1500 messages, 0 gaps"),
        "{stdout}"
    );
    assert!(
        stdout.contains("echoloc/truth: 1500 messages, 0 gaps"),
        "{stdout}"
    );

    let r = Recording::open(&out).unwrap();
    assert!(r.is_complete());
    let sensors = r.read(&topic::sensors()).unwrap();
    let truth = r.read(&topic::truth()).unwrap();
    // What the simulator computes for the same settings, in this process: the recording holds
    // exactly those values, bit for bit.
    let (want_s, want_t) = frames_of("p2", 3, 1500, &["700:20"]);
    assert_eq!(sensors.len(), 1500);
    assert!(
        sensors == want_s,
        "recorded sensor frames differ from the simulated ones"
    );
    assert!(
        truth == want_t,
        "recorded truth differs from the simulated one"
    );
    assert_eq!(truth[700].kidnapped, 1);

    let md: std::collections::BTreeMap<_, _> = r.metadata().unwrap().into_iter().collect();
    let run = &md["run"];
    assert_eq!(run["world"], "p2");
    assert_eq!(run["seed"], "3");
    assert!(run["robot"].starts_with("epuck@"), "{}", run["robot"]);
    // The robot that made the frames, with the range the world sets.
    let robot = r.robot().unwrap();
    assert_eq!(robot, echoloc_schemas::Robot::epuck(0.15).unwrap());
    assert_eq!(run["robot"], robot.attribute());
    assert_eq!(run["noise"], "0.3");
    assert_eq!(run["frame_period_ns"], "64000000");
    assert_eq!(run["kidnap"], "700:20");
    assert_eq!(
        md["recorder"]["echoloc/sensors"],
        "messages=1500 gaps=0 missing=0 duplicates=0"
    );
}

/// The SINAR model through the processes: `deploy/record --world e2-moving` holds the frames
/// and the moving obstacles the simulator makes in this process, bit for bit, draws the
/// obstacles, and names the robot that made them.
#[test]
fn deploy_record_records_the_sinar_robot_in_a_world_with_moving_obstacles() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("e2m.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args([
        "--world",
        "e2-moving",
        "--frames",
        "3000",
        "--seed",
        "4",
        "--kidnap",
        "2000:20",
    ])
    .arg("--out")
    .arg(&out);
    let (status, stdout, stderr) = run(cmd, MINUTE);
    assert!(status.success(), "deploy/record failed:\n{stderr}");
    assert!(
        stdout.contains("echoloc/sensors: 3000 messages, 0 gaps"),
        "{stdout}"
    );
    assert!(!stderr.contains("ERROR"), "{stderr}");
    let r = Recording::open(&out).unwrap();
    let robot = r.robot().unwrap();
    assert_eq!(robot, echoloc_schemas::Robot::sinar());
    let (_, sensors) = r.read_robot_frames(&topic::sensors()).unwrap();
    let truth = r.read(&topic::truth()).unwrap();
    let (want_s, want_t, want_b) = frames_and_bodies_of("e2-moving", 4, 3000, &["2000:20"]);
    let bodies = r.read(&topic::bodies()).unwrap();
    assert_eq!(bodies.len(), 3000);
    assert!(
        bodies == want_b,
        "recorded moving obstacles differ from the simulated ones"
    );
    // Drawn at the start and again as they drive (30 s at 5 mm/s: 15 cm, a drawing per 2 mm).
    let drawings = r.topics().unwrap()[echoloc_scene::bodies::BODIES_TOPIC];
    assert!((20..=200).contains(&drawings), "{drawings} drawings");
    assert!(
        sensors == want_s,
        "recorded SINAR frames differ from the simulated ones"
    );
    assert!(
        truth == want_t,
        "recorded SINAR truth differs from the simulated one"
    );
    assert_eq!(truth[2000].kidnapped, 1);
    assert_eq!(sensors[0].inputs().len(), 18);
    let md: std::collections::BTreeMap<_, _> = r.metadata().unwrap().into_iter().collect();
    assert_eq!(md["run"]["frame_period_ns"], "10000000");
    assert_eq!(md["run"]["world"], "e2-moving");
}

#[test]
fn recorder_takes_topics_that_appear_later_and_counts_their_gaps() {
    let prefix = Prefix::new("later");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("later.mcap");
    let report = dir.path().join("report.json");
    let mut rec = start_recorder(&prefix, &out, &["--report", report.to_str().unwrap()]);

    // A prediction topic that appears after the recorder started, with a gap of 2 (seq 3, 4).
    let config = bus::config(Some(&prefix.0)).unwrap();
    let node = bus::node(&config, "test-publisher").unwrap();
    let channel = topic::prediction(Task::Rooms)
        .create(&node, Delivery::Lossless, &[], bus::Stream::new(0))
        .unwrap();
    let publisher = channel
        .publisher(bus::PublisherOptions::new(Duration::from_secs(10)))
        .unwrap();
    publisher
        .wait_for_subscribers(&node, 1, Duration::from_secs(20))
        .unwrap();
    let seqs = [0u64, 1, 2, 5, 6];
    for &seq in &seqs {
        let mut p = Prediction {
            seq,
            frame_seq: seq * 20 + 19,
            stamp_ns: (seq + 1) * 640_000_000,
            task: Task::Rooms as u32,
            num_classes: 4,
            winner: (seq % 4) as i32,
            frames_covered: 20,
            ..Default::default()
        };
        p.scores[..4].copy_from_slice(&[-1.0, 0.5, -0.25, 0.125]);
        publisher.send(&p).unwrap();
    }
    rec.wait_for("gap: messages lost", Duration::from_secs(20));
    rec.signal(libc::SIGINT);
    assert!(rec.wait(MINUTE).success(), "{}", rec.stderr());
    assert!(
        rec.stdout()
            .contains("echoloc/prediction/rooms: 5 messages, 1 gaps (2 missing)"),
        "{}",
        rec.stdout()
    );
    let json = std::fs::read_to_string(&report).unwrap();
    assert!(json.contains("\"missing\": 2"), "{json}");

    let got = Recording::open(&out)
        .unwrap()
        .read(&topic::prediction(Task::Rooms))
        .unwrap();
    assert_eq!(got.iter().map(|p| p.seq).collect::<Vec<_>>(), seqs);
    assert_eq!(got[3].scores[1], 0.5);
    assert_eq!(got[3].frame_seq, 119);
}

#[test]
fn a_recorder_killed_mid_run_leaves_a_file_readable_up_to_its_last_chunk() {
    let prefix = Prefix::new("killed");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("killed.mcap");
    let mut rec = start_recorder(&prefix, &out, &["--flush-interval-s", "0.2"]);
    let mut sim = Proc::spawn(sim(
        &prefix,
        &[
            "--world",
            "p1",
            "--delivery",
            "lossless",
            "--stall-timeout-s",
            "2",
        ],
    ));
    sim.wait_for("epuck-sim ready", MINUTE);
    // Wait until a few chunks are on disk, then crash the recorder.
    let deadline = std::time::Instant::now() + MINUTE;
    while std::fs::metadata(&out).map(|m| m.len()).unwrap_or(0) < 50_000 {
        assert!(
            std::time::Instant::now() < deadline,
            "recording did not grow"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    rec.signal(libc::SIGKILL);
    rec.wait(MINUTE);

    // The simulator notices that its subscriber stopped consuming and gives up, non-zero.
    let status = sim.wait(MINUTE);
    assert!(!status.success());
    assert!(
        sim.stderr().contains("lossless delivery gave up"),
        "{}",
        sim.stderr()
    );

    let r = Recording::open(&out).unwrap();
    assert!(!r.is_complete());
    let frames = r.read(&topic::sensors()).unwrap();
    assert!(frames.len() > 100, "{}", frames.len());
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.seq, i as u64);
    }
}

#[test]
fn the_simulator_stops_cleanly_on_sigterm() {
    let prefix = Prefix::new("sigterm");
    let mut sim = Proc::spawn(sim(&prefix, &["--world", "p2"])); // live, endless
    sim.wait_for("epuck-sim ready", MINUTE);
    std::thread::sleep(Duration::from_millis(200));
    sim.signal(libc::SIGTERM);
    let status = sim.wait(Duration::from_secs(20));
    assert!(status.success(), "{}", sim.stderr());
    assert!(
        sim.stderr().contains("interrupted=true"),
        "{}",
        sim.stderr()
    );
}

#[test]
fn two_runs_cannot_share_a_prefix() {
    let prefix = Prefix::new("taken");
    let mut first = Proc::spawn(sim(&prefix, &["--world", "p2"]));
    first.wait_for("epuck-sim ready", MINUTE);
    let (status, _, stderr) = run(sim(&prefix, &["--world", "p2", "--frames", "10"]), MINUTE);
    assert!(!status.success());
    assert!(
        stderr.contains("another 'epuck-sim' is running on this iceoryx2 prefix")
            && stderr.contains(&format!("pid {}", first.pid())),
        "{stderr}"
    );
    // Under another service name it is the topic that is taken.
    let mut cmd = sim(&prefix, &["--world", "p2", "--frames", "10"]);
    cmd.env("ECHOLOC_SERVICE", "sim2");
    let (status, _, stderr) = run(cmd, MINUTE);
    assert!(
        !status.success()
            && stderr.contains("cannot publish on service 'echoloc/sensors'")
            && stderr.contains("other publisher(s) alive"),
        "{stderr}"
    );
    first.signal(libc::SIGINT);
    assert!(first.wait(Duration::from_secs(20)).success());
}

// ---- bad input: a clear error naming the file or value, a non-zero exit ----

fn sim_fails_with(args: &[&str], needles: &[&str]) {
    let prefix = Prefix::new("bad");
    let (status, _, stderr) = run(sim(&prefix, args), MINUTE);
    assert_eq!(status.code(), Some(1), "{stderr}");
    for n in needles {
        assert!(stderr.contains(n), "expected {n:?} in:\n{stderr}");
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[test]
fn an_unknown_world_name_is_refused() {
    sim_fails_with(
        &["--world", "p7", "--frames", "5"],
        &["unknown world 'p7'", "p1, p2"],
    );
}

#[test]
fn a_missing_world_file_is_refused() {
    sim_fails_with(
        &["--world", "/nonexistent/w.toml", "--frames", "5"],
        &["/nonexistent/w.toml", "No such file"],
    );
}

#[test]
fn a_malformed_world_file_is_refused_naming_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.toml");
    let text = std::fs::read_to_string(root().join("services/sim/worlds/p2.toml"))
        .unwrap()
        .replace("[\"8\", \"9\"]", "[\"8\", \"99\"]");
    std::fs::write(&bad, text).unwrap();
    sim_fails_with(
        &["--world", bad.to_str().unwrap(), "--frames", "5"],
        &["broken.toml", "edges[7]", "no point named \"99\""],
    );
    std::fs::write(&bad, "name = \"x\"\nmjcf = [").unwrap();
    sim_fails_with(
        &["--world", bad.to_str().unwrap(), "--frames", "5"],
        &["broken.toml", "line 2"],
    );
}

#[test]
fn an_mjcf_that_mujoco_rejects_is_refused_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(root().join("services/sim/worlds/p1.toml")).unwrap();
    std::fs::write(
        dir.path().join("w.toml"),
        text.replace("mjcf = \"p1.xml\"", "mjcf = \"w.xml\""),
    )
    .unwrap();
    std::fs::write(
        dir.path().join("w.xml"),
        "<mujoco><worldbody><geom type=\"sphere\" size=\"-1\"/></worldbody></mujoco>",
    )
    .unwrap();
    let w = dir.path().join("w.toml");
    sim_fails_with(
        &["--world", w.to_str().unwrap(), "--frames", "5", "--no-bus"],
        &["w.xml", "MuJoCo rejected the model"],
    );
}

#[test]
fn impossible_settings_are_refused() {
    sim_fails_with(&["--world", "p1", "--noise=-3"], &["noise", "'-3'"]);
    sim_fails_with(
        &["--world", "p1", "--frame-period-ms", "33"],
        &["frame-period", "multiple"],
    );
    sim_fails_with(
        &["--world", "p2", "--kidnap", "10:nowhere"],
        &["kidnap", "nowhere"],
    );
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("sim.toml");
    std::fs::write(&cfg, "world = \"p1\"\nturbo = true\n").unwrap();
    sim_fails_with(
        &["--config", cfg.to_str().unwrap()],
        &["sim.toml", "unknown field `turbo`"],
    );
}

fn recorder_fails_with(out: &str, code: i32, needles: &[&str]) {
    let prefix = Prefix::new("recbad");
    let mut cmd = Command::new(bin("recorder"));
    cmd.args(["--out", out, "--iox-prefix", &prefix.0]);
    let mut rec = Proc::spawn(cmd);
    // A recorder that can create its file waits for data; stop it so it must finish the file.
    std::thread::sleep(Duration::from_millis(300));
    rec.signal(libc::SIGINT);
    let status = rec.wait(MINUTE);
    assert_eq!(status.code(), Some(code), "{}", rec.stderr());
    for n in needles {
        assert!(
            rec.stderr().contains(n),
            "expected {n:?} in:\n{}",
            rec.stderr()
        );
    }
}

#[test]
fn a_recording_path_that_cannot_be_written_is_refused() {
    recorder_fails_with(
        "/nonexistent/dir/run.mcap",
        1,
        &["/nonexistent/dir/run.mcap", "No such file"],
    );
}

#[test]
fn a_full_disk_is_an_error_naming_the_file() {
    // A full disk has an exit code of its own, so that a supervisor retries it as such.
    recorder_fails_with(
        "/dev/full",
        echoloc_cli::DISK_FULL_EXIT.into(),
        &["/dev/full", "No space left on device"],
    );
}

#[test]
fn an_unknown_topic_is_refused() {
    let prefix = Prefix::new("topic");
    let mut cmd = Command::new(bin("recorder"));
    cmd.args([
        "--out",
        "/tmp/never.mcap",
        "--topic",
        "echoloc/colour",
        "--iox-prefix",
        &prefix.0,
    ]);
    let (status, _, stderr) = run(cmd, MINUTE);
    assert_eq!(status.code(), Some(1));
    assert!(
        stderr.contains("unknown topic 'echoloc/colour'"),
        "{stderr}"
    );
}

#[test]
fn deploy_record_without_a_frame_count_is_refused() {
    let (status, _, stderr) = run(Command::new(root().join("deploy/record")), MINUTE);
    assert_eq!(status.code(), Some(2));
    assert!(stderr.contains("--frames N is required"), "{stderr}");
}

#[test]
fn deploy_record_reports_a_failing_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args([
        "--world",
        "p2",
        "--frames",
        "10",
        "--seed",
        "1",
        "--kidnap",
        "5:nowhere",
    ])
    .arg("--out")
    .arg(&out);
    let (status, _, stderr) = run(cmd, MINUTE);
    assert!(!status.success());
    assert!(stderr.contains("epuck-sim failed"), "{stderr}");
    // A failed run never takes the name of a recording; what the recorder wrote is kept under
    // the partial name, a finished, empty, valid file, not a good-looking dataset.
    assert!(!out.exists(), "{stderr}");
    let partial = dir.path().join("x.partial.mcap");
    assert!(stderr.contains(partial.to_str().unwrap()), "{stderr}");
    let r = Recording::open(&partial).unwrap();
    assert!(r.read(&topic::sensors()).unwrap().is_empty());
}

/// A world given by path travels with the recording: with its files gone, the recording still
/// trains (from the world it carries) and replays; a `--world` that is another world is refused
/// naming both.
#[test]
fn a_recording_made_in_a_world_given_by_path_trains_where_that_world_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let worlds = root().join("services/sim/worlds");
    let mine = dir.path().join("mine");
    std::fs::create_dir(&mine).unwrap();
    let toml = std::fs::read_to_string(worlds.join("p2.toml"))
        .unwrap()
        .replace("name = \"p2\"", "name = \"mine\"");
    std::fs::write(mine.join("mine.toml"), toml).unwrap();
    for f in ["p2.xml", "epuck.xml"] {
        std::fs::copy(worlds.join(f), mine.join(f)).unwrap();
    }
    let out = dir.path().join("mine.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args(["--frames", "2500", "--seed", "3", "--world"])
        .arg(mine.join("mine.toml"))
        .arg("--out")
        .arg(&out);
    let (status, _, stderr) = run(cmd, MINUTE);
    assert!(status.success(), "{stderr}");
    let r = Recording::open(&out).unwrap();
    let names: Vec<String> = r
        .attachments()
        .unwrap()
        .into_iter()
        .map(|a| a.name)
        .collect();
    assert_eq!(
        names,
        ["world/mine.toml", "world/p2.xml", "world/epuck.xml"]
    );
    assert_eq!(r.topics().unwrap()["/world/scene"], 1);
    assert_eq!(r.topics().unwrap()["/world/robot"], 2500);
    std::fs::remove_dir_all(&mine).unwrap();

    let models = dir.path().join("models");
    let mut train = Command::new(bin("trainer"));
    train
        .args(["train", "--task", "rooms", "--reservoirs", "1", "--out-dir"])
        .arg(&models)
        .arg(&out);
    let (status, stdout, stderr) = run(train, MINUTE * 3);
    assert!(status.success(), "{stdout}{stderr}");
    assert!(models.join("rooms.safetensors").is_file());

    let mut wrong = Command::new(bin("trainer"));
    wrong
        .args(["train", "--task", "rooms", "--world", "p1", "--out-dir"])
        .arg(&models)
        .arg(&out);
    let (status, _, stderr) = run(wrong, MINUTE);
    assert!(!status.success());
    assert!(
        stderr.contains("carries world 'mine'") && stderr.contains("is world 'p1'"),
        "{stderr}"
    );

    // A replay of it names the world by where it was unpacked, which exists.
    let prefix = Prefix::new("replayworld");
    let rec2 = dir.path().join("replayed.mcap");
    let mut recorder = start_recorder(&prefix, &rec2, &[]);
    let mut replay = Command::new(bin("replay"));
    replay
        .arg("--iox-prefix")
        .arg(&prefix.0)
        .args(["--unpaced", "--min-subscribers", "1"])
        .arg(&out);
    let (status, _, stderr) = run(replay, MINUTE);
    assert!(status.success(), "{stderr}");
    recorder.signal(libc::SIGINT);
    assert!(recorder.wait(MINUTE).success(), "{}", recorder.stderr());
    let r2 = Recording::open(&rec2).unwrap();
    let world = r2.run_info().unwrap()["world"].clone();
    assert!(
        world.ends_with("/mine.toml") && std::path::Path::new(&world).is_file(),
        "{world}"
    );
    let meta = r2.metadata().unwrap();
    let w = &meta.iter().find(|(n, _)| n == "world").unwrap().1;
    assert_eq!(w["embedded"], "true", "{w:?}");
    assert_eq!(w["name"], "mine");
}
