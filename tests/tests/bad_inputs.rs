//! Every parser of outside input against many damaged copies of a good input (truncated at
//! many points, bits flipped, bytes overwritten; seeded, so the same cases every run): none may
//! panic, every error names the file, and whatever is accepted is what was written (never a
//! silently different model or stream). Then the committed corpus of bad files
//! (`tests/corpus`, see its README) through the binaries: exit code 1, the file named, no panic.

use echoloc_schemas::recording::RecordingOptions;
use echoloc_schemas::{topic, SensorFrame, Truth};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

mod util;

/// Damaged copies of `good`: truncations at `cuts` points (every length near the start, then
/// spread over the file), `flips` single-bit flips and `runs` overwritten byte runs, seeded.
fn damaged(
    good: &[u8],
    cuts: usize,
    flips: usize,
    runs: usize,
    seed: u64,
) -> Vec<(String, Vec<u8>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::new();
    let n = good.len();
    let mut lengths: Vec<usize> = (0..cuts.min(n).min(16)).collect();
    lengths.extend((0..cuts).map(|k| k * n / cuts.max(1)));
    lengths.push(n.saturating_sub(1));
    lengths.sort();
    lengths.dedup();
    for len in lengths.into_iter().filter(|l| *l < n) {
        out.push((
            format!("truncated to {len} of {n} bytes"),
            good[..len].to_vec(),
        ));
    }
    for _ in 0..flips {
        let (at, bit) = (rng.random_range(0..n), rng.random_range(0..8));
        let mut b = good.to_vec();
        b[at] ^= 1 << bit;
        out.push((format!("bit {bit} of byte {at} flipped"), b));
    }
    for _ in 0..runs {
        let at = rng.random_range(0..n);
        let len = rng.random_range(1..=64).min(n - at);
        let mut b = good.to_vec();
        let fill: u8 = rng.random();
        b[at..at + len].fill(fill);
        out.push((format!("bytes {at}..{} set to {fill:#04x}", at + len), b));
    }
    out
}

/// Runs `parse` on each case written to `path`: it must not panic, and an error must name the
/// file; `accepted(value)` judges what it returns when it succeeds. Returns (cases, refused).
fn fuzz<T, E: std::fmt::Display>(
    what: &str,
    path: &Path,
    cases: &[(String, Vec<u8>)],
    parse: impl Fn(&Path) -> Result<T, E>,
    accepted: impl Fn(&T) -> Result<(), String>,
) -> (usize, usize) {
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let mut refused = 0;
    for (case, bytes) in cases {
        std::fs::write(path, bytes).unwrap();
        match catch_unwind(AssertUnwindSafe(|| parse(path))) {
            Err(_) => panic!("{what}: {case}: the parser panicked"),
            Ok(Err(e)) => {
                let e = e.to_string();
                assert!(
                    e.contains(&name),
                    "{what}: {case}: the error does not name the file: {e}"
                );
                refused += 1;
            }
            Ok(Ok(v)) => {
                if let Err(why) = accepted(&v) {
                    panic!("{what}: {case}: accepted, but {why}");
                }
            }
        }
    }
    println!(
        "{what}: {} damaged cases, {refused} refused, the rest read as written",
        cases.len()
    );
    (cases.len(), refused)
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A small rooms model of p2 (`neurons` neurons), as this build saves it. (A clone has no
/// trained models: `up` makes them.)
fn small_model(neurons: usize) -> echoloc_reservoir::model::Model {
    use echoloc_reservoir::esn::{Reservoir, ReservoirConfig};
    use echoloc_reservoir::model::{Model, Normalizer};
    use echoloc_reservoir::readout::Readout;
    let n = neurons;
    Model {
        task: echoloc_schemas::Task::Rooms,
        d_t: 20,
        class_names: ["1", "2", "3", "4"].map(String::from).to_vec(),
        allow_none: false,
        reservoir: Reservoir::build(&ReservoirConfig {
            neurons: n,
            ..Default::default()
        })
        .unwrap(),
        readout: Readout::from_weights(
            n,
            4,
            (0..4 * (n + 1)).map(|i| (i % 5) as f32 * 0.1).collect(),
        )
        .unwrap(),
        normalizer: Normalizer {
            mean: vec![0.0; 10],
            std: vec![1.0; 10],
        },
        robot: echoloc_schemas::Robot::epuck(0.15).unwrap(),
        provenance: [("world".to_string(), "p2".to_string())].into(),
    }
}

#[test]
fn a_damaged_model_file_is_refused_or_is_the_model_that_was_written() {
    let dir = tempfile::tempdir().unwrap();
    let original = small_model(200);
    let good_path = dir.path().join("good.safetensors");
    original.save(&good_path).unwrap();
    let good = std::fs::read(&good_path).unwrap();
    let cases = damaged(&good, 64, 400, 60, 1);
    let (n, refused) = fuzz(
        "model loader",
        &dir.path().join("damaged.safetensors"),
        &cases,
        echoloc_reservoir::model::Model::load,
        |m| {
            (*m == original)
                .then_some(())
                .ok_or("as another model".into())
        },
    );
    // Flips in a model's bytes all change something the checksum covers.
    assert!(refused * 100 >= n * 99, "{refused} of {n} refused");
}

/// A small recording: `count` frames and their truth, in 2 KiB chunks (many of them).
fn small_recording(path: &Path, count: u64) -> (Vec<SensorFrame>, Vec<Truth>) {
    let mut w = RecordingOptions::new()
        .chunk_size(2048)
        .create(path)
        .unwrap();
    let (s, t) = (
        w.channel(&topic::sensors()).unwrap(),
        w.channel(&topic::truth()).unwrap(),
    );
    w.write_robot(&echoloc_schemas::Robot::epuck(0.15).unwrap())
        .unwrap();
    let (mut frames, mut truth) = (Vec::new(), Vec::new());
    for seq in 0..count {
        let proximity: [f32; 8] =
            std::array::from_fn(|k| ((seq * 7 + k as u64) % 23) as f32 * 100.0);
        let f = SensorFrame::new(
            seq,
            (seq + 1) * 64_000_000,
            &proximity,
            &[(seq % 5) as f32, -((seq % 3) as f32)],
        );
        let tr = Truth {
            seq,
            stamp_ns: f.stamp_ns,
            x: seq as f64 * 1e-3,
            location: (seq / 30) as i32,
            room: (seq / 100) as i32,
            event: -1,
            ..Default::default()
        };
        w.write(s, &f).unwrap();
        w.write(t, &tr).unwrap();
        frames.push(f);
        truth.push(tr);
    }
    w.finish().unwrap();
    (frames, truth)
}

/// Each message read must be the one written with its seq.
fn as_written<T: PartialEq + Copy + std::fmt::Debug>(
    read: &[T],
    written: &[T],
    seq: impl Fn(&T) -> u64,
) -> Result<(), String> {
    for m in read {
        match written.get(seq(m) as usize) {
            Some(w) if w == m => {}
            _ => return Err(format!("{m:?} was never written")),
        }
    }
    Ok(())
}

#[test]
fn a_damaged_recording_is_refused_or_reads_back_only_what_was_written() {
    let dir = tempfile::tempdir().unwrap();
    let good_path = dir.path().join("good.mcap");
    let (frames, truth) = small_recording(&good_path, 300);
    let good = std::fs::read(&good_path).unwrap();
    let cases = damaged(&good, 96, 400, 60, 2);
    let path = dir.path().join("damaged.mcap");
    use echoloc_schemas::recording::Recording;
    // The reader every consumer shares (replay opens it the same way, then checks it).
    fuzz(
        "recording reader",
        &path,
        &cases,
        |p| {
            let rec = Recording::open(p)?.settled()?;
            Ok::<_, echoloc_schemas::recording::RecordingError>((
                rec.read(&topic::sensors())?,
                rec.read(&topic::truth())?,
            ))
        },
        |(f, t)| {
            as_written(f, &frames, |m| m.seq)?;
            as_written(t, &truth, |m| m.seq)
        },
    );
    fuzz(
        "replay's loader",
        &path,
        &cases,
        |p| echoloc_replay::load(&echoloc_replay::Settings::new(p)),
        |(f, t, _, _, _)| {
            as_written(f, &frames, |m| m.seq)?;
            as_written(t, &truth, |m| m.seq)
        },
    );
    fuzz(
        "trainer's loader",
        &path,
        &cases,
        echoloc_trainer::data::load,
        |s| {
            as_written(&s.frames, &frames, |m| m.seq)?;
            as_written(&s.truth, &truth, |m| m.seq)
        },
    );
}

/// Text files: truncations, flipped bits (which may leave invalid UTF-8) and overwritten runs.
/// Any text may be a valid file of other values; what matters is no panic and a named file.
fn fuzz_text<T, E: std::fmt::Display>(
    what: &str,
    good: &Path,
    name: &str,
    seed: u64,
    parse: impl Fn(&Path) -> Result<T, E>,
) {
    let dir = tempfile::tempdir().unwrap();
    let cases = damaged(&std::fs::read(good).unwrap(), 64, 300, 60, seed);
    // Beside the original's neighbours (an MJCF a world names, say), so only the text differs.
    let path = good.parent().unwrap().join(name);
    let _cleanup = RemoveOnDrop(path.clone());
    fuzz(what, &path, &cases, parse, |_| Ok(()));
    drop(dir);
}

/// Removes a file when dropped (also when a check fails).
struct RemoveOnDrop(PathBuf);
impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

#[test]
fn damaged_worlds_and_configs_are_refused_naming_the_file_never_a_panic() {
    let worlds = repo().join("services/sim/worlds");
    fuzz_text(
        "world loader",
        &worlds.join("p2.toml"),
        "fuzz-p2.toml",
        3,
        |p| echoloc_world::World::load(p),
    );
    let root = repo();
    fuzz_text(
        "pipeline config",
        &root.join("deploy/sim.toml"),
        "fuzz-pipeline.toml",
        4,
        |p| echoloc_pipeline::config::Config::load(p, &root),
    );
}

#[test]
fn the_bridges_decoders_take_any_bytes_without_a_panic() {
    use echoloc_epuck_bridge::protocol::*;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut decoded = [0usize; 4];
    for _ in 0..20_000 {
        let len = rng.random_range(0..40);
        let v: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        decoded[0] += usize::from(parse_wifi_command(&v).is_some());
        decoded[1] += usize::from(parse_sercom_request(&v).is_some());
        let mut p = [0u8; SENSORS_LEN];
        rng.fill(&mut p[..]);
        decoded[2] += usize::from(parse_sensors_payload(&p).is_some());
        let mut r = [0u8; SERCOM_REPLY_LEN];
        rng.fill(&mut r[..]);
        decoded[3] += usize::from(parse_sercom_reply(&r).is_some());
    }
    println!("bridge decoders: 4 × 20,000 random inputs, decoded {decoded:?}");
    // Round trips of what the encoders make still decode to what was encoded.
    for (l, r) in [(0i16, 0i16), (1000, -1000), (-7, 513)] {
        assert_eq!(
            parse_wifi_command(&wifi_command(l, r)).map(|c| (c.1, c.2)),
            Some((l, r))
        );
    }
}

/// The committed corpus through the binaries (see tests/corpus/README.md for what each file is).
#[test]
fn the_committed_bad_files_are_refused_by_the_binaries_with_exit_1_and_the_file_named() {
    let corpus = repo().join("tests/corpus");
    let bin = util::bin("trainer").parent().unwrap().to_path_buf();
    let dir = tempfile::tempdir().unwrap();
    let good_model = dir.path().join("good.safetensors");
    small_model(16).save(&good_model).unwrap();
    let good_rec = dir.path().join("good.mcap");
    small_recording(&good_rec, 300);
    let mut checked = 0;
    let mut entries: Vec<_> = std::fs::read_dir(&corpus)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    entries.sort();
    for path in entries {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let args: Vec<String> = match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors") => vec![
                "trainer".into(),
                "eval".into(),
                path.display().to_string(),
                good_rec.display().to_string(),
            ],
            Some("mcap") => vec![
                "trainer".into(),
                "eval".into(),
                good_model.display().to_string(),
                path.display().to_string(),
            ],
            Some("toml") if name.starts_with("world-") => vec![
                "epuck-sim".into(),
                "--world".into(),
                path.display().to_string(),
                "--no-bus".into(),
                "--frames".into(),
                "1".into(),
            ],
            Some("toml") => vec![
                "pipeline".into(),
                "--root".into(),
                repo().display().to_string(),
                "status".into(),
                path.display().to_string(),
            ],
            _ => continue,
        };
        let out = std::process::Command::new(bin.join(&args[0]))
            .args(&args[1..])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name}: {args:?}: {err}");
        assert!(
            err.contains(&name),
            "{name}: the error does not name it: {err}"
        );
        assert!(!err.contains("panicked"), "{name}: {err}");
        checked += 1;
    }
    assert!(checked >= 8, "only {checked} corpus files");
}

/// Writes `tests/corpus` (run by hand when a format changes: `cargo test --release -p
/// echoloc-tests --test bad_inputs -- --ignored make_corpus`); the files are committed.
#[test]
#[ignore]
fn make_corpus() {
    let corpus = repo().join("tests/corpus");
    std::fs::create_dir_all(&corpus).unwrap();
    let write = |name: &str, bytes: &[u8]| std::fs::write(corpus.join(name), bytes).unwrap();
    let model = small_model(16);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.safetensors");
    model.save(&p).unwrap();
    let good = std::fs::read(&p).unwrap();
    write("model-truncated.safetensors", &good[..good.len() / 2]);
    let mut flipped = good.clone();
    let n = flipped.len();
    flipped[n - 40] ^= 0x10; // in the last tensor's data
    write("model-flipped.safetensors", &flipped);
    write(
        "model-not-safetensors.safetensors",
        b"echoloc model? no: plain text\n",
    );
    write("model-header-only.safetensors", &good[..8]);
    // A recording: truncated inside its header, a flipped bit in its first chunk, garbage.
    let r = dir.path().join("r.mcap");
    small_recording(&r, 40); // a few chunks: a small fixture
    let rec = std::fs::read(&r).unwrap();
    write("recording-truncated.mcap", &rec[..40]);
    let mut rf = rec.clone();
    rf[200] ^= 0x04;
    write("recording-flipped.mcap", &rf);
    write("recording-not-mcap.mcap", b"\x89MCAP0\r\nnot really");
}
