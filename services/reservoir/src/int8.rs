//! The integer product W_res·x: int8 weights (times one f32 scale) by the state in 14-bit fixed
//! point, every product and every sum exact in integers.
//!
//! The state enters as q(x) = round-half-even(clamp(x, −1, 1) · 2¹⁴), an i16 (the reservoir's
//! state is a tanh output, so the clamp changes nothing there); the weights are integers in
//! −127..=127. Row i's sum A_i = Σ_j w_ij·q(x_j) is exact, so it does not depend on the order of
//! the additions and every path gives the same integer; the result is
//! `(A_i as f64 · (scale as f64 / 2¹⁴)) as f32`.
//!
//! A quarter of the bytes of f32 per weight. The dense AVX-512 VNNI path multiplies the weights
//! as they are stored: with u = q + 2¹⁴ ∈ [0, 2¹⁵] split into bytes u = 256·hi + lo, A_i = 256·Σ w·hi +
//! Σ w·lo − 2¹⁴·Σ w, and `VPDPBUSD` (AVX-512 VNNI, u8 × s8, 64 multiply-adds per instruction,
//! two per cycle here) forms both sums, the row sums Σ w being stored. Widening the weights to
//! i16 for `VPDPWSSD` instead costs a `VPMOVSXBW`, which this CPU runs at 0.7 per cycle: it
//! was the limit. The sparse path and AVX2 use i16 operands (`VPDPWSSD`, or `VPMADDWD` where
//! there is no VNNI). Which kernel runs is [`crate::cpu::Simd::in_force`]'s choice.
//!
//! Exactness bounds: |w·q| ≤ 127 · 2¹⁴, so a sum of up to [`I32_EXACT_TERMS`] (1032) products
//! fits an i32; a lane of a 16-lane register sums at most n/16 products, so lanes are exact up
//! to [`MAX_COLUMNS`] columns, and longer sums are totalled in i64. The byte sums are smaller:
//! |Σ w·hi| ≤ 127 · 128 · n and |Σ w·lo| ≤ 127 · 255 · n fit an i32 for any allowed n.

/// The state's fixed-point unit: q(1.0) = 2¹⁴.
pub const STATE_ONE: f32 = 16384.0;
/// Columns per block of the dense layout: 64 weights, one 512-bit register.
pub const BLOCK: usize = 64;
/// Rows per stored group (and per run of the AVX-512 path: 8 rows × 2 byte sums fill 16
/// accumulators).
pub const GROUP: usize = 8;
const ROWS_AVX2: usize = 4;
/// The most columns a matrix may have (every lane sum stays exact in i32).
pub const MAX_COLUMNS: usize = 16_384;
/// The most products whose sum always fits an i32.
pub const I32_EXACT_TERMS: usize = (i32::MAX as usize) / (127 * 16384);
/// The largest weight magnitude (−128 is excluded so that the bounds above hold).
pub const MAX_WEIGHT: i8 = 127;

/// The state value x as the product's fixed-point operand.
#[inline(always)]
pub fn quantize_state(x: f32) -> i16 {
    // Branch-free so the loop vectorises without SSE4.1: adding 1.5 · 2²³ rounds to an integer
    // (half to even) in the low mantissa bits, which for |v| ≤ 2¹⁴ are v in two's complement.
    let v = x.clamp(-1.0, 1.0) * STATE_ONE;
    let t = v + 12_582_912.0;
    t.to_bits() as u16 as i16
}

/// An n × n int8 matrix with rows padded to whole blocks, laid out for the SIMD paths: each
/// group of [`GROUP`] rows block by block (so that computing the group reads one sequential
/// stream), the last n mod GROUP rows one after the other.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    packed: crate::layout::Grouped<i8, GROUP, BLOCK>,
    /// Σ_j w_ij of each row.
    row_sums: Vec<i32>,
}

/// The state as fixed-point operands (i16, and as the bytes of q + 2¹⁴), and the rows' exact
/// sums.
#[derive(Debug, Clone, PartialEq)]
pub struct Operand {
    q: Aligned<i16>,
    hi: Aligned<u8>,
    lo: Aligned<u8>,
    sums: Vec<i64>,
}

/// q + OFFSET ≥ 0 for every operand.
const OFFSET: i32 = 16384;

impl Operand {
    /// Zeros for an `n`-column matrix.
    pub fn new(n: usize) -> Operand {
        let len = n.div_ceil(BLOCK) * BLOCK;
        Operand {
            q: Aligned::zeros(len),
            hi: Aligned::zeros(len),
            lo: Aligned::zeros(len),
            sums: vec![0; n],
        }
    }

    /// Splits q + 2¹⁴ into its bytes (padding included: the padded weights are zero).
    #[inline(always)]
    fn split(&mut self) {
        for ((h, l), q) in self
            .hi
            .iter_mut()
            .zip(self.lo.iter_mut())
            .zip(self.q.iter())
        {
            let u = (*q as i32 + OFFSET) as u16;
            *h = (u >> 8) as u8;
            *l = u as u8;
        }
    }
}

use crate::layout::{Aligned, Rows};

/// Which SIMD kernel runs at a level (all give the same integers).
#[derive(Clone, Copy, PartialEq, Debug)]
enum Kernel {
    /// `VPDPBUSD` (dense) or `VPDPWSSD` (sparse).
    Avx512Vnni,
    /// `VPMADDWD` on 512-bit registers (sparse only: the dense product's byte trick needs VNNI).
    Avx512,
    Avx2,
    Portable,
}

/// The dense product's kernel at `level`.
fn dense_kernel(level: Simd) -> Kernel {
    match level {
        Simd::Avx512Vnni => Kernel::Avx512Vnni,
        Simd::Avx512 | Simd::Avx2 => Kernel::Avx2,
        Simd::Portable => Kernel::Portable,
    }
}

/// The sparse product's kernel at `level`.
fn sparse_kernel(level: Simd) -> Kernel {
    match level {
        Simd::Avx512Vnni => Kernel::Avx512Vnni,
        Simd::Avx512 => Kernel::Avx512,
        Simd::Avx2 => Kernel::Avx2,
        Simd::Portable => Kernel::Portable,
    }
}

use crate::cpu::Simd;

impl Matrix {
    /// From n × n row-major weights, each in −[`MAX_WEIGHT`]..=[`MAX_WEIGHT`], n ≤
    /// [`MAX_COLUMNS`].
    pub fn new(n: usize, values: &[i8]) -> Matrix {
        assert_eq!(values.len(), n * n);
        assert!(n <= MAX_COLUMNS && values.iter().all(|v| *v >= -MAX_WEIGHT));
        Matrix {
            packed: crate::layout::Grouped::new(n, values),
            row_sums: values
                .chunks(n.max(1))
                .take(n)
                .map(|r| r.iter().map(|v| *v as i32).sum())
                .collect(),
        }
    }

    /// out[i] = scale · Σ_j W[i][j]·q(x_j) / 2¹⁴ (see the module docs). `forward` chooses the row
    /// order (the result does not depend on it).
    pub fn matvec(
        &self,
        level: Simd,
        x: &[f32],
        scale: f32,
        operand: &mut Operand,
        out: &mut [f32],
        forward: bool,
    ) {
        let m = &self.packed;
        assert!(x.len() == m.n && out.len() == m.n);
        assert!(operand.q.len() == m.stride && operand.sums.len() == m.n);
        assert!(level.available(), "SIMD {level} is not available here");
        let kernel = dense_kernel(level);
        #[cfg(target_arch = "x86_64")]
        if kernel == Kernel::Avx512Vnni {
            // SAFETY: the level is available (asserted above), so the CPU has AVX-512 F and BW.
            unsafe { quantize_avx512(x, operand) };
        } else {
            quantize(x, &mut operand.q);
        }
        #[cfg(not(target_arch = "x86_64"))]
        quantize(x, &mut operand.q);
        let blocks = m.blocks();
        let (w, q, sums) = (&m.values[..], &operand.q[..], &mut operand.sums[..]);
        let (hi, lo) = (&operand.hi[..], &operand.lo[..]);
        let run = |i: usize, size: usize| {
            let rows = m.rows(i);
            let s = &mut sums[i..i + size];
            let row_sums = &self.row_sums[i..i + size];
            match (kernel, size) {
                #[cfg(target_arch = "x86_64")]
                // SAFETY (all SIMD arms): the CPU has the kernel's features (the level is
                // available, asserted above); the layout puts `size` rows' `blocks` blocks
                // inside `w` at `rows`, and the operand holds `blocks` blocks.
                (Kernel::Avx512Vnni, GROUP) => unsafe {
                    rows_avx512::<GROUP>(w, rows, blocks, hi, lo, row_sums, s)
                },
                #[cfg(target_arch = "x86_64")]
                (Kernel::Avx512Vnni, 1) => unsafe {
                    rows_avx512::<1>(w, rows, blocks, hi, lo, row_sums, s)
                },
                #[cfg(target_arch = "x86_64")]
                (Kernel::Avx2, ROWS_AVX2) => unsafe {
                    rows_avx2::<ROWS_AVX2>(w, rows, blocks, q, s)
                },
                #[cfg(target_arch = "x86_64")]
                (Kernel::Avx2, 1) => unsafe { rows_avx2::<1>(w, rows, blocks, q, s) },
                _ => {
                    debug_assert_eq!(size, 1);
                    s[0] = row_portable(w, rows, blocks, q);
                }
            }
        };
        let per_run = match kernel {
            Kernel::Avx512Vnni => GROUP,
            Kernel::Avx2 | Kernel::Avx512 => ROWS_AVX2,
            Kernel::Portable => 1,
        };
        m.for_each_run(per_run, forward, run);
        #[cfg(target_arch = "x86_64")]
        if kernel == Kernel::Avx512Vnni {
            // SAFETY: as for the quantisation above.
            unsafe { finish_avx512(sums, scale, out) };
            return;
        }
        finish(sums, scale, out);
    }
}

/// The state as operands.
#[inline(always)]
fn quantize(x: &[f32], q: &mut [i16]) {
    for (q, v) in q.iter_mut().zip(x) {
        *q = quantize_state(*v);
    }
}

/// The exact sums as the product: `(A as f64 · (scale / 2¹⁴)) as f32`.
#[inline(always)]
fn finish(sums: &[i64], scale: f32, out: &mut [f32]) {
    let factor = scale as f64 / STATE_ONE as f64;
    for (o, a) in out.iter_mut().zip(sums) {
        *o = (*a as f64 * factor) as f32;
    }
}

/// [`quantize`] and the byte split, compiled for AVX-512 (the same values, vectorised).
///
/// # Safety
/// The CPU has AVX-512F and BW.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn quantize_avx512(x: &[f32], operand: &mut Operand) {
    quantize(x, &mut operand.q);
    operand.split();
}

/// [`finish`] compiled for AVX-512 DQ, which converts i64 to f64 in vectors (the same values).
///
/// # Safety
/// The CPU has AVX-512F and DQ.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
unsafe fn finish_avx512(sums: &[i64], scale: f32, out: &mut [f32]) {
    finish(sums, scale, out)
}

/// One row, exactly.
#[inline]
fn row_portable(w: &[i8], rows: Rows, blocks: usize, q: &[i16]) -> i64 {
    let mut sum = 0i64;
    for (b, qb) in q.chunks_exact(BLOCK).take(blocks).enumerate() {
        let at = rows.start + b * rows.block_stride;
        let block: i32 = w[at..at + BLOCK]
            .iter()
            .zip(qb)
            .map(|(w, q)| *w as i32 * *q as i32)
            .sum();
        sum += block as i64;
    }
    sum
}

/// `R` rows with `VPDPBUSD`: per block, the 64 weights of each row times the high and the low
/// bytes of the 64 operands (see the module docs).
///
/// # Safety
/// The CPU has AVX-512F, BW and VNNI; `w` holds `R` rows' `blocks` blocks where `rows` says (row
/// r's block b at `start + b·block_stride + r·BLOCK`), `hi` and `lo` `blocks` blocks, `row_sums`
/// and `sums` `R` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni,avx2")]
unsafe fn rows_avx512<const R: usize>(
    w: &[i8],
    rows: Rows,
    blocks: usize,
    hi: &[u8],
    lo: &[u8],
    row_sums: &[i32],
    sums: &mut [i64],
) {
    use std::arch::x86_64::*;
    debug_assert!(
        sums.len() == R
            && row_sums.len() == R
            && hi.len() >= blocks * BLOCK
            && lo.len() >= blocks * BLOCK
            && w.len() >= rows.start + (blocks - 1) * rows.block_stride + R * BLOCK
    );
    let mut ah = [_mm512_setzero_si512(); R];
    let mut al = [_mm512_setzero_si512(); R];
    let pw = unsafe { w.as_ptr().add(rows.start) };
    for b in 0..blocks {
        let (xh, xl) = unsafe {
            (
                _mm512_loadu_si512(hi.as_ptr().add(b * BLOCK) as *const _),
                _mm512_loadu_si512(lo.as_ptr().add(b * BLOCK) as *const _),
            )
        };
        let pb = unsafe { pw.add(b * rows.block_stride) };
        for r in 0..R {
            let wv = unsafe { _mm512_loadu_si512(pb.add(r * BLOCK) as *const _) };
            ah[r] = _mm512_dpbusd_epi32(ah[r], xh, wv);
            al[r] = _mm512_dpbusd_epi32(al[r], xl, wv);
        }
    }
    if R == GROUP {
        // The 8 rows' high and low sums in one transposing tree: lanes 0-7 high, 8-15 low.
        let v: [__m512i; 16] =
            std::array::from_fn(|k| if k < 8 { ah[k % R] } else { al[(k - 8) % R] });
        let t = unsafe { transpose_sum16(&v) };
        let h = _mm512_cvtepi32_epi64(_mm512_castsi512_si256(t));
        let l = _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(t));
        let s = _mm512_cvtepi32_epi64(unsafe { _mm256_loadu_si256(row_sums.as_ptr() as *const _) });
        let a = _mm512_sub_epi64(
            _mm512_add_epi64(_mm512_slli_epi64::<8>(h), l),
            _mm512_slli_epi64::<14>(s),
        );
        unsafe { _mm512_storeu_si512(sums.as_mut_ptr() as *mut _, a) };
    } else {
        for r in 0..R {
            let (h, l) = (
                _mm512_reduce_add_epi32(ah[r]) as i64,
                _mm512_reduce_add_epi32(al[r]) as i64,
            );
            sums[r] = 256 * h + l - OFFSET as i64 * row_sums[r] as i64;
        }
    }
}

/// Lane r of the result is the sum of v[r]'s 16 lanes (wrapping i32 adds).
///
/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn transpose_sum16(v: &[std::arch::x86_64::__m512i; 16]) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    // Within each 128-bit quad: pairs of rows, then fours (quad q of t[m] holds rows 4m..4m+3,
    // summed over quad q's lanes).
    let pairs: [__m512i; 8] = std::array::from_fn(|k| {
        let (a, b) = (v[2 * k], v[2 * k + 1]);
        _mm512_add_epi32(_mm512_unpacklo_epi32(a, b), _mm512_unpackhi_epi32(a, b))
    });
    let fours: [__m512i; 4] = std::array::from_fn(|m| {
        let (a, b) = (pairs[2 * m], pairs[2 * m + 1]);
        _mm512_add_epi32(_mm512_unpacklo_epi64(a, b), _mm512_unpackhi_epi64(a, b))
    });
    // Across quads: [t0.q0+q1, t0.q2+q3, t1.q0+q1, t1.q2+q3], then rows 0-3, 4-7, 8-11, 12-15.
    let half = |a: __m512i, b: __m512i| {
        _mm512_add_epi32(
            _mm512_shuffle_i32x4::<0x88>(a, b),
            _mm512_shuffle_i32x4::<0xDD>(a, b),
        )
    };
    let (u01, u23) = (half(fours[0], fours[1]), half(fours[2], fours[3]));
    half(u01, u23)
}

/// `R` rows with AVX2: 16 weights widened to i16 and `VPMADDWD` with 16 operands, four times
/// per block, into two accumulators per row (so each lane sums at most n/16 products).
///
/// # Safety
/// The CPU has AVX2; `w`, `q` and `sums` as for [`rows_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn rows_avx2<const R: usize>(
    w: &[i8],
    rows: Rows,
    blocks: usize,
    q: &[i16],
    sums: &mut [i64],
) {
    use std::arch::x86_64::*;
    debug_assert!(
        sums.len() == R
            && q.len() >= blocks * BLOCK
            && w.len() >= rows.start + (blocks - 1) * rows.block_stride + R * BLOCK
    );
    let mut lo = [_mm256_setzero_si256(); R];
    let mut hi = [_mm256_setzero_si256(); R];
    let (pw, pq) = (unsafe { w.as_ptr().add(rows.start) }, q.as_ptr());
    for b in 0..blocks {
        let x: [__m256i; 4] = std::array::from_fn(|k| unsafe {
            _mm256_loadu_si256(pq.add(b * BLOCK + 16 * k) as *const _)
        });
        let pb = unsafe { pw.add(b * rows.block_stride) };
        for r in 0..R {
            let wq = |k: usize| {
                _mm256_cvtepi8_epi16(unsafe {
                    _mm_loadu_si128(pb.add(r * BLOCK + 16 * k) as *const _)
                })
            };
            // Quarters 0 and 2 into `lo`, 1 and 3 into `hi`: n/16 products per lane.
            lo[r] = _mm256_add_epi32(lo[r], _mm256_madd_epi16(wq(0), x[0]));
            hi[r] = _mm256_add_epi32(hi[r], _mm256_madd_epi16(wq(1), x[1]));
            lo[r] = _mm256_add_epi32(lo[r], _mm256_madd_epi16(wq(2), x[2]));
            hi[r] = _mm256_add_epi32(hi[r], _mm256_madd_epi16(wq(3), x[3]));
        }
    }
    for r in 0..R {
        // Widen the 16 lane sums to i64 before adding them: exact for any row length.
        let mut lanes = [0i32; 16];
        unsafe {
            _mm256_storeu_si256(lanes.as_mut_ptr() as *mut _, lo[r]);
            _mm256_storeu_si256(lanes.as_mut_ptr().add(8) as *mut _, hi[r]);
        }
        sums[r] = lanes.iter().map(|v| *v as i64).sum();
    }
}

/// Slot pairs a lane may add up before its i32 sum is widened: 2 · 512 products stay below
/// [`I32_EXACT_TERMS`].
const PAIRS_PER_FLUSH: usize = 512;

/// A sparse int8 matrix in the sliced ELLPACK layout of `layout::sliced_ellpack` (rows in
/// groups of 16, one 32-bit lane each; columns in blocks of 64 whose state operands two
/// registers hold and `VPERMT2W` indexes), with int8 weights. A lane adds its row's slot pairs
/// exactly, so the order does not matter here either.
#[derive(Debug, Clone, PartialEq)]
pub struct SparseMatrix {
    n: usize,
    blocks: usize,
    start: Vec<u32>,
    weights: Aligned<i8>,
    index: Aligned<u16>,
    /// The block of each slot pair.
    pair_block: Vec<u16>,
}

/// The state as operands for the sparse product (i16, and as i32 for the AVX2 gathers).
#[derive(Debug, Clone, PartialEq)]
pub struct SparseOperand {
    q: Aligned<i16>,
    wide: Vec<i32>,
}

impl SparseOperand {
    /// Zeros for an `n`-column matrix.
    pub fn new(n: usize) -> SparseOperand {
        let len = n.div_ceil(SPARSE_BLOCK) * SPARSE_BLOCK;
        SparseOperand {
            q: Aligned::zeros(len),
            wide: vec![0; len],
        }
    }
}

use crate::layout::{SPARSE_BLOCK, SPARSE_ROWS};

impl SparseMatrix {
    /// From compressed sparse rows (columns increasing within each row) of weights in
    /// −[`MAX_WEIGHT`]..=[`MAX_WEIGHT`]. Panics on rows that are not that (see
    /// `layout::check_csr`): the kernels index by these columns.
    pub fn new(n: usize, row_ptr: &[u32], cols: &[u32], values: &[i8]) -> SparseMatrix {
        assert!(values.iter().all(|v| *v >= -MAX_WEIGHT));
        let (start, weights, index) = crate::layout::sliced_ellpack(n, row_ptr, cols, values);
        let blocks = n.div_ceil(SPARSE_BLOCK);
        let mut pair_block = vec![0u16; weights.len() / 32];
        for (k, range) in start.windows(2).enumerate() {
            pair_block[range[0] as usize..range[1] as usize].fill((k % blocks) as u16);
        }
        SparseMatrix {
            n,
            blocks,
            pair_block,
            start,
            weights: Aligned::from_slice(&weights),
            index: Aligned::from_slice(&index),
        }
    }

    /// out[i] = scale · Σ_j W[i][j]·q(x_j) / 2¹⁴, like [`Matrix::matvec`].
    pub fn matvec(
        &self,
        level: Simd,
        x: &[f32],
        scale: f32,
        operand: &mut SparseOperand,
        out: &mut [f32],
    ) {
        assert!(x.len() == self.n && out.len() == self.n);
        assert_eq!(operand.q.len(), self.blocks * SPARSE_BLOCK);
        assert!(level.available(), "SIMD {level} is not available here");
        let kernel = sparse_kernel(level);
        quantize(x, &mut operand.q);
        if kernel == Kernel::Avx2 {
            for (w, q) in operand.wide.iter_mut().zip(operand.q.iter()) {
                *w = *q as i32;
            }
        }
        let mut lanes = [0i64; SPARSE_ROWS];
        for g in 0..self.n.div_ceil(SPARSE_ROWS) {
            let dir = &self.start[g * self.blocks..=(g + 1) * self.blocks];
            let (w, ix) = (&self.weights[..], &self.index[..]);
            match kernel {
                #[cfg(target_arch = "x86_64")]
                // SAFETY (all three): the CPU has the kernel's features (asserted above); `dir`
                // indexes pairs inside `weights`/`index`, whose column indices are < 64, within
                // the operand's block.
                Kernel::Avx512Vnni => unsafe {
                    let pairs = dir[0] as usize..dir[self.blocks] as usize;
                    sparse_group_vnni(w, ix, &self.pair_block, pairs, &operand.q, &mut lanes)
                },
                #[cfg(target_arch = "x86_64")]
                Kernel::Avx512 => unsafe {
                    let pairs = dir[0] as usize..dir[self.blocks] as usize;
                    sparse_group_avx512bw(w, ix, &self.pair_block, pairs, &operand.q, &mut lanes)
                },
                #[cfg(target_arch = "x86_64")]
                Kernel::Avx2 => unsafe { sparse_group_avx2(w, ix, dir, &operand.wide, &mut lanes) },
                _ => sparse_group_portable(w, ix, dir, &operand.q, &mut lanes),
            }
            let r0 = g * SPARSE_ROWS;
            let rows = SPARSE_ROWS.min(self.n - r0);
            finish(&lanes[..rows], scale, &mut out[r0..r0 + rows]);
        }
    }
}

fn sparse_group_portable(
    weights: &[i8],
    index: &[u16],
    dir: &[u32],
    q: &[i16],
    lanes: &mut [i64; SPARSE_ROWS],
) {
    *lanes = [0; SPARSE_ROWS];
    for b in 0..dir.len() - 1 {
        let x = &q[b * SPARSE_BLOCK..(b + 1) * SPARSE_BLOCK];
        for p in dir[b] as usize..dir[b + 1] as usize {
            let (w, ix) = (&weights[p * 32..p * 32 + 32], &index[p * 32..p * 32 + 32]);
            for (k, lane) in lanes.iter_mut().enumerate() {
                for e in [2 * k, 2 * k + 1] {
                    *lane += w[e] as i64 * x[ix[e] as usize] as i64;
                }
            }
        }
    }
}

/// One group with `VPERMT2W` (the 32 operands of a slot pair picked from its block's 64) and
/// `VPDPWSSD` (`VNNI`) or `VPMADDWD` then `VPADDD` (the same i32 sums: a pair of products
/// w·q, |w| ≤ 127, cannot overflow either). The group's pairs run as one sequence, each loading its own block's operands
/// (from L1), into 4 accumulators taken in turn: a loop per block would mispredict its exit at
/// nearly every block, and one accumulator would wait on the instruction's latency. Integer sums
/// do not depend on the split. Each accumulator takes at most [`PAIRS_PER_FLUSH`] pairs before
/// the lanes are widened to i64.
///
/// # Safety
/// AVX-512F and BW, and VNNI if `VNNI`; `pairs` lie inside `weights`/`index`/`pair_block`,
/// whose blocks lie inside `q` and whose indices are < 64. Inlined into the two functions
/// below, whose target features the intrinsics are compiled with.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn sparse_group_avx512<const VNNI: bool>(
    weights: &[i8],
    index: &[u16],
    pair_block: &[u16],
    pairs: std::ops::Range<usize>,
    q: &[i16],
    lanes: &mut [i64; SPARSE_ROWS],
) {
    use std::arch::x86_64::*;
    const ACCS: usize = 4;
    let (mut wide_lo, mut wide_hi) = (_mm512_setzero_si512(), _mm512_setzero_si512());
    // Pair p added into accumulator `a` (named locals, so they stay in registers).
    macro_rules! pair {
        ($a:ident, $p:expr) => {
            unsafe {
                let px = q
                    .as_ptr()
                    .add(*pair_block.get_unchecked($p) as usize * SPARSE_BLOCK);
                let lo = _mm512_loadu_si512(px as *const _);
                let hi = _mm512_loadu_si512(px.add(32) as *const _);
                let ix = _mm512_loadu_si512(index.as_ptr().add($p * 32) as *const _);
                let xv = _mm512_permutex2var_epi16(lo, ix, hi);
                let wv = _mm512_cvtepi8_epi16(_mm256_loadu_si256(
                    weights.as_ptr().add($p * 32) as *const _
                ));
                $a = if VNNI {
                    _mm512_dpwssd_epi32($a, wv, xv)
                } else {
                    _mm512_add_epi32($a, _mm512_madd_epi16(wv, xv))
                };
            }
        };
    }
    let mut p = pairs.start;
    while p < pairs.end {
        let end = pairs.end.min(p + ACCS * PAIRS_PER_FLUSH);
        let [mut a0, mut a1, mut a2, mut a3] = [_mm512_setzero_si512(); ACCS];
        while p + ACCS <= end {
            pair!(a0, p);
            pair!(a1, p + 1);
            pair!(a2, p + 2);
            pair!(a3, p + 3);
            p += ACCS;
        }
        if p < end {
            pair!(a0, p);
        }
        if p + 1 < end {
            pair!(a1, p + 1);
        }
        if p + 2 < end {
            pair!(a2, p + 2);
        }
        p = end;
        for a in [a0, a1, a2, a3] {
            wide_lo = _mm512_add_epi64(wide_lo, _mm512_cvtepi32_epi64(_mm512_castsi512_si256(a)));
            wide_hi = _mm512_add_epi64(
                wide_hi,
                _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(a)),
            );
        }
    }
    unsafe {
        _mm512_storeu_si512(lanes.as_mut_ptr() as *mut _, wide_lo);
        _mm512_storeu_si512(lanes.as_mut_ptr().add(8) as *mut _, wide_hi);
    }
}

/// [`sparse_group_avx512`] with `VPDPWSSD`.
///
/// # Safety
/// As [`sparse_group_avx512`], with VNNI.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni,avx2")]
unsafe fn sparse_group_vnni(
    weights: &[i8],
    index: &[u16],
    pair_block: &[u16],
    pairs: std::ops::Range<usize>,
    q: &[i16],
    lanes: &mut [i64; SPARSE_ROWS],
) {
    // SAFETY: this function's features are the body's (with VNNI); the caller's promises.
    unsafe { sparse_group_avx512::<true>(weights, index, pair_block, pairs, q, lanes) }
}

/// [`sparse_group_avx512`] with `VPMADDWD` (no VNNI needed).
///
/// # Safety
/// As [`sparse_group_avx512`], without VNNI.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx2")]
unsafe fn sparse_group_avx512bw(
    weights: &[i8],
    index: &[u16],
    pair_block: &[u16],
    pairs: std::ops::Range<usize>,
    q: &[i16],
    lanes: &mut [i64; SPARSE_ROWS],
) {
    // SAFETY: this function's features are the body's; the caller's promises.
    unsafe { sparse_group_avx512::<false>(weights, index, pair_block, pairs, q, lanes) }
}

/// One group with AVX2 gathers: per 8 rows, the 16 operands of a slot pair gathered as i32,
/// multiplied by the widened weights and pair-added (`VPHADDD`, which leaves rows in the order
/// 0 1 4 5 | 2 3 6 7 within a register: undone at the end).
///
/// # Safety
/// AVX2; `dir` indexes pairs inside `weights`/`index`, indices < 64, `q` holds `dir.len() − 1`
/// blocks of the operands as i32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sparse_group_avx2(
    weights: &[i8],
    index: &[u16],
    dir: &[u32],
    q: &[i32],
    lanes: &mut [i64; SPARSE_ROWS],
) {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_setzero_si256(); 2];
    let mut wide = [0i64; SPARSE_ROWS];
    let mut pairs = 0usize;
    let flush = |acc: &[__m256i; 2], wide: &mut [i64; SPARSE_ROWS]| {
        // Lane order 0 1 4 5 2 3 6 7 within each register of 8 rows.
        const ROW: [usize; 8] = [0, 1, 4, 5, 2, 3, 6, 7];
        for (h, a) in acc.iter().enumerate() {
            let mut v = [0i32; 8];
            unsafe { _mm256_storeu_si256(v.as_mut_ptr() as *mut _, *a) };
            for (l, r) in ROW.iter().enumerate() {
                wide[8 * h + r] += v[l] as i64;
            }
        }
    };
    for b in 0..dir.len() - 1 {
        let (p0, p1) = (dir[b] as usize, dir[b + 1] as usize);
        if p0 == p1 {
            continue;
        }
        if pairs + (p1 - p0) > PAIRS_PER_FLUSH {
            flush(&acc, &mut wide);
            acc = [_mm256_setzero_si256(); 2];
            pairs = 0;
        }
        pairs += p1 - p0;
        let base = unsafe { q.as_ptr().add(b * SPARSE_BLOCK) };
        for p in p0..p1 {
            for (h, a) in acc.iter_mut().enumerate() {
                // Entries 16h..16h+16: rows 8h..8h+8, two slots each.
                let at = p * 32 + 16 * h;
                let prod = |e: usize| unsafe {
                    let ix = _mm256_cvtepu16_epi32(_mm_loadu_si128(
                        index.as_ptr().add(at + e) as *const _
                    ));
                    let x = _mm256_i32gather_epi32::<4>(base, ix);
                    let w = _mm256_cvtepi8_epi32(_mm_loadl_epi64(
                        weights.as_ptr().add(at + e) as *const _
                    ));
                    _mm256_mullo_epi32(w, x)
                };
                *a = _mm256_add_epi32(*a, _mm256_hadd_epi32(prod(0), prod(8)));
            }
        }
    }
    flush(&acc, &mut wide);
    *lanes = wide;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::Simd;

    fn matrix(n: usize, seed: u64) -> Vec<i8> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n * n).map(|_| rng.random_range(-127..=127)).collect()
    }

    fn state(n: usize) -> Vec<f32> {
        (0..n)
            .map(|j| match j % 11 {
                0 => 0.0,
                1 => 1.0,
                2 => -1.0,
                3 => 3e-5, // rounds to 0 (0.49 of a unit)
                _ => (((j * 37) % 101) as f32 - 50.0) / 51.0,
            })
            .collect()
    }

    fn exact(w: &[i8], n: usize, i: usize, x: &[f32]) -> i64 {
        (0..n)
            .map(|j| w[i * n + j] as i64 * quantize_state(x[j]) as i64)
            .sum()
    }

    #[test]
    fn every_path_gives_the_exact_sums() {
        for n in [1usize, 7, 16, 31, 32, 33, 64, 100, 203, 800] {
            let w = matrix(n, n as u64);
            let m = Matrix::new(n, &w);
            let x = state(n);
            let scale = 0.013f32;
            for path in Simd::each_available() {
                for forward in [true, false] {
                    let mut got = vec![f32::NAN; n];
                    m.matvec(path, &x, scale, &mut Operand::new(n), &mut got, forward);
                    for (i, g) in got.iter().enumerate() {
                        let want = (exact(&w, n, i, &x) as f64 * (scale as f64 / 16384.0)) as f32;
                        assert_eq!(
                            g.to_bits(),
                            want.to_bits(),
                            "{path:?} n {n} row {i} forward {forward}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_largest_sums_stay_exact_past_the_i32_range() {
        // Every weight 127 (or −127) and every state ±1: A = ±n · 127 · 2¹⁴, which for n = 1100
        // is beyond i32.
        let n = 1100;
        assert!(n > I32_EXACT_TERMS);
        let w: Vec<i8> = (0..n * n)
            .map(|k| if (k / n) % 2 == 0 { 127 } else { -127 })
            .collect();
        let m = Matrix::new(n, &w);
        let x = vec![1.0f32; n];
        let want = n as i64 * 127 * 16384;
        assert!(want > i32::MAX as i64);
        for path in Simd::each_available() {
            let mut got = vec![0.0f32; n];
            let mut op = Operand::new(n);
            m.matvec(path, &x, 1.0, &mut op, &mut got, true);
            for (i, s) in op.sums.iter().enumerate() {
                let sign = if i % 2 == 0 { 1 } else { -1 };
                assert_eq!(*s, sign * want, "{path:?} row {i}");
            }
            assert_eq!(got[0], (want as f64 / 16384.0) as f32);
        }
    }

    #[test]
    fn every_sparse_path_gives_the_exact_sums() {
        // Densities up to 1 (full blocks: 32 slot pairs), sizes across group and block edges,
        // and n = 1100 with a dense row set so that lanes pass the flush threshold.
        for (n, density) in [
            (1usize, 1.0),
            (17, 0.5),
            (64, 0.1),
            (65, 0.3),
            (200, 1.0),
            (800, 0.1),
            (1100, 1.0),
        ] {
            // The extremes in the dense case of n = 1100, so sums pass the i32 range.
            let dense = if n > 1000 {
                vec![127; n * n]
            } else {
                matrix(n, 3 + n as u64)
            };
            let (row_ptr, cols, values) =
                crate::layout::test_support::random_csr(n, &dense, density);
            let m = SparseMatrix::new(n, &row_ptr, &cols, &values);
            let x = if n > 1000 { vec![1.0f32; n] } else { state(n) };
            let scale = 0.37f32;
            for path in Simd::each_available() {
                let mut got = vec![f32::NAN; n];
                let mut op = SparseOperand::new(n);
                m.matvec(path, &x, scale, &mut op, &mut got);
                for i in 0..n {
                    let a: i64 = (row_ptr[i]..row_ptr[i + 1])
                        .map(|k| {
                            let k = k as usize;
                            values[k] as i64 * quantize_state(x[cols[k] as usize]) as i64
                        })
                        .sum();
                    let want = (a as f64 * (scale as f64 / 16384.0)) as f32;
                    assert_eq!(got[i].to_bits(), want.to_bits(), "{path:?} n {n} row {i}");
                }
            }
        }
    }

    #[test]
    fn the_state_rounds_half_to_even_and_is_clamped() {
        assert_eq!(quantize_state(0.0), 0);
        assert_eq!(quantize_state(1.0), 16384);
        assert_eq!(quantize_state(-1.0), -16384);
        assert_eq!(quantize_state(1.5), 16384);
        assert_eq!(quantize_state(-7.0), -16384);
        assert_eq!(quantize_state(0.5 / 16384.0), 0);
        assert_eq!(quantize_state(1.5 / 16384.0), 2);
        assert_eq!(quantize_state(-2.5 / 16384.0), -2);
        assert_eq!(quantize_state(0.3), (0.3f32 * 16384.0).round() as i16);
        for k in -16384i32..=16384 {
            let x = k as f32 / 16384.0;
            assert_eq!(quantize_state(x) as i32, k);
        }
    }
}
