//! The input and output transforms of [`super::Winograd`]: `B^T d B` for every 6x6 input tile and
//! `A^T m A + bias` for every 4x4 output tile, over the channels of the NHWC layout, one module per
//! vector width (one lane, AVX2, AVX-512) built by one macro so that all three run the same
//! operations.
use super::{tiles_of, Geometry, Slots, TileAt, M, P, T};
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
            use super::{tiles_of, Geometry, Slots, TileAt, M, P, T};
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

            /// `V[p][slot][c0..] = (B^T d B)[p]` for one tile of the NHWC `image` (zero padding 1),
            /// position `p` at `p stride` floats into `v`.
            ///
            /// # Safety
            /// `image` holds `g.h g.w c` floats, `v` `36 stride` with `stride >= (slot + 1) c`,
            /// and `c0 + $l <= c`.
            #[inline(always)]
            pub(super) unsafe fn block_in(image: *const f32, g: Geometry, c: usize, c0: usize, at_: TileAt, stride: usize, v: *mut f32) {
                let z = $zero();
                let mut r = [[z; T]; T];
                for j in 0..T {
                    let x = (at_.x0 + j).wrapping_sub(1);
                    let mut d = [z; T];
                    if x < g.w {
                        for (i, di) in d.iter_mut().enumerate() {
                            let y = (at_.y0 + i).wrapping_sub(1);
                            if y < g.h {
                                *di = $load(image.add((y * g.w + x) * c + c0));
                            }
                        }
                    }
                    for (k, o) in bt(d).into_iter().enumerate() {
                        r[k][j] = o;
                    }
                }
                for (k, row) in r.into_iter().enumerate() {
                    for (l, o) in bt(row).into_iter().enumerate() {
                        $store(v.add((k * T + l) * stride + at_.slot * c + c0), o);
                    }
                }
            }

            /// `image = A^T M_t A + bias` for channels `c0..` of one tile, cropped to the image.
            ///
            /// # Safety
            /// `m` holds `36 stride` floats (position `p` at `p stride`, `stride >= (slot + 1) c`),
            /// `bias` `c`, `image` `g.h g.w c`, and `c0 + $l <= c`.
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            pub(super) unsafe fn block_out(m: *const f32, g: Geometry, c: usize, c0: usize, at_: TileAt, stride: usize, bias: *const f32, image: *mut f32) {
                let z = $zero();
                let mut r = [[z; T]; M];
                for j in 0..T {
                    let s: [$v; T] = std::array::from_fn(|i| $load(m.add((i * T + j) * stride + at_.slot * c + c0)));
                    for (k, o) in at(s).into_iter().enumerate() {
                        r[k][j] = o;
                    }
                }
                let b = $load(bias.add(c0));
                let (ho, wo) = (g.ho(), g.wo());
                for (k, row) in r.into_iter().enumerate() {
                    let y = at_.y0 + k;
                    if y >= ho {
                        break;
                    }
                    for (l, o) in at(row).into_iter().enumerate() {
                        let x = at_.x0 + l;
                        if x < wo {
                            $store(image.add((y * wo + x) * c + c0), $add(o, b));
                        }
                    }
                }
            }

            /// `V[p][slot][c] = (B^T d_t B)[p]` for the tiles `part` of the NHWC `input`, each in
            /// its slot of `v` (`slots`).
            ///
            /// # Safety
            /// The CPU runs this module's instruction set; `input` holds `g.n g.h g.w c` floats
            /// and `v` `36 slots.stride`, of which this call writes only the slots of `part`.
            $(#[$attr])*
            pub(in crate::seg::winograd) unsafe fn input(input: &[f32], g: Geometry, c: usize, v: *mut f32, slots: Slots, part: Range<usize>) {
                let (stride, plane) = (slots.stride, g.h * g.w * c);
                for (b, at_) in tiles_of(g, slots.first, part) {
                    let image = input.as_ptr().add(b * plane);
                    let (mut c0, full) = (0, c - c % $l);
                    while c0 < full {
                        block_in(image, g, c, c0, at_, stride, v);
                        c0 += $l;
                    }
                    for c0 in c0..c {
                        super::portable::block_in(image, g, c, c0, at_, stride, v);
                    }
                }
            }

            /// `out = A^T M_t A + bias` for the tiles `part` (each read from its slot of `m`),
            /// cropped to the image (NHWC).
            ///
            /// # Safety
            /// The CPU runs this module's instruction set; `m` holds `36 slots.stride` floats,
            /// `bias` `c` and `out` `g.n g.h g.w c`, of which this call writes only the pixels of
            /// the tiles `part`.
            $(#[$attr])*
            pub(in crate::seg::winograd) unsafe fn output(m: &[f32], g: Geometry, c: usize, bias: &[f32], out: *mut f32, slots: Slots, part: Range<usize>) {
                let (stride, plane) = (slots.stride, g.ho() * g.wo() * c);
                for (b, at_) in tiles_of(g, slots.first, part) {
                    let image = out.add(b * plane);
                    let (mut c0, full) = (0, c - c % $l);
                    while c0 < full {
                        block_out(m.as_ptr(), g, c, c0, at_, stride, bias.as_ptr(), image);
                        c0 += $l;
                    }
                    for c0 in c0..c {
                        super::portable::block_out(m.as_ptr(), g, c, c0, at_, stride, bias.as_ptr(), image);
                    }
                }
            }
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
