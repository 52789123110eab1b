//! The matrix layouts the SIMD products of [`crate::int8`] read: cache-line-aligned buffers,
//! rows in groups block by block (dense), and sliced ELLPACK (sparse).

/// Columns per block of the sparse layout: the state's 64 operands in two registers, which one
/// `VPERMT2W` indexes.
pub const SPARSE_BLOCK: usize = 64;
/// Rows per group of the sparse layout (one 16-lane accumulator).
pub const SPARSE_ROWS: usize = 16;

/// One cache line.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([u8; 64]);

/// Plain values (integers or bit patterns: any bytes are one) the kernels read 64 bytes at a
/// time, starting on a cache line: a 64-byte load that straddles two lines costs two, and a
/// plain `Vec` lands wherever the allocator puts it (measured: the dense int8 product took
/// 9.4 µs from a misaligned buffer and 6.9 µs from an aligned one).
pub(crate) trait Plain: Copy + Default + PartialEq + std::fmt::Debug {}
impl Plain for u8 {}
impl Plain for i8 {}
impl Plain for u16 {}
impl Plain for i16 {}

/// A buffer of `len` values of `T` on whole cache lines.
#[derive(Clone)]
pub(crate) struct Aligned<T: Plain> {
    lines: Vec<Line>,
    len: usize,
    _t: std::marker::PhantomData<T>,
}

impl<T: Plain> Aligned<T> {
    /// `len` zeros (`T::default()`, all bits zero for the `Plain` types).
    pub fn zeros(len: usize) -> Self {
        let bytes = len * std::mem::size_of::<T>();
        Aligned {
            lines: vec![Line([0; 64]); bytes.div_ceil(64)],
            len,
            _t: std::marker::PhantomData,
        }
    }

    /// A copy of `values`.
    pub fn from_slice(values: &[T]) -> Self {
        let mut a = Self::zeros(values.len());
        a.copy_from_slice(values);
        a
    }
}

impl<T: Plain> std::ops::Deref for Aligned<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: the lines hold at least `len` values of T (a plain integer type, so any bytes
        // are valid), line alignment exceeds T's, and the borrow ties the slice to `self`.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr() as *const T, self.len) }
    }
}

impl<T: Plain> std::ops::DerefMut for Aligned<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        // SAFETY: as for `deref`, with the unique borrow of `self`.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr() as *mut T, self.len) }
    }
}

impl<T: Plain> PartialEq for Aligned<T> {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

impl<T: Plain> std::fmt::Debug for Aligned<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.iter()).finish()
    }
}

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
pub(crate) struct Grouped<T: Plain, const GROUP: usize, const BLOCK: usize> {
    pub n: usize,
    /// Columns per row, padded.
    pub stride: usize,
    pub values: Aligned<T>,
}

impl<T: Plain, const GROUP: usize, const BLOCK: usize> Grouped<T, GROUP, BLOCK> {
    /// From n × n row-major values.
    pub fn new(n: usize, values: &[T]) -> Self {
        assert_eq!(values.len(), n * n);
        let stride = n.div_ceil(BLOCK) * BLOCK;
        let mut m = Grouped {
            n,
            stride,
            values: Aligned::zeros(n * stride),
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

/// Panics unless `row_ptr`, `cols` and `len` values are compressed sparse rows of an n × n
/// matrix: n + 1 row starts from 0, never decreasing, up to `len` = `cols.len()`; columns
/// strictly increasing within each row and below n. The sliced ELLPACK builder relies on it
/// (an unsorted or out-of-range column would wrap a block index, and the AVX2 gathers would read
/// outside the operand), so the public constructors built on it cannot be misused.
pub(crate) fn check_csr(n: usize, row_ptr: &[u32], cols: &[u32], len: usize) {
    assert_eq!(
        row_ptr.len(),
        n + 1,
        "compressed sparse rows: {} row starts for {n} rows",
        row_ptr.len()
    );
    assert_eq!(
        cols.len(),
        len,
        "compressed sparse rows: {} columns for {len} values",
        cols.len()
    );
    assert!(
        row_ptr[0] == 0 && row_ptr[n] as usize == len,
        "compressed sparse rows: the row starts go from {} to {}, not from 0 to {len}",
        row_ptr[0],
        row_ptr[n]
    );
    for (i, r) in row_ptr.windows(2).enumerate() {
        assert!(
            r[0] <= r[1],
            "compressed sparse rows: row {i} starts after it ends"
        );
        let row = &cols[r[0] as usize..r[1] as usize];
        assert!(
            row.windows(2).all(|c| c[0] < c[1]),
            "compressed sparse rows: the columns of row {i} do not increase: {row:?}"
        );
        assert!(
            row.last().is_none_or(|c| (*c as usize) < n),
            "compressed sparse rows: row {i} has a column outside 0..{n}"
        );
    }
}

/// The sliced ELLPACK layout of compressed sparse rows: rows in groups of [`SPARSE_ROWS`] (one
/// lane each), columns in blocks of [`SPARSE_BLOCK`]. For each (group, block) the rows'
/// non-zeros in that block, in column order, fill "slots"; slot pairs are stored as 32 values
/// and 32 column indices within the block (lane j: slots 2p and 2p+1 of row j), shorter rows
/// padded with `T::default()`. Returns the start of each (group, block)'s slot pairs in units
/// of 32 entries (one more entry at the end), the values and the indices.
pub(crate) fn sliced_ellpack<T: Copy + Default>(
    n: usize,
    row_ptr: &[u32],
    cols: &[u32],
    values: &[T],
) -> (Vec<u32>, Vec<T>, Vec<u16>) {
    check_csr(n, row_ptr, cols, values.len());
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_buffers_start_on_a_cache_line_and_hold_their_values() {
        for len in [0usize, 1, 63, 64, 65, 1000] {
            let v: Vec<i16> = (0..len).map(|k| k as i16 - 500).collect();
            let a = Aligned::from_slice(&v);
            let b = a.clone();
            for buf in [&a, &b] {
                assert_eq!(buf.as_ptr() as usize % 64, 0, "len {len}");
                assert_eq!(&buf[..], &v[..]);
            }
            assert_eq!(a, b);
        }
        let g = Grouped::<i8, 8, 64>::new(3, &[1, 2, 3, 4, 5, 6, 7, 8, 9]);
        assert_eq!(g.values.as_ptr() as usize % 64, 0);
        assert_eq!(g.stride, 64);
        // Row 1 of the 3 (all remainder rows): its block at 1 · stride, padded with zeros.
        assert_eq!(&g.values[64..68], &[4, 5, 6, 0]);
    }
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
        use rand::{Rng, SeedableRng};
        let (mut row_ptr, mut cols, mut values) = (vec![0u32], vec![], vec![]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x1234_5678 ^ n as u64);
        for i in 0..n {
            for j in 0..n {
                if rng.random::<f64>() < density {
                    cols.push(j as u32);
                    values.push(dense[i * n + j]);
                }
            }
            row_ptr.push(cols.len() as u32);
        }
        (row_ptr, cols, values)
    }
}

#[cfg(test)]
mod csr_tests {
    #[test]
    fn compressed_rows_are_checked_before_they_are_laid_out() {
        // Valid: 3 × 3 with rows {0, 2}, {}, {1}.
        super::check_csr(3, &[0, 2, 2, 3], &[0, 2, 1], 3);
        let bad: [(&[u32], &[u32], &str); 5] = [
            (&[0, 2, 2, 3], &[2, 0, 1], "do not increase"),
            (&[0, 2, 2, 3], &[0, 0, 1], "do not increase"),
            (&[0, 2, 2, 3], &[0, 3, 1], "outside 0..3"),
            (&[0, 2, 1, 3], &[0, 2, 1], "starts after it ends"),
            (&[0, 2, 2, 2], &[0, 2, 1], "not from 0 to 3"),
        ];
        for (row_ptr, cols, why) in bad {
            let e =
                std::panic::catch_unwind(|| super::check_csr(3, row_ptr, cols, 3)).expect_err(why);
            let text = e.downcast_ref::<String>().cloned().unwrap_or_default();
            assert!(text.contains(why), "{why}: {text}");
        }
    }
}
