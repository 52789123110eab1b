//! The matrix layouts the SIMD products read, shared by the bfloat16 ([`crate::bf16`]) and
//! int8 ([`crate::int8`]) products.

use crate::bf16::{SPARSE_BLOCK, SPARSE_ROWS};

/// Where rows of a run start and how far apart one row's blocks are (in elements).
#[derive(Clone, Copy)]
pub(crate) struct Rows {
    pub start: usize,
    pub block_stride: usize,
}

/// An n × n matrix with rows padded (with `T::default()`) to whole blocks of `BLOCK` columns:
/// each group of `GROUP` rows is stored block by block (block 0 of its rows, then block 1, ...),
/// so that computing the group reads one sequential stream; the last n mod GROUP rows follow
/// one after the other.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Grouped<T, const GROUP: usize, const BLOCK: usize> {
    pub n: usize,
    /// Columns per row, padded.
    pub stride: usize,
    pub values: Vec<T>,
}

impl<T: Copy + Default, const GROUP: usize, const BLOCK: usize> Grouped<T, GROUP, BLOCK> {
    /// From n × n row-major values.
    pub fn new(n: usize, values: &[T]) -> Self {
        assert_eq!(values.len(), n * n);
        let stride = n.div_ceil(BLOCK) * BLOCK;
        let mut m = Grouped {
            n,
            stride,
            values: vec![T::default(); n * stride],
        };
        for i in 0..n {
            let rows = m.rows(i);
            for (b, chunk) in values[i * n..(i + 1) * n].chunks(BLOCK).enumerate() {
                let at = rows.start + b * rows.block_stride;
                m.values[at..at + chunk.len()].copy_from_slice(chunk);
            }
        }
        m
    }

    /// Blocks per row.
    pub fn blocks(&self) -> usize {
        self.stride / BLOCK
    }

    /// The layout of row i (and of the rows after it in its group).
    pub fn rows(&self, i: usize) -> Rows {
        let full = self.n / GROUP * GROUP;
        if i < full {
            let (g, r) = (i / GROUP, i % GROUP);
            Rows {
                start: g * GROUP * self.stride + r * BLOCK,
                block_stride: GROUP * BLOCK,
            }
        } else {
            Rows {
                start: i * self.stride,
                block_stride: BLOCK,
            }
        }
    }

    /// Calls `run(i, size)` for the runs of rows a kernel takes: runs of `per_run` rows (which
    /// divides GROUP) over the whole groups, then each remaining row alone; forward or backward.
    pub fn for_each_run(&self, per_run: usize, forward: bool, mut run: impl FnMut(usize, usize)) {
        debug_assert!(GROUP.is_multiple_of(per_run));
        let full = self.n / GROUP * GROUP;
        let runs = full / per_run;
        let mut each = |k: usize| {
            if k < runs {
                run(k * per_run, per_run)
            } else {
                run(full + (k - runs), 1)
            }
        };
        let total = runs + (self.n - full);
        if forward {
            (0..total).for_each(&mut each);
        } else {
            (0..total).rev().for_each(&mut each);
        }
    }
}

/// The sliced ELLPACK layout of compressed sparse rows (see [`crate::bf16::SparseMatrix`]): the start of
/// each (group, block)'s slot pairs in units of 32 entries (one more entry at the end), then
/// the entries' values (`T::default()` in padding) and column indices within their block.
/// The int8 sparse product ([`crate::int8::SparseMatrix`]) shares it.
pub(crate) fn sliced_ellpack<T: Copy + Default>(
    n: usize,
    row_ptr: &[u32],
    cols: &[u32],
    values: &[T],
) -> (Vec<u32>, Vec<T>, Vec<u16>) {
    assert_eq!(row_ptr.len(), n + 1);
    let blocks = n.div_ceil(SPARSE_BLOCK);
    let groups = n.div_ceil(SPARSE_ROWS);
    let (mut start, mut weights, mut index) = (vec![0u32], Vec::new(), Vec::new());
    for g in 0..groups {
        // Per row of the group: its non-zeros, walked block by block.
        let rows: Vec<(usize, usize)> = (0..SPARSE_ROWS)
            .map(|j| {
                let i = g * SPARSE_ROWS + j;
                if i < n {
                    (row_ptr[i] as usize, row_ptr[i + 1] as usize)
                } else {
                    (0, 0)
                }
            })
            .collect();
        let mut at: Vec<usize> = rows.iter().map(|r| r.0).collect();
        for b in 0..blocks {
            let end = ((b + 1) * SPARSE_BLOCK) as u32;
            let in_block: Vec<usize> = (0..SPARSE_ROWS)
                .map(|j| {
                    let stop = (at[j]..rows[j].1)
                        .find(|k| cols[*k] >= end)
                        .unwrap_or(rows[j].1);
                    stop - at[j]
                })
                .collect();
            let slots = in_block
                .iter()
                .copied()
                .max()
                .unwrap_or(0)
                .next_multiple_of(2);
            for p in 0..slots / 2 {
                for j in 0..SPARSE_ROWS {
                    for half in 0..2 {
                        let slot = 2 * p + half;
                        if slot < in_block[j] {
                            let k = at[j] + slot;
                            weights.push(values[k]);
                            index.push((cols[k] as usize - b * SPARSE_BLOCK) as u16);
                        } else {
                            weights.push(T::default());
                            index.push(0);
                        }
                    }
                }
            }
            for j in 0..SPARSE_ROWS {
                at[j] += in_block[j];
            }
            start.push((weights.len() / 32) as u32);
        }
    }
    (start, weights, index)
}

/// Test matrices shared by the products' tests.
#[cfg(test)]
pub(crate) mod test_support {
    /// Compressed sparse rows of the entries of a dense n × n row-major matrix that a seeded
    /// draw keeps with probability `density`.
    pub fn random_csr<T: Copy>(
        n: usize,
        dense: &[T],
        density: f64,
    ) -> (Vec<u32>, Vec<u32>, Vec<T>) {
        let (mut row_ptr, mut cols, mut values) = (vec![0u32], vec![], vec![]);
        let mut s = 0x1234_5678u64 ^ n as u64;
        for i in 0..n {
            for j in 0..n {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                if ((s >> 11) as f64 / (1u64 << 53) as f64) < density {
                    cols.push(j as u32);
                    values.push(dense[i * n + j]);
                }
            }
            row_ptr.push(cols.len() as u32);
        }
        (row_ptr, cols, values)
    }
}
