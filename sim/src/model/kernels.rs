//! The SIMD kernels of the pure-Rust forward, also borrowed by the learner's fused update:
//! a 16-lane dot product and a row-major GEMM with AVX-512, AVX2+FMA and portable paths.
//! Every path sums in the same order within a build, so results do not depend on the CPU
//! a worker happens to run on beyond what its SIMD width implies (tests pin each path).

/// `c[m, n] += a[m, k] (row stride lda) · b[k, n]`, with the widest SIMD the CPU has.
pub fn gemm(m: usize, k: usize, n: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[allow(unsafe_code)]
            // SAFETY: the CPU supports AVX-512F (checked just above), which is all
            // `gemm_avx512` is compiled for; the kernel itself is safe, bounds-checked code.
            unsafe {
                gemm_avx512(m, k, n, a, lda, b, c)
            };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            #[allow(unsafe_code)]
            // SAFETY: as above, for AVX2 and FMA.
            unsafe {
                gemm_avx2(m, k, n, a, lda, b, c)
            };
            return;
        }
    }
    gemm_kernel::<false>(m, k, n, a, lda, b, c);
}

/// Dot product of equal-length slices with 16 independent partial sums, so it vectorises
/// (one running `f32` sum is a serial chain the compiler may not reorder). The learner's
/// fused update uses it too.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for q in 0..16 {
            acc[q] += x[q] * y[q];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Checks the slice lengths every SIMD kernel relies on (so their unchecked loads stay in
/// bounds); false for shapes they must not touch.
fn gemm_shapes_ok(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &[f32],
) -> bool {
    m == 0
        || k == 0
        || (lda >= k && a.len() >= (m - 1) * lda + k && b.len() >= k * n && c.len() >= m * n)
}

/// The AVX-512 kernel: a 4 × 64 tile of `c` in sixteen zmm accumulators across the `k`
/// loop (four loads of `b` and four broadcasts feed sixteen FMAs), then 4 × 32 and
/// scalar remainders.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(unsafe_code)]
fn gemm_avx512(m: usize, k: usize, n: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32]) {
    use std::arch::x86_64::*;
    if !gemm_shapes_ok(m, k, n, a, lda, b, c) {
        return gemm_kernel::<false>(m, k, n, a, lda, b, c);
    }
    let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let mut i = 0;
    while i + 4 <= m {
        let mut j = 0;
        while j + 64 <= n {
            let mut acc = [_mm512_setzero_ps(); 16];
            for p in 0..k {
                // SAFETY: p < k and j + 64 <= n, so p*n + j + 64 <= k*n <= b.len(); rows
                // i..i+4 < m and p < k <= lda keep a's index below (m-1)*lda + k <= a.len().
                unsafe {
                    let bv = [
                        _mm512_loadu_ps(bp.add(p * n + j)),
                        _mm512_loadu_ps(bp.add(p * n + j + 16)),
                        _mm512_loadu_ps(bp.add(p * n + j + 32)),
                        _mm512_loadu_ps(bp.add(p * n + j + 48)),
                    ];
                    for r in 0..4 {
                        let x = _mm512_set1_ps(*ap.add((i + r) * lda + p));
                        for q in 0..4 {
                            acc[4 * r + q] = _mm512_fmadd_ps(x, bv[q], acc[4 * r + q]);
                        }
                    }
                }
            }
            for r in 0..4 {
                for q in 0..4 {
                    // SAFETY: (i+r)*n + j + 64 <= m*n <= c.len().
                    unsafe {
                        let o = cp.add((i + r) * n + j + 16 * q);
                        _mm512_storeu_ps(o, _mm512_add_ps(_mm512_loadu_ps(o), acc[4 * r + q]));
                    }
                }
            }
            j += 64;
        }
        if j < n {
            columns::<true>(i, 4, j, k, n, a, lda, b, c);
        }
        i += 4;
    }
    for r in i..m {
        columns::<true>(r, 1, 0, k, n, a, lda, b, c);
    }
}

/// The AVX2 kernel: a 4 × 16 tile of `c` in eight ymm accumulators across the `k` loop.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
fn gemm_avx2(m: usize, k: usize, n: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32]) {
    use std::arch::x86_64::*;
    if !gemm_shapes_ok(m, k, n, a, lda, b, c) {
        return gemm_kernel::<false>(m, k, n, a, lda, b, c);
    }
    let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let mut i = 0;
    while i + 4 <= m {
        let mut j = 0;
        while j + 16 <= n {
            let mut acc = [_mm256_setzero_ps(); 8];
            for p in 0..k {
                // SAFETY: as in gemm_avx512, with a 16-wide tile.
                unsafe {
                    let b0 = _mm256_loadu_ps(bp.add(p * n + j));
                    let b1 = _mm256_loadu_ps(bp.add(p * n + j + 8));
                    for r in 0..4 {
                        let x = _mm256_set1_ps(*ap.add((i + r) * lda + p));
                        acc[2 * r] = _mm256_fmadd_ps(x, b0, acc[2 * r]);
                        acc[2 * r + 1] = _mm256_fmadd_ps(x, b1, acc[2 * r + 1]);
                    }
                }
            }
            for r in 0..4 {
                // SAFETY: (i+r)*n + j + 16 <= m*n <= c.len().
                unsafe {
                    let o = cp.add((i + r) * n + j);
                    _mm256_storeu_ps(o, _mm256_add_ps(_mm256_loadu_ps(o), acc[2 * r]));
                    _mm256_storeu_ps(
                        o.add(8),
                        _mm256_add_ps(_mm256_loadu_ps(o.add(8)), acc[2 * r + 1]),
                    );
                }
            }
            j += 16;
        }
        if j < n {
            columns::<true>(i, 4, j, k, n, a, lda, b, c);
        }
        i += 4;
    }
    for r in i..m {
        columns::<true>(r, 1, 0, k, n, a, lda, b, c);
    }
}

/// Rows `i..i + rows`, columns `j0..n` of `c`, one output row at a time, each element
/// summed as the SIMD tiles sum it: from zero over `k` in order, then added to `c`. So an
/// output row is the same bits whether it lands in a 4-row tile or in a remainder row,
/// which makes a row's forward independent of the batch it shares (docs/safety.md#batched-inference).
/// It also keeps the partial sums in registers instead of reloading `c` for every `p`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn columns<const FMA: bool>(
    i: usize,
    rows: usize,
    j0: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &mut [f32],
) {
    // 64 columns at a time: four (AVX-512) or eight (AVX2) independent accumulators, so
    // the FMA chain over `k` is not latency-bound.
    const NR: usize = 64;
    for r in i..i + rows {
        let mut j = j0;
        while j + NR <= n {
            let mut acc = [0f32; NR];
            for p in 0..k {
                let ar = a[r * lda + p];
                let Some(brow) = b.get(p * n + j..p * n + j + NR) else {
                    return;
                };
                let brow: &[f32; NR] = brow.try_into().unwrap_or(&[0.0; NR]);
                for q in 0..NR {
                    acc[q] = madd::<FMA>(acc[q], ar, brow[q]);
                }
            }
            for (cq, v) in c[r * n + j..r * n + j + NR].iter_mut().zip(&acc) {
                *cq += v;
            }
            j += NR;
        }
        for q in j..n {
            let mut acc = 0f32;
            for p in 0..k {
                acc = madd::<FMA>(acc, a[r * lda + p], b[p * n + q]);
            }
            c[r * n + q] += acc;
        }
    }
}

/// Register-blocked kernel: an `MR` × 32 tile of `c` stays in registers over the whole `k`
/// loop (8 zmm or 16 ymm accumulators for MR = 4), so each loaded row of `b` feeds 4 rows
/// of `a`. Inlined into the feature-specific wrappers above, which is what lets LLVM
/// vectorise it for them.
#[inline(always)]
fn gemm_kernel<const FMA: bool>(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &mut [f32],
) {
    let mut i = 0;
    while i + 4 <= m {
        tile::<FMA, 4>(i, k, n, a, lda, b, c);
        i += 4;
    }
    while i < m {
        tile::<FMA, 1>(i, k, n, a, lda, b, c);
        i += 1;
    }
}

#[inline(always)]
fn madd<const FMA: bool>(acc: f32, x: f32, y: f32) -> f32 {
    if FMA { x.mul_add(y, acc) } else { acc + x * y }
}

/// Rows `i..i + MR` of `c`; MR is a constant so the accumulators can live in registers.
#[inline(always)]
fn tile<const FMA: bool, const MR: usize>(
    i: usize,
    k: usize,
    n: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    c: &mut [f32],
) {
    const NR: usize = 32;
    let mut j = 0;
    while j + NR <= n {
        let mut acc = [[0f32; NR]; MR];
        for p in 0..k {
            let Some(brow) = b.get(p * n + j..p * n + j + NR) else {
                return;
            };
            let brow: &[f32; NR] = brow.try_into().unwrap_or(&[0.0; NR]);
            for r in 0..MR {
                let ar = a[(i + r) * lda + p];
                for q in 0..NR {
                    acc[r][q] = madd::<FMA>(acc[r][q], ar, brow[q]);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (cq, v) in c[(i + r) * n + j..(i + r) * n + j + NR].iter_mut().zip(row) {
                *cq += v;
            }
        }
        j += NR;
    }
    // Narrow outputs (the heads) and column remainders.
    if j < n {
        for r in 0..MR {
            for p in 0..k {
                let ar = a[(i + r) * lda + p];
                for q in j..n {
                    c[(i + r) * n + q] = madd::<FMA>(c[(i + r) * n + q], ar, b[p * n + q]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Every kernel this CPU can run, with its name.
    #[allow(clippy::type_complexity)]
    fn kernels() -> Vec<(
        &'static str,
        fn(usize, usize, usize, &[f32], usize, &[f32], &mut [f32]),
    )> {
        let mut v: Vec<(
            &str,
            fn(usize, usize, usize, &[f32], usize, &[f32], &mut [f32]),
        )> = vec![("portable", gemm_kernel::<false>)];
        #[cfg(target_arch = "x86_64")]
        {
            #[allow(unsafe_code)]
            fn avx512(
                m: usize,
                k: usize,
                n: usize,
                a: &[f32],
                lda: usize,
                b: &[f32],
                c: &mut [f32],
            ) {
                // SAFETY: only listed when the CPU has AVX-512F.
                unsafe { gemm_avx512(m, k, n, a, lda, b, c) }
            }
            #[allow(unsafe_code)]
            fn avx2(m: usize, k: usize, n: usize, a: &[f32], lda: usize, b: &[f32], c: &mut [f32]) {
                // SAFETY: only listed when the CPU has AVX2 and FMA.
                unsafe { gemm_avx2(m, k, n, a, lda, b, c) }
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                v.push(("avx512", avx512));
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                v.push(("avx2", avx2));
            }
        }
        v
    }

    #[test]
    fn a_rows_product_is_the_same_bits_whatever_rows_share_it() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // The network's shapes (k = 4, 64, 128; n = 64, 128) and odd ones that leave column
        // remainders; m = 1..9 puts each row in a 4-row tile or in a remainder row.
        for (k, n) in [(4, 64), (64, 64), (128, 128), (4, 128), (7, 40), (33, 3)] {
            let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let bias: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            for (name, kernel) in kernels() {
                for m in 1..=9 {
                    let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
                    let mut c: Vec<f32> = bias.iter().copied().cycle().take(m * n).collect();
                    kernel(m, k, n, &a, k, &b, &mut c);
                    for r in 0..m {
                        let mut alone = bias.clone();
                        kernel(1, k, n, &a[r * k..(r + 1) * k], k, &b, &mut alone);
                        let got = &c[r * n..(r + 1) * n];
                        assert!(
                            got.iter()
                                .zip(&alone)
                                .all(|(x, y)| x.to_bits() == y.to_bits()),
                            "{name}: k={k} n={n} m={m} row {r} differs from the row alone"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn dot_matches_a_plain_sum_at_every_length() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Lengths below, at and between the 16-lane chunks, so the tail is exercised.
        for n in 0..70 {
            let a: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let want: f64 = a.iter().zip(&b).map(|(x, y)| (x * y) as f64).sum();
            let got = dot(&a, &b) as f64;
            assert!(
                (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                "n={n}: {got} vs {want}"
            );
        }
    }
}
