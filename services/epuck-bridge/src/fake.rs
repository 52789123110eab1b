//! A fake e-puck2 for tests and for trying the bridge without a robot: a TCP server speaking the
//! Wi-Fi protocol, or a pseudo-terminal speaking advanced sercom, byte for byte, answering each
//! request with the next reading of a synthetic sequence, with faults on demand. It logs every
//! answer it sent in full, so that a test can check the bridge published exactly those.

use crate::protocol::{self, Reading};
use nix::fcntl::OFlag;
use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use nix::pty::{self, PtyMaster};
use nix::sys::termios;
use rand::{Rng, SeedableRng};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::fd::AsFd;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Faults to inject, each counted in answers sent (0: never).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Faults {
    /// Every this many answers, close the connection halfway through the next packet.
    pub drop_every: u64,
    /// Every this many answers, send bytes that frame no packet before it (Wi-Fi).
    pub garbage_every: u64,
    /// Every this many answers, send an image packet nobody asked for (an oversized packet).
    pub image_every: u64,
    /// Every this many answers, send a sensors packet with impossible values (> 4095).
    pub implausible_every: u64,
    /// Every this many answers, that one answer's motor steps jump by [`STEP_JUMP`] (an encoder
    /// glitch, or a crafted packet); the next answer is back on the count.
    pub step_jump_every: u64,
    /// Every this many answers, send only part of the answer (sercom; Wi-Fi drops instead).
    pub short_every: u64,
    /// After this many answers, stop answering (the connection stays open) for `silent_for`.
    pub silent_after: u64,
    /// How long it stays silent.
    pub silent_for: Duration,
}

/// How far the motor steps of a [`Faults::step_jump_every`] answer jump.
pub const STEP_JUMP: i16 = 16_000;

/// One answer the fake robot sent whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sent {
    /// The connection it went on (1 = the first).
    pub connection: u64,
    /// What it said.
    pub reading: Reading,
    /// The wheel speeds (steps/s) of the request it answered.
    pub command: (i16, i16),
}

/// The synthetic world of the fake robot: proximity readings that drift smoothly and randomly
/// (seeded), and encoders that integrate the commanded speeds over the time between two
/// answers, as a robot's wheels turn: the first answer's interval is `period`.
#[derive(Debug)]
pub struct Sequence {
    rng: rand_chacha::ChaCha8Rng,
    level: [f64; 8],
    steps: [f64; 2],
    period: Duration,
    last: Option<std::time::Instant>,
}

impl Sequence {
    /// The sequence of `seed`, its encoders integrating over `period` per answer.
    pub fn new(seed: u64, period: Duration) -> Sequence {
        Sequence {
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
            level: [300.0; 8],
            steps: [0.0; 2],
            period,
            last: None,
        }
    }

    /// The next reading, after the wheels turned at `command` (steps/s) since the last one.
    pub fn next_reading(&mut self, command: (i16, i16)) -> Reading {
        let now = std::time::Instant::now();
        let dt = self
            .last
            .replace(now)
            .map_or(self.period, |then| now.duration_since(then));
        self.next_reading_after(command, dt)
    }

    /// The next reading, after the wheels turned at `command` (steps/s) for `dt`.
    pub fn next_reading_after(&mut self, command: (i16, i16), dt: Duration) -> Reading {
        for l in &mut self.level {
            *l = (*l + self.rng.random_range(-150.0..150.0)).clamp(0.0, 4095.0);
        }
        let dt = dt.as_secs_f64();
        self.steps[0] += command.0 as f64 * dt;
        self.steps[1] += command.1 as f64 * dt;
        Reading {
            proximity: self.level.map(|l| l.round() as u16),
            // the firmware's counters are 16-bit and wrap
            steps: self.steps.map(|s| (s.round() as i64) as i16),
        }
    }
}

/// A running fake robot.
pub struct FakeRobot {
    /// Where the bridge connects: `127.0.0.1:port`, or the pty's path.
    pub address: String,
    sent: Arc<Mutex<Vec<Sent>>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FakeRobot {
    /// Every answer sent whole so far.
    pub fn sent(&self) -> Vec<Sent> {
        self.sent.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Stops serving.
    pub fn stop(mut self) -> Vec<Sent> {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.sent()
    }
}

impl Drop for FakeRobot {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

struct Server {
    seq: Sequence,
    faults: Faults,
    answers: u64,
    connection: u64,
    sent: Arc<Mutex<Vec<Sent>>>,
    stop: Arc<AtomicBool>,
}

impl Server {
    /// A server whose first connection is numbered `connection + 1` (a pty has one, from 1).
    fn new(seed: u64, period: Duration, faults: Faults, connection: u64) -> Server {
        Server {
            seq: Sequence::new(seed, period),
            faults,
            answers: 0,
            connection,
            sent: Arc::new(Mutex::new(Vec::new())),
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    fn log(&self, reading: Reading, command: (i16, i16)) {
        if let Ok(mut s) = self.sent.lock() {
            s.push(Sent {
                connection: self.connection,
                reading,
                command,
            });
        }
    }

    fn due(&self, every: u64) -> bool {
        every > 0 && self.answers > 0 && self.answers.is_multiple_of(every)
    }

    /// The next reading after the wheels turned at `command`, its steps jumped if one is due.
    fn next_reading(&mut self, command: (i16, i16)) -> Reading {
        let mut reading = self.seq.next_reading(command);
        if self.due(self.faults.step_jump_every) {
            reading.steps = [
                reading.steps[0].wrapping_add(STEP_JUMP),
                reading.steps[1].wrapping_sub(STEP_JUMP),
            ];
        }
        reading
    }

    /// Keeps quiet for `silent_for` once `silent_after` answers were sent.
    fn silence(&mut self) {
        if self.faults.silent_after > 0 && self.answers == self.faults.silent_after {
            let until = std::time::Instant::now() + self.faults.silent_for;
            while std::time::Instant::now() < until && !self.stop.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(5));
            }
            self.faults.silent_after = 0;
        }
    }

    /// Serves one Wi-Fi connection until it closes; false to stop serving.
    fn wifi(&mut self, mut stream: TcpStream) -> bool {
        let _ = stream.set_read_timeout(Some(Duration::from_millis(50)));
        let mut buf = Vec::new();
        let mut chunk = [0u8; 256];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.answers);
        loop {
            if self.stop.load(Ordering::SeqCst) {
                return false;
            }
            match stream.read(&mut chunk) {
                Ok(0) => return true,
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    continue
                }
                Err(_) => return true,
            }
            // Bytes before a command header are not a command: skip them.
            while buf.len() >= protocol::COMMAND_LEN {
                if buf[0] != protocol::COMMAND_HEADER {
                    buf.remove(0);
                    continue;
                }
                let cmd: Vec<u8> = buf.drain(..protocol::COMMAND_LEN).collect();
                let Some((flags, left, right)) = protocol::parse_wifi_command(&cmd) else {
                    continue;
                };
                if flags & protocol::REQUEST_SENSORS == 0 {
                    if stream.write_all(&[protocol::EMPTY_HEADER]).is_err() {
                        return true;
                    }
                    continue;
                }
                self.silence();
                let reading = self.next_reading((left, right));
                let packet = protocol::wifi_sensors_packet(&reading);
                let mut out = Vec::new();
                if self.due(self.faults.garbage_every) {
                    // 0x04..=0x7F and 0x81..: never a packet header
                    out.extend((0..17).map(|_| rng.random_range(0x04u8..=0x7F)));
                }
                if self.due(self.faults.image_every) {
                    out.push(protocol::IMAGE_HEADER);
                    out.extend(std::iter::repeat_n(0x02u8, protocol::IMAGE_LEN));
                }
                if self.due(self.faults.implausible_every) {
                    let mut bad = packet;
                    bad[1 + protocol::PROXIMITY_AT + 1] = 0xF0; // ps0 > 4095
                    out.extend_from_slice(&bad);
                }
                if self.due(self.faults.drop_every) {
                    out.extend_from_slice(&packet[..packet.len() / 2]);
                    let _ = stream.write_all(&out);
                    self.answers += 1; // this answer never arrives whole
                    return true;
                }
                out.extend_from_slice(&packet);
                if stream.write_all(&out).is_err() {
                    return true;
                }
                self.answers += 1;
                self.log(reading, (left, right));
            }
        }
    }

    /// Serves the pty master until stopped.
    fn sercom(&mut self, master: PtyMaster) {
        let mut master = master;
        let mut buf = Vec::new();
        let mut chunk = [0u8; 256];
        loop {
            if self.stop.load(Ordering::SeqCst) {
                return;
            }
            let mut p = [PollFd::new(master.as_fd(), PollFlags::POLLIN)];
            let n = poll(&mut p, PollTimeout::from(50u16)).unwrap_or(0);
            let revents = p[0].revents().unwrap_or(PollFlags::empty());
            if n == 0 || !revents.contains(PollFlags::POLLIN) {
                if revents.contains(PollFlags::POLLHUP) {
                    std::thread::sleep(Duration::from_millis(20)); // no slave open yet
                }
                continue;
            }
            match master.read(&mut chunk) {
                Ok(0) | Err(_) => {
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
            }
            while buf.len() >= protocol::SERCOM_REQUEST_LEN {
                let Some((left, right)) =
                    protocol::parse_sercom_request(&buf[..protocol::SERCOM_REQUEST_LEN])
                else {
                    buf.remove(0);
                    continue;
                };
                buf.drain(..protocol::SERCOM_REQUEST_LEN);
                self.silence();
                let reading = self.next_reading((left, right));
                let reply = protocol::sercom_reply(&reading);
                if self.due(self.faults.short_every) {
                    let _ = master.write_all(&reply[..reply.len() / 2]);
                    self.answers += 1;
                    continue;
                }
                if self.due(self.faults.implausible_every) {
                    let mut bad = reply;
                    bad[1] = 0xF0;
                    let _ = master.write_all(&bad);
                    self.answers += 1;
                    continue;
                }
                if master.write_all(&reply).is_ok() {
                    self.answers += 1;
                    self.log(reading, (left, right));
                }
            }
        }
    }
}

/// Starts a fake robot on Wi-Fi, listening on 127.0.0.1 (`port` 0: any free port).
pub fn wifi(port: u16, seed: u64, period: Duration, faults: Faults) -> std::io::Result<FakeRobot> {
    let listener = TcpListener::bind(("127.0.0.1", port))?;
    listener.set_nonblocking(true)?;
    let address = listener.local_addr()?.to_string();
    let mut server = Server::new(seed, period, faults, 0);
    let (sent, stop) = (server.sent.clone(), server.stop.clone());
    let thread = std::thread::spawn(move || loop {
        if server.stop.load(Ordering::SeqCst) {
            return;
        }
        match listener.accept() {
            Ok((stream, _)) => {
                let _ = stream.set_nonblocking(false);
                server.connection += 1;
                if !server.wifi(stream) {
                    return;
                }
            }
            Err(_) => std::thread::sleep(Duration::from_millis(10)),
        }
    });
    Ok(FakeRobot {
        address,
        sent,
        stop,
        thread: Some(thread),
    })
}

/// Starts a fake robot on a pseudo-terminal; `address` is the path the bridge opens.
pub fn sercom(seed: u64, period: Duration, faults: Faults) -> std::io::Result<FakeRobot> {
    let master = pty::posix_openpt(OFlag::O_RDWR | OFlag::O_NOCTTY)?;
    pty::grantpt(&master)?;
    pty::unlockpt(&master)?;
    let path = PathBuf::from(pty::ptsname_r(&master)?);
    // Raw mode on the master side too: no echo, no line discipline.
    let mut t = termios::tcgetattr(&master)?;
    termios::cfmakeraw(&mut t);
    termios::tcsetattr(&master, termios::SetArg::TCSANOW, &t)?;
    let mut server = Server::new(seed, period, faults, 1);
    let (sent, stop) = (server.sent.clone(), server.stop.clone());
    let thread = std::thread::spawn(move || server.sercom(master));
    Ok(FakeRobot {
        address: path.display().to_string(),
        sent,
        stop,
        thread: Some(thread),
    })
}
