//! The trainer on a real simulated recording: `deploy/record` then `trainer` as processes.

mod util;

use std::process::Command;
use std::time::Duration;
use util::*;

const MINUTES: Duration = Duration::from_secs(300);

#[test]
fn a_rooms_model_trained_on_a_short_p2_recording_is_well_above_chance() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("p2.mcap");
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args(["--world", "p2", "--frames", "20000", "--seed", "5", "--out"])
        .arg(&rec);
    let (status, _, stderr) = run(cmd, MINUTES);
    assert!(status.success(), "{stderr}");

    let out = dir.path().join("models");
    let mut cmd = Command::new(bin("trainer"));
    cmd.args([
        "train",
        "--task",
        "rooms",
        "--reservoirs",
        "3",
        "--neurons",
        "400",
        "--out-dir",
    ])
    .arg(&out)
    .arg(&rec);
    let (status, stdout, stderr) = run(cmd, MINUTES);
    assert!(status.success(), "{stderr}");
    assert!(stdout.contains("rooms: train"), "{stdout}");

    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("rooms-report.json")).unwrap())
            .unwrap();
    let test = report["test"]["mean"].as_f64().unwrap();
    let chance = report["majority_baseline"].as_f64().unwrap();
    assert_eq!(report["raw_frames"], 20000);
    assert_eq!(report["reservoirs"].as_array().unwrap().len(), 3);
    // Held-out folds: far above always answering the most frequent room.
    assert!(test > chance + 0.15, "test {test} vs chance {chance}");
    assert!(std::fs::read_to_string(out.join("rooms-report.md"))
        .unwrap()
        .contains("## Per class"));

    // The saved model scores a recording through the streaming predictor.
    let mut cmd = Command::new(bin("trainer"));
    cmd.arg("eval").arg(out.join("rooms.safetensors")).arg(&rec);
    let (status, stdout, stderr) = run(cmd, MINUTES);
    assert!(status.success(), "{stderr}");
    assert!(stdout.contains("of 20000 raw frames right"), "{stdout}");
}

#[test]
fn impossible_settings_are_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("models");
    // Exit 1: a value the settings refuse; exit 2: one the command line cannot parse (clap's
    // usage error, as for any typed flag).
    for (args, needle, code) in [
        (vec!["--task", "rooms", "--d-t", "0"], "d-t", 1),
        (
            vec!["--task", "rooms", "--leak-rates", "0.5,1.5"],
            "leak-rates: 1.5",
            1,
        ),
        (vec!["--task", "rooms", "--lambdas=-1"], "lambdas: -1", 1),
        (
            vec!["--task", "rooms", "--band-rates", "0.01,0.9,0"],
            "band-rates: 0.9 for a pool of leak rate 0.8",
            1,
        ),
        (vec![], "task: missing", 1),
        (vec!["--task", "walls"], "'walls' for '--task <TASK>'", 2),
        (
            vec!["--task", "rooms", "--readout", "qr"],
            "'qr' for '--readout",
            2,
        ),
    ] {
        let mut cmd = Command::new(bin("trainer"));
        cmd.arg("train")
            .args(&args)
            .arg("--out-dir")
            .arg(&out)
            .arg("/nonexistent.mcap");
        let (status, _, stderr) = run(cmd, MINUTES);
        assert_eq!(status.code(), Some(code), "{stderr}");
        assert!(stderr.contains(needle), "expected {needle:?} in {stderr}");
        assert!(!out.exists());
    }
    let mut cmd = Command::new(bin("trainer"));
    cmd.args([
        "eval",
        "/nonexistent/model.safetensors",
        "/nonexistent.mcap",
    ]);
    let (status, _, stderr) = run(cmd, MINUTES);
    assert_eq!(status.code(), Some(1));
    assert!(
        stderr.contains("/nonexistent/model.safetensors"),
        "{stderr}"
    );
}

/// A copy of built-in world `world`'s files in `into` (its metadata file with `extra`
/// appended); the path of its metadata file.
fn world_copy(world: &str, into: &std::path::Path, extra: &str) -> std::path::PathBuf {
    let files = echoloc_world::load_reference(world)
        .unwrap()
        .files()
        .unwrap();
    for (i, f) in files.iter().enumerate() {
        let p = into.join(&f.name);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        let mut data = f.data.clone();
        if i == 0 {
            data.extend_from_slice(extra.as_bytes());
        }
        std::fs::write(&p, data).unwrap();
    }
    into.join(&files[0].name)
}

fn record(world: &str, seed: &str, out: &std::path::Path) {
    let mut cmd = Command::new(root().join("deploy/record"));
    cmd.args([
        "--world", world, "--frames", "2000", "--seed", seed, "--out",
    ])
    .arg(out);
    let (status, _, stderr) = run(cmd, MINUTES);
    assert!(status.success(), "{stderr}");
}

#[test]
fn a_world_given_by_path_is_the_world_of_its_files_and_a_changed_one_is_told_apart() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let by_path = world_copy("p1", &d.join("mine"), "");
    let by_path = by_path.to_str().unwrap();
    let changed = world_copy("p1", &d.join("changed"), "\n# a wall moved\n");
    let (a, b, c, e) = (
        d.join("a.mcap"),
        d.join("b.mcap"),
        d.join("c.mcap"),
        d.join("e.mcap"),
    );
    record(by_path, "3", &a);
    record(by_path, "4", &b);
    record("p1", "5", &c);
    record(changed.to_str().unwrap(), "6", &e);
    let out = d.join("models");
    let mut cmd = Command::new(bin("trainer"));
    cmd.args([
        "train",
        "--task",
        "rooms",
        "--reservoirs",
        "1",
        "--neurons",
        "100",
        "--d-t",
        "10",
        "--readout",
        "ridge",
        "--world",
        by_path,
        "--out-dir",
    ])
    .arg(&out)
    .arg(&a);
    let (status, _, stderr) = run(cmd, MINUTES);
    assert!(status.success(), "{stderr}");
    let model = out.join("rooms.safetensors");
    let eval = |rec: &std::path::Path| {
        let mut cmd = Command::new(bin("trainer"));
        cmd.arg("eval").arg(&model).arg(rec);
        run(cmd, MINUTES)
    };
    // Another recording of the same files by the same path, and the built-in p1 by its name:
    // the world the model was trained in.
    for rec in [&b, &c] {
        let (status, stdout, stderr) = eval(rec);
        assert!(status.success(), "{}: {stderr}", rec.display());
        assert!(stdout.contains("of 2000 raw frames right"), "{stdout}");
    }
    // The same name over other files: told apart, by name.
    let (status, _, stderr) = eval(&e);
    assert!(!status.success());
    assert!(
        stderr.contains("world 'p1' whose files differ") && stderr.contains("e.mcap"),
        "{stderr}"
    );
    // Training takes recordings of one world by any path, and not two worlds of one name.
    let train = |recs: &[&std::path::Path]| {
        let mut cmd = Command::new(bin("trainer"));
        cmd.args([
            "train",
            "--task",
            "rooms",
            "--reservoirs",
            "1",
            "--neurons",
            "50",
            "--d-t",
            "10",
            "--readout",
            "ridge",
            "--out-dir",
        ])
        .arg(d.join("models2"))
        .args(recs);
        run(cmd, MINUTES)
    };
    let (status, _, stderr) = train(&[&a, &c]);
    assert!(status.success(), "{stderr}");
    let (status, _, stderr) = train(&[&a, &e]);
    assert!(!status.success());
    assert!(stderr.contains("the same name, other files"), "{stderr}");
}
