//! The recorder's journal: every message the recorder takes off a queue is copied here first,
//! into shared memory (see `echoloc_schemas::shm`), until the MCAP chunk that holds it is in
//! the file. A recorder killed with its chunk half full loses nothing: its successor finds
//! those messages here and writes them first.
//!
//! Layout (`/dev/shm/<prefix>echoloc.<service>.journal`): a header word with the current
//! generation, a table of the topics (index → name and stream id), then entries. An entry is
//! `[commit][length][payload, padded to 8 bytes]`; its commit word (magic, generation, topic
//! index) is stored last, so a reader sees an entry only once it is whole. [`Journal::reset`]
//! (after a flush) starts a new generation: the old entries stop counting without being erased.

use echoloc_schemas::shm::{self, MappedFile};
use std::path::PathBuf;
use std::sync::atomic::Ordering;

/// Topics the table holds.
pub const MAX_TOPICS: usize = 32;
const TOPIC_NAME: usize = 48;
const TOPIC_SLOT: usize = 64; // name, stream id, reserved
const W_GENERATION: usize = 0;
const TABLE: usize = 64;
const ENTRIES: usize = TABLE + MAX_TOPICS * TOPIC_SLOT;
const MAGIC: u64 = 0xEC10;

/// A journal being written.
pub struct Journal {
    map: MappedFile,
    generation: u64,
    end: usize,
    topics: Vec<(String, u64)>,
}

/// What a journal held when its writer died.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recovered {
    /// Topic table: name and stream id.
    pub topics: Vec<(String, u64)>,
    /// Entries in the order they were taken: topic index and the message's bytes.
    pub entries: Vec<(usize, Vec<u8>)>,
}

fn commit_word(generation: u64, topic: usize) -> u64 {
    (MAGIC << 48) | ((generation & 0xffff_ffff) << 16) | topic as u64
}

impl Journal {
    /// Opens the journal at `path` with room for `capacity` bytes of entries, and reads what a
    /// previous writer left in its current generation. Nothing is appended until
    /// [`Journal::start`]: until then what was recovered stays recoverable (the caller writes it
    /// somewhere durable first).
    pub fn open(path: PathBuf, capacity: usize) -> std::io::Result<(Journal, Recovered)> {
        let map = MappedFile::open(&path, ENTRIES + capacity, true)?;
        let generation = map.word(W_GENERATION).load(Ordering::Acquire);
        let j = Journal {
            end: ENTRIES,
            generation,
            topics: Vec::new(),
            map,
        };
        let recovered = j.read();
        Ok((j, recovered))
    }

    /// Starts this writer's own entries: a new generation and an empty topic table.
    pub fn start(&mut self) {
        for i in 0..MAX_TOPICS * TOPIC_SLOT / 8 {
            self.map.word(TABLE + 8 * i).store(0, Ordering::Release);
        }
        self.topics.clear();
        self.reset();
    }

    fn read(&self) -> Recovered {
        let mut out = Recovered::default();
        for i in 0..MAX_TOPICS {
            let base = TABLE + i * TOPIC_SLOT;
            let mut name = vec![0u8; TOPIC_NAME];
            self.map.read(base, &mut name);
            let end = name.iter().position(|c| *c == 0).unwrap_or(TOPIC_NAME);
            if end == 0 {
                break;
            }
            let stream = self.map.word(base + TOPIC_NAME).load(Ordering::Acquire);
            out.topics
                .push((String::from_utf8_lossy(&name[..end]).into_owned(), stream));
        }
        let mut off = ENTRIES;
        while off + 16 <= self.map.len() {
            let c = self.map.word(off).load(Ordering::Acquire);
            let topic = (c & 0xffff) as usize;
            if c >> 48 != MAGIC
                || (c >> 16) & 0xffff_ffff != self.generation & 0xffff_ffff
                || topic >= out.topics.len()
            {
                break;
            }
            let len = self.map.word(off + 8).load(Ordering::Acquire) as usize;
            if off + 16 + len > self.map.len() {
                break;
            }
            let mut bytes = vec![0; len];
            self.map.read(off + 16, &mut bytes);
            out.entries.push((topic, bytes));
            off += 16 + len.next_multiple_of(8);
        }
        out
    }

    /// The index of `topic` (with stream `stream_id`) in the table, adding it.
    pub fn topic(&mut self, topic: &str, stream_id: u64) -> Option<usize> {
        if let Some(i) = self.topics.iter().position(|(n, _)| n == topic) {
            return Some(i);
        }
        if self.topics.len() == MAX_TOPICS || topic.len() > TOPIC_NAME {
            return None;
        }
        let i = self.topics.len();
        let base = TABLE + i * TOPIC_SLOT;
        self.map
            .word(base + TOPIC_NAME)
            .store(stream_id, Ordering::Release);
        let mut name = [0u8; TOPIC_NAME];
        name[..topic.len()].copy_from_slice(topic.as_bytes());
        self.map.write(base, &name);
        self.topics.push((topic.to_string(), stream_id));
        Some(i)
    }

    /// Appends a message; false if the journal is full (the caller flushes and resets).
    pub fn append(&mut self, topic: usize, bytes: &[u8]) -> bool {
        let size = 16 + bytes.len().next_multiple_of(8);
        if self.end + size > self.map.len() {
            return false;
        }
        let off = self.end;
        self.map
            .word(off + 8)
            .store(bytes.len() as u64, Ordering::Release);
        self.map.write(off + 16, bytes);
        // Whole: now it counts.
        self.map
            .word(off)
            .store(commit_word(self.generation, topic), Ordering::Release);
        self.end += size;
        true
    }

    /// Bytes of entries written in this generation.
    pub fn used(&self) -> usize {
        self.end - ENTRIES
    }

    /// Bytes of entries it holds at most.
    pub fn capacity(&self) -> usize {
        self.map.len() - ENTRIES
    }

    /// Forgets the entries (they are in the file now): a new generation.
    pub fn reset(&mut self) {
        self.generation += 1;
        self.map
            .word(W_GENERATION)
            .store(self.generation, Ordering::Release);
        self.end = ENTRIES;
    }
}

/// Where the journal of recorder service `name` on the run with iceoryx2 config `config` is.
pub fn path(config: &iceoryx2::config::Config, name: &str) -> PathBuf {
    shm::path(
        &echoloc_schemas::progress::iox_prefix(config),
        &format!("{name}.journal"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dead_writers_entries_are_recovered_and_a_reset_forgets_them() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("j");
        {
            let (mut j, rec) = Journal::open(p.clone(), 4096).unwrap();
            assert_eq!(rec, Recovered::default());
            j.start();
            let a = j.topic("echoloc/sensors", 7).unwrap();
            let b = j.topic("echoloc/truth", 8).unwrap();
            assert!(j.append(a, b"first"));
            assert!(j.reset_then_append_is_separate(b));
        }
        let (j, rec) = Journal::open(p.clone(), 4096).unwrap();
        assert_eq!(
            rec.topics,
            vec![
                ("echoloc/sensors".to_string(), 7),
                ("echoloc/truth".to_string(), 8)
            ]
        );
        assert_eq!(rec.entries, vec![(1, b"second!!x".to_vec())]);
        // Until `start`, a second look finds the same (the first successor died too early).
        drop(j);
        let (mut j, again) = Journal::open(p.clone(), 4096).unwrap();
        assert_eq!(again, rec);
        j.start();
        // A torn entry (bytes written, commit not) is not seen.
        let t = j.topic("echoloc/sensors", 7).unwrap();
        assert!(j.append(t, b"whole"));
        let off = j.end;
        j.map.word(off + 8).store(4, Ordering::Release);
        j.map.write(off + 16, b"torn");
        drop(j);
        let (mut j, rec) = Journal::open(p.clone(), 4096).unwrap();
        assert_eq!(rec.entries, vec![(0, b"whole".to_vec())]);
        j.start();
        // Full: refused, not wrapped.
        let t = j.topic("echoloc/sensors", 7).unwrap();
        let big = vec![1u8; 1000];
        let mut n = 0;
        while j.append(t, &big) {
            n += 1;
        }
        assert_eq!(n, 4);
        assert!(j.used() <= j.capacity());
        j.reset();
        assert_eq!(j.used(), 0);
        drop(j);
        let (_, rec) = Journal::open(p, 4096).unwrap();
        assert!(rec.entries.is_empty(), "reset: nothing left to recover");
    }

    impl Journal {
        fn reset_then_append_is_separate(&mut self, topic: usize) -> bool {
            self.reset();
            self.append(topic, b"second!!x")
        }
    }
}
