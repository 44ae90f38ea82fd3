//! Winograd F(4x4, 3x3) for the folded fp32 3x3 stride-1 convolutions (inference only).
//!
//! A 3x3 convolution over a 4x4 output tile reads a 6x6 input tile. Winograd's minimal filtering
//! (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016) writes it as
//!
//! ```text
//! Y = A^T [ (G g G^T) (.) (B^T d B) ] A
//! ```
//!
//! (`.` the element-wise product over the 6x6 transformed tile, summed over input channels). The
//! sum over channels of each of the 36 transformed positions is one matrix product, so the
//! convolution becomes 36 products `(tiles x c1) (c1 x c2)`: 36 multiplies per tile and channel
//! pair where the direct form needs 144, a 4x cut of the arithmetic that dominates a YOLO11n
//! frame (3x3 stride-1 convolutions are 57 % of its multiply-adds at 224 px). The transforms are
//! additions and small constant multiplies, vectorised over the channels of the NHWC layout; the
//! 36 products are one libtorch `bmm`. The points are 0, +-1, +-2 and infinity; in fp32 the result
//! differs from the direct convolution by a few units in the fifth significant digit (tested below
//! against an f64 reference), far below what the masks or the features notice.
//!
//! Why here: oneDNN, which runs libtorch's convolutions, has no Winograd kernels for AVX2 and
//! its direct fp32 kernels already run near the FMA peak there, so on AVX2-only CPUs this is the
//! one way left to take arithmetic out of the frame (docs/benchmarks.md, "Winograd"). It is used
//! by folded fp32 models on the CPU ([`applies`]); bf16, training and `--precision exact` keep
//! their own convolutions.
use std::ops::Range;
use tch::{Device, Kind, Tensor};

/// Output tile edge (`m` of F(m x m, 3 x 3)).
const M: usize = 4;
/// Input tile edge, `m + r - 1`.
const T: usize = 6;
/// Transformed positions per tile.
const P: usize = T * T;

/// `G` (6 x 3): the filter transform.
const G: [[f64; 3]; T] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Whether the Winograd path is switched on: on unless `USVIEW_WINOGRAD=0` (a diagnostic switch,
/// docs/seg.md, read when a model is prepared).
pub(super) fn enabled() -> bool {
    std::env::var("USVIEW_WINOGRAD").map_or(true, |v| v.trim() != "0")
}

/// Whether layouts of `kind` can take the Winograd path here: fp32, switched on ([`enabled`]),
/// on a CPU with AVX2 + FMA or AVX-512 for the transforms.
pub(super) fn available(kind: Kind) -> bool {
    kind == Kind::Float && enabled() && crate::util::simd::level() > crate::util::simd::Simd::Portable
}

/// Whether a convolution of this geometry and dtype takes the Winograd path: 3x3, stride 1,
/// padding 1, no groups, fp32 on the CPU, with at least [`MIN_CHANNELS`] channels in and out
/// (below that the transforms cost more than the products save; measured, docs/benchmarks.md).
pub(super) fn applies(weight: &Tensor, spec: &super::onednn::ConvSpec) -> bool {
    let size = weight.size();
    weight.device() == Device::Cpu
        && weight.kind() == Kind::Float
        && size.len() == 4
        && size[2] == 3
        && size[3] == 3
        && size[0] >= MIN_CHANNELS
        && size[1] >= MIN_CHANNELS
        && spec.stride == [1, 1]
        && spec.padding == [1, 1]
        && spec.groups == 1
}

/// Fewest input and output channels [`applies`] takes.
pub(super) const MIN_CHANNELS: i64 = 16;

/// Least work (tiles x c1 x c2) for which a call on more than one thread takes the Winograd form;
/// below it [`Winograd::forward`] declines and the layer's direct convolution runs. On two threads
/// the direct convolutions of small maps scale better than the product and the transforms
/// (AVX2 stand-in, session 32: Winograd 0.70 against 1.07 ms for 64 channels at 56x56 and 0.15
/// against 0.27 ms at 28x28, but even or slower at 14x14 and 7x7 and for 32 channels).
const PARALLEL_MIN_WORK: usize = 196 * 1024;

/// A folded 3x3 stride-1 convolution (+ SiLU) in Winograd form.
#[derive(Debug)]
pub(super) struct Winograd {
    /// `(36, c1, c2)`: `G g G^T` for every position, laid out for `bmm`.
    u: Tensor,
    /// `(c2,)`; zeros without a bias.
    bias: Vec<f32>,
    c1: usize,
    c2: usize,
    silu: bool,
}

impl Winograd {
    /// The transformed filters of `weight` (`[c2, c1, 3, 3]`, fp32, CPU) and its `bias`.
    pub(super) fn new(weight: &Tensor, bias: Option<&Tensor>, silu: bool) -> Option<Self> {
        let size = weight.size();
        if size.len() != 4 || size[2] != 3 || size[3] != 3 || weight.kind() != Kind::Float {
            return None;
        }
        let (c2, c1) = (size[0] as usize, size[1] as usize);
        let g = super::conv::host_f32(&weight.contiguous());
        let mut u = vec![0f32; P * c1 * c2];
        for o in 0..c2 {
            for i in 0..c1 {
                let k = &g[(o * c1 + i) * 9..(o * c1 + i + 1) * 9];
                // G k (6 x 3), then (G k) G^T (6 x 6), in f64
                let mut gk = [[0f64; 3]; T];
                for (a, row) in gk.iter_mut().enumerate() {
                    for (col, v) in row.iter_mut().enumerate() {
                        *v = (0..3).map(|r| G[a][r] * k[r * 3 + col] as f64).sum();
                    }
                }
                for a in 0..T {
                    for b in 0..T {
                        let v: f64 = (0..3).map(|col| gk[a][col] * G[b][col]).sum();
                        u[((a * T + b) * c1 + i) * c2 + o] = v as f32;
                    }
                }
            }
        }
        let bias = match bias {
            Some(b) => super::conv::host_f32(&b.to_kind(Kind::Float)),
            None => vec![0.0; c2],
        };
        if bias.len() != c2 {
            return None;
        }
        let u = Tensor::from_slice(&u).view([P as i64, c1 as i64, c2 as i64]);
        Some(Self { u, bias, c1, c2, silu })
    }

    /// `conv(x) (+ SiLU)` for an fp32 CPU input `(B, c1, H, W)` in any memory format, the result
    /// channels-last, on libtorch's intra-op threads; `None` for another dtype, device or channel
    /// count, and for work under [`PARALLEL_MIN_WORK`] on more than one thread.
    pub(super) fn forward(&self, x: &Tensor) -> Option<Tensor> {
        self.forward_on(x, tch::get_num_threads().max(1) as usize)
    }

    /// [`Self::forward`] on `threads` threads.
    fn forward_on(&self, x: &Tensor, threads: usize) -> Option<Tensor> {
        let size = x.size();
        if x.device() != Device::Cpu || x.kind() != Kind::Float || size.len() != 4 || size[1] as usize != self.c1 {
            return None;
        }
        let (n, h, w) = (size[0] as usize, size[2] as usize, size[3] as usize);
        let geom = Geometry { n, h, w };
        if threads > 1 && geom.tiles() * self.c1 * self.c2 < PARALLEL_MIN_WORK {
            return None; // the caller's direct convolution is faster here (see the constant)
        }
        let nhwc = x.permute([0, 2, 3, 1]).contiguous();
        // SAFETY: `nhwc` is a contiguous fp32 CPU tensor of n h w c1 elements, alive to the end.
        let input = unsafe { std::slice::from_raw_parts(nhwc.data_ptr() as *const f32, n * h * w * self.c1) };
        let tiles = geom.tiles();
        let v = Tensor::empty([P as i64, tiles as i64, self.c1 as i64], (Kind::Float, Device::Cpu));
        // SAFETY: `v` was just allocated, contiguous, 36 tiles c1 floats; nothing else sees it.
        let v_host = unsafe { std::slice::from_raw_parts_mut(v.data_ptr() as *mut f32, P * tiles * self.c1) };
        let (input_kernel, output_kernel) = kernels();
        // SAFETY: the kernels are the level this CPU runs (`kernels`).
        unsafe { run_input(input_kernel, input, geom, self.c1, v_host, threads) };
        let m = v.bmm(&self.u);
        drop(v);
        let out = Tensor::empty(
            [n as i64, h as i64, w as i64, self.c2 as i64],
            (Kind::Float, Device::Cpu),
        );
        // SAFETY: `m` is bmm's fresh contiguous (36, tiles, c2) result; `out` was just allocated,
        // contiguous, n h w c2 floats, and no other view of it exists yet.
        let (m_host, out_host) = unsafe {
            (
                std::slice::from_raw_parts(m.data_ptr() as *const f32, P * tiles * self.c2),
                std::slice::from_raw_parts_mut(out.data_ptr() as *mut f32, n * h * w * self.c2),
            )
        };
        // SAFETY: as above.
        unsafe { run_output(output_kernel, m_host, geom, self.c2, &self.bias, out_host, threads) };
        if self.silu {
            super::act::silu_slice(out_host);
        }
        Some(out.permute([0, 3, 1, 2]))
    }
}

/// Batch and spatial size of one call.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    n: usize,
    h: usize,
    w: usize,
}

impl Geometry {
    fn tiles_y(&self) -> usize {
        self.h.div_ceil(M)
    }
    fn tiles_x(&self) -> usize {
        self.w.div_ceil(M)
    }
    fn tiles(&self) -> usize {
        self.n * self.tiles_y() * self.tiles_x()
    }
}

/// Where one tile sits: its index among all tiles and the top-left pixel of its 4x4 output block.
#[derive(Clone, Copy)]
struct TileAt {
    t: usize,
    y0: usize,
    x0: usize,
}

/// The tiles `tiles` of the batch (in `V`'s and `M`'s order), each with its image.
fn tiles_of(g: Geometry, tiles: Range<usize>) -> impl Iterator<Item = (usize, TileAt)> {
    let (ty, tx) = (g.tiles_y(), g.tiles_x());
    tiles.map(move |t| {
        let (b, r) = (t / (ty * tx), t % (ty * tx));
        (
            b,
            TileAt {
                t,
                y0: M * (r / tx),
                x0: M * (r % tx),
            },
        )
    })
}

/// The two transforms for one vector type `$v` of `$l` channels, built from its load, store,
/// add, subtract, multiply, broadcast and zero. Every path runs the same IEEE operations in the
/// same order on each channel (no fused multiply-adds), so every vector width gives the same bits.
/// Channels left over after the last full vector go through the one-lane `portable` module.
macro_rules! transforms {
    ($name:ident, $(#[$attr:meta])*, $v:ty, $l:expr, $load:path, $store:path, $add:path, $sub:path, $mul:path, $splat:path, $zero:path) => {
        // (the one-lane instance divides by 1)
        #[allow(clippy::modulo_one)]
        mod $name {
            #[allow(unused_imports)]
            use super::{tiles_of, Geometry, TileAt, M, P, T};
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

            /// `V[p][t][c0..] = (B^T d B)[p]` for one tile of the NHWC `image` (zero padding 1).
            ///
            /// # Safety
            /// `image` holds `g.h g.w c` floats, `v` `36 tiles c`, and `c0 + $l <= c`.
            #[inline(always)]
            pub(super) unsafe fn block_in(image: *const f32, g: Geometry, c: usize, c0: usize, at_: TileAt, tiles: usize, v: *mut f32) {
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
                        $store(v.add(((k * T + l) * tiles + at_.t) * c + c0), o);
                    }
                }
            }

            /// `image = A^T M_t A + bias` for channels `c0..` of one tile, cropped to the image.
            ///
            /// # Safety
            /// `m` holds `36 tiles c` floats, `bias` `c`, `image` `g.h g.w c`, and `c0 + $l <= c`.
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            pub(super) unsafe fn block_out(m: *const f32, g: Geometry, c: usize, c0: usize, at_: TileAt, tiles: usize, bias: *const f32, image: *mut f32) {
                let z = $zero();
                let mut r = [[z; T]; M];
                for j in 0..T {
                    let s: [$v; T] = std::array::from_fn(|i| $load(m.add(((i * T + j) * tiles + at_.t) * c + c0)));
                    for (k, o) in at(s).into_iter().enumerate() {
                        r[k][j] = o;
                    }
                }
                let b = $load(bias.add(c0));
                for (k, row) in r.into_iter().enumerate() {
                    let y = at_.y0 + k;
                    if y >= g.h {
                        break;
                    }
                    for (l, o) in at(row).into_iter().enumerate() {
                        let x = at_.x0 + l;
                        if x < g.w {
                            $store(image.add((y * g.w + x) * c + c0), $add(o, b));
                        }
                    }
                }
            }

            /// `V[p][t][c] = (B^T d_t B)[p]` for the tiles `part` of the NHWC `input`.
            ///
            /// # Safety
            /// The CPU runs this module's instruction set; `input` holds `g.n g.h g.w c` floats
            /// and `v` `36 g.tiles() c`, of which this call writes only the tiles `part`.
            $(#[$attr])*
            pub(super) unsafe fn input(input: &[f32], g: Geometry, c: usize, v: *mut f32, part: Range<usize>) {
                let (tiles, plane) = (g.tiles(), g.h * g.w * c);
                for (b, at_) in tiles_of(g, part) {
                    let image = input.as_ptr().add(b * plane);
                    let (mut c0, full) = (0, c - c % $l);
                    while c0 < full {
                        block_in(image, g, c, c0, at_, tiles, v);
                        c0 += $l;
                    }
                    for c0 in c0..c {
                        super::portable::block_in(image, g, c, c0, at_, tiles, v);
                    }
                }
            }

            /// `out = A^T M_t A + bias` for the tiles `part`, cropped to the image (NHWC).
            ///
            /// # Safety
            /// The CPU runs this module's instruction set; `m` holds `36 g.tiles() c` floats,
            /// `bias` `c` and `out` `g.n g.h g.w c`, of which this call writes only the pixels of
            /// the tiles `part`.
            $(#[$attr])*
            pub(super) unsafe fn output(m: &[f32], g: Geometry, c: usize, bias: &[f32], out: *mut f32, part: Range<usize>) {
                let (tiles, plane) = (g.tiles(), g.h * g.w * c);
                for (b, at_) in tiles_of(g, part) {
                    let image = out.add(b * plane);
                    let (mut c0, full) = (0, c - c % $l);
                    while c0 < full {
                        block_out(m.as_ptr(), g, c, c0, at_, tiles, bias.as_ptr(), image);
                        c0 += $l;
                    }
                    for c0 in c0..c {
                        super::portable::block_out(m.as_ptr(), g, c, c0, at_, tiles, bias.as_ptr(), image);
                    }
                }
            }
        }
    };
}

/// One-lane operations for the portable path (and every path's leftover channels).
mod scalar {
    #[inline(always)]
    pub(super) unsafe fn load(p: *const f32) -> f32 {
        *p
    }
    #[inline(always)]
    pub(super) unsafe fn store(p: *mut f32, v: f32) {
        *p = v
    }
    #[inline(always)]
    pub(super) unsafe fn add(a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    pub(super) unsafe fn sub(a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    pub(super) unsafe fn mul(a: f32, b: f32) -> f32 {
        a * b
    }
    #[inline(always)]
    pub(super) unsafe fn splat(a: f32) -> f32 {
        a
    }
    #[inline(always)]
    pub(super) unsafe fn zero() -> f32 {
        0.0
    }
}

transforms!(portable, , f32, 1, super::scalar::load, super::scalar::store, super::scalar::add, super::scalar::sub, super::scalar::mul, super::scalar::splat, super::scalar::zero);
#[cfg(target_arch = "x86_64")]
transforms!(avx2, #[target_feature(enable = "avx2,fma")], __m256, 8, _mm256_loadu_ps, _mm256_storeu_ps, _mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps, _mm256_set1_ps, _mm256_setzero_ps);
#[cfg(target_arch = "x86_64")]
transforms!(avx512, #[target_feature(enable = "avx512f")], __m512, 16, _mm512_loadu_ps, _mm512_storeu_ps, _mm512_add_ps, _mm512_sub_ps, _mm512_mul_ps, _mm512_set1_ps, _mm512_setzero_ps);

/// One instruction set's input transform over a part of the tiles.
type InputFn = unsafe fn(&[f32], Geometry, usize, *mut f32, Range<usize>);
/// One instruction set's output transform over a part of the tiles.
type OutputFn = unsafe fn(&[f32], Geometry, usize, &[f32], *mut f32, Range<usize>);

/// The transforms for the level [`crate::util::simd::level`] allows. Calling them is sound only
/// on that level, which `level` guarantees the CPU has.
fn kernels() -> (InputFn, OutputFn) {
    use crate::util::simd::{level, Simd};
    match level() {
        #[cfg(target_arch = "x86_64")]
        Simd::Avx512 => (avx512::input, avx512::output),
        #[cfg(target_arch = "x86_64")]
        Simd::Avx2 => (avx2::input, avx2::output),
        _ => (portable::input, portable::output),
    }
}

/// The input transform of every tile, split over `threads` of libtorch's OpenMP team.
///
/// # Safety
/// `kernel` runs on this CPU (from [`kernels`], or a level the caller checked).
unsafe fn run_input(kernel: InputFn, input: &[f32], g: Geometry, c: usize, v: &mut [f32], threads: usize) {
    assert!(
        input.len() == g.n * g.h * g.w * c && v.len() == P * g.tiles() * c,
        "buffer sizes"
    );
    let v = super::omp::SharedMut(v.as_mut_ptr());
    // SAFETY: sizes checked above; the parts write disjoint tiles of `v`.
    super::omp::parallel_for(g.tiles(), threads, &|part| unsafe {
        kernel(input, g, c, v.get(), part)
    });
}

/// The output transform of every tile, split over `threads` of libtorch's OpenMP team.
///
/// # Safety
/// As [`run_input`].
unsafe fn run_output(
    kernel: OutputFn,
    m: &[f32],
    g: Geometry,
    c: usize,
    bias: &[f32],
    out: &mut [f32],
    threads: usize,
) {
    assert!(
        m.len() == P * g.tiles() * c && bias.len() == c && out.len() == g.n * g.h * g.w * c,
        "buffer sizes"
    );
    let out = super::omp::SharedMut(out.as_mut_ptr());
    // SAFETY: sizes checked above; the parts write the pixels of disjoint tiles of `out`.
    super::omp::parallel_for(g.tiles(), threads, &|part| unsafe {
        kernel(m, g, c, bias, out.get(), part)
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 3x3 convolution, padding 1, in f64: `(n, c1, h, w)` NCHW in, NCHW out.
    fn reference(x: &[f32], wt: &[f32], bias: &[f32], [n, c1, c2, h, w]: [usize; 5]) -> Vec<f64> {
        let mut out = vec![0f64; n * c2 * h * w];
        for b in 0..n {
            for o in 0..c2 {
                for y in 0..h {
                    for xx in 0..w {
                        let mut s = bias[o] as f64;
                        for i in 0..c1 {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (yy, xs) = (y as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                                    if yy < 0 || xs < 0 || yy >= h as isize || xs >= w as isize {
                                        continue;
                                    }
                                    let xv = x[((b * c1 + i) * h + yy as usize) * w + xs as usize] as f64;
                                    s += xv * wt[((o * c1 + i) * 3 + ky) * 3 + kx] as f64;
                                }
                            }
                        }
                        out[((b * c2 + o) * h + y) * w + xx] = s;
                    }
                }
            }
        }
        out
    }

    /// A tensor of `size` with values uniform in `[-scale, scale)`, from a seeded generator.
    fn uniform(size: &[usize], seed: u64, scale: f32) -> Tensor {
        use rand::RngExt;
        let mut rng = crate::util::rng(seed, 0);
        let data: Vec<f32> = (0..size.iter().product())
            .map(|_| rng.random_range(-scale..scale))
            .collect();
        Tensor::from_slice(&data).view(size.iter().map(|&s| s as i64).collect::<Vec<_>>().as_slice())
    }

    /// The transforms on one instruction set, against the f64 reference, for odd sizes and
    /// channel counts (tails of every vector width) and batch 2.
    ///
    /// # Safety
    /// The kernels run on this CPU.
    unsafe fn check_path(name: &str, input: InputFn, output: OutputFn, threads: usize) -> Vec<Vec<f32>> {
        let _g = tch::no_grad_guard();
        let mut results = Vec::new();
        for &(n, c1, c2, h, w) in &[
            (1, 16, 16, 8, 8),
            (2, 3, 5, 7, 9),
            (1, 19, 33, 13, 6),
            (1, 8, 24, 1, 1),
            (1, 32, 16, 14, 14),
        ] {
            // inputs from a local generator (libtorch's is shared with the tests running beside)
            let x = uniform(&[n, c1, h, w], 1, 2.0);
            let wt = uniform(&[c2, c1, 3, 3], 2, 0.5);
            let b = uniform(&[c2], 3, 1.0);
            let win = Winograd::new(&wt, Some(&b), false).expect("3x3 fp32 weights");
            let (xh, wh, bh) = (
                super::super::conv::host_f32(&x),
                super::super::conv::host_f32(&wt),
                super::super::conv::host_f32(&b),
            );
            let want = reference(&xh, &wh, &bh, [n, c1, c2, h, w]);
            // the same steps as `forward`, with this path's transforms
            let nhwc = super::super::conv::host_f32(&x.permute([0, 2, 3, 1]).contiguous());
            let g = Geometry { n, h, w };
            let mut v = vec![0f32; P * g.tiles() * c1];
            run_input(input, &nhwc, g, c1, &mut v, threads);
            let vt = Tensor::from_slice(&v).view([P as i64, g.tiles() as i64, c1 as i64]);
            let m = super::super::conv::host_f32(&vt.bmm(&win.u));
            let mut out = vec![0f32; n * h * w * c2];
            run_output(output, &m, g, c2, &win.bias, &mut out, threads);
            let scale = want.iter().fold(0f64, |a, v| a.max(v.abs()));
            for b_ in 0..n {
                for o in 0..c2 {
                    for y in 0..h {
                        for xx in 0..w {
                            let got = out[((b_ * h + y) * w + xx) * c2 + o] as f64;
                            let r = want[((b_ * c2 + o) * h + y) * w + xx];
                            assert!(
                                (got - r).abs() <= 2e-5 * scale,
                                "{name} {n}x{c1}->{c2} {h}x{w} at ({b_},{o},{y},{xx}): {got} vs {r}"
                            );
                        }
                    }
                }
            }
            results.push(out);
        }
        results
    }

    #[test]
    fn every_path_matches_the_f64_reference_and_the_others_bit_for_bit() {
        // SAFETY: plain scalar code.
        let portable = unsafe { check_path("portable", portable::input, portable::output, 1) };
        let mut paths: Vec<(&str, InputFn, OutputFn)> = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            use crate::util::simd::{detected, Simd};
            if detected() >= Simd::Avx2 {
                paths.push(("avx2", avx2::input, avx2::output));
            }
            if detected() >= Simd::Avx512 {
                paths.push(("avx512", avx512::input, avx512::output));
            }
        }
        paths.push(("portable", portable::input, portable::output));
        for (name, input, output) in paths {
            // one thread and a team of three (parts that split batches and rows of tiles)
            for threads in [1, 3] {
                // SAFETY: the CPU has the level (checked above).
                let got = unsafe { check_path(name, input, output, threads) };
                assert_eq!(got, portable, "{name} on {threads} thread(s) and portable bits differ");
            }
        }
    }

    #[test]
    fn forward_matches_aten_in_every_memory_format_with_silu() {
        let _g = tch::no_grad_guard();
        tch::manual_seed(3);
        let x = Tensor::randn([2, 24, 11, 10], (Kind::Float, Device::Cpu));
        let wt = Tensor::randn([40, 24, 3, 3], (Kind::Float, Device::Cpu)) * 0.2;
        let b = Tensor::randn([40], (Kind::Float, Device::Cpu));
        let want = x.conv2d(&wt, Some(&b), [1, 1], [1, 1], [1, 1], 1).silu();
        let win = Winograd::new(&wt, Some(&b), true).expect("3x3 fp32 weights");
        for input in [
            x.shallow_clone(),
            super::super::conv::to_channels_last(&x),
            x.slice(1, 0, 24, 1),
        ] {
            let got = win.forward_on(&input, 1).expect("fp32 CPU input");
            assert_eq!(got.size(), want.size());
            let err = (&got - &want).abs().max().double_value(&[]);
            assert!(err < 1e-4, "max error {err}");
            assert_eq!(got.stride()[1], 1, "channels-last out");
        }
        assert!(
            win.forward_on(&x.to_kind(Kind::BFloat16), 1).is_none(),
            "bf16 is refused"
        );
        assert!(
            win.forward_on(&x, 2).is_none(),
            "small work on two threads goes to the direct form"
        );
        // enough work for two threads: the transforms split over libtorch's team
        let big = Tensor::randn([1, 24, 100, 120], (Kind::Float, Device::Cpu));
        let want = big.conv2d(&wt, Some(&b), [1, 1], [1, 1], [1, 1], 1).silu();
        let got = win.forward_on(&big, 2).expect("above the parallel threshold");
        assert!((&got - &want).abs().max().double_value(&[]) < 1e-4);
        assert!(
            win.forward_on(&x.slice(1, 0, 20, 1), 1).is_none(),
            "the wrong channel count is refused"
        );
        assert!(Winograd::new(&Tensor::zeros([4, 4, 1, 1], (Kind::Float, Device::Cpu)), None, false).is_none());
    }

    /// Set in the child process of [`held_to_avx2_layouts_and_model_take_winograd`].
    const CHILD: &str = "USVIEW_WINOGRAD_AVX2_CHILD";

    #[test]
    fn layouts_take_winograd_where_onednn_runs_below_avx512() {
        use super::super::conv::InferLayout;
        use super::super::onednn;
        let fp32 = InferLayout::channels_last(Kind::Float, Device::Cpu);
        let avx512 = onednn::profitable();
        assert_eq!(fp32.winograd, !avx512 && available(Kind::Float));
        if fp32.winograd {
            assert_eq!(
                fp32.prepacked,
                onednn::primitives(Kind::Float),
                "kept primitives beside Winograd"
            );
        }
        if avx512 {
            assert_eq!(fp32.prepacked, onednn::available(Kind::Float));
        }
        if std::env::var_os(CHILD).is_some() {
            assert!(!avx512 && fp32.winograd, "held to AVX2, fp32 takes Winograd");
        }
        assert!(
            !InferLayout::channels_last(Kind::BFloat16, Device::Cpu).winograd,
            "fp32 only"
        );
        assert!(!fp32.with_prepacking().winograd);
        assert_eq!(fp32.without_prepacking().winograd, available(Kind::Float));
        assert!(!fp32.without_prepacking().without_winograd().winograd);
    }

    /// With oneDNN, ATen and our kernels held to AVX2 (child processes: the caps are read once per
    /// process), an AVX-512 machine takes the layout an AVX2-only CPU takes, and the prepared
    /// model in it (Winograd beside the kept primitives) still matches the unfolded one.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn held_to_avx2_layouts_and_model_take_winograd() {
        if std::env::var_os(CHILD).is_some() || crate::util::simd::detected() < crate::util::simd::Simd::Avx2 {
            return;
        }
        for test in [
            "seg::winograd::tests::layouts_take_winograd_where_onednn_runs_below_avx512",
            "seg::model::tests::folded_inference_matches_the_trained_model_plain_and_srg",
        ] {
            crate::util::run_test_in_child(
                test,
                &[
                    ("ONEDNN_MAX_CPU_ISA", "AVX2"),
                    ("ATEN_CPU_CAPABILITY", "avx2"),
                    ("USVIEW_MAX_SIMD", "avx2"),
                    (CHILD, "1"),
                ],
                &["USVIEW_WINOGRAD"],
            );
        }
    }

    #[test]
    fn applies_only_to_dense_3x3_stride_1_fp32() {
        let spec = super::super::onednn::ConvSpec {
            stride: [1, 1],
            padding: [1, 1],
            groups: 1,
            silu: true,
        };
        let w = |c2: i64, c1: i64, k: i64, kind: Kind| Tensor::zeros([c2, c1, k, k], (kind, Device::Cpu));
        assert!(applies(&w(32, 32, 3, Kind::Float), &spec));
        assert!(!applies(&w(32, 32, 3, Kind::BFloat16), &spec));
        assert!(!applies(&w(32, 32, 1, Kind::Float), &spec));
        assert!(!applies(&w(8, 32, 3, Kind::Float), &spec), "too few output channels");
        assert!(!applies(
            &w(32, 32, 3, Kind::Float),
            &super::super::onednn::ConvSpec { stride: [2, 2], ..spec }
        ));
        assert!(!applies(
            &w(32, 1, 3, Kind::Float),
            &super::super::onednn::ConvSpec { groups: 32, ..spec }
        ));
    }
}
