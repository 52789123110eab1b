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
}
