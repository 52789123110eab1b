//! The reservoir's inner loop: a dot product of an f32 row with the state.
//!
//! Both paths accumulate in the same order with fused multiply-adds (4 accumulators of 8 lanes,
//! a scalar tail, then a fixed-order reduction), so the AVX2+FMA kernel and the portable one give
//! the same bits: a reservoir gives the same states on any x86-64 (and other) machine.

const LANES: usize = 8;
const ACCS: usize = 4;
const BLOCK: usize = LANES * ACCS;

/// Which implementation [`dot`] uses here.
pub fn implementation() -> &'static str {
    if has_avx2_fma() {
        "avx2+fma"
    } else {
        "portable (f32::mul_add)"
    }
}

/// Whether the AVX2+FMA paths run here (the CPU has them and `ECHOLOC_SIMD` allows them).
#[inline]
pub fn has_avx2_fma() -> bool {
    cfg!(target_arch = "x86_64") && crate::cpu::Simd::Avx2.available()
}

/// Σ a[j]·b[j], in the fixed order described in the module docs.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA (checked above); lengths are equal.
            return unsafe { dot_avx2(a, b) };
        }
    }
    dot_portable(a, b)
}

#[inline(always)]
fn reduce(acc: [[f32; LANES]; ACCS], tail: f32) -> f32 {
    let mut lanes = [0.0f32; LANES];
    for (l, lane) in lanes.iter_mut().enumerate() {
        *lane = ((acc[0][l] + acc[1][l]) + acc[2][l]) + acc[3][l];
    }
    let mut s = 0.0f32;
    for lane in lanes {
        s += lane;
    }
    s + tail
}

#[inline(always)]
fn tail_sum(a: &[f32], b: &[f32]) -> f32 {
    let mut t = 0.0f32;
    for (x, y) in a.iter().zip(b) {
        t = x.mul_add(*y, t);
    }
    t
}

/// The portable kernel: the same operations as the AVX2 one, lane by lane. Inlined into code
/// compiled for AVX2+FMA it vectorises to the same instructions.
#[inline(always)]
pub fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    let blocks = a.len() / BLOCK;
    let mut acc = [[0.0f32; LANES]; ACCS];
    for blk in 0..blocks {
        let base = blk * BLOCK;
        for (k, acc_k) in acc.iter_mut().enumerate() {
            for (l, v) in acc_k.iter_mut().enumerate() {
                let j = base + k * LANES + l;
                *v = a[j].mul_add(b[j], *v);
            }
        }
    }
    let done = blocks * BLOCK;
    reduce(acc, tail_sum(&a[done..], &b[done..]))
}

/// The AVX2+FMA kernel.
///
/// # Safety
/// The CPU must have AVX2 and FMA ([`has_avx2_fma`]); `a` and `b` must have the same length.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let blocks = a.len() / BLOCK;
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let mut acc = [_mm256_setzero_ps(); ACCS];
    for blk in 0..blocks {
        let base = blk * BLOCK;
        for (k, acc_k) in acc.iter_mut().enumerate() {
            let j = base + k * LANES;
            let x = unsafe { _mm256_loadu_ps(pa.add(j)) };
            let y = unsafe { _mm256_loadu_ps(pb.add(j)) };
            *acc_k = _mm256_fmadd_ps(x, y, *acc_k);
        }
    }
    let mut out = [[0.0f32; LANES]; ACCS];
    for k in 0..ACCS {
        unsafe { _mm256_storeu_ps(out[k].as_mut_ptr(), acc[k]) };
    }
    let done = blocks * BLOCK;
    reduce(out, tail_sum(&a[done..], &b[done..]))
}

/// [`dot`] of two rows with the same vector: each result the same bits as [`dot`] of that row,
/// with twice the independent FMA chains (one row alone is bound by the FMA latency).
#[inline]
pub fn dot2(a1: &[f32], a2: &[f32], b: &[f32]) -> (f32, f32) {
    assert!(a1.len() == b.len() && a2.len() == b.len());
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA (checked above); lengths are equal.
            return unsafe { dot2_avx2(a1, a2, b) };
        }
    }
    (dot_portable(a1, b), dot_portable(a2, b))
}

/// The AVX2+FMA kernel of [`dot2`].
///
/// # Safety
/// The CPU must have AVX2 and FMA; the three slices must have the same length.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub unsafe fn dot2_avx2(a1: &[f32], a2: &[f32], b: &[f32]) -> (f32, f32) {
    use std::arch::x86_64::*;
    let blocks = b.len() / BLOCK;
    let (p1, p2, pb) = (a1.as_ptr(), a2.as_ptr(), b.as_ptr());
    let (mut acc1, mut acc2) = ([_mm256_setzero_ps(); ACCS], [_mm256_setzero_ps(); ACCS]);
    for blk in 0..blocks {
        let base = blk * BLOCK;
        for k in 0..ACCS {
            let j = base + k * LANES;
            let y = unsafe { _mm256_loadu_ps(pb.add(j)) };
            acc1[k] = _mm256_fmadd_ps(unsafe { _mm256_loadu_ps(p1.add(j)) }, y, acc1[k]);
            acc2[k] = _mm256_fmadd_ps(unsafe { _mm256_loadu_ps(p2.add(j)) }, y, acc2[k]);
        }
    }
    let done = blocks * BLOCK;
    let finish = |acc: [__m256; ACCS], a: &[f32]| {
        let mut out = [[0.0f32; LANES]; ACCS];
        for k in 0..ACCS {
            unsafe { _mm256_storeu_ps(out[k].as_mut_ptr(), acc[k]) };
        }
        reduce(out, tail_sum(&a[done..], &b[done..]))
    };
    (finish(acc1, a1), finish(acc2, a2))
}

/// [`dot`] of four rows with the same vector, on AVX-512: each 512-bit register holds two of
/// [`dot`]'s 8-lane accumulators side by side, so every lane does the same operations in the
/// same order and each result is the same bits as [`dot`] of that row.
///
/// # Safety
/// The CPU must have AVX-512F, AVX2 and FMA; the rows and `b` must have the same length.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
pub unsafe fn dot4_avx512(rows: [&[f32]; 4], b: &[f32]) -> [f32; 4] {
    use std::arch::x86_64::*;
    let blocks = b.len() / BLOCK;
    let pb = b.as_ptr();
    // acc[r][0] = accumulators 0|1, acc[r][1] = accumulators 2|3 of row r.
    let mut acc = [[_mm512_setzero_ps(); 2]; 4];
    for blk in 0..blocks {
        let base = blk * BLOCK;
        let (y0, y1) = unsafe {
            (
                _mm512_loadu_ps(pb.add(base)),
                _mm512_loadu_ps(pb.add(base + 16)),
            )
        };
        for (r, row) in rows.iter().enumerate() {
            let p = row.as_ptr();
            unsafe {
                acc[r][0] = _mm512_fmadd_ps(_mm512_loadu_ps(p.add(base)), y0, acc[r][0]);
                acc[r][1] = _mm512_fmadd_ps(_mm512_loadu_ps(p.add(base + 16)), y1, acc[r][1]);
            }
        }
    }
    let done = blocks * BLOCK;
    let mut out = [0.0f32; 4];
    for (r, row) in rows.iter().enumerate() {
        let mut lanes = [[0.0f32; LANES]; ACCS];
        // The 4 × 8 lanes are contiguous: store through a pointer to all of them.
        let all = lanes.as_mut_ptr() as *mut f32;
        unsafe {
            _mm512_storeu_ps(all, acc[r][0]);
            _mm512_storeu_ps(all.add(16), acc[r][1]);
        }
        out[r] = reduce(lanes, tail_sum(&row[done..], &b[done..]));
    }
    out
}

/// Lanes of the sparse kernel's accumulator (one AVX-512 register, two AVX2 ones).
const SPARSE_LANES: usize = 16;

/// The sparse kernel's reduction: lanes l + (l + 8), then + 4, + 2, + 1, then the tail.
#[inline(always)]
fn reduce_sparse(acc: &[f32; SPARSE_LANES], tail: f32) -> f32 {
    let mut s8 = [0.0f32; 8];
    for l in 0..8 {
        s8[l] = acc[l] + acc[l + 8];
    }
    let s4 = [s8[0] + s8[4], s8[1] + s8[5], s8[2] + s8[6], s8[3] + s8[7]];
    let s2 = [s4[0] + s4[2], s4[1] + s4[3]];
    (s2[0] + s2[1]) + tail
}

#[inline(always)]
fn sparse_tail(values: &[f32], cols: &[u32], x: &[f32]) -> f32 {
    let mut tail = 0.0f32;
    for (v, c) in values.iter().zip(cols) {
        tail = v.mul_add(x[*c as usize], tail);
    }
    tail
}

/// Σ values[k]·x[cols[k]]: one accumulator of 16 lanes (lane l takes k ≡ l mod 16), a scalar
/// tail, the fixed-order reduction. Every `cols[k]` must be < `x.len()` (checked here).
#[inline(always)]
pub fn sparse_dot_portable(values: &[f32], cols: &[u32], x: &[f32]) -> f32 {
    let chunks = values.len() / SPARSE_LANES;
    let mut acc = [0.0f32; SPARSE_LANES];
    for c in 0..chunks {
        for (l, a) in acc.iter_mut().enumerate() {
            let k = c * SPARSE_LANES + l;
            *a = values[k].mul_add(x[cols[k] as usize], *a);
        }
    }
    let done = chunks * SPARSE_LANES;
    reduce_sparse(&acc, sparse_tail(&values[done..], &cols[done..], x))
}

/// The AVX2 gather version of [`sparse_dot_portable`] (the 16 lanes as two registers), with the
/// same result.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `values` and `cols` have the same length and every
/// `cols[k] < x.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub unsafe fn sparse_dot_avx2(values: &[f32], cols: &[u32], x: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let chunks = values.len() / SPARSE_LANES;
    let (mut lo, mut hi) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    for c in 0..chunks {
        let k = c * SPARSE_LANES;
        unsafe {
            let il = _mm256_loadu_si256(cols.as_ptr().add(k) as *const __m256i);
            let ih = _mm256_loadu_si256(cols.as_ptr().add(k + 8) as *const __m256i);
            let xl = _mm256_i32gather_ps::<4>(x.as_ptr(), il);
            let xh = _mm256_i32gather_ps::<4>(x.as_ptr(), ih);
            lo = _mm256_fmadd_ps(_mm256_loadu_ps(values.as_ptr().add(k)), xl, lo);
            hi = _mm256_fmadd_ps(_mm256_loadu_ps(values.as_ptr().add(k + 8)), xh, hi);
        }
    }
    let mut acc = [0.0f32; SPARSE_LANES];
    unsafe {
        _mm256_storeu_ps(acc.as_mut_ptr(), lo);
        _mm256_storeu_ps(acc.as_mut_ptr().add(8), hi);
    }
    let done = chunks * SPARSE_LANES;
    reduce_sparse(&acc, sparse_tail(&values[done..], &cols[done..], x))
}

/// The AVX-512 gather version of [`sparse_dot_portable`], with the same result.
///
/// # Safety
/// The CPU must have AVX-512F, AVX2 and FMA; as [`sparse_dot_avx2`] otherwise.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
#[inline]
pub unsafe fn sparse_dot_avx512(values: &[f32], cols: &[u32], x: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let chunks = values.len() / SPARSE_LANES;
    let mut acc = _mm512_setzero_ps();
    for c in 0..chunks {
        let k = c * SPARSE_LANES;
        unsafe {
            let idx = _mm512_loadu_si512(cols.as_ptr().add(k) as *const _);
            let xv = _mm512_i32gather_ps::<4>(idx, x.as_ptr());
            acc = _mm512_fmadd_ps(_mm512_loadu_ps(values.as_ptr().add(k)), xv, acc);
        }
    }
    let mut lanes = [0.0f32; SPARSE_LANES];
    unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), acc) };
    let done = chunks * SPARSE_LANES;
    reduce_sparse(&lanes, sparse_tail(&values[done..], &cols[done..], x))
}

/// tanh in single precision as a rational function (the coefficients of Eigen's `ptanh`),
/// evaluated with explicit fused multiply-adds: the same bits on every machine, and a loop of
/// it vectorises (libm's `tanhf` does not). Maximum error about 2 ulp.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    // Beyond ±7.905 tanh rounds to ±1 in f32; tiny inputs are their own tanh.
    let c = x.clamp(-7.905_311, 7.905_311);
    let x2 = c * c;
    let mut p = A13.mul_add(x2, A11);
    p = p.mul_add(x2, A9);
    p = p.mul_add(x2, A7);
    p = p.mul_add(x2, A5);
    p = p.mul_add(x2, A3);
    p = p.mul_add(x2, A1);
    let mut q = B6.mul_add(x2, B4);
    q = q.mul_add(x2, B2);
    q = q.mul_add(x2, B0);
    let r = c * p / q;
    let r = if x.abs() < 4e-4 { x } else { r };
    // Saturate exactly (selects, not branches: the loop still vectorises).
    if x.abs() >= 7.905_311 {
        1.0f32.copysign(x)
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_agree_bit_for_bit_and_with_f64() {
        for n in [0usize, 1, 7, 31, 32, 33, 100, 800, 801] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 17.0)
                .collect();
            let b: Vec<f32> = (0..n)
                .map(|i| ((i * 13 % 89) as f32 - 44.0) / 23.0)
                .collect();
            let fast = dot(&a, &b);
            let slow = dot_portable(&a, &b);
            assert_eq!(fast.to_bits(), slow.to_bits(), "n = {n}");
            let rev: Vec<f32> = a.iter().rev().copied().collect();
            let (x, y) = dot2(&a, &rev, &b);
            assert_eq!(x.to_bits(), slow.to_bits(), "n = {n}");
            assert_eq!(y.to_bits(), dot_portable(&rev, &b).to_bits(), "n = {n}");
            #[cfg(target_arch = "x86_64")]
            if crate::cpu::Simd::Avx512.available() {
                let c: Vec<f32> = a.iter().map(|v| v * 0.5 - 1.0).collect();
                let got = unsafe { dot4_avx512([&a, &rev, &c, &a], &b) };
                let want = [slow, dot_portable(&rev, &b), dot_portable(&c, &b), slow];
                assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits), "n = {n}");
            }
            let exact: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            assert!(
                (fast as f64 - exact).abs() <= 1e-4 * (1.0 + exact.abs()),
                "n = {n}"
            );
        }
    }

    #[test]
    fn sparse_kernels_agree_bit_for_bit() {
        let x: Vec<f32> = (0..800)
            .map(|i| ((i * 31 % 97) as f32 - 48.0) / 50.0)
            .collect();
        for nnz in [0usize, 1, 7, 8, 9, 15, 16, 17, 80, 161] {
            let cols: Vec<u32> = (0..nnz).map(|k| ((k * 389 + 7) % 800) as u32).collect();
            let vals: Vec<f32> = (0..nnz)
                .map(|k| ((k * 13 % 29) as f32 - 14.0) / 9.0)
                .collect();
            let slow = sparse_dot_portable(&vals, &cols, &x);
            #[cfg(target_arch = "x86_64")]
            if has_avx2_fma() {
                let fast = unsafe { sparse_dot_avx2(&vals, &cols, &x) };
                assert_eq!(fast.to_bits(), slow.to_bits(), "nnz = {nnz}");
            }
            #[cfg(target_arch = "x86_64")]
            if crate::cpu::Simd::Avx512.available() {
                let fast = unsafe { sparse_dot_avx512(&vals, &cols, &x) };
                assert_eq!(fast.to_bits(), slow.to_bits(), "nnz = {nnz}");
            }
            let exact: f64 = (0..nnz)
                .map(|k| vals[k] as f64 * x[cols[k] as usize] as f64)
                .sum();
            assert!((slow as f64 - exact).abs() < 1e-4 * (1.0 + exact.abs()));
        }
    }

    #[test]
    fn tanh_is_accurate_odd_and_saturates() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4; // -20 .. 20
            let got = tanh(x) as f64;
            let want = (x as f64).tanh();
            worst = worst.max((got - want).abs());
            assert_eq!(tanh(-x), -tanh(x));
        }
        assert!(worst < 5e-7, "max abs error {worst}"); // a few ulp
        assert_eq!(tanh(50.0), 1.0);
        assert_eq!(tanh(-1e30), -1.0);
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(1e-5), 1e-5);
    }
}
