//! The reservoir's inner loop: a dot product of an f32 row with the state.
//!
//! Both paths accumulate in the same order with fused multiply-adds (4 accumulators of 8 lanes,
//! a scalar tail, then a fixed-order reduction), so the AVX2+FMA kernel and the portable one give
//! the same bits: a reservoir gives the same states on any x86-64 (and other) machine.

const LANES: usize = 8;
const ACCS: usize = 4;
const BLOCK: usize = LANES * ACCS;

/// Which implementation [`dot`] uses on this machine.
pub fn implementation() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            return "avx2+fma";
        }
    }
    "portable (f32::mul_add)"
}

/// Whether this CPU runs the AVX2+FMA paths.
#[cfg(target_arch = "x86_64")]
pub fn has_avx2_fma() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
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

/// An f32 as bfloat16 bits, rounded to nearest even (the top 16 bits of the f32).
pub fn to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    let round = 0x7fff + ((b >> 16) & 1);
    (b.wrapping_add(round) >> 16) as u16
}

/// bfloat16 bits as an f32 (exact).
#[inline(always)]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Σ from_bf16(w[j])·x[j] over a row of bfloat16 weights: blocks of 32 (two halves of 16, each
/// split into 8 even and 8 odd lanes), a scalar tail, a fixed-order reduction. Half the memory
/// of f32 weights: an 800-neuron W_res (1.2 MiB) stays in a 2 MiB L2 cache.
#[inline(always)]
pub fn dot_bf16_portable(w: &[u16], x: &[f32]) -> f32 {
    let blocks = w.len() / BLOCK;
    let mut even = [[0.0f32; LANES]; 2];
    let mut odd = [[0.0f32; LANES]; 2];
    for blk in 0..blocks {
        for half in 0..2 {
            let base = blk * BLOCK + half * 2 * LANES;
            for l in 0..LANES {
                let j = base + 2 * l;
                even[half][l] = from_bf16(w[j]).mul_add(x[j], even[half][l]);
                odd[half][l] = from_bf16(w[j + 1]).mul_add(x[j + 1], odd[half][l]);
            }
        }
    }
    let done = blocks * BLOCK;
    let mut tail = 0.0f32;
    for j in done..w.len() {
        tail = from_bf16(w[j]).mul_add(x[j], tail);
    }
    reduce_bf16(even, odd, tail)
}

#[inline(always)]
fn reduce_bf16(even: [[f32; LANES]; 2], odd: [[f32; LANES]; 2], tail: f32) -> f32 {
    let mut s = 0.0f32;
    for l in 0..LANES {
        s += (even[0][l] + even[1][l]) + (odd[0][l] + odd[1][l]);
    }
    s + tail
}

/// The AVX2 version of [`dot_bf16_portable`], with the same result: 16 bfloat16 weights load as
/// 8 32-bit lanes; a shift gives the even weights as f32, a mask the odd ones. `x_even` and
/// `x_odd` are x's even and odd elements (x_even[k] = x[2k]).
///
/// # Safety
/// The CPU must have AVX2 and FMA; `w.len() == x.len()`, and `x_even`, `x_odd` hold x's even and
/// odd elements.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub unsafe fn dot_bf16_avx2(w: &[u16], x: &[f32], x_even: &[f32], x_odd: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let blocks = w.len() / BLOCK;
    let mask = _mm256_set1_epi32(0xffff_0000u32 as i32);
    let mut even = [_mm256_setzero_ps(); 2];
    let mut odd = [_mm256_setzero_ps(); 2];
    for blk in 0..blocks {
        for half in 0..2 {
            let base = blk * BLOCK + half * 2 * LANES;
            let pairs = unsafe { _mm256_loadu_si256(w.as_ptr().add(base) as *const __m256i) };
            let we = _mm256_castsi256_ps(_mm256_slli_epi32::<16>(pairs));
            let wo = _mm256_castsi256_ps(_mm256_and_si256(pairs, mask));
            let xe = unsafe { _mm256_loadu_ps(x_even.as_ptr().add(base / 2)) };
            let xo = unsafe { _mm256_loadu_ps(x_odd.as_ptr().add(base / 2)) };
            even[half] = _mm256_fmadd_ps(we, xe, even[half]);
            odd[half] = _mm256_fmadd_ps(wo, xo, odd[half]);
        }
    }
    let mut e = [[0.0f32; LANES]; 2];
    let mut o = [[0.0f32; LANES]; 2];
    for h in 0..2 {
        unsafe { _mm256_storeu_ps(e[h].as_mut_ptr(), even[h]) };
        unsafe { _mm256_storeu_ps(o[h].as_mut_ptr(), odd[h]) };
    }
    let done = blocks * BLOCK;
    let mut tail = 0.0f32;
    for j in done..w.len() {
        tail = from_bf16(w[j]).mul_add(x[j], tail);
    }
    reduce_bf16(e, o, tail)
}

/// [`dot_bf16_avx2`] of two rows at once: the same result per row, with twice the independent
/// FMA chains (one row alone is bound by the FMA latency, not its throughput).
///
/// # Safety
/// As [`dot_bf16_avx2`], for both rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub unsafe fn dot2_bf16_avx2(
    wa: &[u16],
    wb: &[u16],
    x: &[f32],
    x_even: &[f32],
    x_odd: &[f32],
) -> (f32, f32) {
    use std::arch::x86_64::*;
    let blocks = wa.len() / BLOCK;
    let mask = _mm256_set1_epi32(0xffff_0000u32 as i32);
    let z = _mm256_setzero_ps();
    let (mut ea, mut oa, mut eb, mut ob) = ([z; 2], [z; 2], [z; 2], [z; 2]);
    for blk in 0..blocks {
        for half in 0..2 {
            let base = blk * BLOCK + half * 2 * LANES;
            let xe = unsafe { _mm256_loadu_ps(x_even.as_ptr().add(base / 2)) };
            let xo = unsafe { _mm256_loadu_ps(x_odd.as_ptr().add(base / 2)) };
            let pa = unsafe { _mm256_loadu_si256(wa.as_ptr().add(base) as *const __m256i) };
            let pb = unsafe { _mm256_loadu_si256(wb.as_ptr().add(base) as *const __m256i) };
            ea[half] = _mm256_fmadd_ps(
                _mm256_castsi256_ps(_mm256_slli_epi32::<16>(pa)),
                xe,
                ea[half],
            );
            oa[half] = _mm256_fmadd_ps(
                _mm256_castsi256_ps(_mm256_and_si256(pa, mask)),
                xo,
                oa[half],
            );
            eb[half] = _mm256_fmadd_ps(
                _mm256_castsi256_ps(_mm256_slli_epi32::<16>(pb)),
                xe,
                eb[half],
            );
            ob[half] = _mm256_fmadd_ps(
                _mm256_castsi256_ps(_mm256_and_si256(pb, mask)),
                xo,
                ob[half],
            );
        }
    }
    let done = blocks * BLOCK;
    let finish = |e: [__m256; 2], o: [__m256; 2], w: &[u16]| {
        let mut ee = [[0.0f32; LANES]; 2];
        let mut oo = [[0.0f32; LANES]; 2];
        for h in 0..2 {
            unsafe { _mm256_storeu_ps(ee[h].as_mut_ptr(), e[h]) };
            unsafe { _mm256_storeu_ps(oo[h].as_mut_ptr(), o[h]) };
        }
        let mut tail = 0.0f32;
        for j in done..w.len() {
            tail = from_bf16(w[j]).mul_add(x[j], tail);
        }
        reduce_bf16(ee, oo, tail)
    };
    (finish(ea, oa, wa), finish(eb, ob, wb))
}

/// Σ values[k]·x[cols[k]]: one accumulator of 8 lanes (lane l takes k ≡ l mod 8), a scalar
/// tail, the fixed-order reduction. Every `cols[k]` must be < `x.len()` (checked here).
#[inline(always)]
pub fn sparse_dot_portable(values: &[f32], cols: &[u32], x: &[f32]) -> f32 {
    let chunks = values.len() / LANES;
    let mut acc = [0.0f32; LANES];
    for c in 0..chunks {
        for (l, a) in acc.iter_mut().enumerate() {
            let k = c * LANES + l;
            *a = values[k].mul_add(x[cols[k] as usize], *a);
        }
    }
    let mut tail = 0.0f32;
    for k in chunks * LANES..values.len() {
        tail = values[k].mul_add(x[cols[k] as usize], tail);
    }
    let mut s = 0.0f32;
    for lane in acc {
        s += lane;
    }
    s + tail
}

/// The AVX2 gather version of [`sparse_dot_portable`], with the same result.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `values` and `cols` have the same length and every
/// `cols[k] < x.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub unsafe fn sparse_dot_avx2(values: &[f32], cols: &[u32], x: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let chunks = values.len() / LANES;
    let mut acc = _mm256_setzero_ps();
    for c in 0..chunks {
        let k = c * LANES;
        let idx = unsafe { _mm256_loadu_si256(cols.as_ptr().add(k) as *const __m256i) };
        let xv = unsafe { _mm256_i32gather_ps::<4>(x.as_ptr(), idx) };
        let v = unsafe { _mm256_loadu_ps(values.as_ptr().add(k)) };
        acc = _mm256_fmadd_ps(v, xv, acc);
    }
    let mut lanes = [0.0f32; LANES];
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc) };
    let mut tail = 0.0f32;
    for k in chunks * LANES..values.len() {
        tail = values[k].mul_add(x[cols[k] as usize], tail);
    }
    let mut s = 0.0f32;
    for lane in lanes {
        s += lane;
    }
    s + tail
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
        for nnz in [0usize, 1, 7, 8, 9, 80, 161] {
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

    #[test]
    fn bf16_kernels_agree_bit_for_bit() {
        for n in [0usize, 1, 31, 32, 33, 64, 100, 800, 801] {
            let w: Vec<u16> = (0..n)
                .map(|i| to_bf16(((i * 37 % 101) as f32 - 50.0) / 17.0))
                .collect();
            let x: Vec<f32> = (0..n)
                .map(|i| ((i * 13 % 89) as f32 - 44.0) / 23.0)
                .collect();
            let slow = dot_bf16_portable(&w, &x);
            let xe: Vec<f32> = x.iter().step_by(2).copied().chain([0.0]).collect();
            let xo: Vec<f32> = x.iter().skip(1).step_by(2).copied().chain([0.0]).collect();
            #[cfg(target_arch = "x86_64")]
            if has_avx2_fma() {
                let fast = unsafe { dot_bf16_avx2(&w, &x, &xe, &xo) };
                assert_eq!(fast.to_bits(), slow.to_bits(), "n = {n}");
                let w2: Vec<u16> = w.iter().rev().copied().collect();
                let (a, b) = unsafe { dot2_bf16_avx2(&w, &w2, &x, &xe, &xo) };
                assert_eq!(a.to_bits(), slow.to_bits(), "n = {n}");
                assert_eq!(b.to_bits(), dot_bf16_portable(&w2, &x).to_bits(), "n = {n}");
            }
            let exact: f64 = w
                .iter()
                .zip(&x)
                .map(|(a, b)| from_bf16(*a) as f64 * *b as f64)
                .sum();
            assert!(
                (slow as f64 - exact).abs() <= 1e-4 * (1.0 + exact.abs()),
                "n = {n}"
            );
        }
        assert_eq!(from_bf16(to_bf16(1.5)), 1.5);
        assert_eq!(from_bf16(to_bf16(-0.0)).to_bits(), (-0.0f32).to_bits());
        let v = 0.1f32;
        assert!((from_bf16(to_bf16(v)) - v).abs() <= v * 2f32.powi(-8));
    }
}
