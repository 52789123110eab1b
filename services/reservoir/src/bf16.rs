//! The bfloat16 product W_res·x: both operands in bfloat16, every product exact in f32, summed in
//! f32.
//!
//! This is what `VDPBF16PS` (AVX-512 BF16) computes, and the one implementation has three
//! paths that give the same bits: the instruction itself, an AVX2+FMA emulation and a portable
//! one. Measured on this machine's CPU, `VDPBF16PS` adds, per 32-bit lane, the odd product then
//! the even one, each with one rounding — and because the product of two bfloat16 numbers is
//! exact in f32, each of those steps is a fused multiply-add, which the other paths use.
//!
//! The instruction also treats denormal inputs and results as zero. Values of magnitude below
//! [`FLUSH_BELOW`] are flushed to zero before they enter the product, so that no denormal can
//! ever appear (every product, hence every partial sum, is a multiple of 2⁻⁷⁸) and the paths
//! cannot differ there either.
//!
//! Rows are padded to a multiple of [`BLOCK`] columns with zeros. Lane l (of 16) of a row's
//! accumulator takes the column pairs (32b + 2l, 32b + 2l + 1) of every block b in order; the 16
//! lanes are then summed as a fixed tree: l + (l+8), then + 4, + 2, + 1.

/// Columns per block: one 512-bit register of bfloat16.
pub const BLOCK: usize = 32;
const LANES: usize = 16;
/// Rows computed together by the AVX-512 path: 16 independent accumulation chains share each
/// load of x (measured: 16 rows 21.3-21.8 µs per 800-neuron step, 8 rows 23.0, 20-24 no better).
const ROWS_AVX512: usize = 16;
const ROWS_AVX2: usize = 4;

/// Magnitudes below this (2⁻³²) are zero in the product (see the module docs).
pub const FLUSH_BELOW: f32 = 2.328_306_4e-10;

/// `v` as the bfloat16 bits of the product: rounded to nearest even, flushed to zero below
/// [`FLUSH_BELOW`].
#[inline(always)]
pub fn quantize(v: f32) -> u16 {
    // A select, not a branch: loops of it vectorise.
    let b = crate::kernel::to_bf16(v);
    let keep = (v.abs() >= FLUSH_BELOW) as u16;
    b * keep
}

/// Whether stored bfloat16 bits are a value the product accepts as is (zero or at least
/// [`FLUSH_BELOW`] in magnitude, finite).
pub fn is_exact_operand(bits: u16) -> bool {
    let v = crate::kernel::from_bf16(bits);
    v.is_finite() && (v == 0.0 || v.abs() >= FLUSH_BELOW)
}

/// Which implementation runs the product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    /// AVX-512 F, BW, DQ, VNNI and BF16 (every CPU with BF16 has the others): `VDPBF16PS` on
    /// 512-bit registers here, `VPDPWSSD` in [`crate::int8`].
    Avx512Bf16,
    /// AVX2 + FMA emulation.
    Avx2,
    /// Plain Rust (`f32::mul_add`).
    Portable,
}

impl Path {
    /// The fastest path this CPU runs.
    pub fn detect() -> Path {
        #[cfg(target_arch = "x86_64")]
        {
            use std::sync::OnceLock;
            static PATH: OnceLock<Path> = OnceLock::new();
            *PATH.get_or_init(|| {
                if crate::kernel::has_avx2_fma()
                    && is_x86_feature_detected!("avx512f")
                    && is_x86_feature_detected!("avx512bw")
                    && is_x86_feature_detected!("avx512dq")
                    && is_x86_feature_detected!("avx512vnni")
                    && is_x86_feature_detected!("avx512bf16")
                {
                    Path::Avx512Bf16
                } else if crate::kernel::has_avx2_fma() {
                    Path::Avx2
                } else {
                    Path::Portable
                }
            })
        }
        #[cfg(not(target_arch = "x86_64"))]
        Path::Portable
    }

    /// Whether this CPU can run the path.
    pub fn available(self) -> bool {
        match self {
            Path::Portable => true,
            Path::Avx2 => matches!(Path::detect(), Path::Avx2 | Path::Avx512Bf16),
            Path::Avx512Bf16 => Path::detect() == Path::Avx512Bf16,
        }
    }
}

/// An n × n bfloat16 matrix with rows padded to whole blocks, laid out for the SIMD paths:
/// each group of [`GROUP`] rows is stored block by block (block 0 of its rows, then block 1,
/// ...), so that computing the group reads one sequential stream; the last n mod GROUP rows follow
/// one after the other.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix(crate::layout::Grouped<u16, GROUP, BLOCK>);

/// Rows per stored group.
pub const GROUP: usize = ROWS_AVX512;

/// The state's bfloat16 copy (and, for the AVX2 path, its even and odd elements as f32).
#[derive(Debug, Clone, PartialEq)]
pub struct Operand {
    bits: Aligned<u16>,
    even: Vec<f32>,
    odd: Vec<f32>,
}

impl Operand {
    /// Zeros for an `n`-column matrix.
    pub fn new(n: usize) -> Operand {
        let stride = n.div_ceil(BLOCK) * BLOCK;
        Operand {
            bits: Aligned::zeros(stride),
            even: vec![0.0; stride / 2],
            odd: vec![0.0; stride / 2],
        }
    }

    fn load(&mut self, x: &[f32], path: Path) {
        for (b, v) in self.bits.iter_mut().zip(x) {
            *b = quantize(*v);
        }
        if path == Path::Avx2 {
            for (k, pair) in self.bits.chunks_exact(2).enumerate() {
                self.even[k] = crate::kernel::from_bf16(pair[0]);
                self.odd[k] = crate::kernel::from_bf16(pair[1]);
            }
        }
    }
}

use crate::layout::{Aligned, Rows};

impl Matrix {
    /// From n × n row-major bfloat16 bits (every value an exact operand, see
    /// [`is_exact_operand`]).
    pub fn new(n: usize, bits: &[u16]) -> Matrix {
        Matrix(crate::layout::Grouped::new(n, bits))
    }

    /// out[i] = Σ_j W[i][j]·x[j] with x rounded through `operand`. `forward` chooses the row
    /// order (the result does not depend on it).
    pub fn matvec(
        &self,
        path: Path,
        x: &[f32],
        operand: &mut Operand,
        out: &mut [f32],
        forward: bool,
    ) {
        let m = &self.0;
        assert!(x.len() == m.n && out.len() == m.n && operand.bits.len() == m.stride);
        assert!(
            path.available(),
            "{path:?} needs CPU features this machine lacks"
        );
        operand.load(x, path);
        let blocks = m.blocks();
        let w = &m.values[..];
        let op = &*operand;
        // Rows i..i+size, all in one group (or one remainder row).
        let run = |i: usize, size: usize| {
            let rows = m.rows(i);
            let o = &mut out[i..i + size];
            match (path, size) {
                #[cfg(target_arch = "x86_64")]
                // SAFETY (all SIMD arms): the CPU has the path's features (asserted above); the
                // layout puts `size` rows' `blocks` blocks inside `w` at `rows`, and the operand
                // holds `blocks` blocks.
                (Path::Avx512Bf16, ROWS_AVX512) => unsafe {
                    rows_avx512::<ROWS_AVX512>(w, rows, blocks, &op.bits, o)
                },
                #[cfg(target_arch = "x86_64")]
                (Path::Avx512Bf16, 1) => unsafe { rows_avx512::<1>(w, rows, blocks, &op.bits, o) },
                #[cfg(target_arch = "x86_64")]
                (Path::Avx2, ROWS_AVX2) => unsafe {
                    rows_avx2::<ROWS_AVX2>(w, rows, blocks, &op.even, &op.odd, o)
                },
                #[cfg(target_arch = "x86_64")]
                (Path::Avx2, 1) => unsafe { rows_avx2::<1>(w, rows, blocks, &op.even, &op.odd, o) },
                _ => {
                    debug_assert_eq!(size, 1);
                    o[0] = row_portable(w, rows, blocks, &op.bits);
                }
            }
        };
        let per_run = match path {
            Path::Avx512Bf16 => ROWS_AVX512,
            Path::Avx2 => ROWS_AVX2,
            Path::Portable => 1,
        };
        m.for_each_run(per_run, forward, run);
    }
}

/// The fixed reduction of the 16 lanes.
#[inline(always)]
fn reduce(acc: &[f32; LANES]) -> f32 {
    let mut s8 = [0.0f32; 8];
    for l in 0..8 {
        s8[l] = acc[l] + acc[l + 8];
    }
    let s4 = [s8[0] + s8[4], s8[1] + s8[5], s8[2] + s8[6], s8[3] + s8[7]];
    let s2 = [s4[0] + s4[2], s4[1] + s4[3]];
    s2[0] + s2[1]
}

/// One row, lane by lane.
#[inline]
fn row_portable(w: &[u16], rows: Rows, blocks: usize, x: &[u16]) -> f32 {
    let f = crate::kernel::from_bf16;
    let mut acc = [0.0f32; LANES];
    for (b, xb) in x.chunks_exact(BLOCK).take(blocks).enumerate() {
        let at = rows.start + b * rows.block_stride;
        let wb = &w[at..at + BLOCK];
        for (l, a) in acc.iter_mut().enumerate() {
            let j = 2 * l;
            *a = f(wb[j + 1]).mul_add(f(xb[j + 1]), *a);
            *a = f(wb[j]).mul_add(f(xb[j]), *a);
        }
    }
    reduce(&acc)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn reduce256(s8: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let s4 = _mm_add_ps(_mm256_castps256_ps128(s8), _mm256_extractf128_ps::<1>(s8));
    let s2 = _mm_add_ps(s4, _mm_movehl_ps(s4, s4));
    _mm_cvtss_f32(_mm_add_ss(s2, _mm_shuffle_ps::<1>(s2, s2)))
}

/// `R` rows with `VDPBF16PS`.
///
/// # Safety
/// The CPU has AVX-512F and AVX-512 BF16; `w` holds `R` rows' `blocks` blocks where `rows`
/// says (row r's block b at `start + b·block_stride + r·BLOCK`), `x` `blocks` blocks, `out` `R`
/// values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx2,fma")]
unsafe fn rows_avx512<const R: usize>(
    w: &[u16],
    rows: Rows,
    blocks: usize,
    x: &[u16],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    debug_assert!(
        out.len() == R
            && x.len() >= blocks * BLOCK
            && w.len() >= rows.start + (blocks - 1) * rows.block_stride + R * BLOCK
    );
    let mut acc = [_mm512_setzero_ps(); R];
    let (pw, px) = (unsafe { w.as_ptr().add(rows.start) }, x.as_ptr());
    for b in 0..blocks {
        let xv: __m512bh =
            unsafe { std::mem::transmute(_mm512_loadu_si512(px.add(b * BLOCK) as *const _)) };
        let pb = unsafe { pw.add(b * rows.block_stride) };
        for (r, a) in acc.iter_mut().enumerate() {
            let wv: __m512bh =
                unsafe { std::mem::transmute(_mm512_loadu_si512(pb.add(r * BLOCK) as *const _)) };
            *a = _mm512_dpbf16_ps(*a, wv, xv);
        }
    }
    for (a, o) in acc.iter().zip(out.iter_mut()) {
        let lo = _mm512_castps512_ps256(*a);
        let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(*a)));
        *o = unsafe { reduce256(_mm256_add_ps(lo, hi)) };
    }
}

/// `R` rows with AVX2 + FMA: a 32-bit load holds an (even, odd) weight pair; a shift gives the
/// even weight as f32 and a mask the odd one.
///
/// # Safety
/// The CPU has AVX2 and FMA; `w` holds the rows as for [`rows_avx512`], `even` and `odd`
/// `blocks · BLOCK / 2` values each, `out` `R` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2<const R: usize>(
    w: &[u16],
    rows: Rows,
    blocks: usize,
    even: &[f32],
    odd: &[f32],
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    debug_assert!(
        out.len() == R
            && even.len() >= blocks * BLOCK / 2
            && w.len() >= rows.start + (blocks - 1) * rows.block_stride + R * BLOCK
    );
    let mask = _mm256_set1_epi32(0xffff_0000u32 as i32);
    let z = _mm256_setzero_ps();
    let (mut lo, mut hi) = ([z; R], [z; R]);
    let pw = unsafe { w.as_ptr().add(rows.start) };
    let odd_w = |v| _mm256_castsi256_ps(_mm256_and_si256(v, mask));
    let even_w = |v| _mm256_castsi256_ps(_mm256_slli_epi32::<16>(v));
    for b in 0..blocks {
        let k = b * BLOCK / 2;
        let (xe_lo, xo_lo, xe_hi, xo_hi) = unsafe {
            (
                _mm256_loadu_ps(even.as_ptr().add(k)),
                _mm256_loadu_ps(odd.as_ptr().add(k)),
                _mm256_loadu_ps(even.as_ptr().add(k + 8)),
                _mm256_loadu_ps(odd.as_ptr().add(k + 8)),
            )
        };
        let pb = unsafe { pw.add(b * rows.block_stride) };
        for r in 0..R {
            let p = unsafe { pb.add(r * BLOCK) };
            let pl = unsafe { _mm256_loadu_si256(p as *const __m256i) };
            let ph = unsafe { _mm256_loadu_si256(p.add(16) as *const __m256i) };
            lo[r] = _mm256_fmadd_ps(odd_w(pl), xo_lo, lo[r]);
            hi[r] = _mm256_fmadd_ps(odd_w(ph), xo_hi, hi[r]);
            lo[r] = _mm256_fmadd_ps(even_w(pl), xe_lo, lo[r]);
            hi[r] = _mm256_fmadd_ps(even_w(ph), xe_hi, hi[r]);
        }
    }
    for r in 0..R {
        out[r] = unsafe { reduce256(_mm256_add_ps(lo[r], hi[r])) };
    }
}

/// Columns per block of the sparse layout: x's 64 bfloat16 values in two registers, which one
/// `VPERMT2W` indexes.
pub const SPARSE_BLOCK: usize = 64;
/// Rows per group of the sparse layout (one 16-lane f32 accumulator).
pub const SPARSE_ROWS: usize = 16;

/// A sparse bfloat16 matrix laid out for `VPERMT2W` + `VDPBF16PS` (sliced ELLPACK): rows in
/// groups of 16 (one lane each), columns in blocks of 64. For each (group, block) the rows'
/// non-zeros in that block, in column order, fill "slots"; slot pairs are stored as 32 weights
/// and 32 column indices within the block (lane j: slots 2p and 2p+1 of row j), shorter rows
/// padded with zero weights. Row i's product is then, block by block and pair by pair, the odd
/// slot's product then the even one's, each added with one rounding — the same on every path.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseMatrix {
    n: usize,
    blocks: usize,
    /// Start of each (group, block)'s pairs in `weights`/`index`, in units of 32; one more entry.
    start: Vec<u32>,
    weights: Aligned<u16>,
    index: Aligned<u16>,
}

/// The state's bfloat16 copy for the sparse product, padded to whole blocks, and as f32 for
/// the AVX2 gathers.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseOperand {
    bits: Aligned<u16>,
    full: Vec<f32>,
}

impl SparseOperand {
    /// Zeros for an `n`-column matrix.
    pub fn new(n: usize) -> SparseOperand {
        let len = n.div_ceil(SPARSE_BLOCK) * SPARSE_BLOCK;
        SparseOperand {
            bits: Aligned::zeros(len),
            full: vec![0.0; len],
        }
    }

    fn load(&mut self, x: &[f32], path: Path) {
        for (b, v) in self.bits.iter_mut().zip(x) {
            *b = quantize(*v);
        }
        if path == Path::Avx2 {
            for (f, b) in self.full.iter_mut().zip(self.bits.iter()) {
                *f = crate::kernel::from_bf16(*b);
            }
        }
    }
}

impl SparseMatrix {
    /// From compressed sparse rows (columns increasing within each row) of bfloat16 bits (each
    /// an exact operand, see [`is_exact_operand`]). Panics on rows that are not that (see
    /// `layout::check_csr`): the kernels index by these columns.
    pub fn new(n: usize, row_ptr: &[u32], cols: &[u32], bits: &[u16]) -> SparseMatrix {
        let (start, weights, index) = crate::layout::sliced_ellpack(n, row_ptr, cols, bits);
        let blocks = n.div_ceil(SPARSE_BLOCK);
        SparseMatrix {
            n,
            blocks,
            start,
            weights: Aligned::from_slice(&weights),
            index: Aligned::from_slice(&index),
        }
    }

    /// out[i] = Σ_j W[i][j]·x[j] with x rounded through `operand`.
    pub fn matvec(&self, path: Path, x: &[f32], operand: &mut SparseOperand, out: &mut [f32]) {
        assert!(x.len() == self.n && out.len() == self.n);
        assert_eq!(operand.bits.len(), self.blocks * SPARSE_BLOCK);
        assert!(
            path.available(),
            "{path:?} needs CPU features this machine lacks"
        );
        operand.load(x, path);
        let mut lanes = [0.0f32; SPARSE_ROWS];
        for g in 0..self.n.div_ceil(SPARSE_ROWS) {
            let dir = &self.start[g * self.blocks..=(g + 1) * self.blocks];
            match path {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the CPU has the path's features (asserted above); `dir` indexes pairs
                // inside `weights`/`index`, whose column indices are < 64, within the
                // operand's block.
                Path::Avx512Bf16 => unsafe {
                    sparse_group_avx512(&self.weights, &self.index, dir, &operand.bits, &mut lanes)
                },
                #[cfg(target_arch = "x86_64")]
                Path::Avx2 => unsafe {
                    sparse_group_avx2(&self.weights, &self.index, dir, &operand.full, &mut lanes)
                },
                _ => sparse_group_portable(
                    &self.weights,
                    &self.index,
                    dir,
                    &operand.bits,
                    &mut lanes,
                ),
            }
            let r0 = g * SPARSE_ROWS;
            let rows = SPARSE_ROWS.min(self.n - r0);
            out[r0..r0 + rows].copy_from_slice(&lanes[..rows]);
        }
    }
}

fn sparse_group_portable(
    weights: &[u16],
    index: &[u16],
    dir: &[u32],
    x: &[u16],
    lanes: &mut [f32; SPARSE_ROWS],
) {
    let f = crate::kernel::from_bf16;
    *lanes = [0.0; SPARSE_ROWS];
    for b in 0..dir.len() - 1 {
        let base = b * SPARSE_BLOCK;
        for p in dir[b] as usize..dir[b + 1] as usize {
            let (w, ix) = (&weights[p * 32..p * 32 + 32], &index[p * 32..p * 32 + 32]);
            for (j, a) in lanes.iter_mut().enumerate() {
                let (e, o) = (2 * j, 2 * j + 1);
                *a = f(w[o]).mul_add(f(x[base + ix[o] as usize]), *a);
                *a = f(w[e]).mul_add(f(x[base + ix[e] as usize]), *a);
            }
        }
    }
}

/// One group with `VPERMT2W` (x's pairs for 16 rows from the block's 64 values) and
/// `VDPBF16PS`.
///
/// # Safety
/// AVX-512F/BW/BF16; `dir` indexes whole pairs of `weights`/`index`; every index < 64; `x` has
/// `(dir.len() - 1) · 64` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16,avx2,fma")]
unsafe fn sparse_group_avx512(
    weights: &[u16],
    index: &[u16],
    dir: &[u32],
    x: &[u16],
    lanes: &mut [f32; SPARSE_ROWS],
) {
    use std::arch::x86_64::*;
    let mut acc = _mm512_setzero_ps();
    for b in 0..dir.len() - 1 {
        let (p0, p1) = (dir[b] as usize, dir[b + 1] as usize);
        if p0 == p1 {
            continue;
        }
        let (lo, hi) = unsafe {
            let px = x.as_ptr().add(b * SPARSE_BLOCK);
            (
                _mm512_loadu_si512(px as *const _),
                _mm512_loadu_si512(px.add(32) as *const _),
            )
        };
        for p in p0..p1 {
            unsafe {
                let ix = _mm512_loadu_si512(index.as_ptr().add(p * 32) as *const _);
                let xv = _mm512_permutex2var_epi16(lo, ix, hi);
                let wv = _mm512_loadu_si512(weights.as_ptr().add(p * 32) as *const _);
                acc = _mm512_dpbf16_ps(
                    acc,
                    std::mem::transmute::<__m512i, __m512bh>(wv),
                    std::mem::transmute::<__m512i, __m512bh>(xv),
                );
            }
        }
    }
    unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), acc) };
}

/// One group with AVX2 gathers (8 rows per register) and the fused multiply-adds of the
/// emulation.
///
/// # Safety
/// AVX2 and FMA; as [`sparse_group_avx512`], `x` as f32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sparse_group_avx2(
    weights: &[u16],
    index: &[u16],
    dir: &[u32],
    x: &[f32],
    lanes: &mut [f32; SPARSE_ROWS],
) {
    use std::arch::x86_64::*;
    let mask = _mm256_set1_epi32(0xffff_0000u32 as i32);
    let low = _mm256_set1_epi32(0xffff);
    let mut acc = [_mm256_setzero_ps(); 2];
    for b in 0..dir.len() - 1 {
        let base = unsafe { x.as_ptr().add(b * SPARSE_BLOCK) };
        for p in dir[b] as usize..dir[b + 1] as usize {
            for (h, a) in acc.iter_mut().enumerate() {
                unsafe {
                    let at = p * 32 + h * 16;
                    let w = _mm256_loadu_si256(weights.as_ptr().add(at) as *const __m256i);
                    let ix = _mm256_loadu_si256(index.as_ptr().add(at) as *const __m256i);
                    let xe = _mm256_i32gather_ps::<4>(base, _mm256_and_si256(ix, low));
                    let xo = _mm256_i32gather_ps::<4>(base, _mm256_srli_epi32::<16>(ix));
                    let we = _mm256_castsi256_ps(_mm256_slli_epi32::<16>(w));
                    let wo = _mm256_castsi256_ps(_mm256_and_si256(w, mask));
                    *a = _mm256_fmadd_ps(wo, xo, *a);
                    *a = _mm256_fmadd_ps(we, xe, *a);
                }
            }
        }
    }
    unsafe {
        _mm256_storeu_ps(lanes.as_mut_ptr(), acc[0]);
        _mm256_storeu_ps(lanes.as_mut_ptr().add(8), acc[1]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::from_bf16;

    fn matrix(n: usize, seed: u64) -> Vec<u16> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n * n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                quantize(((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 4.0)
            })
            .collect()
    }

    #[test]
    fn every_path_gives_the_same_bits_and_the_right_sum() {
        for n in [1usize, 7, 31, 32, 33, 64, 100, 203, 800] {
            let bits = matrix(n, n as u64);
            let m = Matrix::new(n, &bits);
            // Values across magnitudes, including ones the flush removes and exact zeros.
            let x: Vec<f32> = (0..n)
                .map(|j| match j % 9 {
                    0 => 0.0,
                    1 => 1e-12,
                    _ => (((j * 37) % 101) as f32 - 50.0) / 51.0,
                })
                .collect();
            let mut want = vec![0.0f32; n];
            let mut op = Operand::new(n);
            m.matvec(Path::Portable, &x, &mut op, &mut want, true);
            for path in [Path::Avx2, Path::Avx512Bf16] {
                if !path.available() {
                    eprintln!("{path:?} not available on this CPU: not compared");
                    continue;
                }
                for forward in [true, false] {
                    let mut got = vec![f32::NAN; n];
                    m.matvec(path, &x, &mut Operand::new(n), &mut got, forward);
                    let same = got
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{path:?} n = {n} forward = {forward}");
                }
            }
            for i in 0..n {
                let exact: f64 = (0..n)
                    .map(|j| from_bf16(bits[i * n + j]) as f64 * from_bf16(quantize(x[j])) as f64)
                    .sum();
                assert!(
                    (want[i] as f64 - exact).abs() < 1e-4 * (1.0 + exact.abs()),
                    "n {n}"
                );
            }
        }
    }

    #[test]
    fn quantize_rounds_to_nearest_even_and_flushes_tiny_values() {
        assert_eq!(from_bf16(quantize(1.5)), 1.5);
        assert_eq!(quantize(1e-12), 0);
        assert_eq!(quantize(-1e-12), 0);
        assert!(is_exact_operand(quantize(FLUSH_BELOW)));
        assert!(!is_exact_operand(crate::kernel::to_bf16(1e-39)));
        assert!(!is_exact_operand(crate::kernel::to_bf16(f32::INFINITY)));
        let v = 0.1f32;
        assert!((from_bf16(quantize(v)) - v).abs() <= v * 2f32.powi(-8));
    }

    #[test]
    fn every_sparse_path_gives_the_same_bits_and_the_right_sum() {
        for (n, density) in [
            (1usize, 1.0),
            (17, 0.5),
            (64, 0.1),
            (65, 0.3),
            (200, 0.1),
            (800, 0.1),
        ] {
            let dense = matrix(n, 7 + n as u64);
            let (row_ptr, cols, bits) = crate::layout::test_support::random_csr(n, &dense, density);
            let m = SparseMatrix::new(n, &row_ptr, &cols, &bits);
            let x: Vec<f32> = (0..n)
                .map(|j| {
                    if j % 7 == 0 {
                        0.0
                    } else {
                        (((j * 37) % 101) as f32 - 50.0) / 51.0
                    }
                })
                .collect();
            let mut want = vec![0.0f32; n];
            m.matvec(Path::Portable, &x, &mut SparseOperand::new(n), &mut want);
            for path in [Path::Avx2, Path::Avx512Bf16] {
                if !path.available() {
                    eprintln!("{path:?} not available on this CPU: not compared");
                    continue;
                }
                let mut got = vec![f32::NAN; n];
                m.matvec(path, &x, &mut SparseOperand::new(n), &mut got);
                let same = got
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{path:?} n = {n}");
            }
            for i in 0..n {
                let exact: f64 = (row_ptr[i]..row_ptr[i + 1])
                    .map(|k| {
                        let k = k as usize;
                        from_bf16(bits[k]) as f64 * from_bf16(quantize(x[cols[k] as usize])) as f64
                    })
                    .sum();
                assert!(
                    (want[i] as f64 - exact).abs() < 1e-4 * (1.0 + exact.abs()),
                    "n {n} row {i}"
                );
            }
        }
    }
}
