//! The transforms of the stride-2 form ([`super::Form::Stride2`]): a 3x3 stride-2 convolution
//! split by the parity of its input rows and columns into four stride-1 ones, each in Winograd
//! form.
//!
//! Along one axis an output `y_j = g0 x[2j] + g1 x[2j+1] + g2 x[2j+2]` is a 2-tap correlation of
//! the even samples `e_i = x[2i]` with `(g0, g2)` plus a 1-tap one of the odd samples
//! `o_i = x[2i+1]` with `g1`. Four outputs read a 9-sample window: five even samples, whose
//! correlation F(4, 2) (points 0, 1, -1, 2 and infinity) takes five products, and four odd ones,
//! which take four. So one axis has nine positions, `B^T` is F(4, 2)'s on the evens and the
//! identity on the odds, `G` (9 x 3) F(4, 2)'s on `(g0, g2)` and `g1` four times, and `A^T`
//! (4 x 9) F(4, 2)'s plus the identity. In two dimensions a 4x4 output tile is 81 products per
//! channel pair against the direct form's 144 (the four phases: 25 + 20 + 20 + 16).
//!
//! The matrices, from the Cook-Toom construction (derived exactly and checked symbolically):
//!
//! ```text
//!        [ 2 -1 -2  1  0 ]          [ 1/2    0  ]          [ 1  1  1  1  0 ]
//!        [ 0 -2 -1  1  0 ]          [ -1/2 -1/2 ]          [ 0  1 -1  2  0 ]
//! B^T =  [ 0  2 -3  1  0 ]     G =  [ -1/6  1/6 ]   A^T =  [ 0  1  1  4  0 ]
//!        [ 0 -1  0  1  0 ]          [ 1/6   1/3 ]          [ 0  1 -1  8  1 ]
//!        [ 0  2 -1 -2  1 ]          [ 0     1   ]
//! ```
//!
//! Built, like the stride-1 transforms, once per vector width by one macro, so every path runs
//! the same IEEE operations in the same order and gives the same bits.
use super::{tiles_of, Geometry, Slots, TileAt, M};

/// Input window edge of one 4x4 output tile at stride 2.
pub(super) const T2: usize = 9;

/// The filter transform of one axis (9 x 3): F(4, 2)'s `G` on taps 0 and 2 for the five even
/// positions, tap 1 for the four odd ones.
pub(super) const G2: [[f64; 3]; T2] = [
    [0.5, 0.0, 0.0],
    [-0.5, 0.0, -0.5],
    [-1.0 / 6.0, 0.0, 1.0 / 6.0],
    [1.0 / 6.0, 0.0, 1.0 / 3.0],
    [0.0, 0.0, 1.0],
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
];

macro_rules! polyphase {
    ($name:ident, $(#[$attr:meta])*, $v:ty, $l:expr, $load:path, $store:path, $add:path, $sub:path, $mul:path, $splat:path, $zero:path) => {
        // (the one-lane instance divides by 1)
        #[allow(clippy::modulo_one)]
        pub(super) mod $name {
            #[allow(unused_imports)]
            use super::{tiles_of, Geometry, Slots, TileAt, M, T2};
            use std::ops::Range;
            #[cfg(target_arch = "x86_64")]
            #[allow(unused_imports)]
            use std::arch::x86_64::*;

            /// One axis of `B^T` for the window `x[0..9]`: F(4, 2)'s on the evens, then the odds.
            #[inline(always)]
            unsafe fn bt(d: [$v; T2]) -> [$v; T2] {
                let (two, three) = ($splat(2.0), $splat(3.0));
                let [e0, o0, e1, o1, e2, o2, e3, o3, e4] = d;
                let t = $sub(e3, e1);
                [
                    $add($mul(two, $sub(e0, e2)), t),
                    $sub(t, $add(e1, e2)),
                    $add(t, $mul(three, $sub(e1, e2))),
                    t,
                    $sub($sub(e4, e2), $mul(two, t)),
                    o0,
                    o1,
                    o2,
                    o3,
                ]
            }

            /// One axis of `A^T`: F(4, 2)'s over the five even positions plus the four odd ones.
            #[inline(always)]
            unsafe fn at(m: [$v; T2]) -> [$v; M] {
                let (two, four, eight) = ($splat(2.0), $splat(4.0), $splat(8.0));
                let [m0, m1, m2, m3, m4, q0, q1, q2, q3] = m;
                let (s, d) = ($add(m1, m2), $sub(m1, m2));
                [
                    $add($add($add(m0, s), m3), q0),
                    $add($add(d, $mul(two, m3)), q1),
                    $add($add(s, $mul(four, m3)), q2),
                    $add($add($add(d, $mul(eight, m3)), m4), q3),
                ]
            }

            tile_drivers!($v, $l, $load, $store, $add, $zero, T2, 2, $(#[$attr])*);
        }
    };
}

use super::transforms::scalar;
polyphase!(portable, , f32, 1, super::scalar::load, super::scalar::store, super::scalar::add, super::scalar::sub, super::scalar::mul, super::scalar::splat, super::scalar::zero);
#[cfg(target_arch = "x86_64")]
polyphase!(avx2, #[target_feature(enable = "avx2,fma")], __m256, 8, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps, _mm256_set1_ps, _mm256_setzero_ps);
#[cfg(target_arch = "x86_64")]
polyphase!(avx512, #[target_feature(enable = "avx512f")], __m512, 16, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_add_ps, _mm512_sub_ps, _mm512_mul_ps, _mm512_set1_ps, _mm512_setzero_ps);

/// The input and output transforms for the widest vector unit this CPU may use.
pub(super) fn kernels() -> (super::InputFn, super::OutputFn) {
    use crate::util::simd::{level, Simd};
    match level() {
        #[cfg(target_arch = "x86_64")]
        Simd::Avx512 => (avx512::input, avx512::output),
        #[cfg(target_arch = "x86_64")]
        Simd::Avx2 => (avx2::input, avx2::output),
        _ => (portable::input, portable::output),
    }
}
