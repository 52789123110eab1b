//! A lossless publisher's last messages, kept in a shared-memory ring beside its progress
//! record (`/dev/shm/<prefix>echoloc.<service>.<topic>.retained`, see [`crate::shm`]), so that
//! they outlive the publisher.
//!
//! Why: iceoryx2 keeps a topic's history, and the samples queued for each subscriber, in the
//! publisher's own data segment. A consumer whose successor resumes takes what it had not
//! processed from that history; but when the publisher died too (`kill -9` of a stage and its
//! consumer, or of both with the supervisor), the history went with it, and the consumer's
//! successor would count as missing what the stage had published and nobody had taken. The
//! credit ([`crate::bus::LOSSLESS_CREDIT`]) bounds what a consumer may leave unprocessed at
//! [`crate::bus::HISTORY`] messages; the ring holds the last [`crate::bus::HISTORY`], so the
//! stage's successor re-sends them first ([`crate::bus::Publisher::resend_retained`]) and every
//! consumer drops those it had as duplicates.
//!
//! Layout: a 64-byte header (magic, stream id, message size, slots), then one slot per
//! `seq % slots`: a word `seq + 1` (0: empty or being written) and the message's bytes. A put
//! clears the word, copies the bytes, then stores the word, so a kill in the middle leaves an
//! empty slot, never a torn message. There is one writer: the publisher, whose service's
//! record lock makes it the only instance; a successor reads the ring only once its
//! predecessor is dead.

use crate::msg::Message;
use crate::shm::MappedFile;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

const MAGIC: u64 = u64::from_le_bytes(*b"ECHORET1");
const W_MAGIC: usize = 0;
const W_STREAM: usize = 8;
const W_SIZE: usize = 16;
const W_SLOTS: usize = 24;
const HEADER: usize = 64;

/// Where service `service`'s ring for `topic` is, on the run with iceoryx2 config `config`.
pub fn path(config: &iceoryx2::config::Config, service: &str, topic: &str) -> PathBuf {
    let topic: String = topic
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    crate::shm::path(
        &crate::progress::iox_prefix(config),
        &format!("{service}.{topic}.retained"),
    )
}

/// The ring of one publisher's last messages of type `T`.
pub struct Retained<T: Message> {
    map: MappedFile,
    slots: usize,
    _t: std::marker::PhantomData<T>,
}

impl<T: Message> std::fmt::Debug for Retained<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Retained({}, {} slots)",
            self.map.path().display(),
            self.slots
        )
    }
}

fn slot_size<T>() -> usize {
    8 + std::mem::size_of::<T>().next_multiple_of(8)
}

impl<T: Message> Retained<T> {
    /// Opens (creating it if needed) the ring at `path` for stream `stream_id` with `slots`
    /// slots, and returns what it retained of that stream: the messages of the last `slots`
    /// `seq`s, in `seq` order. A ring of another stream or message type starts empty.
    pub fn open(
        path: &Path,
        stream_id: u64,
        slots: usize,
    ) -> std::io::Result<(Retained<T>, Vec<T>)> {
        let len = HEADER + slots * slot_size::<T>();
        let map = MappedFile::open(path, len, true)?;
        let ring = Retained {
            map,
            slots,
            _t: std::marker::PhantomData,
        };
        let same = ring.map.word(W_MAGIC).load(Ordering::Acquire) == MAGIC
            && ring.map.word(W_STREAM).load(Ordering::Acquire) == stream_id
            && ring.map.word(W_SIZE).load(Ordering::Acquire) == std::mem::size_of::<T>() as u64
            && ring.map.word(W_SLOTS).load(Ordering::Acquire) == slots as u64;
        let kept = if same { ring.contents() } else { Vec::new() };
        if !same {
            ring.map.word(W_MAGIC).store(0, Ordering::Release);
            for i in 0..slots {
                ring.map.word(ring.slot(i)).store(0, Ordering::Release);
            }
            ring.map.word(W_STREAM).store(stream_id, Ordering::Release);
            ring.map
                .word(W_SIZE)
                .store(std::mem::size_of::<T>() as u64, Ordering::Release);
            ring.map
                .word(W_SLOTS)
                .store(slots as u64, Ordering::Release);
            ring.map.word(W_MAGIC).store(MAGIC, Ordering::Release);
        }
        Ok((ring, kept))
    }

    fn slot(&self, i: usize) -> usize {
        HEADER + i * slot_size::<T>()
    }

    /// Keeps `msg` (before it is sent: a kill between the two leaves it retained, and the
    /// successor's re-send is then its first send).
    pub fn put(&mut self, msg: &T) {
        let at = self.slot((msg.seq() % self.slots as u64) as usize);
        self.map.word(at).store(0, Ordering::Release);
        self.map.write(at + 8, bytemuck::bytes_of(msg));
        self.map
            .word(at)
            .store(msg.seq().wrapping_add(1), Ordering::Release);
    }

    /// The messages of the newest `slots` `seq`s in the ring, in `seq` order (a slot left from
    /// before a gap in `seq` is older than that and not among them).
    fn contents(&self) -> Vec<T> {
        let mut out: Vec<T> = Vec::new();
        let mut buf = vec![0u8; std::mem::size_of::<T>()];
        for i in 0..self.slots {
            let at = self.slot(i);
            let Some(seq) = self.map.word(at).load(Ordering::Acquire).checked_sub(1) else {
                continue;
            };
            self.map.read(at + 8, &mut buf);
            let msg: T = bytemuck::pod_read_unaligned(&buf);
            // A slot holds the seq its word names, in the slot that seq maps to.
            if msg.seq() == seq && (seq % self.slots as u64) as usize == i {
                out.push(msg);
            }
        }
        out.sort_by_key(|m| m.seq());
        if let Some(newest) = out.last().map(|m| m.seq()) {
            let oldest = newest.saturating_sub(self.slots as u64 - 1);
            out.retain(|m| m.seq() >= oldest);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SensorFrame;

    fn frame(seq: u64) -> SensorFrame {
        SensorFrame {
            seq,
            stamp_ns: seq * 64_000_000,
            ..Default::default()
        }
    }

    fn seqs(v: &[SensorFrame]) -> Vec<u64> {
        v.iter().map(|m| m.seq).collect()
    }

    #[test]
    fn a_successor_gets_the_last_slots_messages_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r");
        let (mut ring, kept) = Retained::<SensorFrame>::open(&p, 7, 8).unwrap();
        assert!(kept.is_empty());
        for s in 0..21 {
            ring.put(&frame(s));
        }
        drop(ring);
        let (_, kept) = Retained::<SensorFrame>::open(&p, 7, 8).unwrap();
        assert_eq!(seqs(&kept), (13..21).collect::<Vec<_>>());
        assert_eq!(kept[3], frame(16));
    }

    #[test]
    fn another_stream_starts_empty() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r");
        let (mut ring, _) = Retained::<SensorFrame>::open(&p, 7, 8).unwrap();
        ring.put(&frame(0));
        drop(ring);
        let (mut ring, kept) = Retained::<SensorFrame>::open(&p, 8, 8).unwrap();
        assert!(kept.is_empty());
        ring.put(&frame(5));
        drop(ring);
        let (_, kept) = Retained::<SensorFrame>::open(&p, 8, 8).unwrap();
        assert_eq!(seqs(&kept), vec![5]);
    }

    #[test]
    fn a_slot_from_before_a_gap_is_not_retained_and_a_torn_put_is_empty() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r");
        let (mut ring, _) = Retained::<SensorFrame>::open(&p, 1, 4).unwrap();
        for s in [0, 1, 2, 3, 4, 5, 7] {
            ring.put(&frame(s));
        }
        // 6 was never sent (a block dropped for a lost frame): slot 2 still holds seq 2,
        // older than the last 4 seqs.
        drop(ring);
        let (ring, kept) = Retained::<SensorFrame>::open(&p, 1, 4).unwrap();
        assert_eq!(seqs(&kept), vec![4, 5, 7]);
        // The put of seq 7 killed after clearing its slot's word: the slot is empty.
        ring.map.word(ring.slot(3)).store(0, Ordering::Release);
        drop(ring);
        let (_, kept) = Retained::<SensorFrame>::open(&p, 1, 4).unwrap();
        assert_eq!(seqs(&kept), vec![2, 4, 5]);
    }
}
