//! Reservoir and readout figures, beside ReservoirPy measured in the same run (prints, asserts
//! nothing). Configuration as `reservoirpy_bench.py` beside this file: 800 neurons, 10 inputs,
//! 3 leak pools, spectral radius 0.9, W_in ternary, T = 10,000, 30 ridge outputs, a 10-value λ grid.
//!
//!     cargo bench -p echoloc-reservoir --bench reservoir            # ours, then ReservoirPy
//!     ECHOLOC_SKIP_RESERVOIRPY=1 cargo bench -p echoloc-reservoir   # ours only
//!     ECHOLOC_SIMD=avx2 cargo bench -p echoloc-reservoir --bench reservoir -- kernels
//!                                     # only the streamed steps, at a forced SIMD level

use echoloc_reservoir::esn::{Reservoir, ReservoirConfig, Weights};
use echoloc_reservoir::int8;
use echoloc_reservoir::kernel;
use echoloc_reservoir::readout::{design, Gram, Readout};
use faer::Par;
use std::hint::black_box;
use std::time::Instant;

const N: usize = 800;
const D: usize = 10;
const T: usize = 10_000;
const K: usize = 30;

fn inputs() -> Vec<Vec<f32>> {
    // Seeded pseudo-random inputs in [-1, 1).
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x2545_f491_4f6c_dd1d);
    (0..T)
        .map(|_| (0..D).map(|_| rng.random_range(-1.0..1.0)).collect())
        .collect()
}

/// The services' percentile (nearest rank, `echoloc_schemas::stats`).
fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    echoloc_schemas::stats::nearest_rank(v, p).expect("timings were taken")
}

/// Streamed step + readout latency (as ReservoirPy's `reservoir.step` + `readout.step`): median
/// and p99 over 3000 steps after 200 of warm-up, µs.
fn latency(r: &Reservoir, readout: &Readout, u: &[Vec<f32>]) -> (f64, f64) {
    let mut s = r.new_state();
    let mut y = vec![0.0f32; readout.classes()];
    for x in &u[..200] {
        black_box(r.step(&mut s, x));
    }
    let mut t: Vec<f64> = u[200..3200]
        .iter()
        .map(|x| {
            let t0 = Instant::now();
            let state = r.step(&mut s, x);
            readout.apply(state, &mut y);
            black_box(&y);
            t0.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    (percentile(&mut t, 0.5), percentile(&mut t, 0.99))
}

/// Peak rates of one core, multiply-adds per second: independent chains in registers of AVX2
/// FMA (8 lanes), AVX-512 FMA (16 lanes) and AVX-512 VNNI `VPDPWSSD` (32 products), each where
/// the CPU has it.
#[cfg(target_arch = "x86_64")]
fn peaks() -> Vec<(&'static str, f64)> {
    use std::arch::x86_64::*;
    #[target_feature(enable = "avx2,fma")]
    unsafe fn fma256(iters: u64) -> f32 {
        let (a, b) = (_mm256_set1_ps(0.999_99), _mm256_set1_ps(1e-6));
        let mut acc = [_mm256_set1_ps(1.0); 10];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm256_fmadd_ps(*x, a, b);
            }
        }
        let mut out = [0.0f32; 8];
        _mm256_storeu_ps(
            out.as_mut_ptr(),
            acc.iter()
                .fold(_mm256_setzero_ps(), |s, x| _mm256_add_ps(s, *x)),
        );
        out.iter().sum()
    }
    #[target_feature(enable = "avx512f")]
    unsafe fn fma512(iters: u64) -> f32 {
        let (a, b) = (_mm512_set1_ps(0.999_99), _mm512_set1_ps(1e-6));
        let mut acc = [_mm512_set1_ps(1.0); 12];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_ps(*x, a, b);
            }
        }
        acc.iter().map(|x| _mm512_reduce_add_ps(*x)).sum()
    }
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn dpwssd(iters: u64) -> i32 {
        let (a, b) = (_mm512_set1_epi16(3), _mm512_set1_epi16(-2));
        let mut acc = [_mm512_setzero_si512(); 12];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm512_dpwssd_epi32(*x, a, b);
            }
        }
        acc.iter().map(|x| _mm512_reduce_add_epi32(*x)).sum()
    }
    let time = |f: &dyn Fn(u64) -> f32, macs_per_iter: f64| {
        black_box(f(1_000_000));
        let iters = 20_000_000u64;
        let t0 = Instant::now();
        black_box(f(iters));
        iters as f64 * macs_per_iter / t0.elapsed().as_secs_f64()
    };
    let mut out = vec![];
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        // SAFETY (all three): the features are detected just before each.
        out.push(("AVX2 FMA", time(&|i| unsafe { fma256(i) }, 80.0)));
    }
    if is_x86_feature_detected!("avx512f") {
        out.push(("AVX-512 FMA", time(&|i| unsafe { fma512(i) }, 192.0)));
    }
    if is_x86_feature_detected!("avx512bw") && is_x86_feature_detected!("avx512vnni") {
        out.push((
            "AVX-512 VNNI VPDPWSSD",
            time(&|i| unsafe { dpwssd(i) as f32 }, 384.0),
        ));
    }
    out
}
/// One core's f64 multiply-add peak (multiply-adds/s) at its widest FMA: the ceiling of the
/// ridge step (the Gram matrix and the Cholesky factorisations are f64).
#[cfg(target_arch = "x86_64")]
fn f64_peak() -> Option<(&'static str, f64)> {
    use std::arch::x86_64::*;
    #[target_feature(enable = "avx2,fma")]
    unsafe fn fma256(iters: u64) -> f64 {
        let (a, b) = (_mm256_set1_pd(0.999_99), _mm256_set1_pd(1e-6));
        let mut acc = [_mm256_set1_pd(1.0); 10];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm256_fmadd_pd(*x, a, b);
            }
        }
        let mut out = [0.0f64; 4];
        _mm256_storeu_pd(
            out.as_mut_ptr(),
            acc.iter()
                .fold(_mm256_setzero_pd(), |s, x| _mm256_add_pd(s, *x)),
        );
        out.iter().sum()
    }
    #[target_feature(enable = "avx512f")]
    unsafe fn fma512(iters: u64) -> f64 {
        let (a, b) = (_mm512_set1_pd(0.999_99), _mm512_set1_pd(1e-6));
        let mut acc = [_mm512_set1_pd(1.0); 12];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_pd(*x, a, b);
            }
        }
        acc.iter().map(|x| _mm512_reduce_add_pd(*x)).sum()
    }
    let time = |f: &dyn Fn(u64) -> f64, macs_per_iter: f64| {
        black_box(f(1_000_000));
        let iters = 20_000_000u64;
        let t0 = Instant::now();
        black_box(f(iters));
        iters as f64 * macs_per_iter / t0.elapsed().as_secs_f64()
    };
    if is_x86_feature_detected!("avx512f") {
        // SAFETY: the feature is detected just before.
        Some(("AVX-512 FMA f64", time(&|i| unsafe { fma512(i) }, 96.0)))
    } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        // SAFETY: the features are detected just before.
        Some(("AVX2 FMA f64", time(&|i| unsafe { fma256(i) }, 40.0)))
    } else {
        None
    }
}
#[cfg(not(target_arch = "x86_64"))]
fn f64_peak() -> Option<(&'static str, f64)> {
    None
}

#[cfg(not(target_arch = "x86_64"))]
fn peaks() -> Vec<(&'static str, f64)> {
    vec![]
}

/// Read bandwidth of one core over a buffer of `bytes` (bytes/s), streaming it repeatedly with
/// the widest loads the CPU has (8 independent integer sums, so the loads are the limit).
fn read_bandwidth(bytes: usize) -> f64 {
    let buf = vec![1u64; bytes / 8];
    #[inline(always)]
    fn sum(b: &[u64]) -> [u64; 64] {
        b.chunks_exact(64).fold([0u64; 64], |mut a, c| {
            for (x, y) in a.iter_mut().zip(c) {
                *x = x.wrapping_add(*y);
            }
            a
        })
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn sum512(b: &[u64]) -> [u64; 64] {
        sum(b)
    }
    let run = |b: &[u64]| {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was just detected.
            return unsafe { sum512(b) };
        }
        sum(b)
    };
    black_box(run(&buf));
    let reps = (400 << 20) / bytes;
    let t0 = Instant::now();
    for _ in 0..reps {
        black_box(run(black_box(&buf)));
    }
    (bytes * reps) as f64 / t0.elapsed().as_secs_f64()
}

fn main() {
    faer::set_global_parallelism(Par::Seq);
    let u = inputs();
    let cfg = ReservoirConfig {
        neurons: N,
        inputs: D,
        leak_rates: vec![1.0, 0.1, 0.01],
        input_scaling: 0.5,
        bias_scaling: 0.0,
        ..Default::default()
    };
    let kernels_only = std::env::args().any(|a| a == "kernels");
    println!(
        "echoloc reservoir: {N} neurons, {D} inputs, {}, f32 dot {}; dense and sparse = the default int8 storage",
        echoloc_reservoir::cpu::describe(),
        kernel::implementation()
    );
    let t0 = Instant::now();
    let dense = Reservoir::build(&cfg).unwrap();
    println!(
        "build (dense, exact spectral radius by full eigendecomposition): {:.0} ms",
        t0.elapsed().as_secs_f64() * 1e3
    );
    let sparse = Reservoir::build(&ReservoirConfig {
        connectivity: 0.1,
        ..cfg.clone()
    })
    .unwrap();

    let readout = Readout::from_weights(N, K, vec![0.01; K * (N + 1)]).unwrap();
    // (weights do not matter for the time; 30 outputs as in the anchor)
    let dense_f32 = Reservoir::build(&ReservoirConfig {
        precision: echoloc_reservoir::esn::Precision::F32,
        ..cfg.clone()
    })
    .unwrap();
    let sparse_f32 = Reservoir::build(&ReservoirConfig {
        connectivity: 0.1,
        precision: echoloc_reservoir::esn::Precision::F32,
        ..cfg.clone()
    })
    .unwrap();
    let mut ours = std::collections::BTreeMap::new();
    for (name, r) in [
        ("dense", &dense),
        ("dense f32", &dense_f32),
        ("sparse 10 %", &sparse),
        ("sparse f32", &sparse_f32),
    ] {
        let (med, p99) = latency(r, &readout, &u);
        let t0 = Instant::now();
        black_box(r.run(&u));
        let per = t0.elapsed().as_secs_f64() / T as f64 * 1e6;
        println!("{name:>12}: streamed step + readout ({K} outputs) median {med:.2} us, p99 {p99:.2} us; batch run {T} steps {:.1} ms ({per:.2} us/step)", per * T as f64 / 1e3);
        ours.insert(name, (med, per));
    }
    if kernels_only {
        return;
    }
    // Where the default dense step's time goes: the int8 product alone, the step without the
    // readout, the readout alone.
    let (product_us, step_us) = {
        let Weights::DenseInt8 { values, scale } = dense.weights() else {
            panic!("the default dense storage is int8")
        };
        let m = int8::Matrix::new(N, values);
        let mut op = int8::Operand::new(N);
        let mut s = dense.new_state();
        for x in &u[..200] {
            dense.step(&mut s, x);
        }
        let x = s.x().to_vec();
        let mut out = vec![0.0f32; N];
        let level = echoloc_reservoir::cpu::Simd::in_force();
        let mut product: Vec<f64> = (0..3000)
            .map(|_| {
                let t0 = Instant::now();
                m.matvec(level, black_box(&x), *scale, &mut op, &mut out, true);
                black_box(&out);
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        let mut step: Vec<f64> = u[200..3200]
            .iter()
            .map(|x| {
                let t0 = Instant::now();
                black_box(dense.step(&mut s, x));
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        let mut y = vec![0.0f32; K];
        let mut read: Vec<f64> = (0..3000)
            .map(|_| {
                let t0 = Instant::now();
                readout.apply(black_box(&x), &mut y);
                black_box(&y);
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        let (p, st, r) = (
            percentile(&mut product, 0.5),
            percentile(&mut step, 0.5),
            percentile(&mut read, 0.5),
        );
        println!("dense (int8) parts, medians: W_res product alone {p:.2} us, step without readout {st:.2} us, readout alone {r:.2} us");
        (p, st)
    };
    // The 800 f32 dot products alone, W_res at two sizes.
    for rows in [N, N / 4] {
        let w: Vec<f32> = (0..rows * N).map(|i| (i % 97) as f32 * 1e-3).collect();
        let x: Vec<f32> = (0..N).map(|i| (i % 13) as f32 * 1e-2).collect();
        let mut t: Vec<f64> = (0..2000)
            .map(|_| {
                let t0 = Instant::now();
                for r in 0..rows {
                    black_box(kernel::dot(&w[r * N..(r + 1) * N], &x));
                }
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        println!(
            "matvec alone, {rows} x {N} f32 ({:.2} MiB): median {:.2} us",
            (rows * N * 4) as f64 / (1 << 20) as f64,
            percentile(&mut t, 0.5)
        );
    }
    let xs: Vec<f32> = (0..N).map(|i| i as f32 / N as f32 - 0.5).collect();
    let t0 = Instant::now();
    for _ in 0..1000 {
        for v in &xs {
            black_box(black_box(*v).tanh());
        }
    }
    println!(
        "{N} tanh with libm tanhf (the step uses a vectorised rational tanh instead): {:.2} us",
        t0.elapsed().as_secs_f64() * 1e3
    );
    // The machine's limits for the dense product: its multiply-adds over each measured peak
    // rate, and its weights' bytes over the measured read bandwidth at that size.
    let macs = (N * N + N * D) as f64;
    let dense_us = ours["dense"].0;
    for (name, rate) in peaks() {
        let limit_us = macs / rate * 1e6;
        let product_limit_us = (N * N) as f64 / rate * 1e6;
        println!(
            "machine limit: one core's {name} peak {:.1} G multiply-adds/s -> {:.0} k multiply-adds per dense step take >= {limit_us:.2} us; dense step + readout is {:.2}x that, the step alone {:.2}x; the {} k of W_res x alone take >= {product_limit_us:.2} us, the product alone is {:.2}x that",
            rate / 1e9,
            macs / 1e3,
            dense_us / limit_us,
            step_us / limit_us,
            N * N / 1000,
            product_us / product_limit_us
        );
    }
    for (name, bytes, row) in [("int8", N * N, "dense"), ("f32", N * N * 4, "dense f32")] {
        let bw = read_bandwidth(bytes);
        let limit_us = bytes as f64 / bw * 1e6;
        let ours_us = ours[row].0;
        println!(
            "memory limit: reading {name} W_res ({:.2} MiB) at the measured {:.1} GB/s takes >= {limit_us:.2} us; {name} dense step + readout is {:.2}x that",
            bytes as f64 / (1 << 20) as f64,
            bw / 1e9,
            ours_us / limit_us
        );
    }

    // Ridge over a 10-value λ grid sharing one Gram matrix: 10,000 × 800 states, 30 outputs.
    let states = dense.run(&u);
    let labels: Vec<i32> = (0..T)
        .map(|t| ((t * 7919) % (K * 3)) as i32)
        .map(|l| if l < K as i32 { l } else { -1 })
        .collect();
    let t0 = Instant::now();
    let x = design(&states, N);
    let gram = Gram::of(x.as_ref(), &labels, K, Par::Seq);
    let t_gram = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    for i in 0..10 {
        black_box(Readout::ridge(&gram, 10f64.powi(i - 8), true).unwrap());
    }
    let t_solve = t1.elapsed().as_secs_f64();
    println!(
        "ridge, 10-value λ grid on {T} x {N} states, {K} outputs: {:.0} ms (Gram X'X {:.0} ms once, 10 Cholesky solves {:.0} ms), one core",
        (t_gram + t_solve) * 1e3,
        t_gram * 1e3,
        t_solve * 1e3
    );
    if let Some((name, rate)) = f64_peak() {
        // Multiply-adds: X'X's lower triangle and X'P; per λ a Cholesky of (n+1)² and two triangular
        // solves for the K outputs.
        let n1 = (N + 1) as f64;
        let gram_macs = T as f64 * n1 * ((n1 + 1.0) / 2.0 + K as f64);
        let solve_macs = 10.0 * (n1 * n1 * n1 / 6.0 + n1 * n1 * K as f64);
        println!(
            "ridge against one core's {name} peak ({:.1} G multiply-adds/s): the Gram X'X runs at {:.0} % of it, the Cholesky solves at {:.0} %",
            rate / 1e9,
            100.0 * gram_macs / t_gram / rate,
            100.0 * solve_macs / t_solve / rate
        );
    }
    faer::set_global_parallelism(Par::rayon(0));
    let t0 = Instant::now();
    let gram = Gram::of(x.as_ref(), &labels, K, Par::rayon(0));
    for i in 0..10 {
        black_box(Readout::ridge(&gram, 10f64.powi(i - 8), true).unwrap());
    }
    let t_grid_par = t0.elapsed().as_secs_f64();
    println!("ridge grid on all cores: {:.0} ms", t_grid_par * 1e3);
    let ours_grid = (t_gram + t_solve).min(t_grid_par);

    if std::env::var_os("ECHOLOC_SKIP_RESERVOIRPY").is_some() {
        return;
    }
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/reservoirpy_bench.py");
    let python = std::env::var("ECHOLOC_PYTHON").unwrap_or_else(|_| "python3".into());
    println!(
        "\n== ReservoirPy, same machine, same run: {python} {}",
        script.display()
    );
    let mut text = String::new();
    for args in [&[][..], &["--dense"][..]] {
        match std::process::Command::new(&python)
            .arg(&script)
            .args(args)
            .output()
        {
            Ok(o) if o.status.success() => {
                let t = String::from_utf8_lossy(&o.stdout).into_owned();
                print!("{t}");
                // Tag the dense run's lines so the ratios below can tell them apart.
                let tag = if args.is_empty() { "" } else { "dense " };
                text.extend(t.lines().map(|l| format!("{tag}{l}\n")));
            }
            Ok(o) => {
                println!(
                    "ReservoirPy run failed: {}",
                    String::from_utf8_lossy(&o.stderr)
                );
                return;
            }
            Err(e) => {
                println!("cannot run {python}: {e} (pip install reservoirpy)");
                return;
            }
        }
    }
    let find = |prefix: &str, after: &str| -> Option<f64> {
        let line = text.lines().find(|l| l.starts_with(prefix))?;
        let rest = &line[line.find(after)? + after.len()..];
        rest.trim_start()
            .split(|c: char| !(c.is_ascii_digit() || c == '.'))
            .next()?
            .parse()
            .ok()
    };
    println!("\n== ratios (ReservoirPy time / echoloc time)");
    if let Some(v) = find("(c1)", "median") {
        println!("streamed step, ReservoirPy reservoir.step + readout.step, sparse 10 % W {v:.1} us vs echoloc sparse (int8) {:.2} us: {:.1}x; vs echoloc sparse f32 {:.2} us: {:.1}x; vs echoloc dense (int8) {:.2} us: {:.1}x",
            ours["sparse 10 %"].0, v / ours["sparse 10 %"].0, ours["sparse f32"].0, v / ours["sparse f32"].0, ours["dense"].0, v / ours["dense"].0);
    }
    if let Some(v) = find("dense (c1)", "median") {
        println!("streamed step, ReservoirPy reservoir.step + readout.step, dense W {v:.1} us vs echoloc dense (int8) {:.2} us: {:.1}x; vs echoloc dense f32 {:.2} us: {:.1}x",
            ours["dense"].0, v / ours["dense"].0, ours["dense f32"].0, v / ours["dense f32"].0);
    }
    if let Some(v) = find("(c3)", "median") {
        println!("streamed step, plain numpy step with the same W {v:.1} us vs echoloc sparse {:.2} us: {:.1}x", ours["sparse 10 %"].0, v / ours["sparse 10 %"].0);
    }
    if let Some(v) = find("(a)", "ms (") {
        println!(
            "batch run per step, ReservoirPy sparse {v:.1} us vs echoloc sparse {:.2} us: {:.1}x",
            ours["sparse 10 %"].1,
            v / ours["sparse 10 %"].1
        );
    }
    if let Some(v) = find("dense (a)", "ms (") {
        println!(
            "batch run per step, ReservoirPy dense {v:.1} us vs echoloc dense (int8) {:.2} us: {:.1}x",
            ours["dense"].1,
            v / ours["dense"].1
        );
    }
    if let Some(v) = find("(b')", "Ridge.fit x10") {
        println!(
            "10-value λ grid, ReservoirPy Ridge.fit x10 {v:.0} ms vs echoloc {:.0} ms: {:.1}x",
            ours_grid * 1e3,
            v / (ours_grid * 1e3)
        );
    }
    if let Some(v) = find("(b')", "solves") {
        println!(
            "10-value λ grid, numpy shared X'X + 10 solves {v:.0} ms vs echoloc {:.0} ms: {:.1}x",
            ours_grid * 1e3,
            v / (ours_grid * 1e3)
        );
    }
}
