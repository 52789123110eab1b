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

use echoloc_schemas::{SensorFrame, NUM_PROXIMITY, NUM_WHEELS};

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
    /// The block mean: `seq` counts blocks from 0, `stamp_ns` is the last raw frame's, the
    /// proximities (in [0, 1]) and wheel speeds (rad/s) are means over the block.
    pub frame: SensorFrame,
    /// `seq` of the first raw frame in the block.
    pub first_seq: u64,
    /// `seq` of the last raw frame in the block.
    pub last_seq: u64,
}

/// Streaming block mean over `d_t` raw frames.
#[derive(Debug, Clone)]
pub struct BlockMean {
    d_t: u32,
    sum: [f64; NUM_PROXIMITY + NUM_WHEELS],
    count: u32,
    first_seq: u64,
    blocks: u64,
}

impl BlockMean {
    /// A downsampler by factor `d_t` (≥ 1).
    pub fn new(d_t: u32) -> Result<BlockMean, DownsampleError> {
        if d_t == 0 {
            return Err(DownsampleError::ZeroFactor);
        }
        Ok(BlockMean {
            d_t,
            sum: [0.0; NUM_PROXIMITY + NUM_WHEELS],
            count: 0,
            first_seq: 0,
            blocks: 0,
        })
    }

    /// The factor.
    pub fn d_t(&self) -> u32 {
        self.d_t
    }

    /// Adds a raw frame; every `d_t`-th one completes a block.
    pub fn push(&mut self, raw: &SensorFrame) -> Option<Block> {
        if self.count == 0 {
            self.first_seq = raw.seq;
        }
        for (s, v) in self.sum.iter_mut().zip(raw.inputs()) {
            *s += v as f64;
        }
        self.count += 1;
        if self.count < self.d_t {
            return None;
        }
        let n = self.d_t as f64;
        let mean = self.sum.map(|s| (s / n) as f32);
        let mut frame = SensorFrame {
            seq: self.blocks,
            stamp_ns: raw.stamp_ns,
            ..Default::default()
        };
        frame.proximity.copy_from_slice(&mean[..NUM_PROXIMITY]);
        frame.wheel_speed.copy_from_slice(&mean[NUM_PROXIMITY..]);
        let block = Block {
            frame,
            first_seq: self.first_seq,
            last_seq: raw.seq,
        };
        self.sum = [0.0; NUM_PROXIMITY + NUM_WHEELS];
        self.count = 0;
        self.blocks += 1;
        Some(block)
    }

    /// Raw frames waiting in an incomplete block.
    pub fn pending(&self) -> u32 {
        self.count
    }
}

/// Downsamples a whole sequence; a trailing incomplete block is left out (as live).
pub fn downsample(raw: &[SensorFrame], d_t: u32) -> Result<Vec<Block>, DownsampleError> {
    let mut ds = BlockMean::new(d_t)?;
    Ok(raw.iter().filter_map(|f| ds.push(f)).collect())
}

/// The label of each block of `d_t` raw labels: the most frequent one (ties: the latest to
/// occur). A trailing incomplete block is left out.
pub fn block_labels(raw: &[i32], d_t: u32) -> Result<Vec<i32>, DownsampleError> {
    if d_t == 0 {
        return Err(DownsampleError::ZeroFactor);
    }
    Ok(raw
        .chunks_exact(d_t as usize)
        .map(|block| {
            let mut best = (0usize, block[block.len() - 1]);
            for l in block.iter().rev() {
                let n = block.iter().filter(|x| *x == l).count();
                if n > best.0 {
                    best = (n, *l);
                }
            }
            best.1
        })
        .collect())
}

/// Each prediction repeated `d_t` times: the raw-frame prediction sequence.
pub fn upsample<T: Copy>(per_block: &[T], d_t: u32) -> Vec<T> {
    per_block
        .iter()
        .flat_map(|p| std::iter::repeat_n(*p, d_t as usize))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u64) -> SensorFrame {
        SensorFrame {
            seq,
            stamp_ns: (seq + 1) * 32,
            proximity: [seq as f32 * 0.1; 8],
            wheel_speed: [1.0, -(seq as f32)],
        }
    }

    #[test]
    fn block_means_cover_exactly_d_t_frames() {
        let raw: Vec<_> = (0..10).map(frame).collect();
        let blocks = downsample(&raw, 3).unwrap();
        assert_eq!(blocks.len(), 3, "the incomplete last block is left out");
        let b = blocks[1];
        assert_eq!((b.first_seq, b.last_seq, b.frame.seq), (3, 5, 1));
        assert_eq!(b.frame.stamp_ns, raw[5].stamp_ns);
        assert!((b.frame.proximity[0] - 0.4).abs() < 1e-6);
        assert_eq!(b.frame.wheel_speed, [1.0, -4.0]);
        assert_eq!(downsample(&raw, 1).unwrap().len(), 10);
        assert_eq!(downsample(&raw, 0), Err(DownsampleError::ZeroFactor));
        let mut ds = BlockMean::new(4).unwrap();
        raw.iter().take(6).for_each(|f| {
            ds.push(f);
        });
        assert_eq!(ds.pending(), 2);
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
    fn block_labels_take_the_majority() {
        assert_eq!(
            block_labels(&[1, 1, 2, 2, 2, 3, 4, 4, 4], 3).unwrap(),
            vec![1, 2, 4]
        );
        // a tie goes to the label that occurs last
        assert_eq!(block_labels(&[1, 2, 2, 1], 4).unwrap(), vec![1]);
        assert_eq!(block_labels(&[5, 5, 6], 2).unwrap(), vec![5]);
        assert!(block_labels(&[1], 0).is_err());
    }
}
