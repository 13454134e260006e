//! What this machine can do at best, to read the FEM figures against: the
//! double-precision FMA peak (independent fused multiply-adds, the widest
//! vectors the CPU has), faer's dense matrix product (the kernel of the
//! supernodal factorization) and the read bandwidth of main memory (what a
//! sparse triangular solve streams), each on 1 and 2 threads. JSON lines
//! like the other benchmark programs: `{"name", "value", "unit", "runs",
//! "sizes"}`, the best of a few repeats (a ceiling, not a typical run).
//!
//! `cargo run -p voxsim --profile dev --example machine_bench`

use std::hint::black_box;
use std::time::Instant;

use faer::{Accum, Mat, Par};

fn record(name: &str, value: f64, unit: &str, runs: usize, threads: usize) {
    println!(
        "{{\"name\": \"{name}\", \"value\": {value:.6e}, \"unit\": \"{unit}\", \"runs\": {runs}, \"sizes\": {{\"threads\": {threads}}}}}"
    );
}

/// Best time of `runs` calls of `f` on each of `threads` threads at once.
fn best_parallel(threads: usize, runs: usize, f: impl Fn() + Sync) -> f64 {
    let mut best = f64::MAX;
    for _ in 0..runs {
        let t = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(&f);
            }
        });
        best = best.min(t.elapsed().as_secs_f64());
    }
    best
}

/// 12 independent chains of `reps` fused multiply-adds on 8-wide vectors:
/// enough chains to hide the FMA latency on both FMA ports.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_chains_avx512(reps: usize) -> f64 {
    use std::arch::x86_64::*;
    let (b, c) = (_mm512_set1_pd(1.000_000_1), _mm512_set1_pd(1e-9));
    let mut acc = [_mm512_set1_pd(0.5); 12];
    for _ in 0..reps {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_pd(*a, b, c);
        }
    }
    let mut sum = 0.0;
    for a in acc {
        sum += _mm512_reduce_add_pd(a);
    }
    sum
}

/// The same with 4-wide AVX2 vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains_avx2(reps: usize) -> f64 {
    use std::arch::x86_64::*;
    let (b, c) = (_mm256_set1_pd(1.000_000_1), _mm256_set1_pd(1e-9));
    let mut acc = [_mm256_set1_pd(0.5); 12];
    for _ in 0..reps {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_pd(*a, b, c);
        }
    }
    let mut lanes = [0.0; 4];
    let mut sum = 0.0;
    for a in acc {
        _mm256_storeu_pd(lanes.as_mut_ptr(), a);
        sum += lanes.iter().sum::<f64>();
    }
    sum
}

/// (flops per call, the kernel) of the widest FMA the CPU has.
fn fma_kernel() -> Option<(f64, fn(usize) -> f64)> {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            return Some((12.0 * 8.0 * 2.0, |r| unsafe { fma_chains_avx512(r) }));
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Some((12.0 * 4.0 * 2.0, |r| unsafe { fma_chains_avx2(r) }));
        }
    }
    None
}

fn main() {
    let runs = 3;
    if let Some((flops_per_rep, kernel)) = fma_kernel() {
        let reps = 50_000_000;
        for threads in [1, 2] {
            let t = best_parallel(threads, runs, || {
                black_box(kernel(black_box(reps)));
            });
            let gflops = threads as f64 * reps as f64 * flops_per_rep / t / 1e9;
            record("fma_peak", gflops, "GFLOP/s", runs, threads);
        }
    }

    // faer's dense product C -= A B at sizes of the factorization's largest
    // supernode updates (the top separators have a few thousand columns).
    for &(m, n, k) in &[(6000usize, 3000usize, 3000usize), (1500, 500, 500)] {
        let a = Mat::<f64>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 11) as f64 * 0.1);
        let b = Mat::<f64>::from_fn(k, n, |i, j| ((i * 5 + j * 2) % 13) as f64 * 0.1);
        let mut c = Mat::<f64>::zeros(m, n);
        let calls = (2e10 / (2.0 * (m * n * k) as f64)).max(1.0) as usize;
        for threads in [1, 2] {
            let par = if threads == 1 {
                Par::Seq
            } else {
                Par::rayon(threads)
            };
            let mut best = f64::MAX;
            for _ in 0..runs {
                let t = Instant::now();
                for _ in 0..calls {
                    faer::linalg::matmul::matmul(
                        c.as_mut(),
                        Accum::Add,
                        a.as_ref(),
                        b.as_ref(),
                        -1.0,
                        par,
                    );
                }
                best = best.min(t.elapsed().as_secs_f64() / calls as f64);
            }
            let gflops = 2.0 * (m * n * k) as f64 / best / 1e9;
            record(
                &format!("dense_gemm_{m}x{n}x{k}"),
                gflops,
                "GFLOP/s",
                runs,
                threads,
            );
        }
        black_box(&c);
    }

    // Read bandwidth: each thread sums its own 1 GiB array (four chains, so
    // the adds are not the limit).
    let len = 1usize << 27;
    for threads in [1, 2] {
        let arrays: Vec<Vec<f64>> = (0..threads)
            .map(|t| (0..len).map(|i| (i + t) as f64 * 1e-9).collect())
            .collect();
        let next = std::sync::atomic::AtomicUsize::new(0);
        let mut best = f64::MAX;
        for _ in 0..runs {
            next.store(0, std::sync::atomic::Ordering::Relaxed);
            let t = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..threads {
                    let (arrays, next) = (&arrays, &next);
                    s.spawn(move || {
                        let a = &arrays[next.fetch_add(1, std::sync::atomic::Ordering::Relaxed)];
                        let mut sums = [0.0f64; 4];
                        for chunk in a.chunks_exact(4) {
                            for (s, x) in sums.iter_mut().zip(chunk) {
                                *s += x;
                            }
                        }
                        black_box(sums);
                    });
                }
            });
            best = best.min(t.elapsed().as_secs_f64());
        }
        let gbs = (threads * len * 8) as f64 / best / 1e9;
        record("read_bandwidth", gbs, "GB/s", runs, threads);
    }
}
