//! A stage's progress record: what it consumed and published, how it is doing, and the state it
//! needs to resume, in a shared-memory file beside the run's topics
//! (`/dev/shm/<prefix>echoloc.<service>.progress`, see [`crate::shm`]).
//!
//! Two readers use it:
//! - **the supervisor**, for health and rates: per input and output topic, the last `seq`, when
//!   it came, how many, and the gaps; the stage's phase and heartbeat. It reads words that the
//!   stage stores atomically, so it never blocks the stage and never sees a torn value.
//! - **the stage's next instance**, after a crash: [`Progress::open`] hands it the last state
//!   the dead instance committed, if that instance did not end cleanly and ran with the same
//!   settings (the fingerprint). A clean end ([`Progress::close`]) makes the next start fresh.
//!
//! Committing is double-buffered: [`Progress::commit`] writes the slot that does not hold the
//! newest state, then publishes it by storing its generation, so a `kill -9` in the middle of a
//! commit leaves the previous state intact. The record is locked (`flock`) by the instance that
//! owns it: a second instance of the same service on the same prefix is refused, and the lock
//! frees itself when the owner dies, however it dies.
//!
//! ```no_run
//! use echoloc_schemas::{bus, progress::{Direction, Phase, Progress}};
//! let config = bus::config(Some("demo_"))?;
//! let (mut p, resumed) = Progress::open(&config, "downsampler-10", 42)?;
//! let input = p.register(Direction::Input, "echoloc/sensors", 7);
//! p.set_phase(Phase::Running);
//! p.count(input, 0, 64_000_000);
//! p.commit(b"state after frame 0");
//! p.close(Phase::Stopped);
//! # let _ = resumed;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use crate::bus::GapCounter;
use crate::shm::{self, MappedFile};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;
use std::sync::atomic::Ordering;

/// Bytes of state a stage may commit (tmpfs allocates only what is touched).
pub const STATE_CAPACITY: usize = 1 << 20;
/// Input and output topics one record tracks.
pub const MAX_PORTS: usize = 24;
/// Longest topic name a port keeps, bytes.
pub const MAX_TOPIC_NAME: usize = 48;

const MAGIC: u64 = u64::from_le_bytes(*b"ECHOPRG1");
const LAYOUT: u64 = 1;
// Header words (byte offsets).
const W_MAGIC: usize = 0;
const W_LAYOUT: usize = 8;
const W_PID: usize = 16;
const W_PHASE: usize = 24;
const W_CLOSED: usize = 32;
const W_FINGERPRINT: usize = 40;
const W_STARTED: usize = 48;
const W_HEARTBEAT: usize = 56;
const W_CAPACITY: usize = 64;
const W_STARTS: usize = 72;
const W_HELD: usize = 80; // ns since the Unix epoch a publisher waits on its consumers; 0 = not
const PORTS: usize = 128;
const PORT_SIZE: usize = 128;
// Port words (offsets within a port).
const P_DIRECTION: usize = 0;
const P_STREAM: usize = 8;
const P_LAST_SEQ: usize = 16; // seq + 1; 0 = nothing yet
const P_LAST_STAMP: usize = 24;
const P_LAST_UNIX: usize = 32;
const P_COUNT: usize = 40;
const P_GAPS: usize = 48;
const P_MISSING: usize = 56;
const P_DUPLICATES: usize = 64;
const P_WANTED: usize = 72;
const P_NAME: usize = 80; // MAX_TOPIC_NAME bytes as 6 words
/// Named counters one record keeps (what a stage refused or counted beside its topics).
pub const MAX_COUNTERS: usize = 8;
/// Longest counter name, bytes.
pub const MAX_COUNTER_NAME: usize = 24;
const COUNTERS: usize = PORTS + MAX_PORTS * PORT_SIZE;
const COUNTER_SIZE: usize = MAX_COUNTER_NAME + 8; // name, then the value
/// Longest note (a line of what the stage is using now, e.g. its model), bytes.
pub const MAX_NOTE: usize = 512;
const NOTE: usize = COUNTERS + MAX_COUNTERS * COUNTER_SIZE; // generation (odd: being written), length, text
const HEADER_SIZE: usize = 4096;
const SLOT_HEADER: usize = 16; // generation, length
const _: () = assert!(NOTE + 16 + MAX_NOTE <= HEADER_SIZE);
const _: () = assert!(P_NAME + MAX_TOPIC_NAME == PORT_SIZE);

fn slot_offset(i: usize) -> usize {
    HEADER_SIZE + i * (SLOT_HEADER + STATE_CAPACITY)
}

/// The size of a record file, bytes.
pub const RECORD_SIZE: usize = HEADER_SIZE + 2 * (SLOT_HEADER + STATE_CAPACITY);

/// Errors of progress records.
#[derive(Debug, thiserror::Error)]
pub enum ProgressError {
    /// The record's file could not be opened, sized or mapped.
    #[error("{path}: {source}")]
    Io {
        /// The record.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Another live process owns the record: the same service runs twice on one prefix.
    #[error("another '{name}' is running on this iceoryx2 prefix (pid {pid}; record {path}): stop it, or use another prefix")]
    Busy {
        /// The service name.
        name: String,
        /// The owner's pid, as it recorded it.
        pid: u64,
        /// The record.
        path: PathBuf,
    },
    /// The file is not a progress record of this layout.
    #[error("{path}: not an echoloc progress record (layout {layout})")]
    Foreign {
        /// The file.
        path: PathBuf,
        /// The layout word found.
        layout: u64,
    },
}

/// What a stage is doing, as the supervisor shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    /// Opening its topics.
    Starting = 1,
    /// Its input topic does not exist yet.
    WaitingForInput = 2,
    /// Lossless: waiting for the subscribers the graph declares.
    WaitingForSubscribers = 3,
    /// Consuming and publishing.
    Running = 4,
    /// A finite source published everything and ended.
    Finished = 5,
    /// Ended on SIGINT/SIGTERM after draining.
    Stopped = 6,
    /// Re-making what its predecessor had published before it continues (a lossless simulator
    /// re-simulating from its seed).
    Resuming = 7,
    /// Its lossless delivery gave up on a subscriber that stopped consuming (the process exits
    /// with `echoloc_cli::STALLED_EXIT`); the supervisor does not restart it past the consumer.
    Stalled = 8,
}

impl Phase {
    fn from_word(w: u64) -> Option<Phase> {
        [
            Phase::Starting,
            Phase::WaitingForInput,
            Phase::WaitingForSubscribers,
            Phase::Running,
            Phase::Finished,
            Phase::Stopped,
            Phase::Resuming,
            Phase::Stalled,
        ]
        .into_iter()
        .find(|p| *p as u64 == w)
    }

    /// The name `status` shows.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Starting => "starting",
            Phase::WaitingForInput => "waiting for input",
            Phase::WaitingForSubscribers => "waiting for subscribers",
            Phase::Running => "running",
            Phase::Finished => "finished",
            Phase::Stopped => "stopped",
            Phase::Resuming => "resuming",
            Phase::Stalled => "stalled on a consumer",
        }
    }
}

/// Whether a port is a topic the stage consumes or publishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Direction {
    /// A topic the stage subscribes to.
    Input = 1,
    /// A topic the stage publishes.
    Output = 2,
}

/// A registered port of a [`Progress`] record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PortId(usize);

/// A registered counter of a [`Progress`] record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CounterId(usize);

/// The record of the stage instance that owns it.
pub struct Progress {
    map: MappedFile,
    generation: u64,
}

/// The first word of this process's open record (a service has one), for [`mark_stalled`] and
/// [`begin_held`], which the bus calls where it has no record at hand.
static OPEN_RECORD: std::sync::atomic::AtomicPtr<AtomicU64> =
    std::sync::atomic::AtomicPtr::new(std::ptr::null_mut());

/// Header word `offset` of this process's open record, if one is open, to `f`.
fn with_open_word(offset: usize, f: impl FnOnce(&AtomicU64)) {
    assert!(offset.is_multiple_of(8) && offset < PORTS);
    let p = OPEN_RECORD.load(Ordering::Acquire);
    if !p.is_null() {
        // SAFETY: `p` points at the first word of the mapping of the record this process has
        // open: `open_at` stores it after mapping, and `Drop for Progress` clears it before the
        // mapping goes. `offset` is a header word (8-aligned, below `PORTS`), inside the
        // mapping. The stages publish from the thread that owns the record, so it cannot be
        // dropped while this runs. The words are `AtomicU64`s: any access is sound.
        f(unsafe { &*p.add(offset / 8) });
    }
}

/// Sets the phase of this process's open record to [`Phase::Stalled`] (nothing if none is
/// open): a lossless send gave up.
pub fn mark_stalled() {
    with_open_word(W_PHASE, |w| {
        w.store(Phase::Stalled as u64, Ordering::Release)
    });
}

/// Whether this process took over a wait on consumers from a predecessor that gave up on it
/// (see [`begin_held`]) that no wait of its own has ended yet.
static HELD_INHERITED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Records in this process's open record that a lossless publisher waits for its consumers to
/// take what it published, since `since_unix_ns` (ns since the Unix epoch), so that its health
/// says so at once instead of after the stall floor. A wait already recorded (one a
/// predecessor that stalled passed on) keeps its start.
pub fn begin_held(since_unix_ns: u64) {
    with_open_word(W_HELD, |w| {
        let _ = w.compare_exchange(0, since_unix_ns, Ordering::AcqRel, Ordering::Acquire);
    });
}

/// The wait [`begin_held`] recorded is over, or one inherited (the first message of this
/// process went out).
pub fn end_held() {
    HELD_INHERITED.store(false, Ordering::Relaxed);
    with_open_word(W_HELD, |w| w.store(0, Ordering::Release));
}

/// Whether a wait inherited from a stalled predecessor is still recorded (see [`end_held`]).
pub fn held_inherited() -> bool {
    HELD_INHERITED.load(Ordering::Relaxed)
}

impl Drop for Progress {
    fn drop(&mut self) {
        let mine = self.map.word(0) as *const AtomicU64 as *mut AtomicU64;
        let _ = OPEN_RECORD.compare_exchange(
            mine,
            std::ptr::null_mut(),
            Ordering::AcqRel,
            Ordering::Acquire,
        );
    }
}

/// The iceoryx2 prefix of a config, as its files in `/dev/shm` start.
pub fn iox_prefix(config: &iceoryx2::config::Config) -> String {
    config.global.prefix.to_string()
}

/// Where the record of service `name` on the run with iceoryx2 config `config` is.
pub fn record_path(config: &iceoryx2::config::Config, name: &str) -> PathBuf {
    shm::path(&iox_prefix(config), &format!("{name}.progress"))
}

/// The names of the services whose records are on this prefix.
pub fn record_names(config: &iceoryx2::config::Config) -> Vec<String> {
    let head = format!("{}echoloc.", iox_prefix(config));
    let mut out: Vec<String> = std::fs::read_dir(shm::SHM_DIR)
        .map(|rd| {
            rd.filter_map(|e| {
                let name = e.ok()?.file_name().into_string().ok()?;
                let rest = name.strip_prefix(&head)?.strip_suffix(".progress")?;
                valid_name(rest).then(|| rest.to_string())
            })
            .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// The last `seq` any service on this prefix published on `topic` in stream `stream_id`.
pub fn last_published(
    config: &iceoryx2::config::Config,
    topic: &str,
    stream_id: u64,
) -> Option<u64> {
    record_names(config)
        .iter()
        .filter_map(|n| Reader::open(config, n).ok().flatten()?.snapshot())
        .filter_map(|s| {
            let p = s.port(Direction::Output, topic)?;
            (p.stream_id == stream_id).then_some(p.last_seq).flatten()
        })
        .max()
}

/// The name of this service's record: `ECHOLOC_SERVICE` (the supervisor sets it to the
/// service's name in the pipeline config), else `default`.
pub fn service_name(default: &str) -> String {
    std::env::var("ECHOLOC_SERVICE")
        .ok()
        .filter(|n| valid_name(n))
        .unwrap_or_else(|| default.to_string())
}

/// Names may be used in file names: letters, digits, `-`, `_`, `.`.
pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
}

/// Set (to anything) by the supervisor when it restarts a service within a run: its record is
/// resumed even if its predecessor ended cleanly.
pub const RESUME_ENV: &str = "ECHOLOC_RESUME";

impl Progress {
    /// Opens (creating it if needed) and locks the record of service `name`. Returns the state
    /// the previous instance last committed if it died without [`Progress::close`] and ran with
    /// the same `fingerprint`; otherwise the record starts fresh (ports and counters cleared).
    pub fn open(
        config: &iceoryx2::config::Config,
        name: &str,
        fingerprint: u64,
    ) -> Result<(Progress, Option<Vec<u8>>), ProgressError> {
        Self::open_at(&record_path(config, name), name, fingerprint)
    }

    /// [`Progress::open`] at an explicit path (tests).
    pub fn open_at(
        path: &Path,
        name: &str,
        fingerprint: u64,
    ) -> Result<(Progress, Option<Vec<u8>>), ProgressError> {
        let io = |source| ProgressError::Io {
            path: path.to_path_buf(),
            source,
        };
        let map = MappedFile::open(path, RECORD_SIZE, true).map_err(io)?;
        if !map.try_lock().map_err(io)? {
            return Err(ProgressError::Busy {
                name: name.to_string(),
                pid: map.word(W_PID).load(Ordering::Acquire),
                path: path.to_path_buf(),
            });
        }
        let w = |o| map.word(o).load(Ordering::Acquire);
        let magic = w(W_MAGIC);
        if magic != 0 && (magic != MAGIC || w(W_LAYOUT) != LAYOUT) {
            return Err(ProgressError::Foreign {
                path: path.to_path_buf(),
                layout: w(W_LAYOUT),
            });
        }
        // A clean end makes the next start fresh, except for a restart within the same run
        // (the supervisor says so with `ECHOLOC_RESUME`): a stage stopped by a SIGTERM from
        // outside continues its stream, which its consumers still hold.
        let resumable = magic == MAGIC
            && (w(W_CLOSED) == 0 || std::env::var_os(RESUME_ENV).is_some())
            && w(W_FINGERPRINT) == fingerprint
            && w(W_CAPACITY) == STATE_CAPACITY as u64;
        // A predecessor that gave up waiting on its consumers: its successor waits on them
        // still, since the predecessor began to (health shows one wait, not a restart cycle).
        let held = if w(W_PHASE) == Phase::Stalled as u64 {
            w(W_HELD)
        } else {
            0
        };
        let mut p = Progress { map, generation: 0 };
        let state = if resumable { p.newest_state() } else { None };
        let held = if state.is_some() { held } else { 0 };
        let store = |o, v| p.map.word(o).store(v, Ordering::Release);
        if state.is_none() {
            // Fresh: nothing of a previous instance carries over.
            for i in 0..MAX_PORTS {
                for k in (0..PORT_SIZE).step_by(8) {
                    store(PORTS + i * PORT_SIZE + k, 0);
                }
            }
            for o in (COUNTERS..NOTE + 16).step_by(8) {
                store(o, 0);
            }
            for i in 0..2 {
                store(slot_offset(i), 0);
            }
            store(W_STARTS, 0);
        }
        p.generation = (0..2)
            .map(|i| p.map.word(slot_offset(i)).load(Ordering::Acquire))
            .max()
            .unwrap_or(0);
        let now = shm::unix_ns();
        let store = |o, v| p.map.word(o).store(v, Ordering::Release);
        store(W_LAYOUT, LAYOUT);
        store(W_PID, std::process::id() as u64);
        store(W_PHASE, Phase::Starting as u64);
        store(W_CLOSED, 0);
        store(W_FINGERPRINT, fingerprint);
        store(W_STARTED, now);
        store(W_HEARTBEAT, now);
        store(W_HELD, held);
        HELD_INHERITED.store(held != 0, Ordering::Relaxed);
        store(W_CAPACITY, STATE_CAPACITY as u64);
        p.map.word(W_STARTS).fetch_add(1, Ordering::AcqRel);
        store(W_MAGIC, MAGIC);
        OPEN_RECORD.store(
            p.map.word(0) as *const AtomicU64 as *mut AtomicU64,
            Ordering::Release,
        );
        Ok((p, state))
    }

    fn newest_state(&self) -> Option<Vec<u8>> {
        let (slot, generation) = (0..2)
            .map(|i| (i, self.map.word(slot_offset(i)).load(Ordering::Acquire)))
            .max_by_key(|(_, g)| *g)?;
        if generation == 0 {
            return None;
        }
        let len = self.map.word(slot_offset(slot) + 8).load(Ordering::Acquire) as usize;
        if len > STATE_CAPACITY {
            return None;
        }
        let mut out = vec![0; len];
        self.map.read(slot_offset(slot) + SLOT_HEADER, &mut out);
        Some(out)
    }

    /// The record's file.
    pub fn path(&self) -> &Path {
        self.map.path()
    }

    /// Registers a topic the stage consumes or publishes (an instance resuming finds its
    /// predecessor's port, counters and all). `stream_id` is the stream's identity (see
    /// [`crate::bus::Channel::stream_id`]). Panics if more than [`MAX_PORTS`] are registered.
    pub fn register(&mut self, direction: Direction, topic: &str, stream_id: u64) -> PortId {
        let words = topic_words(topic);
        let base = |i: usize| PORTS + i * PORT_SIZE;
        let w = |i: usize, o: usize| self.map.word(base(i) + o);
        let matches = |i: usize| {
            w(i, P_DIRECTION).load(Ordering::Acquire) == direction as u64
                && (0..words.len())
                    .all(|k| w(i, P_NAME + 8 * k).load(Ordering::Acquire) == words[k])
        };
        let i = match (0..MAX_PORTS).find(|&i| matches(i)) {
            Some(i) => i,
            None => {
                let i = (0..MAX_PORTS)
                    .find(|&i| w(i, P_DIRECTION).load(Ordering::Acquire) == 0)
                    .expect("more ports than MAX_PORTS in one progress record");
                for (k, v) in words.iter().enumerate() {
                    w(i, P_NAME + 8 * k).store(*v, Ordering::Release);
                }
                w(i, P_DIRECTION).store(direction as u64, Ordering::Release);
                i
            }
        };
        w(i, P_STREAM).store(stream_id, Ordering::Release);
        PortId(i)
    }

    fn port_word(&self, port: PortId, o: usize) -> &std::sync::atomic::AtomicU64 {
        self.map.word(PORTS + port.0 * PORT_SIZE + o)
    }

    /// Counts a message on `port` (received or sent), now.
    pub fn count(&self, port: PortId, seq: u64, stamp_ns: u64) {
        let now = shm::unix_ns();
        self.port_word(port, P_LAST_SEQ)
            .store(seq.wrapping_add(1), Ordering::Release);
        self.port_word(port, P_LAST_STAMP)
            .store(stamp_ns, Ordering::Release);
        self.port_word(port, P_LAST_UNIX)
            .store(now, Ordering::Release);
        self.port_word(port, P_COUNT).fetch_add(1, Ordering::AcqRel);
        self.map.word(W_HEARTBEAT).store(now, Ordering::Release);
    }

    /// Records an input's gap counts.
    pub fn gaps(&self, port: PortId, g: &GapCounter) {
        self.port_word(port, P_GAPS)
            .store(g.gaps, Ordering::Release);
        self.port_word(port, P_MISSING)
            .store(g.missing, Ordering::Release);
        self.port_word(port, P_DUPLICATES)
            .store(g.duplicates, Ordering::Release);
    }

    /// An input's gap counts as recorded (a predecessor's, for a stage that resumes its
    /// counting): gaps, missing, duplicates.
    pub fn recorded_gaps(&self, port: PortId) -> (u64, u64, u64) {
        (
            self.port_word(port, P_GAPS).load(Ordering::Acquire),
            self.port_word(port, P_MISSING).load(Ordering::Acquire),
            self.port_word(port, P_DUPLICATES).load(Ordering::Acquire),
        )
    }

    /// The `seq` of the last message counted on `port` (a predecessor's, for a stage that
    /// resumes), if any was.
    pub fn recorded_last_seq(&self, port: PortId) -> Option<u64> {
        let v = self.port_word(port, P_LAST_SEQ).load(Ordering::Acquire);
        v.checked_sub(1)
    }

    /// Records how many subscribers an output waits for (lossless), for `status`.
    pub fn wanted(&self, port: PortId, subscribers: usize) {
        self.port_word(port, P_WANTED)
            .store(subscribers as u64, Ordering::Release);
    }

    /// Registers a counter of something the stage counts beside its topics (what it refused,
    /// say), shown by `status` under `name` (at most [`MAX_COUNTER_NAME`] bytes kept). An
    /// instance resuming finds its predecessor's count. Panics if more than [`MAX_COUNTERS`]
    /// are registered.
    pub fn counter(&mut self, name: &str) -> CounterId {
        let mut bytes = [0u8; MAX_COUNTER_NAME];
        let n = name.len().min(MAX_COUNTER_NAME);
        bytes[..n].copy_from_slice(&name.as_bytes()[..n]);
        let words: Vec<u64> = bytes
            .chunks(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect();
        let w = |i: usize, k: usize| self.map.word(COUNTERS + i * COUNTER_SIZE + 8 * k);
        let named =
            |i: usize| (0..words.len()).all(|k| w(i, k).load(Ordering::Acquire) == words[k]);
        let empty = |i: usize| w(i, 0).load(Ordering::Acquire) == 0;
        let i = match (0..MAX_COUNTERS).find(|&i| !empty(i) && named(i)) {
            Some(i) => i,
            None => {
                let i = (0..MAX_COUNTERS)
                    .find(|&i| empty(i))
                    .expect("more counters than MAX_COUNTERS in one progress record");
                w(i, words.len()).store(0, Ordering::Release);
                for (k, v) in words.iter().enumerate().rev() {
                    w(i, k).store(*v, Ordering::Release);
                }
                i
            }
        };
        CounterId(i)
    }

    fn counter_word(&self, id: CounterId) -> &AtomicU64 {
        self.map
            .word(COUNTERS + id.0 * COUNTER_SIZE + MAX_COUNTER_NAME)
    }

    /// Adds `n` to a counter.
    pub fn bump(&self, id: CounterId, n: u64) {
        self.counter_word(id).fetch_add(n, Ordering::AcqRel);
    }

    /// Sets a counter to `n` (a count the stage keeps itself).
    pub fn set_count(&self, id: CounterId, n: u64) {
        self.counter_word(id).store(n, Ordering::Release);
    }

    /// A counter's value (a predecessor's, for an instance that resumes).
    pub fn counted(&self, id: CounterId) -> u64 {
        self.counter_word(id).load(Ordering::Acquire)
    }

    /// Sets the stage's note: one line of what it is using now (its model, say), at most
    /// [`MAX_NOTE`] bytes (longer is cut at a character boundary). A reader never sees half of
    /// one: the note's generation is odd while it is written, and its text is stored word by
    /// word, atomically, as every word of the record is.
    pub fn set_note(&self, note: &str) {
        let mut n = note.len().min(MAX_NOTE);
        while !note.is_char_boundary(n) {
            n -= 1;
        }
        // Odd while written, even once whole, whatever a predecessor killed mid-write left.
        let generation = self.map.word(NOTE);
        let odd = generation.load(Ordering::Acquire) | 1;
        generation.store(odd, Ordering::Release);
        for (k, chunk) in note.as_bytes()[..n].chunks(8).enumerate() {
            let mut word = [0u8; 8];
            word[..chunk.len()].copy_from_slice(chunk);
            self.map
                .word(NOTE + 16 + 8 * k)
                .store(u64::from_le_bytes(word), Ordering::Release);
        }
        self.map.word(NOTE + 8).store(n as u64, Ordering::Release);
        generation.store(odd + 1, Ordering::Release);
    }

    /// Says the stage is alive (for stages idle between messages).
    pub fn heartbeat(&self) {
        self.map
            .word(W_HEARTBEAT)
            .store(shm::unix_ns(), Ordering::Release);
    }

    /// Sets the phase.
    pub fn set_phase(&self, phase: Phase) {
        self.map
            .word(W_PHASE)
            .store(phase as u64, Ordering::Release);
        self.heartbeat();
    }

    /// Commits the state a restarted instance resumes from. Returns false (committing
    /// nothing) if it is larger than [`STATE_CAPACITY`].
    pub fn commit(&mut self, state: &[u8]) -> bool {
        if state.len() > STATE_CAPACITY {
            return false;
        }
        let next = self.generation + 1;
        let slot = (next % 2) as usize;
        let o = slot_offset(slot);
        self.map.write(o + SLOT_HEADER, state);
        self.map
            .word(o + 8)
            .store(state.len() as u64, Ordering::Release);
        // Publishing the generation last makes the slot the newest only once it is whole.
        self.map.word(o).store(next, Ordering::Release);
        self.generation = next;
        true
    }

    /// Ends the record cleanly: the next instance starts fresh.
    pub fn close(&mut self, phase: Phase) {
        self.set_phase(phase);
        self.map.word(W_CLOSED).store(1, Ordering::Release);
    }
}

/// A port as a reader sees it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct PortSnapshot {
    /// Consumed or published.
    pub direction: Direction,
    /// The topic.
    pub topic: String,
    /// The stream's identity.
    pub stream_id: u64,
    /// The last `seq`, if any message passed.
    pub last_seq: Option<u64>,
    /// Its stamp, ns.
    pub last_stamp_ns: u64,
    /// When it passed, ns since the Unix epoch.
    pub last_unix_ns: u64,
    /// Messages received or sent.
    pub count: u64,
    /// Gaps seen (inputs).
    pub gaps: u64,
    /// Messages missing in them.
    pub missing: u64,
    /// Repeated messages dropped.
    pub duplicates: u64,
    /// Subscribers the output waits for (lossless).
    pub wanted: u64,
}

/// A record as a reader (the supervisor, `status`) sees it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Snapshot {
    /// The pid of the instance that wrote it last.
    pub pid: u64,
    /// Its phase (None: a value this build does not know).
    pub phase: Option<Phase>,
    /// Whether that instance ended cleanly.
    pub closed: bool,
    /// When it started, ns since the Unix epoch.
    pub started_unix_ns: u64,
    /// Its last sign of life, ns since the Unix epoch.
    pub heartbeat_unix_ns: u64,
    /// Instances that opened the record since it was last fresh.
    pub starts: u64,
    /// Since when (ns since the Unix epoch) a lossless publisher of it waits for its consumers
    /// to take what it published; `None` while it does not.
    pub held_since_unix_ns: Option<u64>,
    /// Its topics.
    pub ports: Vec<PortSnapshot>,
    /// Its counters ([`Progress::counter`]), in the order registered.
    pub counters: Vec<(String, u64)>,
    /// Its note ([`Progress::set_note`]), if it has one.
    pub note: Option<String>,
}

impl Snapshot {
    /// The port of `topic` in `direction`, if registered.
    pub fn port(&self, direction: Direction, topic: &str) -> Option<&PortSnapshot> {
        self.ports
            .iter()
            .find(|p| p.direction == direction && p.topic == topic)
    }
}

/// A topic's name as a port stores it: [`MAX_TOPIC_NAME`] bytes (cut, zero-padded) in words.
fn topic_words(topic: &str) -> [u64; MAX_TOPIC_NAME / 8] {
    let mut name = [0u8; MAX_TOPIC_NAME];
    let n = topic.len().min(MAX_TOPIC_NAME);
    name[..n].copy_from_slice(&topic.as_bytes()[..n]);
    let mut words = [0u64; MAX_TOPIC_NAME / 8];
    for (w, c) in words.iter_mut().zip(name.chunks(8)) {
        *w = u64::from_le_bytes(c.try_into().expect("8 bytes"));
    }
    words
}

/// Reads records without owning them (no lock, no write).
pub struct Reader {
    map: MappedFile,
}

impl Reader {
    /// Maps the record of service `name`; `Ok(None)` if it does not exist (yet).
    pub fn open(
        config: &iceoryx2::config::Config,
        name: &str,
    ) -> Result<Option<Reader>, ProgressError> {
        Self::open_at(&record_path(config, name))
    }

    /// [`Reader::open`] at an explicit path. A record shorter than its size is one its stage
    /// has created and not yet sized (or one cut short, which the stage sizes again when it
    /// opens it): not there yet.
    pub fn open_at(path: &Path) -> Result<Option<Reader>, ProgressError> {
        match MappedFile::open(path, RECORD_SIZE, false) {
            Ok(map) => Ok(Some(Reader { map })),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Ok(None),
            Err(source) => Err(ProgressError::Io {
                path: path.to_path_buf(),
                source,
            }),
        }
    }

    /// The last `seq` this record's stage took of `topic` (as [`topic_words`]) in stream
    /// `stream_id`, without allocating: `None` if the record is not initialised, was closed
    /// cleanly, has no such input, or has taken nothing of it yet.
    /// `None`: no input port of that topic's stream (or the record is closed);
    /// `Some(None)`: the port is there but has taken nothing yet; `Some(Some(seq))`: took `seq`
    /// last.
    fn input_taken(
        &self,
        topic: &[u64; MAX_TOPIC_NAME / 8],
        stream_id: u64,
    ) -> Option<Option<u64>> {
        let w = |o| self.map.word(o).load(Ordering::Acquire);
        if w(W_MAGIC) != MAGIC || w(W_LAYOUT) != LAYOUT || w(W_CLOSED) == 1 {
            return None;
        }
        (0..MAX_PORTS).find_map(|i| {
            let b = PORTS + i * PORT_SIZE;
            let this = w(b + P_DIRECTION) == Direction::Input as u64
                && w(b + P_STREAM) == stream_id
                && (0..topic.len()).all(|k| w(b + P_NAME + 8 * k) == topic[k]);
            this.then(|| w(b + P_LAST_SEQ).checked_sub(1))
        })
    }

    /// The record now; `None` while it has never been initialised.
    pub fn snapshot(&self) -> Option<Snapshot> {
        let w = |o| self.map.word(o).load(Ordering::Acquire);
        if w(W_MAGIC) != MAGIC || w(W_LAYOUT) != LAYOUT {
            return None;
        }
        let mut ports = Vec::new();
        for i in 0..MAX_PORTS {
            let b = PORTS + i * PORT_SIZE;
            let direction = match w(b + P_DIRECTION) {
                1 => Direction::Input,
                2 => Direction::Output,
                _ => continue,
            };
            let mut name = Vec::with_capacity(MAX_TOPIC_NAME);
            for k in 0..MAX_TOPIC_NAME / 8 {
                name.extend_from_slice(&w(b + P_NAME + 8 * k).to_le_bytes());
            }
            let end = name.iter().position(|c| *c == 0).unwrap_or(name.len());
            let last = w(b + P_LAST_SEQ);
            ports.push(PortSnapshot {
                direction,
                topic: String::from_utf8_lossy(&name[..end]).into_owned(),
                stream_id: w(b + P_STREAM),
                last_seq: last.checked_sub(1),
                last_stamp_ns: w(b + P_LAST_STAMP),
                last_unix_ns: w(b + P_LAST_UNIX),
                count: w(b + P_COUNT),
                gaps: w(b + P_GAPS),
                missing: w(b + P_MISSING),
                duplicates: w(b + P_DUPLICATES),
                wanted: w(b + P_WANTED),
            });
        }
        Some(Snapshot {
            pid: w(W_PID),
            phase: Phase::from_word(w(W_PHASE)),
            closed: w(W_CLOSED) == 1,
            started_unix_ns: w(W_STARTED),
            heartbeat_unix_ns: w(W_HEARTBEAT),
            starts: w(W_STARTS),
            held_since_unix_ns: Some(w(W_HELD)).filter(|t| *t != 0),
            ports,
            counters: self.counters(),
            note: self.note(),
        })
    }

    fn counters(&self) -> Vec<(String, u64)> {
        let w = |o| self.map.word(o).load(Ordering::Acquire);
        (0..MAX_COUNTERS)
            .filter_map(|i| {
                let b = COUNTERS + i * COUNTER_SIZE;
                let mut name = Vec::with_capacity(MAX_COUNTER_NAME);
                for k in 0..MAX_COUNTER_NAME / 8 {
                    name.extend_from_slice(&w(b + 8 * k).to_le_bytes());
                }
                let end = name.iter().position(|c| *c == 0).unwrap_or(name.len());
                (end > 0).then(|| {
                    (
                        String::from_utf8_lossy(&name[..end]).into_owned(),
                        w(b + MAX_COUNTER_NAME),
                    )
                })
            })
            .collect()
    }

    /// The note as its writer left it whole (retrying while it is written; `None` if there is
    /// none, or it is being rewritten faster than it can be read).
    fn note(&self) -> Option<String> {
        for _ in 0..100 {
            let before = self.map.word(NOTE).load(Ordering::Acquire);
            if before % 2 == 1 {
                std::thread::yield_now();
                continue;
            }
            let len = (self.map.word(NOTE + 8).load(Ordering::Acquire) as usize).min(MAX_NOTE);
            let mut text: Vec<u8> = (0..len.div_ceil(8))
                .flat_map(|k| {
                    self.map
                        .word(NOTE + 16 + 8 * k)
                        .load(Ordering::Acquire)
                        .to_le_bytes()
                })
                .collect();
            text.truncate(len);
            if self.map.word(NOTE).load(Ordering::Acquire) == before {
                return (before > 0 && len > 0)
                    .then(|| String::from_utf8_lossy(&text).into_owned());
            }
        }
        None
    }
}

/// Set by the supervisor: the consumers the graph declares for each of a service's outputs
/// (`topic=name,name;topic=name`). A lossless publisher waits for a declared consumer that died
/// (the supervisor restarts it); one the graph does not declare counts only while it runs.
pub const DECLARED_CONSUMERS_ENV: &str = "ECHOLOC_CONSUMERS";

/// The consumers the supervisor declared for `topic`, if it declared any (see
/// [`DECLARED_CONSUMERS_ENV`]).
fn declared_consumers(topic: &str) -> Vec<String> {
    let Ok(all) = std::env::var(DECLARED_CONSUMERS_ENV) else {
        return Vec::new();
    };
    all.split(';')
        .filter_map(|e| e.split_once('='))
        .filter(|(t, _)| *t == topic)
        .flat_map(|(_, names)| {
            names
                .split(',')
                .filter(|n| !n.is_empty())
                .map(str::to_string)
        })
        .collect()
}

/// Whether process `pid` exists (it may be another process that got the pid: the record's
/// start time is not compared; a false "alive" only makes a publisher wait longer).
fn alive(pid: u64) -> bool {
    let Ok(pid) = i32::try_from(pid) else {
        return false;
    };
    // Signal "none" sends nothing: it only asks whether the process exists (EPERM: it does,
    // as another user's).
    pid > 0
        && matches!(
            nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), None),
            Ok(()) | Err(nix::errno::Errno::EPERM)
        )
}

/// How often [`Consumers`] looks for records that appeared.
const CONSUMER_RESCAN: std::time::Duration = std::time::Duration::from_millis(250);

/// The consumers of one stream of a topic, as far as their records say each has taken it:
/// what a lossless publisher needs to keep each consumer within [`crate::bus::LOSSLESS_CREDIT`]
/// messages of what it sent (see [`crate::bus::Publisher::send`]).
///
/// A consumer counts from the moment its record has an input port of the stream until it ends
/// cleanly. One that has taken nothing yet is held to where the publisher was when it first saw
/// it (its queue must not fill before it starts reading: iceoryx2 drops, without a word, a
/// message sent to a full queue whose subscriber has not yet attached to the publisher). One
/// the graph declares ([`DECLARED_CONSUMERS_ENV`]) counts dead or alive: killed mid-stream, it
/// is waited for, since the supervisor restarts it and its successor resumes from its record.
/// Any other counts only while its process runs (nobody restarts it). Records of other streams
/// (another run on this prefix) and observers (which take no input in their records) do not
/// count.
pub struct Consumers {
    config: iceoryx2::config::Config,
    topic: [u64; MAX_TOPIC_NAME / 8],
    stream_id: u64,
    declared: Vec<String>,
    /// Each record, with the first `seq` it is owed while it has taken nothing.
    readers: Vec<(String, Reader, Option<u64>)>,
    scanned: Option<std::time::Instant>,
}

/// The consumer furthest behind.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Slowest {
    /// Its service name.
    pub name: String,
    /// The last `seq` it took (`None`: nothing yet).
    pub taken: Option<u64>,
}

impl Consumers {
    /// The consumers of `topic`'s stream `stream_id` on the prefix of `config`.
    pub fn new(config: &iceoryx2::config::Config, topic: &str, stream_id: u64) -> Consumers {
        Consumers {
            config: config.clone(),
            topic: topic_words(topic),
            stream_id,
            declared: declared_consumers(topic),
            readers: Vec::new(),
            scanned: None,
        }
    }

    /// The first `seq` consumer `i` has not taken (its owed start while it has taken
    /// nothing, set to `next` when first seen so), if it counts now.
    fn owed(&mut self, i: usize, next: u64) -> Option<u64> {
        let (name, r, start) = &mut self.readers[i];
        let port = r.input_taken(&self.topic, self.stream_id)?;
        let counts = self.declared.iter().any(|d| d == name)
            || alive(r.map.word(W_PID).load(Ordering::Acquire));
        if !counts {
            return None;
        }
        match port {
            Some(taken) => {
                *start = None;
                Some(taken.wrapping_add(1))
            }
            None => Some(*start.get_or_insert(next)),
        }
    }

    /// The first `seq` the slowest consumer has not taken (`None`: no consumer counts), for a
    /// publisher about to send `next`. Cheap: no allocation, except when it looks for new
    /// records (every 250 ms at most).
    pub fn first_untaken(&mut self, next: u64) -> Option<u64> {
        if self.scanned.is_none_or(|t| t.elapsed() >= CONSUMER_RESCAN) {
            self.rescan();
        }
        (0..self.readers.len())
            .filter_map(|i| self.owed(i, next))
            .min()
    }

    /// The consumer furthest behind, named (for an error message).
    pub fn slowest(&mut self, next: u64) -> Option<Slowest> {
        let first = self.first_untaken(next)?;
        let i = (0..self.readers.len()).find(|&i| self.owed(i, next) == Some(first))?;
        let (name, r, _) = &self.readers[i];
        let taken = r.input_taken(&self.topic, self.stream_id).flatten();
        Some(Slowest {
            name: name.clone(),
            taken,
        })
    }

    fn rescan(&mut self) {
        self.scanned = Some(std::time::Instant::now());
        for name in record_names(&self.config) {
            if self.readers.iter().any(|(n, _, _)| *n == name) {
                continue;
            }
            if let Ok(Some(r)) = Reader::open(&self.config, &name) {
                self.readers.push((name, r, None));
            }
        }
    }
}

/// Little-endian encoding helpers for the state stages commit (plain words, no framing
/// library: a state is a handful of numbers and perhaps one float vector).
#[derive(Debug, Default)]
pub struct StateWriter(Vec<u8>);

impl StateWriter {
    /// An empty state.
    pub fn new() -> StateWriter {
        StateWriter::default()
    }
    /// Appends a u64.
    pub fn u64(&mut self, v: u64) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    /// Appends an f64.
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.u64(v.to_bits())
    }
    /// Appends a length and the f32s.
    pub fn f32s(&mut self, v: &[f32]) -> &mut Self {
        self.u64(v.len() as u64);
        for x in v {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
        self
    }
    /// Appends a length and the bytes.
    pub fn bytes(&mut self, v: &[u8]) -> &mut Self {
        self.u64(v.len() as u64);
        self.0.extend_from_slice(v);
        self
    }
    /// The bytes so far.
    pub fn as_slice(&self) -> &[u8] {
        &self.0
    }
    /// Empties it for reuse (keeps the allocation).
    pub fn clear(&mut self) -> &mut Self {
        self.0.clear();
        self
    }
}

/// Reads what a [`StateWriter`] wrote; every read is `None` past the end.
#[derive(Debug)]
pub struct StateReader<'a>(&'a [u8]);

impl<'a> StateReader<'a> {
    /// Reads `bytes`.
    pub fn new(bytes: &'a [u8]) -> StateReader<'a> {
        StateReader(bytes)
    }
    /// The next u64.
    pub fn u64(&mut self) -> Option<u64> {
        let (h, t) = self.0.split_first_chunk::<8>()?;
        self.0 = t;
        Some(u64::from_le_bytes(*h))
    }
    /// The next f64.
    pub fn f64(&mut self) -> Option<f64> {
        self.u64().map(f64::from_bits)
    }
    /// The next f32 vector.
    pub fn f32s(&mut self) -> Option<Vec<f32>> {
        let n = self.u64()? as usize;
        if n.checked_mul(4)? > self.0.len() {
            return None;
        }
        let (h, t) = self.0.split_at(n * 4);
        self.0 = t;
        Some(
            h.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
        )
    }
    /// Whether everything has been read (a state followed by more bytes is not the state
    /// its reader expected).
    pub fn is_at_end(&self) -> bool {
        self.0.is_empty()
    }
    /// The next byte string.
    pub fn bytes(&mut self) -> Option<&'a [u8]> {
        let n = self.u64()? as usize;
        if n > self.0.len() {
            return None;
        }
        let (h, t) = self.0.split_at(n);
        self.0 = t;
        Some(h)
    }
}

/// The checkpoint of a stage with one input and one output topic (downsampler, reservoir):
/// the streams, the last input it finished, the input it was working on, and its own state.
///
/// A stage commits twice per input message: [`StageCheckpoint::begin`] when it has taken the
/// message off its queue (the message is then only in the stage's memory: the checkpoint keeps
/// it), and [`StageCheckpoint::done`] once it has published what the message made. A
/// successor that finds a pending message works on it again before anything else; it drops
/// the inputs up to the last one finished, which the topic's history hands it again. So a kill
/// at any point loses no input; one that lands after a send and before its `done` repeats that
/// output, which consumers drop as a duplicate.
#[derive(Debug, Clone, PartialEq)]
pub struct StageCheckpoint<T> {
    /// The input's stream id.
    pub input: u64,
    /// The output stream.
    pub output: crate::bus::Stream,
    /// `seq` of the last input finished.
    pub done: Option<u64>,
    /// The input taken but not finished.
    pub pending: Option<T>,
    /// The stage's own state (after `done`, before `pending`).
    pub state: Vec<u8>,
}

impl<T: crate::msg::Message> StageCheckpoint<T> {
    /// Encodes it into `w` (cleared first).
    pub fn encode(&self, w: &mut StateWriter) {
        Self::encode_parts(
            w,
            self.input,
            self.output,
            self.done,
            self.pending.as_ref(),
            &self.state,
        );
    }

    /// Encodes the parts of a checkpoint without building one (the per-message path).
    pub fn encode_parts(
        w: &mut StateWriter,
        input: u64,
        output: crate::bus::Stream,
        done: Option<u64>,
        pending: Option<&T>,
        state: &[u8],
    ) {
        w.clear()
            .u64(input)
            .u64(output.id)
            .u64(output.first_seq)
            .u64(done.map_or(0, |d| d + 1))
            .bytes(pending.map_or(&[][..], |m| bytemuck::bytes_of(m)))
            .bytes(state);
    }

    /// Decodes a committed checkpoint; `None` if it is not one (or another type's).
    pub fn decode(bytes: &[u8]) -> Option<StageCheckpoint<T>> {
        let mut r = StateReader::new(bytes);
        let input = r.u64()?;
        let output = crate::bus::Stream {
            id: r.u64()?,
            first_seq: r.u64()?,
        };
        let done = r.u64()?.checked_sub(1);
        let pending = match r.bytes()? {
            [] => None,
            b if b.len() == std::mem::size_of::<T>() => Some(bytemuck::pod_read_unaligned(b)),
            _ => return None,
        };
        let state = r.bytes()?.to_vec();
        Some(StageCheckpoint {
            input,
            output,
            done,
            pending,
            state,
        })
    }

    /// Where the successor's subscription starts: after the pending input, or after the last
    /// finished one.
    pub fn resume_after(&self) -> Option<u64> {
        self.pending.as_ref().map(|m| m.seq()).or(self.done)
    }
}

/// The checkpoint of a source (simulator, replay, hardware bridge): its streams and the last
/// frame it published. A source commits it after publishing each frame; a successor resumes
/// after that frame (a kill between the send and the commit repeats one frame, which consumers
/// drop as a duplicate).
#[derive(Debug, Clone, PartialEq)]
pub struct SourceCheckpoint {
    /// The sensor stream.
    pub sensors: crate::bus::Stream,
    /// The truth stream (unused by a source without truth).
    pub truth: crate::bus::Stream,
    /// seq, stamp (ns) and wall time (ns since the Unix epoch) of the last frame published.
    pub last: Option<(u64, u64, u64)>,
    /// What the source needs to make the next frame exactly (the simulator's physics and
    /// random generators); empty for sources that need nothing.
    pub state: Vec<u8>,
}

impl SourceCheckpoint {
    /// Encodes it into `w` (cleared first).
    pub fn encode(&self, w: &mut StateWriter) {
        w.clear()
            .u64(self.sensors.id)
            .u64(self.sensors.first_seq)
            .u64(self.truth.id)
            .u64(self.truth.first_seq);
        match self.last {
            Some((seq, stamp, wall)) => w.u64(seq + 1).u64(stamp).u64(wall),
            None => w.u64(0).u64(0).u64(0),
        };
        w.bytes(&self.state);
    }

    /// Decodes a committed checkpoint; `None` if it is not one.
    pub fn decode(bytes: &[u8]) -> Option<SourceCheckpoint> {
        let mut r = StateReader::new(bytes);
        let sensors = crate::bus::Stream {
            id: r.u64()?,
            first_seq: r.u64()?,
        };
        let truth = crate::bus::Stream {
            id: r.u64()?,
            first_seq: r.u64()?,
        };
        let last = r.u64()?.checked_sub(1);
        let (stamp, wall) = (r.u64()?, r.u64()?);
        let state = r.bytes()?.to_vec();
        Some(SourceCheckpoint {
            sensors,
            truth,
            last: last.map(|s| (s, stamp, wall)),
            state,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bus marks the record the process opened last (a static): tests that open records
    /// run one at a time, so that one's marks never land in another's record.
    fn serial() -> std::sync::MutexGuard<'static, ()> {
        static RECORDS: std::sync::Mutex<()> = std::sync::Mutex::new(());
        RECORDS.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn path(dir: &tempfile::TempDir) -> PathBuf {
        dir.path().join("stage.progress")
    }

    /// A reader that comes between a stage's creating its record and sizing it sees no record
    /// yet, not an error; once the stage has opened it, the record.
    #[test]
    fn a_record_being_created_is_not_there_yet() {
        let _serial = serial();
        let dir = tempfile::tempdir().unwrap();
        let p = path(&dir);
        std::fs::write(&p, b"").unwrap();
        assert!(Reader::open_at(&p).unwrap().is_none());
        let (_a, _) = Progress::open_at(&p, "stage", 7).unwrap();
        assert!(Reader::open_at(&p).unwrap().unwrap().snapshot().is_some());
    }

    #[test]
    fn a_crashed_instance_hands_its_last_commit_to_the_next() {
        let _serial = serial();
        let dir = tempfile::tempdir().unwrap();
        let p = path(&dir);
        {
            let (mut a, resumed) = Progress::open_at(&p, "stage", 7).unwrap();
            assert!(resumed.is_none(), "a new record has nothing to resume");
            let port = a.register(Direction::Input, "echoloc/sensors", 99);
            a.count(port, 41, 5);
            assert!(a.commit(b"one"));
            assert!(a.commit(b"two"));
            // Dropped without close: as if killed.
        }
        let (b, resumed) = Progress::open_at(&p, "stage", 7).unwrap();
        assert_eq!(resumed.as_deref(), Some(&b"two"[..]));
        let snap = Reader::open_at(&p).unwrap().unwrap().snapshot().unwrap();
        assert_eq!(snap.starts, 2);
        let port = snap.port(Direction::Input, "echoloc/sensors").unwrap();
        assert_eq!(
            (port.last_seq, port.count, port.stream_id),
            (Some(41), 1, 99)
        );
        drop(b);
    }

    #[test]
    fn counters_and_the_note_are_read_as_written_and_resumed_or_cleared_with_the_record() {
        let _serial = serial();
        let dir = tempfile::tempdir().unwrap();
        let p = path(&dir);
        let snap = || Reader::open_at(&p).unwrap().unwrap().snapshot().unwrap();
        {
            let (mut a, _) = Progress::open_at(&p, "stage", 7).unwrap();
            let refused = a.counter("refused claims");
            let other = a.counter("a-counter-name-longer-than-24-bytes");
            assert_eq!(
                a.counter("refused claims"),
                refused,
                "one name, one counter"
            );
            a.bump(refused, 2);
            a.bump(other, 1);
            assert!(a.commit(b"s"));
            assert_eq!(snap().note, None);
            a.set_note("model models/locations.safetensors (fnv 1234)");
            a.set_note("model: é".repeat(100).as_str()); // cut to MAX_NOTE at a char boundary
            let note = snap().note.unwrap();
            assert!(
                note.len() <= MAX_NOTE && note.starts_with("model: é"),
                "{note}"
            );
            a.set_note("model b");
            assert_eq!(snap().note.as_deref(), Some("model b"));
            assert_eq!(
                snap().counters,
                vec![
                    ("refused claims".to_string(), 2),
                    ("a-counter-name-longer-t".to_string() + "h", 1)
                ]
            );
            // Killed: the next instance of the same run goes on counting.
        }
        {
            let (mut b, resumed) = Progress::open_at(&p, "stage", 7).unwrap();
            assert!(resumed.is_some());
            let refused = b.counter("refused claims");
            assert_eq!(b.counted(refused), 2);
            b.close(Phase::Stopped);
        }
        // A fresh start (after a clean end) forgets them.
        let (_c, _) = Progress::open_at(&p, "stage", 7).unwrap();
        assert_eq!((snap().counters, snap().note), (vec![], None));
    }

    /// A stage that gave up waiting on its consumers hands the wait's start to its successor
    /// (health then shows one wait, not a restart that looks healthy every cycle); one that
    /// died while waiting but did not give up starts its own; a wait that ends clears it.
    #[test]
    fn a_stalled_instance_hands_its_wait_to_the_next() {
        let _serial = serial();
        let dir = tempfile::tempdir().unwrap();
        let p = path(&dir);
        let held = || {
            Reader::open_at(&p)
                .unwrap()
                .unwrap()
                .snapshot()
                .unwrap()
                .held_since_unix_ns
        };
        {
            let (mut a, _) = Progress::open_at(&p, "stage", 7).unwrap();
            assert!(a.commit(b"state"));
            begin_held(1234);
            begin_held(9999); // a later wait of the same hold keeps its start
            assert_eq!(held(), Some(1234));
            mark_stalled();
        }
        let (b, _) = Progress::open_at(&p, "stage", 7).unwrap();
        assert_eq!(held(), Some(1234));
        assert!(held_inherited());
        begin_held(5555);
        assert_eq!(held(), Some(1234));
        end_held();
        assert_eq!(held(), None);
        assert!(!held_inherited());
        begin_held(4321);
        drop(b); // killed while waiting, not stalled
        let (c, _) = Progress::open_at(&p, "stage", 7).unwrap();
        assert_eq!(held(), None);
        drop(c);
    }

    #[test]
    fn a_clean_end_or_other_settings_start_fresh() {
        let _serial = serial();
        let dir = tempfile::tempdir().unwrap();
        let p = path(&dir);
        {
            let (mut a, _) = Progress::open_at(&p, "stage", 7).unwrap();
            a.register(Direction::Output, "echoloc/sensors", 1);
            a.commit(b"x");
            a.close(Phase::Finished);
        }
        let (mut b, resumed) = Progress::open_at(&p, "stage", 7).unwrap();
        assert!(resumed.is_none(), "closed cleanly: fresh");
        assert!(Reader::open_at(&p)
            .unwrap()
            .unwrap()
            .snapshot()
            .unwrap()
            .ports
            .is_empty());
        b.commit(b"y");
        drop(b);
        let (_c, resumed) = Progress::open_at(&p, "stage", 8).unwrap();
        assert!(resumed.is_none(), "another fingerprint: fresh");
    }

    #[test]
    fn a_torn_commit_leaves_the_previous_state() {
        let _serial = serial();
        let dir = tempfile::tempdir().unwrap();
        let p = path(&dir);
        {
            let (mut a, _) = Progress::open_at(&p, "stage", 1).unwrap();
            a.commit(b"complete");
            // A commit killed after writing its bytes but before publishing its generation:
            let next = a.generation + 1;
            let o = slot_offset((next % 2) as usize);
            a.map.write(o + SLOT_HEADER, b"half-writ");
            a.map.word(o + 8).store(9, Ordering::Release);
        }
        let (_b, resumed) = Progress::open_at(&p, "stage", 1).unwrap();
        assert_eq!(resumed.as_deref(), Some(&b"complete"[..]));
    }

    #[test]
    fn two_instances_of_one_service_are_refused_with_the_owner() {
        let _serial = serial();
        let dir = tempfile::tempdir().unwrap();
        let p = path(&dir);
        let (_a, _) = Progress::open_at(&p, "recorder", 1).unwrap();
        let e = Progress::open_at(&p, "recorder", 1).err().unwrap();
        let text = e.to_string();
        assert!(
            text.contains("another 'recorder'")
                && text.contains(&format!("pid {}", std::process::id())),
            "{text}"
        );
    }

    #[test]
    fn a_file_that_is_not_a_record_is_refused() {
        let _serial = serial();
        let dir = tempfile::tempdir().unwrap();
        let p = path(&dir);
        std::fs::write(&p, b"something else entirely").unwrap();
        let e = Progress::open_at(&p, "x", 1).err().unwrap();
        assert!(matches!(e, ProgressError::Foreign { .. }), "{e}");
    }

    #[test]
    fn state_words_round_trip_and_stop_at_the_end() {
        let mut w = StateWriter::new();
        w.u64(5).f64(-0.25).f32s(&[1.0, 2.5]).bytes(b"ab");
        let mut r = StateReader::new(w.as_slice());
        assert_eq!(r.u64(), Some(5));
        assert_eq!(r.f64(), Some(-0.25));
        assert_eq!(r.f32s(), Some(vec![1.0, 2.5]));
        assert_eq!(r.bytes(), Some(&b"ab"[..]));
        assert_eq!(r.u64(), None);
        let mut r = StateReader::new(&[9, 0, 0, 0, 0, 0, 0, 0, 1]);
        assert_eq!(r.f32s(), None, "a length past the end is refused");
    }

    #[test]
    fn a_stage_checkpoint_round_trips() {
        use crate::msg::SensorFrame;
        let c = StageCheckpoint {
            input: 11,
            output: crate::bus::Stream {
                id: 12,
                first_seq: 3,
            },
            done: Some(0),
            pending: Some(SensorFrame {
                seq: 1,
                ..Default::default()
            }),
            state: vec![1, 2, 3],
        };
        let mut w = StateWriter::new();
        c.encode(&mut w);
        let d = StageCheckpoint::<SensorFrame>::decode(w.as_slice()).unwrap();
        assert_eq!(d, c);
        assert_eq!(d.resume_after(), Some(1));
        let none = StageCheckpoint::<SensorFrame> {
            done: None,
            pending: None,
            ..c
        };
        none.encode(&mut w);
        let d = StageCheckpoint::<SensorFrame>::decode(w.as_slice()).unwrap();
        assert_eq!((d.done, d.pending, d.resume_after()), (None, None, None));
        assert!(StageCheckpoint::<SensorFrame>::decode(&[1, 2]).is_none());
    }

    #[test]
    fn names_are_file_safe() {
        assert!(valid_name("reservoir-locations"));
        assert!(valid_name("downsampler_10.a"));
        assert!(!valid_name("../x"));
        assert!(!valid_name(""));
        assert!(!valid_name("a b"));
    }
}
