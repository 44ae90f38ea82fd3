//! The frozen pair stage as one fused CPU loop (inference only).
//!
//! For frozen weights the scores are
//!
//! ```text
//! s_pq + b_pq = sum_k w_b[k] LeakyReLU_0.2(u_p[k] + v_q[k] + a_theta[k] dtheta_pq + a_r[k] dr_pq) + b_pq
//! ```
//!
//! with `u = X~ A^T`, `v = X~ B^T` (two small matmuls done by libtorch). The tensor form makes the
//! `(B, P, N, d)` pre-activation and runs three passes over it (add, activation, reduction); here
//! each element lives in a register: the offset term is recomputed from the two offsets instead of
//! read from an `(N, N, d)` cache, so the loop reads `O(N d)` floats from L1/L2 and writes `O(N^2)`.
//! Sixteen columns `q` go in the 16 lanes of one accumulator (`v` is passed transposed, so a lane
//! block of `v_q[k]` is contiguous) and each lane sums over `k` in order: no horizontal reduction,
//! and the loop is compiled for AVX-512 or AVX2 when the CPU has them (runtime detection, portable
//! binary; both use fused multiply-adds, the portable path separate ones).

use super::LEAKY_SLOPE;

/// Lanes of the accumulator: one AVX-512 register of f32.
const LANES: usize = 16;

/// Weight-only inputs of the fused loop for one node geometry, fp32, host memory.
#[derive(Debug, Clone)]
pub(super) struct PairWeights {
    /// Nodes `N`.
    pub n: usize,
    /// Scorer width `d`.
    pub d: usize,
    /// `(d,)` columns `dtheta` and `dr` of `W_a`, and `w_b`.
    pub w_theta: Vec<f32>,
    pub w_r: Vec<f32>,
    pub w_b: Vec<f32>,
    /// `(N, N)` each: `dtheta_pq` and `dr_pq`, row-major.
    pub dtheta: Vec<f32>,
    pub dr: Vec<f32>,
    /// `(N, N)`: the offset bias `b_pq` (zeros without a bias).
    pub bias: Vec<f32>,
}

/// `out[b, p, q] = s_pq + b_pq` for `u` `(B, N, d)` and `v_t` `(B, d, N)` (`v` transposed),
/// row-major; `out` is `(B, N, N)`. The rows are split over libtorch's intra-op threads, on its
/// own OpenMP team (`super::super::omp`): threads of our own, spawned next to its spinning
/// workers, made a 2-thread frame slower (docs/srg.md). Each row is computed alone, so the split
/// gives the same bits as one thread.
///
/// # Panics
/// If the slice lengths do not match `batch`, `n` and `d`.
pub(super) fn fused_scores(u: &[f32], v_t: &[f32], w: &PairWeights, batch: usize, out: &mut [f32]) {
    fused_scores_on(u, v_t, w, batch, out, tch::get_num_threads().max(1) as usize)
}

/// [`fused_scores`] on `threads` threads.
fn fused_scores_on(u: &[f32], v_t: &[f32], w: &PairWeights, batch: usize, out: &mut [f32], threads: usize) {
    let (n, d) = (w.n, w.d);
    assert_eq!(u.len(), batch * n * d, "u must be (B, N, d)");
    assert_eq!(v_t.len(), batch * n * d, "v_t must be (B, d, N)");
    assert_eq!(out.len(), batch * n * n, "out must be (B, N, N)");
    assert!(w.w_theta.len() == d && w.w_r.len() == d && w.w_b.len() == d);
    assert!(w.dtheta.len() == n * n && w.dr.len() == n * n && w.bias.len() == n * n);
    let rows = batch * n;
    if threads > 1 && rows >= 2 {
        let shared = crate::util::omp::SharedMut(out.as_mut_ptr());
        crate::util::omp::parallel_for(rows, threads, &|part| {
            // SAFETY: the parts' row ranges are disjoint, inside `out` (length checked above).
            let out = unsafe { std::slice::from_raw_parts_mut(shared.get().add(part.start * n), part.len() * n) };
            rows_dispatch(u, v_t, w, part.start, out);
        });
    } else if rows > 0 {
        rows_dispatch(u, v_t, w, 0, out);
    }
}

/// Rows `first..first + out.len() / N` of the flattened `(B N)` row index, on the widest ISA
/// [`crate::util::simd::level`] allows.
fn rows_dispatch(u: &[f32], v_t: &[f32], w: &PairWeights, first: usize, out: &mut [f32]) {
    use crate::util::simd::{level, Simd};
    match level() {
        // SAFETY: `level` reports only instruction sets this CPU has.
        #[cfg(target_arch = "x86_64")]
        Simd::Avx512 => unsafe { rows_avx512(u, v_t, w, first, out) },
        // SAFETY: as above (AVX2 and FMA).
        #[cfg(target_arch = "x86_64")]
        Simd::Avx2 => unsafe { rows_avx2(u, v_t, w, first, out) },
        _ => rows_generic(u, v_t, w, first, out),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn rows_avx512(u: &[f32], v_t: &[f32], w: &PairWeights, first: usize, out: &mut [f32]) {
    rows::<true>(u, v_t, w, first, out)
}

/// The AVX2 path, written for 16 ymm registers (the 16-lane blocks of [`rows`] spill on AVX2).
/// It uses `LeakyReLU_a(z) = a z + (1 - a) ReLU(z)`: the linear part of the sum over `k` is
/// `a (w_b.u_p + w_b.v_q + (w_b.a_theta) dtheta_pq + (w_b.a_r) dr_pq)`, computed once per row,
/// column and pair, so the inner loop is add, two multiply-adds, max and a multiply-add per
/// element, with 3 x 8 columns per pass (accumulators, `dtheta` and `dr` in 9 registers, the four
/// broadcasts and the temporary in the rest).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2(u: &[f32], v_t: &[f32], w: &PairWeights, first: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    const L: usize = 8;
    const BLOCKS: usize = 3;
    let (n, d) = (w.n, w.d);
    let a = LEAKY_SLOPE as f32;
    let wr: Vec<f32> = w.w_b.iter().map(|&x| (1.0 - a) * x).collect();
    let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).fold(0f32, |s, (p, q)| p.mul_add(*q, s));
    let c_theta = dot(&w.w_b, &w.w_theta);
    let c_r = dot(&w.w_b, &w.w_r);
    // w_b . v_q for every column of the current batch
    let mut lin_v = vec![0f32; n];
    let mut batch_of_lin_v = usize::MAX;
    for (i, out_row) in out.chunks_exact_mut(n).enumerate() {
        let row = first + i;
        let (b, p) = (row / n, row % n);
        let u_p = &u[row * d..(row + 1) * d];
        let v_b = &v_t[b * d * n..(b + 1) * d * n];
        if batch_of_lin_v != b {
            lin_v.fill(0.0);
            for (k, &wk) in w.w_b.iter().enumerate() {
                for (l, &v) in lin_v.iter_mut().zip(&v_b[k * n..(k + 1) * n]) {
                    *l = wk.mul_add(v, *l);
                }
            }
            batch_of_lin_v = b;
        }
        let lin_u = dot(&w.w_b, u_p);
        let theta_p = &w.dtheta[p * n..(p + 1) * n];
        let r_p = &w.dr[p * n..(p + 1) * n];
        let bias_p = &w.bias[p * n..(p + 1) * n];
        let linear = |q: usize| a * (c_r.mul_add(r_p[q], c_theta.mul_add(theta_p[q], lin_u + lin_v[q]))) + bias_p[q];
        let zero = _mm256_setzero_ps();
        let mut q0 = 0;
        while q0 + BLOCKS * L <= n {
            // SAFETY (all loads and the store): q0 + BLOCKS * L <= n, and every row slice has n
            // elements (v_b rows too: k * n + q0 + BLOCKS * L <= (k + 1) * n).
            let ld = |s: &[f32], at: usize| _mm256_loadu_ps(s.as_ptr().add(at));
            let dt = [ld(theta_p, q0), ld(theta_p, q0 + L), ld(theta_p, q0 + 2 * L)];
            let dr = [ld(r_p, q0), ld(r_p, q0 + L), ld(r_p, q0 + 2 * L)];
            let mut acc = [zero; BLOCKS];
            for k in 0..d {
                let uk = _mm256_set1_ps(*u_p.get_unchecked(k));
                let tk = _mm256_set1_ps(*w.w_theta.get_unchecked(k));
                let rk = _mm256_set1_ps(*w.w_r.get_unchecked(k));
                let wk = _mm256_set1_ps(*wr.get_unchecked(k));
                let vk = v_b.as_ptr().add(k * n + q0);
                for j in 0..BLOCKS {
                    let z = _mm256_add_ps(_mm256_loadu_ps(vk.add(j * L)), uk);
                    let z = _mm256_fmadd_ps(rk, dr[j], _mm256_fmadd_ps(tk, dt[j], z));
                    acc[j] = _mm256_fmadd_ps(wk, _mm256_max_ps(z, zero), acc[j]);
                }
            }
            for (j, acc_j) in acc.iter().enumerate() {
                let mut lanes = [0f32; L];
                _mm256_storeu_ps(lanes.as_mut_ptr(), *acc_j);
                for (l, v) in lanes.iter().enumerate() {
                    let q = q0 + j * L + l;
                    out_row[q] = v + linear(q);
                }
            }
            q0 += BLOCKS * L;
        }
        // the last columns: the same sum, one column at a time
        for q in q0..n {
            let mut acc = 0f32;
            for k in 0..d {
                let z = w.w_r[k].mul_add(r_p[q], w.w_theta[k].mul_add(theta_p[q], u_p[k] + v_b[k * n + q]));
                acc = wr[k].mul_add(z.max(0.0), acc);
            }
            out_row[q] = acc + linear(q);
        }
    }
}

/// The portable path: separate multiply and add (a software `fma` would be far slower).
fn rows_generic(u: &[f32], v_t: &[f32], w: &PairWeights, first: usize, out: &mut [f32]) {
    rows::<false>(u, v_t, w, first, out)
}

/// `a b + c`, fused when `FMA` (only inside functions compiled with the `fma` feature).
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// One scorer term: `acc + w_b[k] LeakyReLU(u_p[k] + v_q[k] + a_theta[k] dtheta + a_r[k] dr)`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn term<const FMA: bool>(acc: f32, uk: f32, vk: f32, tk: f32, dt: f32, rk: f32, dr: f32, wk: f32) -> f32 {
    let z = madd::<FMA>(rk, dr, madd::<FMA>(tk, dt, uk + vk));
    let slope = LEAKY_SLOPE as f32;
    let a = if z > slope * z { z } else { slope * z };
    madd::<FMA>(wk, a, acc)
}

#[inline(always)]
fn rows<const FMA: bool>(u: &[f32], v_t: &[f32], w: &PairWeights, first: usize, out: &mut [f32]) {
    let (n, d) = (w.n, w.d);
    for (i, out_row) in out.chunks_exact_mut(n).enumerate() {
        let row = first + i; // b * N + p
        let (b, p) = (row / n, row % n);
        let u_p = &u[row * d..(row + 1) * d];
        let v_b = &v_t[b * d * n..(b + 1) * d * n]; // (d, N)
        let theta_p = &w.dtheta[p * n..(p + 1) * n];
        let r_p = &w.dr[p * n..(p + 1) * n];
        let bias_p = &w.bias[p * n..(p + 1) * n];
        // 64, then 16 columns q at a time, one per lane, each lane summing over k in order (four
        // independent accumulators hide the add latency)
        let mut q0 = 0;
        while q0 + 4 * LANES <= n {
            column_block::<4, FMA>(u_p, v_b, w, theta_p, r_p, bias_p, q0, &mut out_row[q0..q0 + 4 * LANES]);
            q0 += 4 * LANES;
        }
        while q0 + LANES <= n {
            column_block::<1, FMA>(u_p, v_b, w, theta_p, r_p, bias_p, q0, &mut out_row[q0..q0 + LANES]);
            q0 += LANES;
        }
        // the last N mod 16 columns: the same operations in the same order
        for q in q0..n {
            let mut acc = 0f32;
            for k in 0..d {
                let (tk, rk, wk) = (w.w_theta[k], w.w_r[k], w.w_b[k]);
                acc = term::<FMA>(acc, u_p[k], v_b[k * n + q], tk, theta_p[q], rk, r_p[q], wk);
            }
            out_row[q] = acc + bias_p[q];
        }
    }
}

/// Scores of row `p` for the columns `q0..q0 + 16 BLOCKS` (`out`), `BLOCKS` accumulators of 16 lanes.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn column_block<const BLOCKS: usize, const FMA: bool>(
    u_p: &[f32],
    v_b: &[f32],
    w: &PairWeights,
    theta_p: &[f32],
    r_p: &[f32],
    bias_p: &[f32],
    q0: usize,
    out: &mut [f32],
) {
    let (n, d) = (w.n, w.d);
    let mut dt = [[0f32; LANES]; BLOCKS];
    let mut dr = [[0f32; LANES]; BLOCKS];
    for j in 0..BLOCKS {
        let q = q0 + j * LANES;
        dt[j].copy_from_slice(&theta_p[q..q + LANES]);
        dr[j].copy_from_slice(&r_p[q..q + LANES]);
    }
    let mut acc = [[0f32; LANES]; BLOCKS];
    for k in 0..d {
        let (uk, tk, rk, wk) = (u_p[k], w.w_theta[k], w.w_r[k], w.w_b[k]);
        let vk = &v_b[k * n + q0..k * n + q0 + BLOCKS * LANES];
        for j in 0..BLOCKS {
            for l in 0..LANES {
                acc[j][l] = term::<FMA>(acc[j][l], uk, vk[j * LANES + l], tk, dt[j][l], rk, dr[j][l], wk);
            }
        }
    }
    for j in 0..BLOCKS {
        for l in 0..LANES {
            out[j * LANES + l] = acc[j][l] + bias_p[q0 + j * LANES + l];
        }
    }
}

/// The pair stage when the offset term separates: where no offset wraps around, `dtheta_pq =
/// theta_p - theta_q` and `dr_pq = r_p - r_q`, so `a_theta dtheta_pq + a_r dr_pq` splits into a
/// term of `p` and one of `q`, which join `u_p` and `v_q` (`src/seg/srg/host.rs`). The scores are
/// then `sum_k w_b[k] LeakyReLU_0.2(u_p[k] + v_q[k]) + b_pq`: an add, a max and a multiply-add per
/// element instead of [`fused_scores`]' five operations.
#[derive(Debug, Clone)]
pub(super) struct SeparablePairs {
    /// Nodes `N`.
    pub n: usize,
    /// Scorer width `d`.
    pub d: usize,
    /// `(d,)`: `w_b`.
    pub w_b: Vec<f32>,
    /// `(N, N)`: the offset bias `b_pq` (zeros without a bias).
    pub bias: Vec<f32>,
}

/// `out[b, p, q] = s_pq + b_pq` of [`SeparablePairs`] for `u` `(B, N, d)` and `v_t` `(B, d, N)`
/// (the shifted `u` and `v`, `v` transposed), row-major, on `threads` threads of libtorch's team.
/// Each row is computed alone, so the split gives the same bits as one thread.
///
/// # Panics
/// If the slice lengths do not match `batch`, `n` and `d`.
pub(super) fn separable_scores(
    u: &[f32],
    v_t: &[f32],
    w: &SeparablePairs,
    batch: usize,
    out: &mut [f32],
    threads: usize,
) {
    let (n, d) = (w.n, w.d);
    assert_eq!(u.len(), batch * n * d, "u must be (B, N, d)");
    assert_eq!(v_t.len(), batch * n * d, "v_t must be (B, d, N)");
    assert_eq!(out.len(), batch * n * n, "out must be (B, N, N)");
    assert!(w.w_b.len() == d && w.bias.len() == n * n);
    // the linear part of the LeakyReLU, a (w_b.u_p + w_b.v_q), once per row and column
    let a = LEAKY_SLOPE as f32;
    // (separate multiply and add: this function is not compiled for FMA, and a software `fma` is slow)
    let dot = |x: &[f32], stride: usize| {
        w.w_b
            .iter()
            .enumerate()
            .fold(0f32, |s, (k, &wk)| wk * x[k * stride] + s)
    };
    let lin_u: Vec<f32> = (0..batch * n).map(|row| a * dot(&u[row * d..], 1)).collect();
    let lin_v: Vec<f32> = (0..batch * n)
        .map(|col| a * dot(&v_t[(col / n) * d * n + col % n..], n))
        .collect();
    let relu_w: Vec<f32> = w.w_b.iter().map(|&x| (1.0 - a) * x).collect();
    let job = SeparableJob {
        u,
        v_t,
        w,
        relu_w: &relu_w,
        lin_u: &lin_u,
        lin_v: &lin_v,
    };
    let rows = batch * n;
    let shared = crate::util::omp::SharedMut(out.as_mut_ptr());
    crate::util::omp::parallel_for(rows, threads, &|part| {
        // SAFETY: the parts' row ranges are disjoint, inside `out` (length checked above).
        let out = unsafe { std::slice::from_raw_parts_mut(shared.get().add(part.start * n), part.len() * n) };
        job.rows_dispatch(part.start, out);
    });
}

/// What one row of [`separable_scores`] reads (see [`SeparableJob::row`]).
struct RowInputs<'a> {
    u_p: &'a [f32],
    v_b: &'a [f32],
    lin_u: f32,
    lin_v: &'a [f32],
    bias: &'a [f32],
}

impl RowInputs<'_> {
    fn constant(&self, q: usize) -> f32 {
        self.lin_u + self.lin_v[q] + self.bias[q]
    }
}

/// What every row of [`separable_scores`] reads.
struct SeparableJob<'a> {
    u: &'a [f32],
    v_t: &'a [f32],
    w: &'a SeparablePairs,
    /// `(1 - 0.2) w_b`.
    relu_w: &'a [f32],
    /// `(B N)` each: `0.2 w_b.u_p` and `0.2 w_b.v_q`.
    lin_u: &'a [f32],
    lin_v: &'a [f32],
}

impl SeparableJob<'_> {
    /// Rows `first..first + out.len() / N` of the flattened `(B N)` row index, in AVX2 where the
    /// CPU has it (AVX-512 CPUs too: this path serves the fp32 layouts of CPUs below AVX-512).
    fn rows_dispatch(&self, first: usize, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if crate::util::simd::level() >= crate::util::simd::Simd::Avx2 {
            // SAFETY: the CPU has AVX2 and FMA (`level` reports only what it has).
            return unsafe { self.rows_avx2(first, out) };
        }
        self.rows_portable(first, out)
    }

    /// Row `row`'s inputs: `u_p`, the batch's `v_t`, and the scores' constant part `lin_u + lin_v[q]
    /// + bias[q]` as `lin_u`, `lin_v` and `bias`.
    fn row(&self, row: usize) -> RowInputs<'_> {
        let (n, d) = (self.w.n, self.w.d);
        let (b, p) = (row / n, row % n);
        RowInputs {
            u_p: &self.u[row * d..(row + 1) * d],
            v_b: &self.v_t[b * d * n..(b + 1) * d * n],
            lin_u: self.lin_u[row],
            lin_v: &self.lin_v[b * n..(b + 1) * n],
            bias: &self.w.bias[p * n..(p + 1) * n],
        }
    }

    /// One lane at a time, separate multiply and add (a software `fma` would be far slower).
    fn rows_portable(&self, first: usize, out: &mut [f32]) {
        let n = self.w.n;
        for (i, out_row) in out.chunks_exact_mut(n).enumerate() {
            let row = self.row(first + i);
            for (q, o) in out_row.iter_mut().enumerate() {
                let mut acc = 0f32;
                for (k, (&uk, &wk)) in row.u_p.iter().zip(self.relu_w).enumerate() {
                    acc += wk * (uk + row.v_b[k * n + q]).max(0.0);
                }
                *o = acc + row.constant(q);
            }
        }
    }

    /// 32, then 8 columns at a time in AVX2 registers, each lane summing over `k` in order (four
    /// accumulators hide the multiply-add latency); the last `N mod 8` one at a time.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_avx2(&self, first: usize, out: &mut [f32]) {
        use std::arch::x86_64::*;
        const L: usize = 8;
        #[inline(always)]
        unsafe fn columns<const B: usize>(
            u_p: &[f32],
            v_b: &[f32],
            relu_w: &[f32],
            n: usize,
            q0: usize,
        ) -> [__m256; B] {
            let zero = _mm256_setzero_ps();
            let mut acc = [zero; B];
            for (k, (&uk, &wk)) in u_p.iter().zip(relu_w).enumerate() {
                let (uk, wk) = (_mm256_set1_ps(uk), _mm256_set1_ps(wk));
                // SAFETY: q0 + B L <= n (the callers' loops), so the loads stay in row k of v_b
                let vk = v_b.as_ptr().add(k * n + q0);
                for (j, acc) in acc.iter_mut().enumerate() {
                    let z = _mm256_add_ps(_mm256_loadu_ps(vk.add(j * L)), uk);
                    *acc = _mm256_fmadd_ps(wk, _mm256_max_ps(z, zero), *acc);
                }
            }
            acc
        }
        /// `out_row[q0..]` = the accumulators plus the constant part, eight columns at a time.
        #[inline(always)]
        unsafe fn store(row: &RowInputs, out_row: &mut [f32], q0: usize, acc: &[__m256]) {
            let lin_u = _mm256_set1_ps(row.lin_u);
            for (j, acc) in acc.iter().enumerate() {
                let q = q0 + j * L;
                // SAFETY: q + L <= n, the length of every slice here
                let lin_v = _mm256_loadu_ps(row.lin_v.as_ptr().add(q));
                let constant = _mm256_add_ps(_mm256_add_ps(lin_u, lin_v), _mm256_loadu_ps(row.bias.as_ptr().add(q)));
                _mm256_storeu_ps(out_row.as_mut_ptr().add(q), _mm256_add_ps(*acc, constant));
            }
        }
        let n = self.w.n;
        for (i, out_row) in out.chunks_exact_mut(n).enumerate() {
            let row = self.row(first + i);
            let mut q0 = 0;
            while q0 + 4 * L <= n {
                store(&row, out_row, q0, &columns::<4>(row.u_p, row.v_b, self.relu_w, n, q0));
                q0 += 4 * L;
            }
            while q0 + L <= n {
                store(&row, out_row, q0, &columns::<1>(row.u_p, row.v_b, self.relu_w, n, q0));
                q0 += L;
            }
            for (q, o) in out_row.iter_mut().enumerate().skip(q0) {
                let mut acc = 0f32;
                for (k, (&uk, &wk)) in row.u_p.iter().zip(self.relu_w).enumerate() {
                    acc = wk.mul_add((uk + row.v_b[k * n + q]).max(0.0), acc);
                }
                *o = acc + row.constant(q);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// The scores straight from the equation, in f64.
    fn reference(u: &[f32], v_t: &[f32], w: &PairWeights, batch: usize) -> Vec<f64> {
        let (n, d) = (w.n, w.d);
        let mut out = vec![0f64; batch * n * n];
        for b in 0..batch {
            for p in 0..n {
                for q in 0..n {
                    let (dt, dr) = (w.dtheta[p * n + q] as f64, w.dr[p * n + q] as f64);
                    let mut s = w.bias[p * n + q] as f64;
                    for k in 0..d {
                        let z = u[(b * n + p) * d + k] as f64
                            + v_t[(b * d + k) * n + q] as f64
                            + w.w_theta[k] as f64 * dt
                            + w.w_r[k] as f64 * dr;
                        s += w.w_b[k] as f64 * if z > 0.0 { z } else { LEAKY_SLOPE * z };
                    }
                    out[(b * n + p) * n + q] = s;
                }
            }
        }
        out
    }

    /// The separable form against the general one on offsets that are differences of node
    /// coordinates: every path, a team of three, row counts with every column remainder.
    #[test]
    fn separable_scores_equal_the_fused_form_where_offsets_are_differences() {
        let mut seed = 11u64;
        for (batch, n, d) in [(1usize, 5usize, 3usize), (2, 49, 16), (1, 196, 64), (2, 256, 32)] {
            let mut r = |len: usize| (0..len).map(|_| lcg(&mut seed)).collect::<Vec<f32>>();
            let (theta, radius) = (r(n), r(n));
            let diff = |c: &[f32]| (0..n * n).map(|i| c[i / n] - c[i % n]).collect::<Vec<f32>>();
            let w = PairWeights {
                n,
                d,
                w_theta: r(d),
                w_r: r(d),
                w_b: r(d),
                dtheta: diff(&theta),
                dr: diff(&radius),
                bias: r(n * n),
            };
            let (u, v_t) = (r(batch * n * d), r(batch * n * d));
            let mut want = vec![0f32; batch * n * n];
            fused_scores_on(&u, &v_t, &w, batch, &mut want, 1);
            // u_p + a_theta theta_p + a_r r_p, v_q - a_theta theta_q - a_r r_q
            let shift = |k: usize, node: usize| w.w_theta[k] * theta[node] + w.w_r[k] * radius[node];
            let u2: Vec<f32> = (0..batch * n * d).map(|i| u[i] + shift(i % d, (i / d) % n)).collect();
            let v2: Vec<f32> = (0..batch * n * d).map(|i| v_t[i] - shift((i / n) % d, i % n)).collect();
            let sep = SeparablePairs {
                n,
                d,
                w_b: w.w_b.clone(),
                bias: w.bias.clone(),
            };
            let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
            let check = |name: &str, got: &[f32]| {
                let err = got.iter().zip(&want).fold(0f32, |m, (g, w)| m.max((g - w).abs())) / scale;
                assert!(err < 1e-5, "{name}, B {batch} N {n} d {d}: relative error {err}");
            };
            let mut one = vec![0f32; batch * n * n];
            separable_scores(&u2, &v2, &sep, batch, &mut one, 1);
            check("dispatched", &one);
            let mut three = vec![0f32; batch * n * n];
            separable_scores(&u2, &v2, &sep, batch, &mut three, 3);
            assert_eq!(three, one, "three threads differ from one");
            let a = LEAKY_SLOPE as f32;
            let dot = |x: &[f32], stride: usize| {
                sep.w_b
                    .iter()
                    .enumerate()
                    .fold(0f32, |s, (k, &wk)| wk * x[k * stride] + s)
            };
            let (lin_u, lin_v): (Vec<f32>, Vec<f32>) = (
                (0..batch * n).map(|row| a * dot(&u2[row * d..], 1)).collect(),
                (0..batch * n)
                    .map(|c| a * dot(&v2[(c / n) * d * n + c % n..], n))
                    .collect(),
            );
            let relu_w: Vec<f32> = sep.w_b.iter().map(|&x| (1.0 - a) * x).collect();
            let job = SeparableJob {
                u: &u2,
                v_t: &v2,
                w: &sep,
                relu_w: &relu_w,
                lin_u: &lin_u,
                lin_v: &lin_v,
            };
            let mut portable = vec![0f32; batch * n * n];
            job.rows_portable(0, &mut portable);
            check("portable", &portable);
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                let mut avx2 = vec![0f32; batch * n * n];
                // SAFETY: the CPU has AVX2 and FMA (checked).
                unsafe { job.rows_avx2(0, &mut avx2) };
                check("avx2", &avx2);
            }
        }
    }

    #[test]
    fn fused_scores_match_the_equation_for_any_width() {
        let mut seed = 7u64;
        // node counts below, at and above the lane count, with and without a remainder
        for (batch, n, d) in [
            (1usize, 5usize, 3usize),
            (2, 16, 9),
            (2, 40, 37),
            (1, 64, 128),
            (1, 256, 32),
        ] {
            let mut r = |len: usize| (0..len).map(|_| lcg(&mut seed)).collect::<Vec<f32>>();
            let w = PairWeights {
                n,
                d,
                w_theta: r(d),
                w_r: r(d),
                w_b: r(d),
                dtheta: r(n * n),
                dr: r(n * n),
                bias: r(n * n),
            };
            let (u, v) = (r(batch * n * d), r(batch * n * d));
            let want = reference(&u, &v, &w, batch);
            let scale = want.iter().fold(0f64, |m, x| m.max(x.abs()));
            let rel_err = |got: &[f32]| {
                got.iter()
                    .zip(&want)
                    .fold(0f64, |m, (g, w)| m.max((*g as f64 - w).abs()))
                    / scale
            };
            let mut dispatched = vec![0f32; batch * n * n];
            fused_scores_on(&u, &v, &w, batch, &mut dispatched, 1);
            let err = rel_err(&dispatched);
            assert!(err < 1e-5, "B {batch} N {n} d {d}: relative error {err}");
            // rows split over a team of three: the same bits
            let mut split = vec![0f32; batch * n * n];
            fused_scores_on(&u, &v, &w, batch, &mut split, 3);
            assert_eq!(
                split, dispatched,
                "B {batch} N {n} d {d}: three threads differ from one"
            );
            let mut generic = vec![0f32; batch * n * n];
            rows_generic(&u, &v, &w, 0, &mut generic);
            let err = rel_err(&generic);
            assert!(err < 1e-5, "portable path, B {batch} N {n} d {d}: relative error {err}");
            // every SIMD path this CPU has, whatever the dispatch picks (an AVX-512 machine
            // tests its AVX2 path too), and on a part of the rows (a later batch first)
            #[cfg(target_arch = "x86_64")]
            {
                type RowsFn = unsafe fn(&[f32], &[f32], &PairWeights, usize, &mut [f32]);
                let mut paths: Vec<(&str, RowsFn)> = Vec::new();
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    paths.push(("avx2", rows_avx2));
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    paths.push(("avx512", rows_avx512));
                }
                for (name, f) in paths {
                    let mut got = vec![0f32; batch * n * n];
                    // SAFETY: the CPU has the features (checked above)
                    unsafe { f(&u, &v, &w, 0, &mut got) };
                    let err = rel_err(&got);
                    assert!(err < 1e-5, "{name} path, B {batch} N {n} d {d}: relative error {err}");
                    let tail_rows = n.min(3);
                    let first = batch * n - tail_rows;
                    let mut part = vec![0f32; tail_rows * n];
                    unsafe { f(&u, &v, &w, first, &mut part) };
                    assert_eq!(&part[..], &got[first * n..], "{name}: rows from {first} alone");
                }
            }
        }
    }
}
