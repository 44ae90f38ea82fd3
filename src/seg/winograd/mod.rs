//! Winograd F(4x4, 3x3) for the folded fp32 3x3 stride-1 convolutions, and a polyphase form
//! for the large stride-2 ones (inference only).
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
//!
//! The 3x3 stride-2 convolutions split by input parity into four stride-1 ones with 2x2, 2x1,
//! 1x2 and 1x1 taps, each in Winograd form: 81 products per 4x4 output tile against 144
//! ([`polyphase`], [`Form::Stride2`]). Their transforms cost about what the products save except
//! on the largest maps, so only outputs of [`STRIDE2_MIN_OUTPUT`] or more take it.
//!
//! A layer runs in passes of whole rows of tiles ([`PASS_BYTES`]): input transform into `V`, one
//! product per position into `M`, output transform (+ SiLU) into the NHWC result, with both
//! buffers' positions padded apart ([`position_stride`]).
use std::ops::Range;
use tch::{Device, Kind, Tensor};
use transforms::{InputFn, OutputFn};

use super::gemm;

#[macro_use]
mod tiles;
mod polyphase;
mod transforms;

/// Output tile edge (`m` of F(m x m, 3 x 3)).
const M: usize = 4;
/// Input tile edge, `m + r - 1`.
const T: usize = 6;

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

/// Whether a convolution of this geometry and dtype takes the Winograd path, and in which form:
/// 3x3, padding 1, stride 1 or (unless `USVIEW_WINOGRAD_STRIDE2=0`, read when a model is
/// prepared) 2, no groups, fp32 on the CPU, with at least [`MIN_CHANNELS`] channels in and out
/// (below that the transforms cost more than the products save; measured, docs/benchmarks.md).
pub(super) fn applies(weight: &Tensor, spec: &super::onednn::ConvSpec) -> Option<Form> {
    let size = weight.size();
    let dense = weight.device() == Device::Cpu
        && weight.kind() == Kind::Float
        && size.len() == 4
        && size[2] == 3
        && size[3] == 3
        && size[0] >= MIN_CHANNELS
        && size[1] >= MIN_CHANNELS
        && spec.padding == [1, 1]
        && spec.groups == 1;
    match spec.stride {
        _ if !dense => None,
        [1, 1] => Some(Form::Stride1),
        [2, 2] if stride2_enabled() => Some(Form::Stride2),
        _ => None,
    }
}

/// Whether stride-2 layers may take the polyphase form: unless `USVIEW_WINOGRAD_STRIDE2=0` (a
/// diagnostic switch, docs/seg.md, read when a model is prepared).
pub(super) fn stride2_enabled() -> bool {
    std::env::var("USVIEW_WINOGRAD_STRIDE2").map_or(true, |v| v.trim() != "0")
}

/// The two Winograd forms, by stride.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Form {
    /// F(4x4, 3x3): 36 products per 4x4 output tile against 144.
    Stride1,
    /// Polyphase F(4x4, 2x2) and its three smaller phases ([`polyphase`]): 81 against 144.
    Stride2,
}

impl Form {
    fn stride(self) -> usize {
        match self {
            Form::Stride1 => 1,
            Form::Stride2 => 2,
        }
    }

    /// Edge of the transformed tile (of one axis's positions).
    fn edge(self) -> usize {
        match self {
            Form::Stride1 => T,
            Form::Stride2 => polyphase::T2,
        }
    }

    fn positions(self) -> usize {
        self.edge() * self.edge()
    }

    /// One axis's filter transform `G` (`edge` x 3).
    fn filter_transform(self) -> &'static [[f64; 3]] {
        match self {
            Form::Stride1 => &G,
            Form::Stride2 => &polyphase::G2,
        }
    }

    /// The input and output transforms on the widest vector unit this CPU may use.
    fn kernels(self) -> (InputFn, OutputFn) {
        match self {
            Form::Stride1 => transforms::kernels(),
            Form::Stride2 => polyphase::kernels(),
        }
    }
}

/// Smallest output edge at which a stride-2 layer takes the polyphase form. Per layer, one
/// thread, an AMD EPYC Zen 5 held to AVX2 (session 35; transforms + products against the direct
/// form on our kernel): 64 channels 56x56 -> 28x28 0.53 against 0.59 ms, 16 -> 32 channels
/// 112x112 -> 56x56 0.35 against 0.38, but 128 channels 28x28 -> 14x14 0.62 against 0.61 and 64
/// channels 0.20 against 0.16: at a 14x14 output the 4x4 tiles overhang the map (16x16) and the
/// transforms cost what the products save.
pub(super) const STRIDE2_MIN_OUTPUT: usize = 28;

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
    /// Stride 1 (F(4x4, 3x3)) or 2 (polyphase, [`polyphase`]).
    form: Form,
    /// `G g G^T` for every position, packed for the products ([`gemm::Packed`]).
    u: gemm::Packed,
    /// `(c2,)`; zeros without a bias.
    bias: Vec<f32>,
    c1: usize,
    c2: usize,
    silu: bool,
}

impl Winograd {
    /// The transformed filters of `weight` (`[c2, c1, 3, 3]`, fp32, CPU) and its `bias`, for a
    /// convolution of this `form`'s stride.
    pub(super) fn new(form: Form, weight: &Tensor, bias: Option<&Tensor>, silu: bool) -> Option<Self> {
        let size = weight.size();
        if size.len() != 4 || size[2] != 3 || size[3] != 3 || weight.kind() != Kind::Float {
            return None;
        }
        let (c2, c1) = (size[0] as usize, size[1] as usize);
        let g = super::conv::host_f32(&weight.contiguous());
        let (gt, t) = (form.filter_transform(), form.edge());
        let positions = t * t;
        let mut u = vec![0f32; positions * c1 * c2];
        for o in 0..c2 {
            for i in 0..c1 {
                let k = &g[(o * c1 + i) * 9..(o * c1 + i + 1) * 9];
                // G k (t x 3), then (G k) G^T (t x t), in f64
                let gk: Vec<[f64; 3]> = gt
                    .iter()
                    .map(|ga| std::array::from_fn(|col| (0..3).map(|r| ga[r] * k[r * 3 + col] as f64).sum()))
                    .collect();
                for a in 0..t {
                    for b in 0..t {
                        let v: f64 = (0..3).map(|col| gk[a][col] * gt[b][col]).sum();
                        u[((a * t + b) * c1 + i) * c2 + o] = v as f32;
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
            form,
            u: gemm::Packed::new(&u, positions, c1, c2, None),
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
                px: self.c1,
                form: self.form,
            };
            if threads > 1 && geom.tiles() * self.c1 * self.c2 < PARALLEL_MIN_WORK {
                return None; // the caller's direct convolution is faster here (see the constant)
            }
            if self.form == Form::Stride2 && geom.ho().min(geom.wo()) < STRIDE2_MIN_OUTPUT {
                return None; // see the constant
            }
        }
        self.in_passes(x, threads, PASS_BYTES)
    }

    /// [`Self::forward_on`] in passes that fill at most `pass_bytes` of `V` and `M` each
    /// ([`PASS_BYTES`]).
    fn in_passes(&self, x: &Tensor, threads: usize, pass_bytes: usize) -> Option<Tensor> {
        let nhwc = super::nhwc::nhwc_input(x, self.c1)?;
        let ([n, h, w], input) = (nhwc.dims, nhwc.data());
        let geom = Geometry {
            n,
            h,
            w,
            px: nhwc.px(),
            form: self.form,
        };
        let (ho, wo, positions) = (geom.ho(), geom.wo(), self.form.positions());
        let (bands, tx) = (n * geom.tiles_y(), geom.tiles_x());
        let per_pass = bands_per_pass(pass_bytes, tx, positions, self.c1 + self.c2).min(bands);
        let (sv, sm) = (
            position_stride(per_pass * tx, self.c1),
            position_stride(per_pass * tx, self.c2),
        );
        let v = Tensor::empty([(positions * sv) as i64], (Kind::Float, Device::Cpu));
        let m = Tensor::empty([(positions * sm) as i64], (Kind::Float, Device::Cpu));
        // SAFETY: `v` and `m` were just allocated, contiguous, of these lengths; nothing else
        // sees them.
        let (v_host, m_host) = unsafe {
            (
                std::slice::from_raw_parts_mut(v.data_ptr() as *mut f32, positions * sv),
                std::slice::from_raw_parts_mut(m.data_ptr() as *mut f32, positions * sm),
            )
        };
        let out = Tensor::empty(
            [n as i64, ho as i64, wo as i64, self.c2 as i64],
            (Kind::Float, Device::Cpu),
        );
        // SAFETY: `out` was just allocated, contiguous, n ho wo c2 floats, and no other view of it
        // exists yet.
        let out_host = unsafe { std::slice::from_raw_parts_mut(out.data_ptr() as *mut f32, n * ho * wo * self.c2) };
        let (input_kernel, output_kernel) = self.form.kernels();
        let kernel = gemm::Kernel::for_this_cpu();
        for first in (0..bands).step_by(per_pass) {
            let pass = first..(first + per_pass).min(bands);
            let tiles = pass.start * tx..pass.end * tx;
            let (vs, ms) = (
                Slots {
                    first: tiles.start,
                    stride: sv,
                },
                Slots {
                    first: tiles.start,
                    stride: sm,
                },
            );
            // SAFETY: the kernels are the level this CPU runs (`kernels`, `for_this_cpu`); the
            // buffers hold `positions` strides of at least `per_pass tx` slots (`position_stride`).
            unsafe {
                run_input(input_kernel, input, geom, self.c1, v_host, vs, tiles.clone(), threads);
                run_products(kernel, (v_host, sv), &self.u, (m_host, sm), tiles.len(), threads);
                run_output(
                    output_kernel,
                    (m_host, ms),
                    geom,
                    self.c2,
                    &self.bias,
                    out_host,
                    pass,
                    self.silu,
                    threads,
                );
            }
        }
        Some(out.permute([0, 3, 1, 2]))
    }
}

/// Batch, input size, input layout and form (so the stride) of one call (3x3, padding 1).
#[derive(Debug, Clone, Copy)]
struct Geometry {
    n: usize,
    h: usize,
    w: usize,
    /// Floats from one input pixel to the next (NHWC; more than the channels where the input is
    /// a slice of a wider map's channels, `nhwc::nhwc_input`).
    px: usize,
    form: Form,
}

impl Geometry {
    /// Output rows.
    fn ho(&self) -> usize {
        (self.h - 1) / self.form.stride() + 1
    }
    /// Output columns.
    fn wo(&self) -> usize {
        (self.w - 1) / self.form.stride() + 1
    }
    fn tiles_y(&self) -> usize {
        self.ho().div_ceil(M)
    }
    fn tiles_x(&self) -> usize {
        self.wo().div_ceil(M)
    }
    fn tiles(&self) -> usize {
        self.n * self.tiles_y() * self.tiles_x()
    }
}

/// Where one tile sits: its slot in the pass's `V` and `M` and the top-left pixel of its 4x4
/// output block.
#[derive(Clone, Copy)]
struct TileAt {
    slot: usize,
    y0: usize,
    x0: usize,
}

/// Where a pass keeps its tiles in `V` (or `M`): tile `t` of the batch in slot `t - first`, and
/// position `p` of every slot `p stride` floats into the buffer.
#[derive(Clone, Copy, Debug)]
struct Slots {
    first: usize,
    stride: usize,
}

/// The tiles `tiles` of the batch (tiles in order over images, rows and columns), each with its
/// image, slotted from `first`.
fn tiles_of(g: Geometry, first: usize, tiles: Range<usize>) -> impl Iterator<Item = (usize, TileAt)> {
    let (ty, tx) = (g.tiles_y(), g.tiles_x());
    tiles.map(move |t| {
        let (b, r) = (t / (ty * tx), t % (ty * tx));
        (
            b,
            TileAt {
                slot: t - first,
                y0: M * (r / tx),
                x0: M * (r % tx),
            },
        )
    })
}

/// Bytes of `V` and `M` one pass may fill: a layer's tiles are transformed, multiplied and
/// transformed back in passes of whole rows of tiles that keep both buffers within this (the L2
/// of a Zen 3 core), so that the products read `V` and the output transform reads `M` from L2
/// rather than from L3 (each pass reads the packed filters `U` once more in exchange). Only the
/// largest maps take more than one pass (64 channels at 56x56: four). The whole frame,
/// interleaved in one process on an AMD EPYC Zen 5 held to AVX2 (session 35): 0.98 of the time
/// with one pass per layer (docs/benchmarks.md, "Winograd in passes").
const PASS_BYTES: usize = 512 * 1024;

/// Fewest tiles a pass takes, whatever [`PASS_BYTES`] says: four of the kernel's row blocks
/// ([`gemm::MR`]). Below it the products run short blocks at a fraction of the kernel's peak
/// (the stride-2 form's 56x56 -> 28x28 layer of 64 channels, one row of 7 tiles per pass: 37
/// against 44 GFLOP/s).
const MIN_PASS_TILES: usize = 4 * gemm::MR;

/// Rows of `tiles_x` tiles per pass that fill at most `pass_bytes` of `V` and `M`
/// ([`PASS_BYTES`]) at `positions` per tile and `channels` (`c1 + c2`), and hold at least
/// [`MIN_PASS_TILES`].
fn bands_per_pass(pass_bytes: usize, tiles_x: usize, positions: usize, channels: usize) -> usize {
    (pass_bytes / (tiles_x * positions * channels * 4)).max(MIN_PASS_TILES.div_ceil(tiles_x))
}

/// The position stride (floats) of a buffer of `slots` tiles of `c` channels: at least
/// `slots c`, padded to an odd multiple of 16 floats (64 bytes), so that the 36 positions a
/// transform writes or reads for one tile fall in 36 different sets of the L1 cache. Unpadded,
/// a 14x14 map of 128 channels (16 tiles, 8 KiB a position) put all 36 in one set.
fn position_stride(slots: usize, c: usize) -> usize {
    let n = (slots * c).next_multiple_of(16);
    if (n / 16).is_multiple_of(2) {
        n + 16
    } else {
        n
    }
}

/// The input transform of the tiles `tiles` into their slots of `v`, split over `threads` of
/// libtorch's OpenMP team.
///
/// # Safety
/// `kernel` runs on this CPU (from [`kernels`], or a level the caller checked).
#[allow(clippy::too_many_arguments)]
unsafe fn run_input(
    kernel: InputFn,
    input: &[f32],
    g: Geometry,
    c: usize,
    v: &mut [f32],
    slots: Slots,
    tiles: Range<usize>,
    threads: usize,
) {
    assert!(
        g.px >= c
            && input.len() == (g.n * g.h * g.w - 1) * g.px + c
            && tiles.start >= slots.first
            && tiles.end <= g.tiles()
            && slots.stride >= (tiles.end - slots.first) * c
            && v.len() >= g.form.positions() * slots.stride,
        "buffer sizes"
    );
    let v = crate::util::omp::SharedMut(v.as_mut_ptr());
    let start = tiles.start;
    // SAFETY: sizes checked above; the parts write disjoint slots of `v`.
    crate::util::omp::parallel_for(tiles.len(), threads, &|part| unsafe {
        kernel(input, g, c, v.get(), slots, start + part.start..start + part.end)
    });
}

/// The output transform (+ SiLU where `silu`) of the bands `bands` (rows of tiles over the batch),
/// read from their slots of `m`, split over `threads` of libtorch's OpenMP team by band: a band
/// writes four whole rows of pixels, which the SiLU then runs over while they are in cache, on
/// the same thread.
///
/// # Safety
/// As [`run_input`].
#[allow(clippy::too_many_arguments)]
unsafe fn run_output(
    kernel: OutputFn,
    (m, slots): (&[f32], Slots),
    g: Geometry,
    c: usize,
    bias: &[f32],
    out: &mut [f32],
    bands: Range<usize>,
    silu: bool,
    threads: usize,
) {
    let (ty, tx) = (g.tiles_y(), g.tiles_x());
    assert!(
        bands.end <= g.n * ty
            && bands.start * tx >= slots.first
            && slots.stride >= (bands.end * tx - slots.first) * c
            && m.len() >= g.form.positions() * slots.stride
            && bias.len() == c
            && out.len() == g.n * g.ho() * g.wo() * c,
        "buffer sizes"
    );
    let out = crate::util::omp::SharedMut(out.as_mut_ptr());
    let start = bands.start;
    // SAFETY: sizes checked above; each band writes the pixels of its own tiles, rows
    // y0..y1 of its image, and nothing else touches them.
    crate::util::omp::parallel_for(bands.len(), threads, &|part| unsafe {
        for band in start + part.start..start + part.end {
            kernel(m, g, c, bias, out.get(), slots, band * tx..(band + 1) * tx);
            if silu {
                let (b, y0, ho, wo) = (band / ty, M * (band % ty), g.ho(), g.wo());
                let y1 = (y0 + M).min(ho);
                let start = (b * ho + y0) * wo * c;
                super::act::silu_slice(std::slice::from_raw_parts_mut(out.get().add(start), (y1 - y0) * wo * c));
            }
        }
    });
}

/// `m[p] = v[p] u[p]` for every position `p` over the first `tiles` slots (`v` position `p` at
/// `p sv` floats, its slots `c1` floats apart; `m` at `p sm`, `c2` apart), split over `threads`
/// of libtorch's OpenMP team by position and block of tiles.
///
/// # Safety
/// `kernel` runs on this CPU.
unsafe fn run_products(
    kernel: gemm::Kernel,
    (v, sv): (&[f32], usize),
    u: &gemm::Packed,
    (m, sm): (&mut [f32], usize),
    tiles: usize,
    threads: usize,
) {
    let (c1, c2, positions) = (u.k(), u.c2(), u.groups());
    assert!(
        sv >= tiles * c1 && sm >= tiles * c2 && v.len() >= positions * sv && m.len() >= positions * sm,
        "buffer sizes"
    );
    let tb = gemm::block_rows(c1);
    let blocks = tiles.div_ceil(tb);
    let (v, m) = (v.as_ptr() as usize, crate::util::omp::SharedMut(m.as_mut_ptr()));
    // SAFETY: sizes checked above; each item reads its position's rows of `v` and writes its own
    // position's rows of its own block of `m`.
    crate::util::omp::parallel_for(positions * blocks, threads, &|items| {
        for item in items {
            let (p, b) = (item / blocks, item % blocks);
            let (t0, t1) = (b * tb, ((b + 1) * tb).min(tiles));
            unsafe {
                let a = (v as *const f32).add(p * sv + t0 * c1);
                let c = m.get().add(p * sm + t0 * c2);
                gemm::sweep(
                    kernel,
                    u,
                    p,
                    |r| a.add(r * c1),
                    &[0],
                    t1 - t0,
                    (c, c2),
                    false,
                    gemm::Order::RowBlocks,
                );
            }
        }
    });
}

#[cfg(test)]
mod tests;
