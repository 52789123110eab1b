//! Blocks of raw frames: which raw frames a downsampled frame (and so a prediction) stands for.
//!
//! Block k at factor d_t covers the raw frames with seq k·d_t ..= (k+1)·d_t − 1. Blocks align
//! to seq, not to when a stage started, so the downsampler, the reservoir service, the
//! trainer, the monitor and the kidnapping analysis agree on the blocks without talking. This
//! is the one definition they all use; [`Prediction::raw_frames`] reads it back off the wire.

use crate::msg::Prediction;
use std::ops::{Range, RangeInclusive};

/// The block raw frame `raw_seq` belongs to. `d_t` ≥ 1 (the downsampler and the model loader
/// refuse 0).
pub fn block_of(raw_seq: u64, d_t: u32) -> u64 {
    assert!(d_t >= 1, "d_t = 0 has no blocks");
    raw_seq / d_t as u64
}

/// Whether `raw_seq` is the first raw frame of its block.
pub fn starts_block(raw_seq: u64, d_t: u32) -> bool {
    assert!(d_t >= 1, "d_t = 0 has no blocks");
    raw_seq.is_multiple_of(d_t as u64)
}

/// The raw frames block `block` covers, or `None` if they lie beyond u64 (a seq no stream
/// reaches; an untrusted one can).
pub fn raw_frames(block: u64, d_t: u32) -> Option<RangeInclusive<u64>> {
    assert!(d_t >= 1, "d_t = 0 has no blocks");
    let first = block.checked_mul(d_t as u64)?;
    let last = first.checked_add(d_t as u64 - 1)?;
    Some(first..=last)
}

/// The positions of block number `i`'s raw frames in a sequence of whole blocks (the
/// trainer's: gaps skipped, so index i·d_t starts block i).
pub fn raw_positions(i: usize, d_t: u32) -> Range<usize> {
    let d = d_t as usize;
    i * d..(i + 1) * d
}

/// The label of a block: the most frequent of its raw labels (ties: the latest to occur). The
/// trainer labels its blocks with it and an online learner its taught blocks.
pub fn majority(labels: &[i32]) -> i32 {
    let mut best = (0usize, labels.last().copied().unwrap_or(-1));
    for l in labels.iter().rev() {
        let n = labels.iter().filter(|x| *x == l).count();
        if n > best.0 {
            best = (n, *l);
        }
    }
    best.1
}

/// Each block's value repeated `d_t` times: the raw-frame sequence of whole blocks.
pub fn upsample<T: Copy>(per_block: &[T], d_t: u32) -> Vec<T> {
    per_block
        .iter()
        .flat_map(|p| std::iter::repeat_n(*p, d_t as usize))
        .collect()
}

impl Prediction {
    /// The raw frames this prediction covers, `frame_seq − frames_covered + 1 ..= frame_seq`,
    /// or `None` if the fields (untrusted, off the wire) describe no such range.
    pub fn raw_frames(&self) -> Option<RangeInclusive<u64>> {
        let covered = (self.frames_covered as u64).checked_sub(1)?;
        let first = self.frame_seq.checked_sub(covered)?;
        Some(first..=self.frame_seq)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_raw_frame_is_in_exactly_the_block_that_covers_it() {
        for d_t in [1u32, 4, 10, 15, 20] {
            for seq in 0..200u64 {
                let b = block_of(seq, d_t);
                assert!(raw_frames(b, d_t).unwrap().contains(&seq), "{seq} {d_t}");
                assert_eq!(
                    starts_block(seq, d_t),
                    *raw_frames(b, d_t).unwrap().start() == seq
                );
                let at = seq as usize;
                assert!(raw_positions(b as usize, d_t).contains(&at));
            }
        }
        assert_eq!(raw_frames(3, 10), Some(30..=39));
        assert_eq!(upsample(&[7, 8], 3), [7, 7, 7, 8, 8, 8]);
    }

    #[test]
    fn blocks_beyond_u64_are_none_not_wrapped() {
        assert_eq!(raw_frames(u64::MAX, 10), None);
        assert_eq!(raw_frames(u64::MAX / 10 + 1, 10), None);
        assert_eq!(raw_frames(u64::MAX, 1), Some(u64::MAX..=u64::MAX));
    }

    #[test]
    fn a_prediction_reads_back_its_block_and_refuses_impossible_fields() {
        let p = |frame_seq, frames_covered| Prediction {
            frame_seq,
            frames_covered,
            ..Default::default()
        };
        assert_eq!(p(39, 10).raw_frames(), Some(30..=39));
        assert_eq!(p(9, 10).raw_frames(), Some(0..=9));
        assert_eq!(p(8, 10).raw_frames(), None, "would start before seq 0");
        assert_eq!(p(10, 0).raw_frames(), None);
        assert_eq!(p(u64::MAX, 2).raw_frames(), Some(u64::MAX - 1..=u64::MAX));
        assert_eq!(p(0, u32::MAX).raw_frames(), None);
    }
}
