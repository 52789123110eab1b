//! Two machines' prefixes joined only through Zenoh (peer to peer on localhost): the simulator
//! and `zenoh-bridge export` on one, `zenoh-bridge import` and the inference on the other.

mod util;

use echoloc_schemas::recording::Recording;
use echoloc_schemas::{topic, SensorFrame, Truth};
use std::path::Path;
use std::process::Command;
use std::time::Duration;
use util::*;

const LONG: Duration = Duration::from_secs(180);

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A listener on a free port the bridge takes itself (it says which: [`listening`]).
const ANY_PORT: &str = "tcp/127.0.0.1:0";

/// `zenoh-bridge DIRECTION` of robot `id` on `prefix`, peers only through `link` flags. Each
/// test has robot ids of its own, so that two tests' bridges never take each other's streams.
fn bridge(prefix: &Prefix, direction: &str, id: &str, link: &[&str], extra: &[&str]) -> Proc {
    let mut cmd = Command::new(bin("zenoh-bridge"));
    cmd.arg(direction)
        .args(["--robot-id", id, "--iox-prefix", &prefix.0])
        .args(link)
        .args(extra);
    Proc::spawn(cmd)
}

/// `epuck-sim` on `prefix`: world p2, lossless, `frames` frames of seed `seed`, waiting for
/// `consumers` subscribers of the frames and of the truth.
fn lossless_sim(prefix: &Prefix, frames: u32, seed: u32, consumers: usize) -> Command {
    let (frames, seed, n) = (frames.to_string(), seed.to_string(), consumers.to_string());
    sim(
        prefix,
        &[
            "--world",
            "p2",
            "--frames",
            &frames,
            "--seed",
            &seed,
            "--delivery",
            "lossless",
            "--min-subscribers",
            &n,
            "--min-truth-subscribers",
            &n,
        ],
    )
}

fn stop(p: &mut Proc) -> String {
    p.signal(libc::SIGINT);
    let status = p.wait(Duration::from_secs(60));
    assert!(status.success(), "{} failed:\n{}", p.name, p.stderr());
    p.stdout()
}

fn frames_of(path: &Path) -> (Vec<SensorFrame>, Vec<Truth>) {
    let rec = Recording::open(path).unwrap();
    assert!(rec.is_complete(), "{}", path.display());
    (
        rec.read(&topic::sensors()).unwrap(),
        rec.read(&topic::truth()).unwrap(),
    )
}

#[test]
fn a_robot_on_another_prefix_is_inferred_through_zenoh_as_the_trainer_predicts() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let (a, b) = (Prefix::new("zenoh_a"), Prefix::new("zenoh_b"));

    // Machine B: the consumers, downstream first; its importer comes last (below).
    let out_b = dir.path().join("b.mcap");
    let mut recorder_b = start_recorder(&b, &out_b, &[]);
    let mut reservoir = stage(&b, "reservoir", &["--model", model.to_str().unwrap()]);
    let mut downsampler = stage(
        &b,
        "downsampler",
        &["--d-t", "10", "--min-subscribers", "2"],
    );
    // Machine A: a recorder of its own (what the robot's side recorded) and the exporter.
    let out_a = dir.path().join("a.mcap");
    let mut recorder_a = start_recorder(&a, &out_a, &[]);
    let mut export = bridge(&a, "export", "epuck-1", &["--listen", ANY_PORT], &[]);
    let ep_a = listening(&mut export);
    // An independent client of the robot's keys, connected to the exporter. The exporter takes
    // nothing before a subscriber matches, so the client, there first, sees every frame.
    let python = python();
    let mut client_cmd = Command::new(python);
    client_cmd.arg(root().join("tests/zenoh_client.py")).args([
        &ep_a,
        "echoloc/epuck-1/*",
        "3000",
        "150",
    ]);
    let mut client = Proc::spawn(client_cmd);
    client.wait_for("ready", Duration::from_secs(60));
    // B's importer: it finds the exporter, waits for its two consumers of the frames (the
    // downsampler and the recorder), then subscribes; it acknowledges each frame it publishes,
    // and the exporter holds at most 8 unacknowledged.
    let mut import = bridge(
        &b,
        "import",
        "epuck-1",
        &["--connect", &ep_a],
        &["--min-subscribers", "2"],
    );

    let sim_cmd = lossless_sim(&a, 3000, 11, 2);
    // A lossless source finishes once every consumer has taken its last frame; a stopped
    // exporter stays until the importer has acknowledged all it put.
    let (status, _, stderr) = run(sim_cmd, LONG);
    assert!(
        status.success(),
        "{stderr}\nexport:\n{}\nimport:\n{}",
        export.stderr(),
        import.stderr()
    );
    let exported = stop(&mut export);
    assert!(
        exported.contains("sensors 3000 messages (0 gaps, 0 missing, 0 refused), truth 3000 messages (0 gaps, 0 missing, 0 refused), 0 unacknowledged"),
        "{exported}"
    );
    let imported = stop(&mut import);
    assert!(
        imported.contains("sensors 3000 messages (0 gaps, 0 missing, 0 refused), truth 3000 messages (0 gaps, 0 missing, 0 refused), 0 dropped"),
        "{imported}"
    );
    for p in [
        &mut downsampler,
        &mut reservoir,
        &mut recorder_b,
        &mut recorder_a,
    ] {
        stop(p);
    }
    let status = client.wait(Duration::from_secs(60));
    assert!(status.success(), "the Python client: {}", client.stderr());

    // B recorded what A recorded, frame for frame and bit for bit, with A's run attributes and
    // robot description.
    let (frames_a, truth_a) = frames_of(&out_a);
    let (frames_b, truth_b) = frames_of(&out_b);
    assert_eq!(frames_a.len(), 3000);
    assert_eq!(frames_b, frames_a);
    assert_eq!(truth_b, truth_a);
    let (ra, rb) = (
        Recording::open(&out_a).unwrap(),
        Recording::open(&out_b).unwrap(),
    );
    assert_eq!(rb.robot().unwrap(), ra.robot().unwrap());
    let (info_a, info_b) = (ra.run_info().unwrap(), rb.run_info().unwrap());
    for k in ["world", "seed", "source", "delivery"] {
        assert_eq!(info_b.get(k), info_a.get(k), "run attribute {k}");
    }
    assert_eq!(info_b.get("world").map(String::as_str), Some("p2"));
    // The inference on B is the trainer's on B's recording.
    assert_live_equals_offline(&model, &out_b, 3000);

    // The independent client decoded the same values from the same bytes.
    let mut seen = 0;
    let mut last = None;
    for line in client.stdout().lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let seq = v["seq"].as_u64().unwrap();
        if let Some(l) = last {
            assert_eq!(seq, l + 1, "the client's samples are contiguous");
        }
        last = Some(seq);
        let f = &frames_a[seq as usize];
        assert_eq!(v["stamp_ns"].as_u64().unwrap(), f.stamp_ns);
        assert_eq!(v["num_ranges"].as_u64().unwrap(), u64::from(f.num_ranges));
        assert_eq!(
            v["num_actuators"].as_u64().unwrap(),
            u64::from(f.num_actuators)
        );
        let values: Vec<f32> = v["value"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(values, f.value.to_vec(), "seq {seq}");
        assert!(v["attachment"].as_str().is_some_and(|a| a.len() == 16));
        seen += 1;
    }
    assert_eq!(
        seen, 3000,
        "the client subscribed before the first frame was sent"
    );
    assert_eq!(last, Some(2999));
}

#[test]
fn an_importer_without_an_exporter_or_with_two_for_one_robot_id_says_so() {
    let (a1, a2, b) = (
        Prefix::new("zenoh_two_a1"),
        Prefix::new("zenoh_two_a2"),
        Prefix::new("zenoh_two_b"),
    );
    // Nobody exports the robot: a clear error naming the key, after the connect timeout.
    let mut alone = bridge(
        &b,
        "import",
        "epuck-9",
        &["--listen", ANY_PORT],
        &["--connect-timeout-s", "2"],
    );
    let status = alone.wait(Duration::from_secs(60));
    assert!(!status.success());
    let e = alone.stderr();
    assert!(
        e.contains("no exporter answered on echoloc/epuck-9/@meta")
            && e.contains("--robot-id epuck-9"),
        "{e}"
    );

    // Two simulated robots exported under one id: the importer refuses to mix them.
    let sims: Vec<Proc> = [(&a1, 1), (&a2, 2)]
        .into_iter()
        .map(|(p, seed)| Proc::spawn(lossless_sim(p, 200, seed, 1)))
        .collect();
    let mut exports: Vec<Proc> = [&a1, &a2]
        .into_iter()
        .map(|p| bridge(p, "export", "two-1", &["--listen", ANY_PORT], &[]))
        .collect();
    let eps: Vec<String> = exports.iter_mut().map(listening).collect();
    // No consumers on B: the import runs at once, and meets both exporters.
    let mut import = bridge(
        &b,
        "import",
        "two-1",
        &["--connect", &eps[0], "--connect", &eps[1]],
        &["--min-subscribers", "0"],
    );
    let status = import.wait(Duration::from_secs(60));
    assert!(!status.success());
    let e = import.stderr();
    assert!(
        e.contains("robot id 'two-1' is exported by 2 bridges at once") && e.contains("own id"),
        "{e}"
    );
    drop(sims);
}

#[test]
fn bad_flags_are_refused_naming_them() {
    let p = Prefix::new("zenoh_flags");
    for (args, needle) in [
        (
            vec!["export", "--robot-id", "Epuck/1"],
            "invalid robot-id: 'Epuck/1': expected 1 to 64 lowercase letters",
        ),
        (
            vec!["import", "--robot-id", "epuck-1", "--connect", "nonsense"],
            "invalid connect: 'nonsense': expected tcp/<host>:<port>",
        ),
        (
            vec!["export", "--robot-id", "epuck-1"],
            "invalid listen: the bridge would reach nothing",
        ),
        (
            vec![
                "import",
                "--robot-id",
                "epuck-1",
                "--connect-timeout-s",
                "0",
            ],
            "connect-timeout-s",
        ),
    ] {
        let mut cmd = Command::new(bin("zenoh-bridge"));
        cmd.args(&args).args(["--iox-prefix", &p.0]);
        let (status, _, stderr) = run(cmd, Duration::from_secs(30));
        assert_eq!(status.code(), Some(1), "{args:?}: {stderr}");
        assert!(
            stderr.contains("zenoh-bridge: error:") && stderr.contains(needle),
            "{args:?}: {stderr}"
        );
    }
}

/// `ECHOLOC_CONSUMERS` as the supervisor sets it for a source: `topic=name,…;…`. A declared
/// consumer counts for the lossless credit while it is dead, so the source waits for its
/// successor instead of running on into the dead one's queue.
fn declared(consumers: &str) -> String {
    format!("echoloc/sensors={consumers};echoloc/truth={consumers}")
}

#[test]
fn a_killed_exporter_or_importer_is_replaced_and_nothing_is_lost() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (Prefix::new("zenoh_kill_a"), Prefix::new("zenoh_kill_b"));
    // The importer's successor listens where the exporter reconnects: a fixed port.
    let ep_b = endpoint(fixed_ports(1));
    let out_b = dir.path().join("b.mcap");
    let out_a = dir.path().join("a.mcap");
    let mut recorder_b = start_recorder(&b, &out_b, &[]);
    let mut recorder_a = start_recorder(&a, &out_a, &[]);
    let importer = || {
        let mut cmd = Command::new(bin("zenoh-bridge"));
        cmd.args(["import", "--robot-id", "kill-1"])
            .args(["--iox-prefix", &b.0, "--listen", &ep_b])
            .env("ECHOLOC_CONSUMERS", declared("recorder"));
        Proc::spawn(cmd)
    };
    let exporter = || bridge(&a, "export", "kill-1", &["--connect", &ep_b], &[]);
    let mut import = importer();
    let mut export = exporter();
    let mut sim_cmd = lossless_sim(&a, 6000, 11, 2);
    sim_cmd.env("ECHOLOC_CONSUMERS", declared("zenoh-export,recorder"));
    let mut sim_proc = Proc::spawn(sim_cmd);
    let published = || sent(&b, "zenoh-import", "echoloc/sensors");
    wait_until("1,500 frames on B", LONG, || published() >= 1500);
    export.signal(libc::SIGKILL);
    export.wait(Duration::from_secs(10));
    let mut export = exporter();
    wait_until("3,500 frames on B", LONG, || published() >= 3500);
    import.signal(libc::SIGKILL);
    import.wait(Duration::from_secs(10));
    let mut import = importer();
    let status = sim_proc.wait(LONG);
    assert!(
        status.success(),
        "{}\nexport:\n{}\nimport:\n{}",
        sim_proc.stderr(),
        export.stderr(),
        import.stderr()
    );
    let exported = stop(&mut export);
    assert!(exported.contains("0 unacknowledged"), "{exported}");
    stop(&mut import);
    stop(&mut recorder_b);
    stop(&mut recorder_a);
    // The restarted exporter was the same stream's, followed, not a claim on the robot id.
    let counters = progress(&b, "zenoh-import").unwrap().counters;
    assert!(
        !counters
            .iter()
            .any(|(name, n)| name == "refused exporters" && *n > 0),
        "{counters:?}"
    );
    // Every frame and truth on B once, as A recorded them.
    let (frames_a, truth_a) = frames_of(&out_a);
    let (frames_b, truth_b) = frames_of(&out_b);
    assert_eq!(frames_a.len(), 6000);
    assert_eq!(frames_b, frames_a);
    assert_eq!(truth_b, truth_a);
}

#[test]
fn an_import_told_there_is_no_truth_refuses_an_exporter_that_carries_it() {
    let (a, b) = (Prefix::new("zenoh_truth_a"), Prefix::new("zenoh_truth_b"));
    let _sim = Proc::spawn(lossless_sim(&a, 200, 1, 1));
    let mut export = bridge(&a, "export", "truth-1", &["--listen", ANY_PORT], &[]);
    let ep = listening(&mut export);
    let mut import = bridge(
        &b,
        "import",
        "truth-1",
        &["--connect", &ep],
        &["--no-truth", "--min-subscribers", "0"],
    );
    let status = import.wait(Duration::from_secs(60));
    assert_eq!(status.code(), Some(1));
    let e = import.stderr();
    assert!(
        e.contains("echoloc/truth-1/@meta: the exporter carries truth") && e.contains("--no-truth"),
        "{e}"
    );
}

#[test]
fn an_export_told_there_is_no_truth_refuses_a_source_that_publishes_it() {
    let a = Prefix::new("zenoh_notruth_a");
    let _sim = Proc::spawn(lossless_sim(&a, 200, 1, 1));
    let mut export = bridge(
        &a,
        "export",
        "notruth-1",
        &["--listen", ANY_PORT],
        &["--no-truth"],
    );
    let status = export.wait(Duration::from_secs(60));
    assert_eq!(status.code(), Some(1));
    let e = export.stderr();
    assert!(
        e.contains("invalid no-truth: echoloc/truth exists on this prefix")
            && e.contains("without --no-truth"),
        "{e}"
    );
}

#[test]
fn a_second_lossless_importer_of_one_robot_is_refused() {
    let (a, b1, b2) = (
        Prefix::new("zenoh_imp2_a"),
        Prefix::new("zenoh_imp2_b1"),
        Prefix::new("zenoh_imp2_b2"),
    );
    let _sim = Proc::spawn(lossless_sim(&a, 200, 1, 1));
    let mut export = bridge(&a, "export", "imp2-1", &["--listen", ANY_PORT], &[]);
    let ep = listening(&mut export);
    let mut first = bridge(
        &b1,
        "import",
        "imp2-1",
        &["--connect", &ep],
        &["--min-subscribers", "0"],
    );
    // The first importer is there once it has published the run's frames.
    wait_until("the first import's 200 frames", LONG, || {
        sent(&b1, "zenoh-import", "echoloc/sensors") >= 200
    });
    let mut second = bridge(
        &b2,
        "import",
        "imp2-1",
        &["--connect", &ep],
        &["--min-subscribers", "0"],
    );
    let status = second.wait(Duration::from_secs(60));
    assert_eq!(status.code(), Some(1));
    let e = second.stderr();
    assert!(
        e.contains("robot 'imp2-1' is already imported by session")
            && e.contains("a lossless stream has one importer"),
        "{e}"
    );
    // It never subscribed: nothing of the run went to its prefix.
    assert_eq!(sent(&b2, "zenoh-import", "echoloc/sensors"), 0);
    // The first goes on, and ends cleanly.
    let report = stop(&mut first);
    assert!(report.contains("sensors 200 messages (0 gaps"), "{report}");
}

/// A TCP relay on a port of its own to `target` on localhost: the link between the two sides,
/// which the test cuts (every connection closed, new ones closed at once) and restores.
struct Relay {
    port: u16,
    up: std::sync::Arc<std::sync::atomic::AtomicBool>,
    open: std::sync::Arc<std::sync::Mutex<Vec<std::net::TcpStream>>>,
}

impl Relay {
    /// A relay to a bridge's endpoint (`tcp/127.0.0.1:<port>`).
    fn to(endpoint: &str) -> Relay {
        let port = endpoint.rsplit(':').next().and_then(|p| p.parse().ok());
        Relay::new(port.unwrap_or_else(|| panic!("no port in {endpoint}")))
    }

    fn new(target: u16) -> Relay {
        use std::net::{TcpListener, TcpStream};
        use std::sync::atomic::Ordering;
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let up = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
        let open = std::sync::Arc::new(std::sync::Mutex::new(Vec::<TcpStream>::new()));
        let (up2, open2) = (up.clone(), open.clone());
        std::thread::spawn(move || {
            for client in listener.incoming() {
                let Ok(client) = client else { continue };
                if !up2.load(Ordering::Acquire) {
                    continue; // dropped: closed at once
                }
                let Ok(server) = TcpStream::connect(("127.0.0.1", target)) else {
                    continue;
                };
                let _ = (client.set_nodelay(true), server.set_nodelay(true));
                let mut kept = open2.lock().unwrap();
                for (mut from, mut to) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server.try_clone().unwrap(), client.try_clone().unwrap()),
                ] {
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut from, &mut to);
                        let _ = to.shutdown(std::net::Shutdown::Both);
                    });
                }
                kept.extend([client, server]);
            }
        });
        Relay { port, up, open }
    }

    fn endpoint(&self) -> String {
        endpoint(self.port)
    }

    /// Closes every connection through it, and every new one until [`Relay::restore`].
    fn cut(&self) {
        self.up.store(false, std::sync::atomic::Ordering::Release);
        for s in self.open.lock().unwrap().drain(..) {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
    }

    fn restore(&self) {
        self.up.store(true, std::sync::atomic::Ordering::Release);
    }
}

/// The last `seq` B's importer received on robot `id`'s sensor key.
fn received_last(b: &Prefix, id: &str) -> Option<u64> {
    progress(b, "zenoh-import").and_then(|s| {
        s.port(
            echoloc_schemas::progress::Direction::Input,
            &format!("echoloc/{id}/sensors"),
        )
        .and_then(|p| p.last_seq)
    })
}

#[test]
fn a_cut_link_is_a_counted_gap_when_live_and_the_stream_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (Prefix::new("zenoh_cut_a"), Prefix::new("zenoh_cut_b"));
    let (out_a, out_b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    let mut recorder_b = start_recorder(&b, &out_b, &[]);
    let mut recorder_a = start_recorder(&a, &out_a, &[]);
    // A live robot at 125 frames/s of wall-clock time.
    const FRAMES: u64 = 2000;
    let mut sim_proc = Proc::spawn(sim(
        &a,
        &[
            "--world",
            "p2",
            "--frames",
            &FRAMES.to_string(),
            "--seed",
            "5",
            "--frame-period-ms",
            "8",
            "--delivery",
            "live",
        ],
    ));
    let mut export = bridge(&a, "export", "cutlive-1", &["--listen", ANY_PORT], &[]);
    let relay = Relay::to(&listening(&mut export));
    // B reaches A only through the relay.
    let mut import = bridge(
        &b,
        "import",
        "cutlive-1",
        &["--connect", &relay.endpoint()],
        &["--min-subscribers", "1"],
    );
    wait_until("frames on B", LONG, || {
        received_last(&b, "cutlive-1").is_some_and(|s| s >= 200)
    });
    relay.cut();
    export.wait_for("an importer left", Duration::from_secs(30));
    let at_cut = received_last(&b, "cutlive-1").unwrap();
    // The robot runs on: 100 frames that cannot cross.
    let sim_at_cut = sent(&a, "epuck-sim", "echoloc/sensors");
    wait_until("100 frames on A during the cut", LONG, || {
        sent(&a, "epuck-sim", "echoloc/sensors") >= sim_at_cut + 100
    });
    relay.restore();
    wait_until("the stream resumed on B", LONG, || {
        received_last(&b, "cutlive-1").is_some_and(|s| s > at_cut + 100)
    });
    assert!(sim_proc.wait(LONG).success(), "{}", sim_proc.stderr());
    wait_until("the last frame on B", LONG, || {
        received_last(&b, "cutlive-1") == Some(FRAMES - 1)
    });
    stop(&mut export);
    let imported = stop(&mut import);
    stop(&mut recorder_b);
    stop(&mut recorder_a);
    let (frames_a, truth_a) = frames_of(&out_a);
    let (frames_b, truth_b) = frames_of(&out_b);
    // What B has is A's, frame for frame (A's live recorder may itself miss the first frames,
    // sent before it subscribed); what B lacks is counted, and the cut is among it.
    let a_frames: std::collections::HashMap<u64, SensorFrame> =
        frames_a.iter().map(|f| (f.seq, *f)).collect();
    let a_truth: std::collections::HashMap<u64, Truth> =
        truth_a.iter().map(|t| (t.seq, *t)).collect();
    let unseen_on_a = frames_b
        .iter()
        .filter(|f| !a_frames.contains_key(&f.seq))
        .count();
    assert!(unseen_on_a as u64 <= FRAMES - frames_a.len() as u64);
    for f in frames_b.iter().filter(|f| a_frames.contains_key(&f.seq)) {
        assert_eq!(*f, a_frames[&f.seq]);
    }
    for t in truth_b.iter().filter(|t| a_truth.contains_key(&t.seq)) {
        assert_eq!(*t, a_truth[&t.seq]);
    }
    let missing: u64 = imported
        .split("sensors ")
        .nth(1)
        .and_then(|s| s.split(" missing").next())
        .and_then(|s| s.rsplit(", ").next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no missing count in {imported}"));
    assert_eq!(frames_b.len() as u64 + missing, FRAMES, "{imported}");
    let after_cut = frames_b.iter().filter(|f| f.seq > at_cut).count() as u64;
    assert!(missing >= 100 && after_cut > 100, "{imported}");
    assert!(frames_b.windows(2).any(|w| w[1].seq > w[0].seq + 100));
}

#[test]
fn a_cut_link_loses_nothing_when_lossless() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (Prefix::new("zenoh_cutl_a"), Prefix::new("zenoh_cutl_b"));
    let (out_a, out_b) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
    let mut recorder_b = start_recorder(&b, &out_b, &[]);
    let mut recorder_a = start_recorder(&a, &out_a, &[]);
    let mut sim_cmd = lossless_sim(&a, 4000, 11, 2);
    sim_cmd.env("ECHOLOC_CONSUMERS", declared("zenoh-export,recorder"));
    let mut sim_proc = Proc::spawn(sim_cmd);
    let mut export = bridge(&a, "export", "cutlossless-1", &["--listen", ANY_PORT], &[]);
    let relay = Relay::to(&listening(&mut export));
    let mut import = bridge(
        &b,
        "import",
        "cutlossless-1",
        &["--connect", &relay.endpoint()],
        &["--min-subscribers", "1"],
    );
    wait_until("1,000 frames on B", LONG, || {
        received_last(&b, "cutlossless-1").is_some_and(|s| s >= 1000)
    });
    relay.cut();
    export.wait_for("an importer left", Duration::from_secs(30));
    relay.restore();
    let status = sim_proc.wait(LONG);
    assert!(
        status.success(),
        "{}\nexport:\n{}\nimport:\n{}",
        sim_proc.stderr(),
        export.stderr(),
        import.stderr()
    );
    let exported = stop(&mut export);
    assert!(exported.contains("0 unacknowledged"), "{exported}");
    assert!(
        export.stderr().matches("an importer joined").count() >= 2,
        "it rejoined:\n{}",
        export.stderr()
    );
    let imported = stop(&mut import);
    assert!(
        imported.contains("sensors 4000 messages (0 gaps, 0 missing"),
        "{imported}"
    );
    stop(&mut recorder_b);
    stop(&mut recorder_a);
    let (frames_a, truth_a) = frames_of(&out_a);
    let (frames_b, truth_b) = frames_of(&out_b);
    assert_eq!(frames_a.len(), 4000);
    assert_eq!(frames_b, frames_a);
    assert_eq!(truth_b, truth_a);
}

#[test]
fn four_robots_of_a_fleet_each_go_to_their_own_topics_and_recordings() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let root = dir.path();
    std::fs::create_dir_all(root.join("fleet")).unwrap();
    // Each run's own prefix, for the test to look at and clean up: robot k's are
    // <base>k_ (`prefix = "{…}{index}"` in the templates).
    let (base_r, base_i) = (Prefix::new("fleetr"), Prefix::new("fleeti"));
    let per_robot = |base: &Prefix| -> Vec<Prefix> {
        (1..=4)
            .map(|k| Prefix(format!("{}{k}_", base.name())))
            .collect()
    };
    let (robot_prefixes, inference_prefixes) = (per_robot(&base_r), per_robot(&base_i));
    const FRAMES: usize = 600;
    std::fs::write(
        root.join("fleet/robot.toml"),
        format!(
            r#"prefix = "{{robot_prefix}}{{index}}"
run_dir = "run/{{robot}}/robot"

[[service]]
name = "export"
bin = "zenoh-export"
args = ["--robot-id", "{{robot}}", "--listen", "tcp/127.0.0.1:{{port}}"]

[[service]]
name = "sim"
bin = "epuck-sim"
args = ["--world", "p2", "--seed", "{{index}}", "--frames", "{FRAMES}", "--delivery", "lossless"]
"#
        ),
    )
    .unwrap();
    std::fs::write(
        root.join("fleet/inference.toml"),
        format!(
            r#"prefix = "{{inference_prefix}}{{index}}"
run_dir = "run/{{robot}}/inference"

[[service]]
name = "recorder"
bin = "recorder"
args = ["--out", "{{out}}/{{robot}}.mcap"]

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
name = "import"
bin = "zenoh-import"
args = ["--robot-id", "{{robot}}", "--connect", "tcp/127.0.0.1:{{port}}"]
"#,
            model = model.display()
        ),
    )
    .unwrap();
    let fleet = root.join("fleet.toml");
    std::fs::write(
        &fleet,
        format!(
            r#"[fleet]
robots = ["fleet-1", "fleet-2", "fleet-3", "fleet-4"]
runs = ["fleet/robot.toml", "fleet/inference.toml"]
port = {port}
vars = {{ robot_prefix = "{r}", inference_prefix = "{i}", out = "{out}" }}
"#,
            port = fixed_ports(4),
            r = base_r.name(),
            i = base_i.name(),
            out = root.display()
        ),
    )
    .unwrap();
    let f = fleet.to_str().unwrap();
    // However the test ends, the fleet's detached supervisors and services stop (before the
    // temporary root goes).
    let _down = DownOnDrop(root, f);
    let (status, stdout, stderr) = run(pipeline(root, &["up", f]), LONG);
    assert!(status.success(), "{stdout}{stderr}");
    assert!(
        stdout.contains("fleet") && stdout.contains("8 runs up"),
        "{stdout}"
    );
    // Its exporters listen on loopback, its importers nowhere.
    let run_dirs: Vec<_> = (1..=4)
        .flat_map(|k| ["robot", "inference"].map(|r| root.join(format!("run/fleet-{k}/{r}"))))
        .collect();
    assert_only_loopback_listeners(&run_dirs);
    // Lossless: each robot's whole run reaches its own inference.
    for p in &inference_prefixes {
        wait_until("every robot's predictions", LONG, || {
            sent(p, "reservoir-locations", "echoloc/prediction/locations") >= (FRAMES / 10) as u64
        });
    }
    // Healthy once every supervisor has seen its simulator finish (status says "unhealthy:
    // exited since the supervisor last looked" for the moment in between).
    let mut stdout = String::new();
    wait_until("the fleet healthy", LONG, || {
        let (status, out, _) = run(pipeline(root, &["status", f, "--sample-s", "0"]), LONG);
        stdout = out;
        status.success()
    });
    for k in 1..=4 {
        let line = format!(
            "robot fleet-{k}: {FRAMES} received on echoloc/fleet-{k}/sensors, 0 gaps (0 missing)"
        );
        assert!(stdout.contains(&line), "{line}\n{stdout}");
    }
    // One robot's runs alone, by --robot.
    let (status, stdout, _) = run(
        pipeline(
            root,
            &["status", f, "--robot", "fleet-2", "--sample-s", "0"],
        ),
        LONG,
    );
    assert!(status.success());
    assert!(
        stdout.contains("robot fleet-2") && !stdout.contains("robot fleet-3"),
        "{stdout}"
    );
    // fleet-4 taken out of the file while it runs: status and down still know its runs, from
    // the fleet's record, and down stops them too.
    let text = std::fs::read_to_string(&fleet).unwrap();
    std::fs::write(&fleet, text.replace(", \"fleet-4\"", "")).unwrap();
    let (status, stdout, _) = run(pipeline(root, &["status", f, "--sample-s", "0"]), LONG);
    assert_eq!(status.code(), Some(1), "{stdout}");
    assert_eq!(
        stdout
            .matches("robot fleet-4, which the fleet file no longer lists")
            .count(),
        2,
        "{stdout}"
    );
    let (status, stdout, stderr) = run(pipeline(root, &["down", f]), LONG);
    assert!(status.success(), "{stdout}{stderr}");
    assert_eq!(stdout.matches(": stopped").count(), 8, "{stdout}");
    let (status, stdout, _) = run(pipeline(root, &["status", f]), LONG);
    assert_eq!(status.code(), Some(3), "{stdout}");

    // Each robot's recording holds its own run (its seed) and its own predictions, as the
    // trainer predicts them from that recording.
    let mut lasts = Vec::new();
    for k in 1..=4 {
        let path = root.join(format!("fleet-{k}.mcap"));
        let rec = Recording::open(&path).unwrap();
        let info = rec.run_info().unwrap();
        assert_eq!(
            info.get("seed").map(String::as_str),
            Some(k.to_string().as_str()),
            "{}: {info:?}",
            path.display()
        );
        let (frames, truth) = frames_of(&path);
        assert_eq!((frames.len(), truth.len()), (FRAMES, FRAMES));
        lasts.push(frames[FRAMES - 1]);
        assert_live_equals_offline(&model, &path, FRAMES);
    }
    for (i, a) in lasts.iter().enumerate() {
        for b in &lasts[..i] {
            assert_ne!(a, b, "two robots' runs are not the same run");
        }
    }
    for p in robot_prefixes.iter().chain(&inference_prefixes) {
        assert!(p.shm_files().is_empty(), "{:?}", p.shm_files());
    }
}

#[test]
fn a_lossless_import_that_would_start_with_a_gap_is_refused() {
    let (a, b1, b2) = (
        Prefix::new("zenoh_gap_a"),
        Prefix::new("zenoh_gap_b1"),
        Prefix::new("zenoh_gap_b2"),
    );
    let _sim = Proc::spawn(lossless_sim(&a, 40_000, 1, 1));
    let mut export = bridge(&a, "export", "gap-1", &["--listen", ANY_PORT], &[]);
    let ep = listening(&mut export);
    let first = bridge(
        &b1,
        "import",
        "gap-1",
        &["--connect", &ep],
        &["--min-subscribers", "0"],
    );
    wait_until("frames through the first import", LONG, || {
        sent(&b1, "zenoh-import", "echoloc/sensors") >= 1000
    });
    // Frozen, the first importer's Zenoh lease runs out: the exporter takes it for gone, and a
    // second importer is let in, in the middle of the stream.
    first.signal(libc::SIGSTOP);
    export.wait_for("an importer left", Duration::from_secs(60));
    let mut second = bridge(
        &b2,
        "import",
        "gap-1",
        &["--connect", &ep],
        &["--min-subscribers", "0"],
    );
    let status = second.wait(Duration::from_secs(60));
    assert_eq!(status.code(), Some(1));
    let e = second.stderr();
    assert!(
        e.contains("lossless: the") && e.contains("never reached this import"),
        "{e}"
    );
    // It published nothing with a gap in it.
    assert_eq!(sent(&b2, "zenoh-import", "echoloc/sensors"), 0);
    first.signal(libc::SIGKILL);
}

#[test]
fn an_exporter_claiming_the_id_of_a_robot_being_imported_is_refused_and_the_stream_goes_on() {
    let (a, a2, b) = (
        Prefix::new("zenoh_claim_a"),
        Prefix::new("zenoh_claim_a2"),
        Prefix::new("zenoh_claim_b"),
    );
    let _sim = Proc::spawn(lossless_sim(&a, 40_000, 1, 1));
    let mut import = bridge(
        &b,
        "import",
        "claim-1",
        &["--listen", ANY_PORT],
        &["--min-subscribers", "0"],
    );
    let ep = listening(&mut import);
    let _export = bridge(&a, "export", "claim-1", &["--connect", &ep], &[]);
    let published = || sent(&b, "zenoh-import", "echoloc/sensors");
    wait_until("500 frames through the import", LONG, || published() >= 500);
    // Another robot's run exported under the same id, reaching the importer.
    let _sim2 = Proc::spawn(lossless_sim(&a2, 40_000, 2, 1));
    let mut claimant = bridge(&a2, "export", "claim-1", &["--connect", &ep], &[]);
    let status = claimant.wait(Duration::from_secs(60));
    assert_eq!(
        status.code(),
        Some(1),
        "{}\nimport:\n{}",
        claimant.stderr(),
        import.stderr()
    );
    let e = claimant.stderr();
    assert!(
        e.contains("robot id 'claim-1' is already exported") && e.contains("its own id"),
        "{e}"
    );
    // The import never ended, counted the claim, and goes on with its stream, gapless.
    let at = published();
    wait_until("500 more frames through the import", LONG, || {
        published() >= at + 500
    });
    let snap = progress(&b, "zenoh-import").unwrap();
    assert!(
        snap.counters
            .contains(&("refused exporters".to_string(), 1)),
        "{:?}",
        snap.counters
    );
    assert!(
        import
            .stderr()
            .contains("another exporter claims robot id 'claim-1'"),
        "{}",
        import.stderr()
    );
    let report = stop(&mut import);
    assert!(
        report.contains("sensors") && report.contains("(0 gaps, 0 missing"),
        "{report}"
    );
}

/// An auth file pair in `dir`: the exporter's, accepting `users` (user, password), and one
/// importer's per user.
fn auth_files(dir: &Path, users: &[(&str, &str)]) -> std::path::PathBuf {
    let lines: Vec<String> = users.iter().map(|(u, p)| format!("{u}:{p}")).collect();
    std::fs::write(dir.join("users"), lines.join("\n") + "\n").unwrap();
    std::fs::write(dir.join("exporter.toml"), "users-file = \"users\"\n").unwrap();
    for (u, p) in users {
        std::fs::write(dir.join(format!("{u}.password")), format!("{p}\n")).unwrap();
        std::fs::write(
            dir.join(format!("{u}.toml")),
            format!("user = \"{u}\"\npassword-file = \"{u}.password\"\n"),
        )
        .unwrap();
    }
    dir.join("exporter.toml")
}

#[test]
fn a_bridge_beyond_loopback_takes_only_authenticated_peers() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let exporter_auth = auth_files(d, &[("inference", "s3cret-1"), ("viewer", "s3cret-2")]);
    std::fs::write(d.join("wrong.password"), "guess\n").unwrap();
    std::fs::write(
        d.join("wrong.toml"),
        "user = \"inference\"\npassword-file = \"wrong.password\"\n",
    )
    .unwrap();
    let (a, b) = (Prefix::new("zenoh_auth_a"), Prefix::new("zenoh_auth_b"));
    let port = fixed_ports(1);
    let ep = endpoint(port);
    let path = |p: &Path| p.to_str().unwrap().to_string();
    // Without --auth, every interface is refused before anything opens.
    let mut open = bridge(&a, "export", "auth-1", &["--listen", "tcp/0.0.0.0:0"], &[]);
    assert_eq!(open.wait(Duration::from_secs(60)).code(), Some(1));
    assert!(
        open.stderr()
            .contains("tcp/0.0.0.0:0 reaches beyond this machine"),
        "{}",
        open.stderr()
    );
    let _sim = Proc::spawn(lossless_sim(&a, 2000, 1, 1));
    let mut export = bridge(
        &a,
        "export",
        "auth-1",
        &[
            "--listen",
            &format!("tcp/0.0.0.0:{port}"),
            "--auth",
            &path(&exporter_auth),
        ],
        &[],
    );
    export.wait_for("listening on", Duration::from_secs(60));
    // No password, or a wrong one: no session, so no exporter.
    for auth in [None, Some(d.join("wrong.toml"))] {
        let mut args = vec!["--connect".to_string(), ep.clone()];
        if let Some(f) = &auth {
            args.extend(["--auth".to_string(), path(f)]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut refused = bridge(
            &b,
            "import",
            "auth-1",
            &args,
            &["--min-subscribers", "0", "--connect-timeout-s", "3"],
        );
        assert_eq!(refused.wait(Duration::from_secs(60)).code(), Some(1));
        assert!(
            refused.stderr().contains("no exporter answered"),
            "{auth:?}: {}",
            refused.stderr()
        );
    }
    // The independent client: refused without the password, served with the viewer's.
    let python = python();
    let client = |seconds: &str, creds: &[String]| {
        let mut cmd = Command::new(&python);
        cmd.arg(root().join("tests/zenoh_client.py"))
            .args([&ep, "echoloc/auth-1/*", "200", seconds])
            .args(creds);
        Proc::spawn(cmd)
    };
    let mut stranger = client("4", &[]);
    assert_eq!(stranger.wait(LONG).code(), Some(1));
    assert!(
        stranger.stderr().contains("no peer"),
        "{}",
        stranger.stderr()
    );
    let mut viewer = client("60", &["viewer".into(), path(&d.join("viewer.password"))]);
    viewer.wait_for("ready", Duration::from_secs(60));
    // The importer with its password takes the whole run.
    let mut import = bridge(
        &b,
        "import",
        "auth-1",
        &["--connect", &ep, "--auth", &path(&d.join("inference.toml"))],
        &["--min-subscribers", "0"],
    );
    wait_until("the run through the import", LONG, || {
        sent(&b, "zenoh-import", "echoloc/sensors") >= 2000
    });
    let report = stop(&mut import);
    assert!(
        report.contains("sensors 2000 messages (0 gaps, 0 missing, 0 refused)"),
        "{report}"
    );
    assert!(viewer.wait(LONG).success(), "{}", viewer.stderr());
    assert_eq!(viewer.stdout().lines().count(), 200);
}

/// A lossless run's inference on `b` (downsampler and reservoir, each waiting for two
/// consumers: a recorder and the next stage or the exporter) and the predictions' exporter of
/// robot `id`, listening on a port of its own: the downsampler, the reservoir, the exporter and
/// its endpoint. The exporter waits up to 120 s for the prediction topic, while a test starts
/// its clients.
fn inference_exporting_predictions(
    b: &Prefix,
    model: &Path,
    id: &str,
) -> (Proc, Proc, Proc, String) {
    let reservoir = stage(
        b,
        "reservoir",
        &["--model", model.to_str().unwrap(), "--min-subscribers", "2"],
    );
    let downsampler = stage(b, "downsampler", &["--d-t", "10", "--min-subscribers", "2"]);
    let mut export_p = bridge(
        b,
        "export",
        id,
        &["--listen", ANY_PORT],
        &["--prediction", "locations", "--connect-timeout-s", "120"],
    );
    let endpoint = listening(&mut export_p);
    (downsampler, reservoir, export_p, endpoint)
}

#[test]
fn predictions_reach_a_third_machine_as_the_reservoir_made_them() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let (a, b, c) = (
        Prefix::new("zenoh_pred_a"),
        Prefix::new("zenoh_pred_b"),
        Prefix::new("zenoh_pred_c"),
    );
    // B: the inference and a recorder; its predictions' exporter, which C's importer reaches.
    let out_b = dir.path().join("b.mcap");
    let mut recorder_b = start_recorder(&b, &out_b, &[]);
    let (mut downsampler, mut reservoir, mut export_p, ep_b) =
        inference_exporting_predictions(&b, &model, "pred-1");
    // C: a dashboard's machine: the predictions' importer and a recorder.
    let out_c = dir.path().join("c.mcap");
    let mut recorder_c = start_recorder(&c, &out_c, &[]);
    let mut import_p = bridge(
        &c,
        "import",
        "pred-1",
        &["--connect", &ep_b],
        &["--prediction", "locations", "--min-subscribers", "1"],
    );
    // An independent client of the predictions' key, there before the first.
    let python = python();
    let mut client_cmd = Command::new(&python);
    client_cmd.arg(root().join("tests/zenoh_client.py")).args([
        &ep_b,
        "echoloc/pred-1/prediction/*",
        "300",
        "150",
    ]);
    let mut client = Proc::spawn(client_cmd);
    // An independent client of B's figures: the accuracy once it covers the whole run.
    let mut figures_cmd = Command::new(&python);
    figures_cmd
        .arg(root().join("tests/zenoh_figures.py"))
        .args([&ep_b, "pred-1", "locations", "300", "3000", "150"]);
    let mut figures = Proc::spawn(figures_cmd);
    client.wait_for("ready", Duration::from_secs(60));
    figures.wait_for("ready", Duration::from_secs(60));
    // A: the robot, and its raw stream to B.
    let mut export = bridge(&a, "export", "pred-1", &["--listen", ANY_PORT], &[]);
    let ep_a = listening(&mut export);
    let mut import = bridge(
        &b,
        "import",
        "pred-1",
        &["--connect", &ep_a],
        &["--min-subscribers", "2"],
    );
    let (status, _, stderr) = run(lossless_sim(&a, 3000, 11, 1), LONG);
    assert!(status.success(), "{stderr}");
    assert!(figures.wait(LONG).success(), "{}", figures.stderr());
    stop(&mut export);
    stop(&mut import);
    stop(&mut downsampler);
    stop(&mut reservoir);
    let exported = stop(&mut export_p);
    assert!(
        exported
            .contains("locations 300 messages (0 gaps, 0 missing, 0 refused); 0 unacknowledged"),
        "{exported}"
    );
    let imported = stop(&mut import_p);
    assert!(
        imported.contains("locations 300 messages (0 gaps, 0 missing, 0 refused)"),
        "{imported}"
    );
    stop(&mut recorder_b);
    stop(&mut recorder_c);
    // C recorded B's predictions, bit for bit, with B's stream identity.
    let read = |p: &Path| {
        Recording::open(p)
            .unwrap()
            .read(&topic::prediction(echoloc_schemas::Task::Locations))
            .unwrap()
    };
    let (on_b, on_c) = (read(&out_b), read(&out_c));
    assert_eq!(on_b.len(), 300);
    assert_eq!(on_c, on_b);
    // The independent client decoded the same predictions from the same bytes.
    assert!(client.wait(LONG).success(), "{}", client.stderr());
    let decoded: Vec<serde_json::Value> = client
        .stdout()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    assert_eq!(decoded.len(), 300);
    for (v, p) in decoded.iter().zip(&on_b) {
        assert_eq!(v["seq"].as_u64(), Some(p.seq));
        assert_eq!(v["frame_seq"].as_u64(), Some(p.frame_seq));
        assert_eq!(v["winner"].as_i64(), Some(i64::from(p.winner)));
        let scores: Vec<f32> = v["scores"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(scores, p.scores.to_vec(), "seq {}", p.seq);
    }
    let docs: Vec<serde_json::Value> = figures
        .stdout()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let doc = |via: &str, key: &str| {
        docs.iter()
            .find(|d| d["via"] == via && d["key"] == key)
            .map(|d| d["doc"].clone())
            .unwrap_or_else(|| panic!("no {via} of {key} in {docs:?}"))
    };
    // B's figures, put and answered: its predictions scored against the truth B recorded,
    // every raw frame each covers (counted here from the recording, not by echoloc's scorer).
    let truth: std::collections::HashMap<u64, Truth> = Recording::open(&out_b)
        .unwrap()
        .read::<Truth>(&topic::truth())
        .unwrap()
        .into_iter()
        .map(|t| (t.seq, t))
        .collect();
    // The exporter scores from the first truth it took (it may join after the first frames):
    // every frame from there on, none before.
    let a = doc("put", "echoloc/pred-1/accuracy/locations");
    assert_eq!(
        (a["truth"]["gaps"].as_u64(), a["truth"]["missing"].as_u64()),
        (Some(0), Some(0)),
        "{a}"
    );
    println!("B's figures of the locations: {a}");
    let first = a["truth"]["first_seq"].as_u64().expect("truth taken");
    assert!(
        first < 3000,
        "no truth taken during the run: from frame {first} on"
    );
    let mut right = Vec::new();
    for p in &on_b {
        for seq in
            (p.frame_seq + 1 - u64::from(p.frames_covered)..=p.frame_seq).filter(|s| *s >= first)
        {
            right.push(truth[&seq].location == p.winner);
        }
    }
    let scored = right.len() as u64;
    let correct = right.iter().filter(|r| **r).count() as u64;
    let recent = &right[right.len().saturating_sub(1000)..];
    let recent = recent.iter().filter(|r| **r).count() as f64 / recent.len() as f64;
    for via in ["put", "get"] {
        let a = doc(via, "echoloc/pred-1/accuracy/locations");
        assert_eq!(a["predictions"], 300, "{a}");
        assert_eq!(
            (a["scored"].as_u64(), a["unscored"].as_u64()),
            (Some(scored), Some(3000 - scored)),
            "{a}"
        );
        assert_eq!(a["correct"].as_u64(), Some(correct), "{a}");
        assert_eq!(a["accuracy"].as_f64(), Some(correct as f64 / scored as f64));
        assert_eq!(a["recent_accuracy"].as_f64(), Some(recent), "{a}");
        assert_eq!(a["gaps"], 0);
        assert_eq!(a["task"], "locations");
        // Started by hand: no supervisor's word on the services.
        let h = doc(via, "echoloc/pred-1/health");
        assert_eq!(h["supervisor"], "none", "{h}");
    }
}

#[test]
fn the_figures_go_out_while_a_lossless_put_waits_for_its_importer() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model(dir.path());
    let (b, c) = (Prefix::new("zenoh_held_b"), Prefix::new("zenoh_held_c"));
    // B: a lossless run, its predictions' exporter; C: their importer, which is then stopped.
    let mut recorder = start_recorder(&b, &dir.path().join("b.mcap"), &[]);
    let (mut downsampler, mut reservoir, mut export_p, ep_b) =
        inference_exporting_predictions(&b, &model, "held-1");
    let mut import_p = bridge(
        &c,
        "import",
        "held-1",
        &["--connect", &ep_b],
        &["--prediction", "locations", "--min-subscribers", "0"],
    );
    // Its frames wait for the downsampler and the recorder, its truth for the recorder.
    let mut sim = Proc::spawn(sim(
        &b,
        &[
            "--world",
            "p2",
            "--frames",
            "1000000",
            "--seed",
            "12",
            "--delivery",
            "lossless",
            "--min-subscribers",
            "2",
            "--min-truth-subscribers",
            "1",
        ],
    ));
    wait_until("predictions through the importer", LONG, || {
        sent(&c, "zenoh-import", "echoloc/prediction/locations") >= 50
    });
    // The importer stops acknowledging: the exporter's puts wait (at most 8 unacknowledged),
    // and its figures still go out every second.
    send_signal(import_p.pid(), libc::SIGSTOP);
    let mut count = Command::new(python());
    count
        .arg(root().join("tests/zenoh_figures.py"))
        .args([&ep_b, "held-1", "--count-health", "4"]);
    let (st, out, err) = run(count, LONG);
    send_signal(import_p.pid(), libc::SIGCONT);
    assert!(st.success(), "{err}");
    let counted: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!(
        counted["health_puts"].as_u64().unwrap() >= 3,
        "the health stopped while the exporter waited: {counted}"
    );
    stop(&mut sim);
    for p in [
        &mut downsampler,
        &mut reservoir,
        &mut export_p,
        &mut import_p,
        &mut recorder,
    ] {
        p.signal(libc::SIGINT);
        p.wait(Duration::from_secs(60));
    }
}
