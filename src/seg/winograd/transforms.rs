//! The input and output transforms of [`super::Winograd`]: `B^T d B` for every 6x6 input tile and
//! `A^T m A + bias` for every 4x4 output tile, over the channels of the NHWC layout, one module per
//! vector width (one lane, AVX2, AVX-512) built by one macro so that all three run the same
//! operations.
use super::{tiles_of, Geometry, Slots, TileAt, M, T};
use std::ops::Range;

/// The two transforms for one vector type `$v` of `$l` channels, built from its load, store,
/// add, subtract, multiply, broadcast and zero. Every path runs the same IEEE operations in the
/// same order on each channel (no fused multiply-adds), so every vector width gives the same bits.
/// Channels left over after the last full vector go through the one-lane `portable` module.
macro_rules! transforms {
    ($name:ident, $(#[$attr:meta])*, $v:ty, $l:expr, $load:path, $store:path, $add:path, $sub:path, $mul:path, $splat:path, $zero:path) => {
        // (the one-lane instance divides by 1)
        #[allow(clippy::modulo_one)]
        pub(super) mod $name {
            #[allow(unused_imports)]
            use super::{tiles_of, Geometry, Slots, TileAt, M, T};
            use std::ops::Range;
            #[cfg(target_arch = "x86_64")]
            #[allow(unused_imports)]
            use std::arch::x86_64::*;

            /// `B^T d` for the six-vector `d`.
            #[inline(always)]
            unsafe fn bt(d: [$v; T]) -> [$v; T] {
                let (two, four, five) = ($splat(2.0), $splat(4.0), $splat(5.0));
                let [a0, a1, a2, a3, a4, a5] = d;
                [
                    $add($sub($mul(four, a0), $mul(five, a2)), a4),
                    $sub($add(a3, a4), $mul(four, $add(a1, a2))),
                    $add($mul(four, $sub(a1, a2)), $sub(a4, a3)),
                    $add($mul(two, $sub(a3, a1)), $sub(a4, a2)),
                    $add($mul(two, $sub(a1, a3)), $sub(a4, a2)),
                    $add($sub($mul(four, a1), $mul(five, a3)), a5),
                ]
            }

            /// `A^T m` for the six-vector `m`.
            #[inline(always)]
            unsafe fn at(m: [$v; T]) -> [$v; M] {
                let (two, four, eight) = ($splat(2.0), $splat(4.0), $splat(8.0));
                let [a0, a1, a2, a3, a4, a5] = m;
                let (s12, d12, s34, d34) = ($add(a1, a2), $sub(a1, a2), $add(a3, a4), $sub(a3, a4));
                [
                    $add($add(s12, s34), a0),
                    $add(d12, $mul(two, d34)),
                    $add(s12, $mul(four, s34)),
                    $add($add(d12, $mul(eight, d34)), a5),
                ]
            }

            tile_drivers!($v, $l, $load, $store, $add, $zero, T, 1, $(#[$attr])*);
        }
    };
}

/// One-lane operations for the portable path (and every path's leftover channels), here and in
/// [`super::polyphase`].
pub(super) mod scalar {
    #[inline(always)]
    pub(in crate::seg::winograd) unsafe fn load(p: *const f32) -> f32 {
        *p
    }
    #[inline(always)]
    pub(in crate::seg::winograd) unsafe fn store(p: *mut f32, v: f32) {
        *p = v
    }
    #[inline(always)]
    pub(in crate::seg::winograd) unsafe fn add(a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    pub(in crate::seg::winograd) unsafe fn sub(a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    pub(in crate::seg::winograd) unsafe fn mul(a: f32, b: f32) -> f32 {
        a * b
    }
    #[inline(always)]
    pub(in crate::seg::winograd) unsafe fn splat(a: f32) -> f32 {
        a
    }
    #[inline(always)]
    pub(in crate::seg::winograd) unsafe fn zero() -> f32 {
        0.0
    }
}

transforms!(portable, , f32, 1, super::scalar::load, super::scalar::store, super::scalar::add, super::scalar::sub, super::scalar::mul, super::scalar::splat, super::scalar::zero);
#[cfg(target_arch = "x86_64")]
transforms!(avx2, #[target_feature(enable = "avx2,fma")], __m256, 8, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps, _mm256_set1_ps, _mm256_setzero_ps);
#[cfg(target_arch = "x86_64")]
transforms!(avx512, #[target_feature(enable = "avx512f")], __m512, 16, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_add_ps, _mm512_sub_ps, _mm512_mul_ps, _mm512_set1_ps, _mm512_setzero_ps);

/// One instruction set's input transform over a part of the tiles.
pub(super) type InputFn = unsafe fn(&[f32], Geometry, usize, *mut f32, Slots, Range<usize>);
/// One instruction set's output transform over a part of the tiles.
pub(super) type OutputFn = unsafe fn(&[f32], Geometry, usize, &[f32], *mut f32, Slots, Range<usize>);

/// The transforms for the level [`crate::util::simd::level`] allows. Calling them is sound only
/// on that level, which `level` guarantees the CPU has.
pub(super) fn kernels() -> (InputFn, OutputFn) {
    use crate::util::simd::{level, Simd};
    match level() {
        #[cfg(target_arch = "x86_64")]
        Simd::Avx512 => (avx512::input, avx512::output),
        #[cfg(target_arch = "x86_64")]
        Simd::Avx2 => (avx2::input, avx2::output),
        _ => (portable::input, portable::output),
    }
}
