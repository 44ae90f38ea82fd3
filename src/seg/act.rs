//! SiLU and softmax for inference, in place on the host: `silu(x) = x / (1 + exp(-x))`, and the
//! row softmax of the SRG modules' attention (`src/seg/srg/host.rs`).
//!
//! libtorch's CPU SiLU calls Sleef's 1-ulp `expf` and writes a new tensor: on one AVX2 core that is
//! about 1 ns per element (measured: 95 us for a 64 x 40 x 40 map, 6x a ReLU of the same map), and
//! at 160 px the activations after YOLO11n-seg's convolutions are 6 % of SRG-YOLO's forward pass
//! (`perf`, docs/benchmarks.md, session 27). This loop: 0.6 ns per element there. Here `exp` is a range reduction to `2^n exp(r)`,
//! `|r| <= ln 2 / 2`, with a degree-5 polynomial fitted minimax to the relative error on that range
//! (1.05e-7 before rounding: single-precision rounding of the result is 6e-8, so Cephes' degree 7,
//! used until session 38, bought nothing visible in f32; the SiLU stays within 2.2e-7 of the f64
//! value; two fused multiply-adds fewer made the frame's 463 SiLU calls 12-15 % faster on one Zen 3
//! core, 1.85 against 2.15 us a call in the network), and the loop runs in place over the conv
//! output, which no one else holds.
//!
//! Only correctly rounded operations (add, multiply, divide, fused multiply-add, integer shifts),
//! so the AVX-512, AVX2 and portable builds of the loop return the same bits; they differ only in
//! how many lanes the compiler packs. The multiply-adds are fused (`f32::mul_add`: one instruction
//! on every AVX2 and AVX-512 CPU and on aarch64; a library call on the portable path of an x86 CPU
//! without FMA, as in the product kernel): on one Zen 3 core that made the loop 18 % faster than
//! with separate multiplies and adds (session 36, docs/benchmarks.md). Inputs below `-88` give
//! `-0` (the true value is below 5e-37 in size), NaN stays NaN. The softmax takes the same `exp` and sums in a fixed lane order, so it too
//! gives the same bits on every path.
use tch::{Device, Kind, Tensor};

/// `log2(e)`.
const LOG2E: f32 = std::f32::consts::LOG2_E;
/// `ln 2` split in a part exact in 9 bits and the rest (Cody-Waite), so `t - n ln2` loses no bits.
const LN2_HI: f32 = 0.693_359_4; // = 355 / 512 exactly
const LN2_LO: f32 = -2.121_944_4e-4;
/// `1.5 * 2^23`: adding and subtracting it rounds an f32 of magnitude below `2^22` to an integer
/// (to nearest, ties to even), and the sum's low mantissa bits hold that integer.
const ROUND_MAGIC: f32 = 12_582_912.0;
/// `exp(r) ~ 1 + r + r^2 (P0 + P1 r + P2 r^2 + P3 r^3)` on `|r| <= ln 2 / 2`: the coefficients
/// minimise the largest relative error of `exp` there (Lawson's iteration on 4000 Chebyshev nodes,
/// in f64, then rounded to f32; session 38).
const P: [f32; 4] = [0.499_992_3, 0.166_671_14, 0.041_890_114, 0.008_312_525];

/// Elements per block of [`silu_block`]: eight AVX2 (four AVX-512) registers side by side; on one
/// Zen 3 core 16, 32 and 64 ran at 0.90, 0.65 and 0.59 ns per element (libtorch: 0.93-1.05).
const BLOCK: usize = 64;

/// `exp(t)` for one block with `t` in `[-87, 88]` (so `2^n` stays a normal float), written step
/// by step over the whole block: each step compiles to a few independent vector operations, so the
/// ~30-deep dependency chain of one element's `exp` overlaps with the others' (element by element,
/// the SiLU loop waited on that chain: 0.9 ns per element on one Zen 3 core, no faster than
/// libtorch). The arrays stay in L1.
#[inline(always)]
fn exp_block(t: &[f32; BLOCK], e: &mut [f32; BLOCK]) {
    // plain loops, not `array::from_fn`, whose closures are not compiled for the caller's target
    // features
    let (mut y, mut r) = ([0f32; BLOCK], [0f32; BLOCK]);
    for i in 0..BLOCK {
        y[i] = t[i].mul_add(LOG2E, ROUND_MAGIC);
    }
    for i in 0..BLOCK {
        let n = y[i] - ROUND_MAGIC;
        r[i] = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, t[i]));
    }
    let mut p = [P[3]; BLOCK];
    for c in [P[2], P[1], P[0]] {
        for i in 0..BLOCK {
            p[i] = p[i].mul_add(r[i], c);
        }
    }
    for i in 0..BLOCK {
        let scale = f32::from_bits(((y[i].to_bits() as i32 - ROUND_MAGIC.to_bits() as i32 + 127) << 23) as u32);
        e[i] = (p[i].mul_add(r[i] * r[i], r[i]) + 1.0) * scale;
    }
}

/// `silu(x)` for one block: `x / (1 + exp(-x))` through [`exp_block`].
#[inline(always)]
fn silu_block(x: &mut [f32; BLOCK]) {
    let (mut t, mut e) = ([0f32; BLOCK], [0f32; BLOCK]);
    for i in 0..BLOCK {
        t[i] = (-x[i]).clamp(-87.0, 88.0);
    }
    exp_block(&t, &mut e);
    for i in 0..BLOCK {
        // -x clamped to 88 keeps `e` finite; below -88 the true value is under 5e-37 in size, and
        // x / (1 + e(88)) would not be (-2 for f32::MIN), so those give -0 (libtorch: -0 to -1e-36).
        // NaN stays NaN.
        x[i] = if x[i] < -88.0 { -0.0 } else { x[i] / (1.0 + e[i]) };
    }
}

#[inline(always)]
fn silu_loop(xs: &mut [f32]) {
    let mut blocks = xs.chunks_exact_mut(BLOCK);
    for b in &mut blocks {
        silu_block(b.try_into().expect("chunks_exact_mut yields BLOCK elements"));
    }
    let rest = blocks.into_remainder();
    if !rest.is_empty() {
        let mut tail = [0f32; BLOCK];
        tail[..rest.len()].copy_from_slice(rest);
        silu_block(&mut tail);
        rest.copy_from_slice(&tail[..rest.len()]);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn silu_avx512(xs: &mut [f32]) {
    silu_loop(xs)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn silu_avx2(xs: &mut [f32]) {
    silu_loop(xs)
}

fn silu_portable(xs: &mut [f32]) {
    silu_loop(xs)
}

/// `xs[i] = silu(xs[i])` on the widest vector unit [`crate::util::simd::level`] allows.
pub(crate) fn silu_slice(xs: &mut [f32]) {
    use crate::util::simd::{level, Simd};
    match level() {
        // SAFETY: `level` reports only instruction sets this CPU has.
        #[cfg(target_arch = "x86_64")]
        Simd::Avx512 => unsafe { silu_avx512(xs) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Simd::Avx2 => unsafe { silu_avx2(xs) },
        _ => silu_portable(xs),
    }
}

/// Lanes of the row sums and maxima of [`softmax_loop`]: one AVX2 register. Fixed, so every
/// instruction set sums in the same order and gives the same bits.
const SUM_LANES: usize = 8;

/// `softmax` over each row of `n` elements of `xs`, in place: `exp(x - max)` through
/// [`exp_block`] (arguments below `-87` are taken as `-87`: their share of a row's sum is below
/// `1e-37`), summed in [`SUM_LANES`] lanes, then scaled by one reciprocal.
#[inline(always)]
fn softmax_loop(xs: &mut [f32], n: usize) {
    for row in xs.chunks_exact_mut(n) {
        let mut lanes = [f32::NEG_INFINITY; SUM_LANES];
        let mut chunks = row.chunks_exact(SUM_LANES);
        for c in &mut chunks {
            for l in 0..SUM_LANES {
                lanes[l] = if c[l] > lanes[l] { c[l] } else { lanes[l] };
            }
        }
        for (l, &x) in chunks.remainder().iter().enumerate() {
            lanes[l] = if x > lanes[l] { x } else { lanes[l] };
        }
        let max = lanes.iter().fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
        let mut sums = [0f32; SUM_LANES];
        for b in row.chunks_mut(BLOCK) {
            let (mut t, mut e) = ([-87f32; BLOCK], [0f32; BLOCK]);
            for (t, &x) in t.iter_mut().zip(b.iter()) {
                *t = (x - max).max(-87.0);
            }
            exp_block(&t, &mut e);
            e[b.len()..].fill(0.0);
            for c in e.chunks_exact(SUM_LANES) {
                for l in 0..SUM_LANES {
                    sums[l] += c[l];
                }
            }
            b.copy_from_slice(&e[..b.len()]);
        }
        let inv = 1.0 / sums.iter().sum::<f32>();
        for x in row.iter_mut() {
            *x *= inv;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn softmax_avx512(xs: &mut [f32], n: usize) {
    softmax_loop(xs, n)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_avx2(xs: &mut [f32], n: usize) {
    softmax_loop(xs, n)
}

fn softmax_portable(xs: &mut [f32], n: usize) {
    softmax_loop(xs, n)
}

/// Softmax over each row of `n` elements of `xs` (`xs.len()` a multiple of `n`), in place, on
/// the widest vector unit [`crate::util::simd::level`] allows; every path gives the same bits.
pub(crate) fn softmax_rows(xs: &mut [f32], n: usize) {
    use crate::util::simd::{level, Simd};
    assert!(n > 0 && xs.len().is_multiple_of(n), "rows of {n} elements");
    match level() {
        // SAFETY: `level` reports only instruction sets this CPU has.
        #[cfg(target_arch = "x86_64")]
        Simd::Avx512 => unsafe { softmax_avx512(xs, n) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Simd::Avx2 => unsafe { softmax_avx2(xs, n) },
        _ => softmax_portable(xs, n),
    }
}

/// Whether `t`'s elements fill its storage span exactly once (contiguous in some dimension order,
/// as NCHW and channels-last tensors are), so it can be walked as one flat slice.
fn dense(t: &Tensor) -> bool {
    let (size, stride) = (t.size(), t.stride());
    let mut dims: Vec<(i64, i64)> = size.into_iter().zip(stride).filter(|&(s, _)| s != 1).collect();
    dims.sort_by_key(|&(_, st)| st);
    let mut expect = 1;
    for (s, st) in dims {
        if st != expect {
            return false;
        }
        expect *= s;
    }
    true
}

/// `silu(t)`, taking `t`: in place through [`silu_slice`] when `t` is a dense fp32 host tensor
/// outside autograd (inference), else libtorch's `silu`.
pub(super) fn silu_owned(t: Tensor) -> Tensor {
    let fast = t.device() == Device::Cpu && t.kind() == Kind::Float && !t.requires_grad() && dense(&t);
    if !fast {
        return t.silu();
    }
    let n = t.numel();
    if n > 0 {
        // SAFETY: `t` is a dense fp32 CPU tensor of `n` elements starting at `data_ptr` (checked
        // above), and the caller hands it over, so no other view reads it while it is rewritten.
        let xs = unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, n) };
        silu_slice(xs);
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    fn reference(x: f32) -> f64 {
        let x = x as f64;
        x / (1.0 + (-x).exp())
    }

    /// Inputs over the whole range the activations take and beyond: a dense grid of [-100, 100],
    /// tiny values, the clamp edges, and specials.
    fn inputs() -> Vec<f32> {
        let mut xs: Vec<f32> = (-200_000..=200_000).map(|i| i as f32 * 5e-4).collect();
        xs.extend([
            0.0, -0.0, 1e-30, -1e-30, 87.0, -87.0, 88.0, -88.0, 88.5, -88.5, 1e30, -1e30,
        ]);
        xs.extend([f32::MAX, f32::MIN, f32::INFINITY, f32::MIN_POSITIVE, -f32::MIN_POSITIVE]);
        xs.extend([-88.0 - 1e-5, -87.99, -1000.0, 1000.0]);
        xs
    }

    fn check(name: &str, f: fn(&mut [f32])) -> Vec<f32> {
        let xs = inputs();
        let mut ys = xs.clone();
        f(&mut ys);
        for (&x, &y) in xs.iter().zip(&ys) {
            let r = reference(x);
            let tol = 4e-7 * r.abs() + 1e-36;
            let ok = if r.is_infinite() {
                y as f64 == r
            } else {
                (y as f64 - r).abs() <= tol
            };
            assert!(ok, "{name}: silu({x}) = {y}, reference {r}");
        }
        let mut nan = [f32::NAN];
        f(&mut nan);
        assert!(nan[0].is_nan(), "{name}: NaN in, NaN out");
        ys
    }

    #[test]
    fn every_path_matches_the_f64_reference_and_the_others_bit_for_bit() {
        let portable = check("portable", silu_portable);
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: AVX2 present (checked).
                let avx2 = check("avx2", |xs| unsafe { silu_avx2(xs) });
                assert_eq!(avx2, portable, "avx2 and portable bits differ");
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: AVX-512F present (checked).
                let avx512 = check("avx512", |xs| unsafe { silu_avx512(xs) });
                assert_eq!(avx512, portable, "avx512 and portable bits differ");
            }
        }
        let dispatched = check("dispatched", silu_slice);
        assert_eq!(dispatched, portable);
    }

    /// Rows of 1 to 300 elements (every remainder of a block and of the lanes), scores spread
    /// over a wide range, against an f64 softmax; every path bit for bit against the portable one.
    #[test]
    fn softmax_rows_match_the_f64_softmax_on_every_path() {
        let mut rng = crate::util::rng(11, 0);
        for n in [1usize, 7, 8, 49, 64, 65, 196, 256, 300] {
            let xs: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-40f32..40.0)).collect();
            let mut portable = xs.clone();
            softmax_portable(&mut portable, n);
            for (row, got) in xs.chunks(n).zip(portable.chunks(n)) {
                let max = row.iter().fold(f64::NEG_INFINITY, |m, &x| m.max(x as f64));
                let sum: f64 = row.iter().map(|&x| (x as f64 - max).exp()).sum();
                for (&x, &y) in row.iter().zip(got) {
                    let t = x as f64 - max;
                    let want = t.exp() / sum;
                    // `x - max` rounds to f32 first: a relative error of up to |t| 2^-24 in exp
                    let tol = (1e-6 + 1.2e-7 * t.abs()) * want + 1e-37;
                    assert!((y as f64 - want).abs() <= tol, "n {n}: {y} vs {want}");
                }
            }
            let mut dispatched = xs.clone();
            softmax_rows(&mut dispatched, n);
            assert_eq!(dispatched, portable, "n {n}: dispatched path");
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") {
                    let mut avx2 = xs.clone();
                    // SAFETY: AVX2 present (checked).
                    unsafe { softmax_avx2(&mut avx2, n) };
                    assert_eq!(avx2, portable, "n {n}: avx2 bits");
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    let mut avx512 = xs.clone();
                    // SAFETY: AVX-512F present (checked).
                    unsafe { softmax_avx512(&mut avx512, n) };
                    assert_eq!(avx512, portable, "n {n}: avx512 bits");
                }
            }
        }
    }

    #[test]
    fn tensors_in_place_when_dense_fp32_else_libtorch() {
        let _g = tch::no_grad_guard();
        let x = Tensor::randn([2, 5, 7, 3], (Kind::Float, Device::Cpu)) * 6.0;
        let want = x.silu();
        let close = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) < 1e-5;
        // NCHW, channels-last, and a strided (non-dense) view: same values as libtorch's silu
        let nchw = silu_owned(x.copy());
        assert!(close(&nchw, &want));
        let cl = silu_owned(crate::seg::to_channels_last(&x));
        assert!(close(&cl, &want));
        assert_eq!(cl.stride(), crate::seg::to_channels_last(&x).stride(), "layout kept");
        let strided = x.copy();
        let view = strided.narrow(1, 1, 3);
        assert!(!dense(&view));
        assert!(close(&silu_owned(view), &want.narrow(1, 1, 3)));
        assert!(close(&strided, &x), "a non-dense view is not rewritten in place");
        // in place: the dense path returns the same storage
        let y = x.copy();
        let ptr = y.data_ptr();
        assert_eq!(silu_owned(y).data_ptr(), ptr);
        // bf16 and empty tensors go through libtorch / do nothing
        let b = silu_owned(x.to_kind(Kind::BFloat16));
        assert_eq!(b.kind(), Kind::BFloat16);
        assert_eq!(silu_owned(Tensor::zeros([0, 3], (Kind::Float, Device::Cpu))).numel(), 0);
    }

    #[test]
    fn autograd_inputs_keep_libtorch_silu() {
        let x = Tensor::randn([4, 3], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let y = silu_owned(&x * 1.0);
        y.sum(Kind::Float).backward();
        assert!(x.grad().defined(), "the gradient reaches the input");
    }
}
