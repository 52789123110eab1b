//! # echoloc-downsampler: the paper's resampling
//!
//! The reservoir runs on block means of `d_t` raw frames, and its predictions are upsampled back
//! (each repeated `d_t` times) to be scored against every raw frame. This crate is that one
//! implementation, shared by the live downsampler service and the offline trainer.
//!
//! ```
//! use echoloc_downsampler::BlockMean;
//! use echoloc_schemas::SensorFrame;
//! let mut ds = BlockMean::new(2).unwrap();
//! assert!(ds.push(&SensorFrame { seq: 0, ..Default::default() }).is_none());
//! let block = ds.push(&SensorFrame { seq: 1, ..Default::default() }).unwrap();
//! assert_eq!((block.frame.seq, block.last_seq), (0, 1));
//! ```
#![warn(missing_docs)]

use echoloc_schemas::progress::{StateReader, StateWriter};
use echoloc_schemas::{blocks, SensorFrame, MAX_VALUES};

pub mod service;

/// Errors of the downsampling.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DownsampleError {
    /// d_t = 0.
    #[error("d_t = 0: the downsampling factor must be at least 1")]
    ZeroFactor,
}

/// One downsampled frame and the raw frames it covers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Block {
    /// The block mean: `seq` counts blocks from 0, `stamp_ns` is the last raw frame's, every
    /// value is the mean over the block (in its raw unit), and the counts are the raw frames'.
    pub frame: SensorFrame,
    /// `seq` of the first raw frame in the block.
    pub first_seq: u64,
    /// `seq` of the last raw frame in the block.
    pub last_seq: u64,
}

/// Streaming block mean over `d_t` raw frames, aligned to `seq`: block k covers the raw frames
/// with seq k·d_t .. (k+1)·d_t − 1 and has seq k. A block that misses a raw frame (a gap, or a
/// start in mid-block) is not emitted, never padded or shortened: it is counted in
/// [`BlockMean::dropped`]. The live downsampler and the trainer both use this, so a prediction
/// made live and one made offline from a recording of the same frames cover the same frames.
/// A frame whose counts (its robot's layout) differ from the block's so far breaks the block
/// as a gap does: a mean over two layouts would mix values of different sensors.
#[derive(Debug, Clone)]
pub struct BlockMean {
    d_t: u32,
    sum: [f64; MAX_VALUES],
    layout: (u32, u32),
    count: u32,
    first_seq: u64,
    next_seq: Option<u64>,
    // The block whose remaining frames are being dropped (counted once).
    skipping: Option<u64>,
    dropped: Dropped,
}

/// Raw frames that did not make a complete block.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Dropped {
    /// Blocks left incomplete (by a gap in `seq`, or by starting or ending mid-block).
    pub blocks: u64,
    /// Raw frames in those blocks.
    pub frames: u64,
}

impl BlockMean {
    /// A downsampler by factor `d_t` (≥ 1).
    pub fn new(d_t: u32) -> Result<BlockMean, DownsampleError> {
        if d_t == 0 {
            return Err(DownsampleError::ZeroFactor);
        }
        Ok(BlockMean {
            d_t,
            sum: [0.0; MAX_VALUES],
            layout: (0, 0),
            count: 0,
            first_seq: 0,
            next_seq: None,
            skipping: None,
            dropped: Dropped::default(),
        })
    }

    /// The factor.
    pub fn d_t(&self) -> u32 {
        self.d_t
    }

    fn abandon(&mut self) {
        if self.count > 0 {
            self.dropped.blocks += 1;
            self.dropped.frames += self.count as u64;
            self.skipping = Some(blocks::block_of(self.first_seq, self.d_t));
        }
        self.sum = [0.0; MAX_VALUES];
        self.count = 0;
    }

    /// Adds a raw frame; the last frame of a block (seq ≡ d_t − 1 mod d_t) completes it if none
    /// of its frames was missing.
    pub fn push(&mut self, raw: &SensorFrame) -> Option<Block> {
        let layout = (raw.num_ranges, raw.num_actuators);
        let contiguous = self.next_seq == Some(raw.seq) && layout == self.layout;
        self.layout = layout;
        self.next_seq = Some(raw.seq.wrapping_add(1));
        if blocks::starts_block(raw.seq, self.d_t) {
            self.abandon();
            self.first_seq = raw.seq;
        } else if !contiguous || self.count == 0 {
            // A gap inside the block (or a start in mid-block): wait for the next block.
            self.abandon();
            self.dropped.frames += 1;
            let block = blocks::block_of(raw.seq, self.d_t);
            if self.skipping != Some(block) {
                self.dropped.blocks += 1;
                self.skipping = Some(block);
            }
            return None;
        }
        for (s, v) in self.sum.iter_mut().zip(raw.inputs()) {
            *s += *v as f64;
        }
        self.count += 1;
        if self.count < self.d_t {
            return None;
        }
        let n = self.d_t as f64;
        let mut frame = SensorFrame {
            seq: blocks::block_of(raw.seq, self.d_t),
            stamp_ns: raw.stamp_ns,
            num_ranges: raw.num_ranges,
            num_actuators: raw.num_actuators,
            ..Default::default()
        };
        for (m, s) in frame.value.iter_mut().zip(&self.sum).take(raw.len()) {
            *m = (s / n) as f32;
        }
        let block = Block {
            frame,
            first_seq: self.first_seq,
            last_seq: raw.seq,
        };
        self.sum = [0.0; MAX_VALUES];
        self.count = 0;
        Some(block)
    }

    /// Raw frames waiting in an incomplete block.
    pub fn pending(&self) -> u32 {
        self.count
    }

    /// What was dropped so far (not counting the frames [`BlockMean::pending`]).
    pub fn dropped(&self) -> Dropped {
        self.dropped
    }

    /// Writes the whole state (the partial block included), for a restarted downsampler to
    /// carry on exactly where this one stopped.
    pub fn save(&self, w: &mut StateWriter) {
        w.u64(self.d_t as u64)
            .u64(self.layout.0 as u64)
            .u64(self.layout.1 as u64);
        for s in self.sum {
            w.f64(s);
        }
        w.u64(self.count as u64)
            .u64(self.first_seq)
            .u64(self.next_seq.map_or(0, |s| s.wrapping_add(1)))
            .u64(self.skipping.map_or(0, |s| s + 1))
            .u64(self.dropped.blocks)
            .u64(self.dropped.frames);
    }

    /// The state [`BlockMean::save`] wrote, if it is one of factor `d_t`.
    pub fn restore(d_t: u32, r: &mut StateReader) -> Option<BlockMean> {
        if r.u64()? != d_t as u64 || d_t == 0 {
            return None;
        }
        let layout = (u32::try_from(r.u64()?).ok()?, u32::try_from(r.u64()?).ok()?);
        let mut sum = [0.0; MAX_VALUES];
        for s in sum.iter_mut() {
            *s = r.f64()?;
        }
        let count = u32::try_from(r.u64()?).ok().filter(|c| *c < d_t)?;
        Some(BlockMean {
            d_t,
            sum,
            layout,
            count,
            first_seq: r.u64()?,
            next_seq: r.u64()?.checked_sub(1),
            skipping: r.u64()?.checked_sub(1),
            dropped: Dropped {
                blocks: r.u64()?,
                frames: r.u64()?,
            },
        })
    }
}

/// Downsamples a whole sequence; a trailing incomplete block is left out (as live).
pub fn downsample(raw: &[SensorFrame], d_t: u32) -> Result<Vec<Block>, DownsampleError> {
    let mut ds = BlockMean::new(d_t)?;
    Ok(raw.iter().filter_map(|f| ds.push(f)).collect())
}

pub use echoloc_schemas::blocks::majority;

/// The raw frames of each block: for blocks from [`downsample`] of `raw`, the index range in
/// `raw` of each block's d_t frames.
pub fn block_ranges(raw: &[SensorFrame], blocks: &[Block]) -> Vec<std::ops::Range<usize>> {
    blocks
        .iter()
        .map(|b| {
            let start = raw.partition_point(|f| f.seq < b.first_seq);
            let end = raw.partition_point(|f| f.seq <= b.last_seq);
            start..end
        })
        .collect()
}

pub use echoloc_schemas::blocks::upsample;

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u64) -> SensorFrame {
        SensorFrame::new(
            seq,
            (seq + 1) * 32,
            &[seq as f32 * 0.1; 8],
            &[1.0, -(seq as f32)],
        )
    }

    #[test]
    fn any_robots_layout_is_averaged_and_a_layout_change_breaks_the_block() {
        // 17 ranges and a steering value, as SINAR sends them.
        let sinar = |seq: u64| SensorFrame::new(seq, seq, &[seq as f32; 17], &[0.5]);
        let raw: Vec<_> = (0..4).map(sinar).collect();
        let b = downsample(&raw, 2).unwrap();
        assert_eq!(b.len(), 2);
        assert_eq!((b[1].frame.num_ranges, b[1].frame.num_actuators), (17, 1));
        assert_eq!(b[1].frame.ranges(), &[2.5; 17]);
        assert_eq!(b[1].frame.actuators(), &[0.5]);
        assert!(b[1].frame.value[18..].iter().all(|v| *v == 0.0));
        // Frame 1 comes from another layout: block 0 is dropped, not a mix of two robots.
        let mixed = [sinar(0), frame(1), sinar(2), sinar(3)];
        let mut ds = BlockMean::new(2).unwrap();
        let out: Vec<_> = mixed.iter().filter_map(|f| ds.push(f)).collect();
        assert_eq!(out.iter().map(|b| b.frame.seq).collect::<Vec<_>>(), vec![1]);
        assert_eq!(ds.dropped().blocks, 1);
    }

    #[test]
    fn block_means_cover_exactly_d_t_frames() {
        let raw: Vec<_> = (0..10).map(frame).collect();
        let blocks = downsample(&raw, 3).unwrap();
        assert_eq!(blocks.len(), 3, "the incomplete last block is left out");
        let b = blocks[1];
        assert_eq!((b.first_seq, b.last_seq, b.frame.seq), (3, 5, 1));
        assert_eq!(b.frame.stamp_ns, raw[5].stamp_ns);
        assert!((b.frame.ranges()[0] - 0.4).abs() < 1e-6);
        assert_eq!(b.frame.actuators(), [1.0, -4.0]);
        assert_eq!(downsample(&raw, 1).unwrap().len(), 10);
        assert_eq!(downsample(&raw, 0), Err(DownsampleError::ZeroFactor));
        let mut ds = BlockMean::new(4).unwrap();
        raw.iter().take(6).for_each(|f| {
            ds.push(f);
        });
        assert_eq!(ds.pending(), 2);
    }

    #[test]
    fn a_restored_block_mean_carries_on_bit_for_bit() {
        let raw: Vec<_> = (0..23).map(frame).collect();
        let whole = downsample(&raw, 5).unwrap();
        // Stop after 7 frames (in mid-block), save, restore, feed the rest.
        let mut a = BlockMean::new(5).unwrap();
        let mut out: Vec<_> = raw[..7].iter().filter_map(|f| a.push(f)).collect();
        let mut w = StateWriter::new();
        a.save(&mut w);
        let mut b = BlockMean::restore(5, &mut StateReader::new(w.as_slice())).unwrap();
        out.extend(raw[7..].iter().filter_map(|f| b.push(f)));
        assert_eq!(out, whole);
        assert_eq!(b.dropped(), Dropped::default());
        assert!(BlockMean::restore(4, &mut StateReader::new(w.as_slice())).is_none());
        assert!(BlockMean::restore(5, &mut StateReader::new(&w.as_slice()[..20])).is_none());
    }

    #[test]
    fn upsampling_maps_each_prediction_to_exactly_its_d_t_raw_frames() {
        let up = upsample(&[7, 8, 9], 4);
        assert_eq!(up.len(), 12);
        for (i, p) in up.iter().enumerate() {
            assert_eq!(*p, [7, 8, 9][i / 4]);
        }
        // The block of raw frame i is i / d_t: the same map the downsampler uses.
        let raw: Vec<_> = (0..12).map(frame).collect();
        let blocks = downsample(&raw, 4).unwrap();
        for (i, f) in raw.iter().enumerate() {
            let b = blocks[i / 4];
            assert!(b.first_seq <= f.seq && f.seq <= b.last_seq);
        }
    }

    #[test]
    fn majority_takes_the_most_frequent_label() {
        assert_eq!(majority(&[1, 1, 2]), 1);
        assert_eq!(majority(&[2, 2, 2]), 2);
        assert_eq!(majority(&[4, 3, 4]), 4);
        // a tie goes to the label that occurs last
        assert_eq!(majority(&[1, 2, 2, 1]), 1);
        assert_eq!(majority(&[5, 6]), 6);
    }

    #[test]
    fn blocks_align_to_seq_and_a_gap_drops_its_block() {
        // seq 0..=11 without 4 and 9: with d_t = 3, blocks 0 (0-2), 1 (3-5, missing 4), 2 (6-8),
        // 3 (9-11, missing 9). Starting in mid-block (seq 1) drops the first one too.
        let raw: Vec<_> = (0..12).filter(|s| *s != 4 && *s != 9).map(frame).collect();
        let blocks = downsample(&raw, 3).unwrap();
        let seqs: Vec<_> = blocks
            .iter()
            .map(|b| (b.frame.seq, b.first_seq, b.last_seq))
            .collect();
        assert_eq!(seqs, vec![(0, 0, 2), (2, 6, 8)]);
        let mut ds = BlockMean::new(3).unwrap();
        raw.iter().for_each(|f| {
            ds.push(f);
        });
        // block 1 lost 3 and 5; block 3 lost 10 and 11
        assert_eq!(
            ds.dropped(),
            Dropped {
                blocks: 2,
                frames: 4
            }
        );
        let late: Vec<_> = (1..9).map(frame).collect();
        let blocks = downsample(&late, 3).unwrap();
        assert_eq!(
            blocks.iter().map(|b| b.frame.seq).collect::<Vec<_>>(),
            vec![1, 2]
        );
        let ranges = block_ranges(&late, &blocks);
        assert_eq!(ranges, vec![2..5, 5..8]);
        // A restarted publisher (seq back to 0) starts over cleanly.
        let mut ds = BlockMean::new(2).unwrap();
        let out: Vec<_> = [0, 1, 2, 0, 1]
            .into_iter()
            .filter_map(|s| ds.push(&frame(s)))
            .map(|b| b.frame.seq)
            .collect();
        assert_eq!(out, vec![0, 0]);
        assert_eq!(
            ds.dropped(),
            Dropped {
                blocks: 1,
                frames: 1
            }
        );
    }
}
