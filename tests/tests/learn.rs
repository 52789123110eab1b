//! Online learning in the live pipeline: a reservoir service that learns its readout
//! from the simulator's truth or from published labels, its snapshots, its bad inputs, and the
//! trainer's replay of what it did.

mod util;

use echoloc_reservoir::learner::Start;
use echoloc_reservoir::model::Model;
use echoloc_schemas::bus::{self, Delivery};
use echoloc_schemas::recording::Recording;
use echoloc_schemas::{topic, Label, Prediction, Task};
use echoloc_trainer::online::{self, LearnSettings, Teaching};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use util::*;

const LONG: Duration = Duration::from_secs(180);

fn stop(p: &mut Proc) -> std::process::ExitStatus {
    p.signal(libc::SIGINT);
    p.wait(Duration::from_secs(30))
}

fn replay_settings(start: Start, follow: bool) -> LearnSettings {
    LearnSettings {
        start,
        rls: Default::default(),
        delta: None,
        teaching: Teaching::Truth,
        pretrain: Vec::new(),
        pretrain_skip_room: None,
        follow,
        window: 1000,
        snapshot: None,
        held_out: None,
    }
}

#[test]
fn a_service_learning_from_the_truth_from_scratch_rises_and_the_replay_gives_its_every_prediction()
{
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("learn_truth");
    let out = dir.path().join("live.mcap");
    let snapshot = dir.path().join("learned.safetensors");
    let mut recorder = start_recorder(&prefix, &out, &[]);
    let m = model.to_str().unwrap();
    let s = snapshot.to_str().unwrap();
    let mut reservoir = stage(
        &prefix,
        "reservoir",
        &[
            "--model",
            m,
            "--learn-from",
            "truth",
            "--learn-start",
            "scratch",
            "--snapshot",
            s,
        ],
    );
    let mut downsampler = stage(
        &prefix,
        "downsampler",
        &["--d-t", "10", "--min-subscribers", "2"],
    );
    // The truth has two consumers too (recorder, the learning reservoir): nothing is taught
    // that the recording does not hold, and nothing recorded goes untaught.
    let sim_cmd = sim(
        &prefix,
        &[
            "--world",
            "p2",
            "--frames",
            "6000",
            "--seed",
            "11",
            "--delivery",
            "lossless",
            "--min-subscribers",
            "2",
            "--min-truth-subscribers",
            "2",
        ],
    );
    let (status, _, stderr) = run(sim_cmd, LONG);
    assert!(status.success(), "{stderr}");
    for p in [&mut downsampler, &mut reservoir, &mut recorder] {
        let status = stop(p);
        assert!(status.success(), "{} failed:\n{}", p.name, p.stderr());
    }
    let said = reservoir.stdout();
    assert!(said.contains("600 predictions"), "{said}");
    assert!(
        said.contains("learned 600 blocks") && said.contains(", 0 late, 0 partly labelled"),
        "every block was learned, after its prediction:\n{said}"
    );
    assert!(
        said.contains("6000 teaching messages (0 gaps, 0 missing)")
            && said.contains("1 snapshots, 0 failed"),
        "{said}"
    );

    // The predictions say how much had been learned; the first knew nothing.
    let live: Vec<Prediction> = Recording::open(&out)
        .unwrap()
        .read(&topic::prediction(Task::Locations))
        .unwrap();
    assert_eq!(live.len(), 600);
    assert_eq!(
        (live[0].updates, live[0].num_classes, live[0].winner),
        (0, 0, -1)
    );
    assert!(live.windows(2).all(|w| w[1].updates >= w[0].updates));
    assert!(live[599].updates >= 590, "{}", live[599].updates);

    // The trainer's replay of the same teaching gives every live prediction, bit for bit.
    let paths = vec![vec![out.clone()]];
    let replay = online::learn(&model, &paths, &replay_settings(Start::Scratch, true)).unwrap();
    let f = replay.followed.clone().unwrap();
    assert_eq!((f.compared, f.equal, f.unpredicted), (600, 600, 0), "{f:?}");

    // Accuracy rises as it learns. Each block is predicted before it is learned, but the next
    // block is much like the last, so that share is high from the start (the first 1000 frames:
    // 78 %). What rises is the accuracy of the readout as learned after each 1000 frames on the
    // whole run (from x = 0, as `trainer eval` scores a model): it knows more of its places.
    let mut settings = replay_settings(Start::Scratch, true);
    settings.held_out = Some(out.clone());
    let replay = online::learn(&model, &paths, &settings).unwrap();
    let held: Vec<f64> = replay
        .curve
        .iter()
        .map(|p| p.held_out_accuracy.unwrap())
        .collect();
    assert_eq!(held.len(), 6);
    let chance = 1.0 / 30.0;
    assert!(
        held[5] > held[0] + 0.1 && held[5] > 5.0 * chance,
        "accuracy on the whole run after each 1000 frames: {held:?}"
    );

    // The snapshot is a model file of what it learned, for every point of the world.
    let learned = Model::load(&snapshot).unwrap();
    assert_eq!(learned.class_names.len(), 30);
    assert_eq!(learned.provenance["online_start"], "scratch");
    // Every block: the replay stops at the last prediction, before the last block's label.
    assert_eq!(learned.provenance["online_updates"], "600");
    assert_eq!(replay.counts.taught, 599);
    let eval = echoloc_trainer::eval(&snapshot, &out).unwrap();
    assert!(
        (eval.performance - held[5]).abs() < 0.02,
        "the snapshot scores as the learned readout did: {} against {}",
        eval.performance,
        held[5]
    );
}

/// A source for the label tests: live (paced by the clock), so that labels published right
/// after it starts are ahead of the blocks they label.
fn live_sim(prefix: &Prefix, frames: &str) -> Proc {
    Proc::spawn(sim(
        prefix,
        &[
            "--world",
            "p2",
            "--frames",
            frames,
            "--seed",
            "5",
            "--delivery",
            "live",
        ],
    ))
}

/// A publisher on `echoloc/teach/locations` of labels of the sensor stream `stream`.
fn labeller(prefix: &Prefix, stream: &str) -> (bus::BusNode, bus::Publisher<Label>) {
    let config = bus::config(Some(&prefix.0)).unwrap();
    let node = bus::node(&config, "labeller").unwrap();
    let publisher = topic::teach(Task::Locations)
        .create(
            &node,
            Delivery::Live,
            &[(topic::SENSORS_STREAM, stream.to_string())],
            bus::Stream::new(0),
        )
        .unwrap()
        .publisher(bus::PublisherOptions::new(Duration::from_secs(5)))
        .unwrap();
    (node, publisher)
}

fn sensor_stream(prefix: &Prefix) -> String {
    let config = bus::config(Some(&prefix.0)).unwrap();
    let node = bus::node(&config, "looker").unwrap();
    let c = topic::sensors()
        .open_when_created(&node, Duration::from_secs(30))
        .unwrap();
    topic::sensors_stream_value(c.stream().unwrap().id)
}

fn label(seq: u64, frames: std::ops::RangeInclusive<u64>, task: Task, class: i32) -> Label {
    Label {
        seq,
        stamp_ns: seq,
        first_frame: *frames.start(),
        last_frame: *frames.end(),
        task: task as u32,
        label: class,
    }
}

fn learning_reservoir(prefix: &Prefix, model: &Path, snapshot: &Path) -> Proc {
    stage(
        prefix,
        "reservoir",
        &[
            "--model",
            model.to_str().unwrap(),
            "--learn-from",
            "labels",
            "--snapshot",
            snapshot.to_str().unwrap(),
        ],
    )
}

#[test]
fn published_labels_teach_and_bad_ones_are_refused_while_it_keeps_predicting() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("learn_labels");
    // A snapshot that cannot be written: counted, logged, and the exit says so.
    let snapshot: PathBuf = dir.path().join("no-such-dir/learned.safetensors");
    let mut reservoir = learning_reservoir(&prefix, &model, &snapshot);
    let mut downsampler = stage(&prefix, "downsampler", &["--d-t", "10"]);
    let mut sim = live_sim(&prefix, "200");
    let stream = sensor_stream(&prefix);
    let labels = [
        label(0, 0..=49, Task::Locations, 3),
        // Another task's label on this task's topic.
        label(1, 50..=59, Task::Rooms, 1),
        // A class the world does not have (30 points).
        label(2, 50..=59, Task::Locations, 30),
        label(3, 50..=119, Task::Locations, 4),
        // Frames already labelled.
        label(4, 100..=109, Task::Locations, 4),
        label(5, 120..=199, Task::Locations, 5),
    ];
    let (_node, publisher) = labeller(&prefix, &stream);
    reservoir.wait_for(
        "learning from echoloc/teach/locations",
        Duration::from_secs(30),
    );
    for l in &labels {
        publisher.send(l).unwrap();
    }
    // A snapshot on request, mid-run.
    reservoir.signal(libc::SIGUSR1);
    reservoir.wait_for("snapshot (SIGUSR1) not written", Duration::from_secs(30));
    assert!(sim.wait(LONG).success(), "{}", sim.stderr());
    assert!(stop(&mut downsampler).success(), "{}", downsampler.stderr());
    let status = stop(&mut reservoir);
    let (said, log) = (reservoir.stdout(), reservoir.stderr());
    assert!(
        !status.success(),
        "a lost snapshot fails the exit:\n{said}\n{log}"
    );
    assert!(
        said.contains("20 predictions"),
        "it kept predicting:\n{said}"
    );
    assert!(
        said.contains("learned 20 blocks") && said.contains("1 + 2 refused"),
        "frames 0-199 learned; the other task's label and the two bad ones refused:\n{said}"
    );
    assert!(said.contains("0 snapshots, 2 failed"), "{said}");
    for needle in [
        "is for task 2 (wire value), this service learns locations",
        "label 30: expected -1 (none) or a class from 0 to 29",
        "frames up to 119 are already labelled",
        "no-such-dir/learned.safetensors",
    ] {
        assert!(log.contains(needle), "{needle}:\n{log}");
    }
}

#[test]
fn reload_and_snapshot_requests_during_start_up_are_kept_not_fatal() {
    // As the supervisor starts a reservoir service: SIGHUP and SIGUSR1 blocked from the fork
    // on, so that a request sent before the service has its handlers waits for them.
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("learn_early_signals");
    let mut cmd = Command::new(bin("reservoir"));
    cmd.arg("--iox-prefix").arg(&prefix.0).args([
        "--model",
        model.to_str().unwrap(),
        "--learn-from",
        "truth",
        "--snapshot",
        dir.path().join("learned.safetensors").to_str().unwrap(),
    ]);
    // SAFETY: sigprocmask is async-signal-safe and allocates nothing.
    unsafe {
        cmd.pre_exec(|| {
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            libc::sigaddset(&mut set, libc::SIGHUP);
            libc::sigaddset(&mut set, libc::SIGUSR1);
            libc::sigprocmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
            Ok(())
        });
    }
    let mut reservoir = Proc::spawn(cmd);
    // From the first instant on: before exec, while the model loads, while it waits.
    for k in 0..300 {
        reservoir.signal(if k % 2 == 0 {
            libc::SIGUSR1
        } else {
            libc::SIGHUP
        });
        std::thread::sleep(Duration::from_millis(1));
    }
    // Its input appears: the kept requests are answered (a reload, which a learner refuses; a
    // snapshot, written or, if nothing is learned yet, said not to be), and it runs on.
    let mut downsampler = stage(&prefix, "downsampler", &["--d-t", "10"]);
    let mut sim = live_sim(&prefix, "200");
    for needle in ["learning: SIGHUP does not load another model", "(SIGUSR1)"] {
        reservoir.wait_for(needle, Duration::from_secs(30));
    }
    assert!(sim.wait(LONG).success(), "{}", sim.stderr());
    assert!(stop(&mut downsampler).success(), "{}", downsampler.stderr());
    let status = stop(&mut reservoir);
    assert!(status.success(), "{status:?}\n{}", reservoir.stderr());
}

#[test]
fn labels_of_another_run_are_refused_and_it_keeps_predicting_with_its_readout() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("learn_other");
    let snapshot = dir.path().join("learned.safetensors");
    let mut reservoir = learning_reservoir(&prefix, &model, &snapshot);
    let mut downsampler = stage(&prefix, "downsampler", &["--d-t", "10"]);
    let mut sim = live_sim(&prefix, "100");
    let ours = sensor_stream(&prefix);
    let theirs = if ours == "0000000000000001" {
        "0000000000000002"
    } else {
        "0000000000000001"
    };
    let (_node, publisher) = labeller(&prefix, theirs);
    publisher
        .send(&label(0, 0..=99, Task::Locations, 2))
        .unwrap();
    reservoir.wait_for("labels of another run", Duration::from_secs(30));
    assert!(sim.wait(LONG).success(), "{}", sim.stderr());
    assert!(stop(&mut downsampler).success());
    assert!(stop(&mut reservoir).success(), "{}", reservoir.stderr());
    let (said, log) = (reservoir.stdout(), reservoir.stderr());
    assert!(
        said.contains("10 predictions") && said.contains("learned 0 blocks"),
        "{said}"
    );
    assert!(
        log.contains(&format!("labels frames of sensor stream {theirs}"))
            && log.contains(&format!("are of sensor stream {ours}")),
        "{log}"
    );
    // Started from the model's readout and learned nothing: the snapshot is that readout.
    let before = Model::load(&model).unwrap();
    let after = Model::load(&snapshot).unwrap();
    assert_eq!(after.readout, before.readout);
    assert_eq!(after.provenance["online_updates"], "0");
}

#[test]
fn a_learning_service_killed_mid_run_continues_from_its_last_snapshot() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("learn_kill");
    let out = dir.path().join("live.mcap");
    let snapshot = dir.path().join("learned.safetensors");
    let (m, s) = (model.to_str().unwrap(), snapshot.to_str().unwrap());
    let args = [
        "--model",
        m,
        "--learn-from",
        "truth",
        "--snapshot",
        s,
        "--snapshot-every-s",
        "0.2",
    ];
    let mut recorder = start_recorder(&prefix, &out, &[]);
    let mut first = stage(&prefix, "reservoir", &args);
    let mut downsampler = stage(
        &prefix,
        "downsampler",
        &["--d-t", "10", "--min-subscribers", "2"],
    );
    let mut sim = Proc::spawn(sim(
        &prefix,
        &[
            "--world",
            "p2",
            "--frames",
            "20000",
            "--seed",
            "11",
            "--delivery",
            "lossless",
            "--min-subscribers",
            "2",
            "--min-truth-subscribers",
            "2",
        ],
    ));
    first.wait_for("snapshot of the learned readout written (periodic)", LONG);
    first.signal(libc::SIGKILL);
    first.wait(Duration::from_secs(10));
    let mut second = stage(&prefix, "reservoir", &args);
    second.wait_for("continuing the learning this snapshot holds", LONG);
    assert!(sim.wait(LONG).success(), "{}", sim.stderr());
    for p in [&mut downsampler, &mut second, &mut recorder] {
        let status = stop(p);
        assert!(status.success(), "{} failed:\n{}", p.name, p.stderr());
    }
    // Every block predicted once, none lost across the kill.
    let live: Vec<Prediction> = Recording::open(&out)
        .unwrap()
        .read(&topic::prediction(Task::Locations))
        .unwrap();
    assert_eq!(live.len(), 2000, "{}", second.stdout());
    assert!(live.iter().enumerate().all(|(k, p)| p.seq == k as u64));
    // The learning went on from the snapshot: the count steps back at most to it, once.
    let back: Vec<(u64, u64)> = live
        .windows(2)
        .filter(|w| w[1].updates < w[0].updates)
        .map(|w| (w[0].updates, w[1].updates))
        .collect();
    assert!(back.len() <= 1, "{back:?}");
    let resumed_at: u64 = second
        .stderr()
        .lines()
        .find(|l| l.contains("continuing the learning"))
        .and_then(|l| l.split("updates=").nth(1))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("the resumed update count is logged");
    assert!(resumed_at > 0);
    if let Some((_, after)) = back.first() {
        assert!(*after >= resumed_at, "{back:?} from {resumed_at}");
    }
    assert!(live[1999].updates > resumed_at);
    // The replay follows the run up to the restart, and says where it stops.
    let replay = online::learn(
        &model,
        &[vec![out.clone()]],
        &replay_settings(Start::Model, true),
    )
    .unwrap();
    // A restart shows where the count of updates went back; before it every prediction is
    // the replay's. (A kill right after a snapshot leaves no step back: the replay then
    // compares on, and either the restart lost nothing or the first block learned otherwise
    // is reported.)
    let f = replay.followed.unwrap();
    match f.restart_at {
        Some(k) => assert_eq!(
            (f.equal, f.compared, f.compared + f.not_followed),
            (k, k, 2000),
            "{f:?}"
        ),
        None => assert_eq!(f.compared, 2000, "{f:?}"),
    }
    let learned = Model::load(&snapshot).unwrap();
    assert_eq!(
        learned.provenance["online_updates"],
        live[1999].updates.saturating_add(1).to_string()
    );
}

/// `deploy/sim-learn.toml` as shipped (its prefix and port aside, and a snapshot every second):
/// `up` bootstraps the reservoir, the robot drives live and the service learns as it goes.
#[test]
fn the_shipped_learning_config_learns_live_and_writes_its_snapshots() {
    let dir = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(root().join("deploy"), dir.path().join("deploy")).unwrap();
    let prefix = Prefix::new("learnup");
    let shipped = std::fs::read_to_string(root().join("deploy/sim-learn.toml")).unwrap();
    let (port, every) = (
        r#"args = ["--port", "8765"]"#,
        r#""--learn-start", "scratch","#,
    );
    assert!(
        shipped.contains(port) && shipped.contains(every),
        "{shipped}"
    );
    let config = format!("prefix = \"{}\"\n{shipped}", prefix.name())
        .replace(port, r#"args = ["--port", "0"]"#)
        .replace(
            every,
            r#""--learn-start", "scratch", "--snapshot-every-s", "1","#,
        );
    let c = dir.path().join("sim-learn.toml");
    std::fs::write(&c, config).unwrap();
    let c = c.to_str().unwrap();
    let (st, so, se) = run(pipeline(dir.path(), &["up", c]), LONG);
    assert!(st.success(), "{so}{se}");
    let snapshot = dir.path().join("models/locations-learned.safetensors");
    let learned = || {
        Model::load(&snapshot)
            .ok()
            .and_then(|m| m.provenance.get("online_updates")?.parse::<u64>().ok())
            .unwrap_or(0)
    };
    wait_until("a snapshot with 10 blocks learned", LONG, || {
        learned() >= 10
    });
    let (down, _, de) = run(pipeline(dir.path(), &["down", c]), LONG);
    assert!(down.success(), "{de}");
    let at_exit = learned();
    let live: Vec<_> = std::fs::read_dir(dir.path().join("recordings"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("live-learn-")
        })
        .collect();
    assert_eq!(live.len(), 1, "{live:?}");
    let predictions: Vec<Prediction> = Recording::open(&live[0])
        .unwrap()
        .read(&topic::prediction(Task::Locations))
        .unwrap();
    let last = predictions.last().expect("predictions were recorded");
    assert!(predictions.windows(2).all(|w| w[1].updates >= w[0].updates));
    // The exit's snapshot holds every block learned: the last prediction's count, and its own
    // block when its label came.
    assert!(
        at_exit >= 10 && last.updates > 0 && at_exit >= last.updates,
        "last prediction after {} updates, the snapshot at exit {at_exit}",
        last.updates
    );
}

/// `teach`, a person's labelling tool: two runs of it (the robot at one place, then another)
/// teach a service learning from nothing; the second goes on with the first one's stream.
#[test]
fn the_teach_tool_labels_what_the_robot_senses_now_and_a_second_run_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let prefix = Prefix::new("learn_teach");
    let snapshot = dir.path().join("learned.safetensors");
    let mut reservoir = stage(
        &prefix,
        "reservoir",
        &[
            "--model",
            model.to_str().unwrap(),
            "--learn-from",
            "labels",
            "--learn-start",
            "scratch",
            "--snapshot",
            snapshot.to_str().unwrap(),
        ],
    );
    let mut downsampler = stage(&prefix, "downsampler", &["--d-t", "10"]);
    let mut sim = live_sim(&prefix, "260");
    let teach = |label: &str, frames: &str| {
        let mut cmd = Command::new(bin("teach"));
        cmd.arg("--iox-prefix").arg(&prefix.0).args([
            "--task",
            "locations",
            "--label",
            label,
            "--frames",
            frames,
        ]);
        let (status, out, err) = run(cmd, LONG);
        assert!(status.success(), "{out}{err}");
        out
    };
    let first = teach("4", "60");
    assert!(
        first.contains("labelled 60 frames") && first.contains("in 6 labels"),
        "{first}"
    );
    let second = teach("none", "40");
    assert!(
        second.contains("labelled 40 frames") && second.contains("as -1"),
        "{second}"
    );
    assert!(sim.wait(LONG).success(), "{}", sim.stderr());
    assert!(stop(&mut downsampler).success());
    assert!(stop(&mut reservoir).success(), "{}", reservoir.stderr());
    let said = reservoir.stdout();
    // 100 frames labelled: 10 blocks, less the ones the runs began or ended inside of (at
    // most one at each end of each run), all learned.
    let learned: u64 = said
        .split("learned ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{said}"));
    assert!((6..=10).contains(&learned), "{said}");
    assert!(
        said.contains("0 late") && said.contains("0 + 0 refused"),
        "{said}"
    );
    // Both runs' labels arrived, the second's after the first's on one stream (a restart at
    // seq 0 would have been dropped as duplicates).
    assert!(
        said.contains("10 teaching messages (0 gaps, 0 missing)"),
        "{said}"
    );
    assert!(
        learned >= 7,
        "the second run's blocks were learned too: {said}"
    );
    let snap = Model::load(&snapshot).unwrap();
    assert_eq!(
        snap.provenance["online_classes"], "5",
        "label 4 named classes 0 to 4"
    );
    assert_eq!(snap.provenance["online_updates"], learned.to_string());
}
