//! What the Zenoh hop costs (prints figures, asserts nothing): `cargo bench -p
//! echoloc-zenoh-bridge --bench hop` (or `deploy/bench-bridge`).
//!
//! This process is the robot's source on prefix A: it publishes e-puck frames through
//! `SourcePublisher`, as the simulator does, and notes when it sent each. It subscribes to
//! `echoloc/sensors` on A (the local path: one iceoryx2 hop) and on B, which is joined to A only
//! by `zenoh-bridge export` (on A) and `zenoh-bridge import` (on B) over TCP on localhost (the
//! bridged path: iceoryx2 → exporter → Zenoh → importer → iceoryx2). For each frame: sent → seen
//! on A, and sent → seen on B; the hop's added latency is their difference.
//!
//! Phases: live at the e-puck's rate (15.6 frames/s, with the bridges' CPU use), live at
//! 500 frames/s, and lossless unpaced (the highest lossless rate through the bridge).

use echoloc_schemas::bus::{self, Delivery, SubscribeFrom};
use echoloc_schemas::source::{SourcePublisher, SourceSpec};
use echoloc_schemas::{shm, topic, Robot, SensorFrame};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_zenoh-bridge");

struct Phase {
    name: &'static str,
    delivery: Delivery,
    frames: u64,
    /// None: unpaced.
    period: Option<Duration>,
}

/// Receive times (Unix ns) by seq on `prefix`, until `frames` or `deadline`.
fn watch(prefix: String, frames: u64, deadline: Duration) -> std::thread::JoinHandle<Vec<u64>> {
    std::thread::spawn(move || {
        let config = bus::config(Some(&prefix)).unwrap();
        let node = bus::node(&config, "bench-watch").unwrap();
        let ch = topic::sensors()
            .open_when_created(&node, Duration::from_secs(60))
            .unwrap();
        let sub = ch.subscriber(SubscribeFrom::Start).unwrap();
        let mut seen = vec![0u64; frames as usize];
        let mut n = 0;
        let start = Instant::now();
        while n < frames && start.elapsed() < deadline {
            let got = sub
                .drain(|f: &SensorFrame, _| {
                    let now = shm::unix_ns();
                    if let Some(s) = seen.get_mut(f.seq as usize) {
                        if *s == 0 {
                            *s = now;
                            n += 1;
                        }
                    }
                    Ok::<(), bus::BusError>(())
                })
                .unwrap();
            if got == 0 {
                // A short spin: the figure is the transport's, not a wake-up's.
                std::thread::sleep(Duration::from_micros(20));
            }
        }
        seen
    })
}

fn cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    // utime and stime: fields 14 and 15 of stat(5), 12 and 13 after the name.
    f.get(11).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0)
        + f.get(12).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0)
}

fn quantiles(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.99), *v.last().unwrap())
}

fn spawn(args: &[&str]) -> Child {
    Command::new(BIN)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn stop(mut c: Child) {
    // SAFETY: kill(2) with the pid of a child this process started and has not reaped.
    unsafe { libc::kill(c.id() as i32, libc::SIGINT) };
    let _ = c.wait();
}

/// A port free on localhost now and below the kernel's ephemeral range, so that no socket the
/// kernel numbers (an outgoing connection's source port) takes it before the exporter binds it.
fn quiet_port() -> u16 {
    let low: u16 = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(32768);
    let start = 20_000 + (std::process::id() % 5_000) as u16;
    (start..low)
        .find(|&p| std::net::TcpListener::bind(("127.0.0.1", p)).is_ok())
        .expect("a free port below the ephemeral range")
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("hop: bench");
        return;
    }
    let robot = Robot::epuck(0.15).unwrap();
    let phases = [
        Phase {
            name: "live, 15.6 frames/s (the e-puck's rate), 20 s",
            delivery: Delivery::Live,
            frames: 312,
            period: Some(Duration::from_millis(64)),
        },
        Phase {
            name: "live, 500 frames/s, 10 s",
            delivery: Delivery::Live,
            frames: 5000,
            period: Some(Duration::from_millis(2)),
        },
        Phase {
            name: "lossless, unpaced, 40,000 frames",
            delivery: Delivery::Lossless,
            frames: 40_000,
            period: None,
        },
    ];
    let ticks_per_s = 100.0; // sysconf(_SC_CLK_TCK) on Linux
    for (k, phase) in phases.iter().enumerate() {
        let (a, b) = (
            format!("benchhopa{}x{k}_", std::process::id()),
            format!("benchhopb{}x{k}_", std::process::id()),
        );
        let ep = format!("tcp/127.0.0.1:{}", quiet_port());
        let config = bus::config(Some(&a)).unwrap();
        let node = bus::node(&config, "bench-source").unwrap();
        let lossless = phase.delivery == Delivery::Lossless;
        let mut out = SourcePublisher::open(
            &config,
            &node,
            SourceSpec {
                service: "bench-source",
                robot: &robot,
                run_info: vec![("source", "bench".into())],
                fingerprint: k as u64,
                delivery: phase.delivery,
                truth: false,
                bodies: false,
                // Lossless: A's watcher and the exporter.
                min_subscribers: if lossless { 2 } else { 0 },
                min_truth_subscribers: 0,
                stall_timeout: Duration::from_secs(30),
                first_seq: (0, 0),
                stream_id: None,
            },
        )
        .unwrap();
        let deadline = Duration::from_secs(600);
        let seen_a = watch(a.clone(), phase.frames, deadline);
        let seen_b = watch(b.clone(), phase.frames, deadline);
        let export = spawn(&[
            "export",
            "--robot-id",
            "bench-1",
            "--no-truth",
            "--listen",
            &ep,
            "--iox-prefix",
            &a,
        ]);
        let import = spawn(&[
            "import",
            "--robot-id",
            "bench-1",
            "--no-truth",
            "--connect",
            &ep,
            "--min-subscribers",
            "1",
            "--iox-prefix",
            &b,
        ]);
        // Both watchers and the importer's subscription are there before the first frame: live,
        // the importer is ready once its progress record says it runs.
        let ready = Instant::now();
        loop {
            let b_cfg = bus::config(Some(&b)).unwrap();
            let running = echoloc_schemas::progress::Reader::open(&b_cfg, "zenoh-import")
                .ok()
                .flatten()
                .and_then(|r| r.snapshot())
                .is_some_and(|s| s.phase == Some(echoloc_schemas::progress::Phase::Running));
            let a_subs = out.record().path().exists();
            if running && a_subs {
                break;
            }
            assert!(
                ready.elapsed() < Duration::from_secs(60),
                "the importer did not start"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        // The importer declares its Zenoh subscription just before it runs: a moment for the
        // declaration to reach the exporter (live; lossless waits for it by itself).
        std::thread::sleep(Duration::from_millis(500));
        assert!(out.wait_declared(&node, Duration::from_secs(60)).unwrap());
        let cpu0 = (cpu_ticks(export.id()), cpu_ticks(import.id()));
        let mut sent = vec![0u64; phase.frames as usize];
        let t0 = Instant::now();
        for seq in 0..phase.frames {
            if let Some(p) = phase.period {
                let due = t0 + p * seq as u32;
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
            }
            let f = SensorFrame::new(seq, (seq + 1) * 64_000_000, &[0.01; 8], &[1.0, -1.0]);
            sent[seq as usize] = shm::unix_ns();
            assert!(out.publish(&f, &[], &[]).unwrap());
        }
        let a_seen = seen_a.join().unwrap();
        let b_seen = seen_b.join().unwrap();
        let wall = t0.elapsed().as_secs_f64();
        let cpu1 = (cpu_ticks(export.id()), cpu_ticks(import.id()));
        out.finish(false).unwrap();
        stop(import);
        stop(export);
        echoloc_pipeline::supervisor::remove_prefix_files(&a);
        echoloc_pipeline::supervisor::remove_prefix_files(&b);

        println!("== {}", phase.name);
        let got_b = b_seen.iter().filter(|&&t| t > 0).count();
        let ms = |later: &[u64]| -> Vec<f64> {
            later
                .iter()
                .zip(&sent)
                .filter(|(l, _)| **l > 0)
                .map(|(l, s)| (*l as f64 - *s as f64) * 1e-6)
                .collect()
        };
        let (la, lb) = (ms(&a_seen), ms(&b_seen));
        let added: Vec<f64> = a_seen
            .iter()
            .zip(&b_seen)
            .filter(|(a, b)| **a > 0 && **b > 0)
            .map(|(a, b)| (*b as f64 - *a as f64) * 1e-6)
            .collect();
        if phase.period.is_some() {
            let (a50, a99, amax) = quantiles(la);
            let (b50, b99, bmax) = quantiles(lb);
            let (d50, d99, _) = quantiles(added);
            println!("  sent → seen, ms        p50      p99      max");
            println!("  local (iceoryx2)   {a50:8.3} {a99:8.3} {amax:8.3}");
            println!("  through the bridge {b50:8.3} {b99:8.3} {bmax:8.3}");
            println!(
                "  the hop adds        {d50:8.3} {d99:8.3}   (per frame: seen on B − seen on A)"
            );
            println!(
                "  ratio, bridge / local: p50 {:.0}x, p99 {:.0}x",
                b50 / a50.max(1e-6),
                b99 / a99.max(1e-6)
            );
        } else {
            let last_b = b_seen.iter().copied().max().unwrap_or(0);
            let first = sent[0];
            let span = (last_b.saturating_sub(first)) as f64 * 1e-9;
            let last_a = a_seen.iter().copied().max().unwrap_or(0);
            let span_a = (last_a.saturating_sub(first)) as f64 * 1e-9;
            println!(
                "  {} frames on B in {span:.2} s: {:.0} frames/s through the bridge, lossless \
                 ({} missing)",
                got_b,
                got_b as f64 / span,
                phase.frames as usize - got_b
            );
            println!(
                "  (the publisher alone, held by the slowest consumer: A's watcher saw them all \
                 in {span_a:.2} s)"
            );
        }
        println!(
            "  frames seen on B: {got_b} of {}; wall {wall:.1} s",
            phase.frames
        );
        let cpu = |t1: u64, t0: u64| (t1 - t0) as f64 / ticks_per_s / wall * 100.0;
        println!(
            "  CPU, % of one core: exporter {:.2}, importer {:.2} (both: {:.2} per robot)",
            cpu(cpu1.0, cpu0.0),
            cpu(cpu1.1, cpu0.1),
            cpu(cpu1.0, cpu0.0) + cpu(cpu1.1, cpu0.1)
        );
    }
}
