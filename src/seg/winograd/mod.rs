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
//! 36 products run on our own kernel ([`gemm`]). The points are 0, +-1, +-2 and infinity; in fp32 the result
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
use transforms::{InputFn, OutputFn};

use super::gemm;

mod transforms;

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
    /// `G g G^T` for every position, packed for the products ([`gemm::Packed`]).
    u: gemm::Packed,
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
        Some(Self {
            u: gemm::Packed::new(&u, P, c1, c2, None),
            bias,
            c1,
            c2,
            silu,
        })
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
        if size.len() == 4 && size.iter().all(|&d| d > 0) {
            let geom = Geometry {
                n: size[0] as usize,
                h: size[2] as usize,
                w: size[3] as usize,
            };
            if threads > 1 && geom.tiles() * self.c1 * self.c2 < PARALLEL_MIN_WORK {
                return None; // the caller's direct convolution is faster here (see the constant)
            }
        }
        let nhwc = super::nhwc::nhwc_input(x, self.c1)?;
        let ([n, h, w], input) = (nhwc.dims, nhwc.data());
        let geom = Geometry { n, h, w };
        let tiles = geom.tiles();
        let v = Tensor::empty([P as i64, tiles as i64, self.c1 as i64], (Kind::Float, Device::Cpu));
        // SAFETY: `v` was just allocated, contiguous, 36 tiles c1 floats; nothing else sees it.
        let v_host = unsafe { std::slice::from_raw_parts_mut(v.data_ptr() as *mut f32, P * tiles * self.c1) };
        let (input_kernel, output_kernel) = transforms::kernels();
        // SAFETY: the kernels are the level this CPU runs (`kernels`).
        unsafe { run_input(input_kernel, input, geom, self.c1, v_host, threads) };
        let m = Tensor::empty([P as i64, tiles as i64, self.c2 as i64], (Kind::Float, Device::Cpu));
        // SAFETY: `m` was just allocated, contiguous, 36 tiles c2 floats; nothing else sees it.
        let m_host = unsafe { std::slice::from_raw_parts_mut(m.data_ptr() as *mut f32, P * tiles * self.c2) };
        // SAFETY: the kernel is the level this CPU runs (`Kernel::for_this_cpu`).
        unsafe { run_products(gemm::Kernel::for_this_cpu(), v_host, &self.u, m_host, tiles, threads) };
        drop(v);
        let out = Tensor::empty(
            [n as i64, h as i64, w as i64, self.c2 as i64],
            (Kind::Float, Device::Cpu),
        );
        // SAFETY: `out` was just allocated, contiguous, n h w c2 floats, and no other view of it
        // exists yet.
        let out_host = unsafe { std::slice::from_raw_parts_mut(out.data_ptr() as *mut f32, n * h * w * self.c2) };
        // SAFETY: as above.
        unsafe {
            run_output(
                output_kernel,
                m_host,
                geom,
                self.c2,
                &self.bias,
                out_host,
                self.silu,
                threads,
            )
        };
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

/// The output transform of every tile (+ SiLU where `silu`), split over `threads` of libtorch's
/// OpenMP team by band of tiles: a band (one row of tiles) writes four whole rows of pixels, which
/// the SiLU then runs over while they are in cache, on the same thread.
///
/// # Safety
/// As [`run_input`].
#[allow(clippy::too_many_arguments)]
unsafe fn run_output(
    kernel: OutputFn,
    m: &[f32],
    g: Geometry,
    c: usize,
    bias: &[f32],
    out: &mut [f32],
    silu: bool,
    threads: usize,
) {
    assert!(
        m.len() == P * g.tiles() * c && bias.len() == c && out.len() == g.n * g.h * g.w * c,
        "buffer sizes"
    );
    let (ty, tx) = (g.tiles_y(), g.tiles_x());
    let out = super::omp::SharedMut(out.as_mut_ptr());
    // SAFETY: sizes checked above; each band writes the pixels of its own tiles, rows
    // y0..y1 of its image, and nothing else touches them.
    super::omp::parallel_for(g.n * ty, threads, &|bands| unsafe {
        for band in bands {
            kernel(m, g, c, bias, out.get(), band * tx..(band + 1) * tx);
            if silu {
                let (b, y0) = (band / ty, M * (band % ty));
                let y1 = (y0 + M).min(g.h);
                let start = (b * g.h + y0) * g.w * c;
                super::act::silu_slice(std::slice::from_raw_parts_mut(
                    out.get().add(start),
                    (y1 - y0) * g.w * c,
                ));
            }
        }
    });
}

/// `m[p] = v[p] u[p]` for every position `p` (`v` `(36, tiles, c1)`, `m` `(36, tiles, c2)`), split
/// over `threads` of libtorch's OpenMP team by position and block of tiles.
///
/// # Safety
/// `kernel` runs on this CPU.
unsafe fn run_products(kernel: gemm::Kernel, v: &[f32], u: &gemm::Packed, m: &mut [f32], tiles: usize, threads: usize) {
    let (c1, c2) = (u.k(), u.c2());
    assert!(v.len() == P * tiles * c1 && m.len() == P * tiles * c2, "buffer sizes");
    let tb = gemm::block_rows(c1);
    let blocks = tiles.div_ceil(tb);
    let (v, m) = (v.as_ptr() as usize, super::omp::SharedMut(m.as_mut_ptr()));
    // SAFETY: sizes checked above; each item reads its position's rows of `v` and writes its own
    // position's rows of its own block of `m`.
    super::omp::parallel_for(P * blocks, threads, &|items| {
        for item in items {
            let (p, b) = (item / blocks, item % blocks);
            let (t0, t1) = (b * tb, ((b + 1) * tb).min(tiles));
            unsafe {
                let a = (v as *const f32).add((p * tiles + t0) * c1);
                let c = m.get().add((p * tiles + t0) * c2);
                gemm::sweep(kernel, u, p, |r| a.add(r * c1), &[0], t1 - t0, c, c2, false);
            }
        }
    });
}

#[cfg(test)]
mod tests;
