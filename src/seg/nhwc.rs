//! Folded fp32 convolutions (+ SiLU) on our own product kernel (`src/seg/gemm.rs`), NHWC in and
//! out, for inference on CPUs where oneDNN runs below AVX-512.
//!
//! Taken for the dense 1x1 stride-1 convolutions and the 3x3 stride-1 and stride-2 ones with
//! padding 1 ([`applies`]); the 3x3 stride-1 ones with 16 or more channels each way take the
//! Winograd form first (`src/seg/winograd/`). In NHWC a 1x1 convolution is one product
//! `(pixels x c1) (c1 x c2)`; a 3x3 one reads, for each output pixel, nine runs of `c1` input
//! floats at fixed offsets in a zero-padded copy of the input, which the kernel takes as nine
//! taps, so nothing is unrolled (no im2col). The bias starts the sums and the SiLU runs on each
//! block of outputs while it is still in cache.
//!
//! Why: the kernel was already there for the Winograd products, and per layer it ran these
//! convolutions in 0.83-1.07x the time of oneDNN's kept AVX2 primitives, which also run near the
//! FMA peak; the whole fp32 frame was 5-7 % faster at one thread (an AMD EPYC Zen 5 held to AVX2,
//! session 33, docs/benchmarks.md).
use super::gemm::{self, Packed};
use super::onednn::ConvSpec;
use tch::{Device, Kind, Tensor};

/// Whether `USVIEW_NHWC=0` leaves these convolutions to oneDNN (a diagnostic switch, docs/seg.md,
/// read when a model is prepared).
pub(super) fn enabled() -> bool {
    std::env::var("USVIEW_NHWC").map_or(true, |v| v.trim() != "0")
}

/// Fewest output channels taken: one panel of the kernel (a narrower layer would compute zeros).
const MIN_OUT_CHANNELS: i64 = gemm::NR as i64;

/// Fewest input channels of a 3x3 convolution taken. Below it each tap's run of inputs is too
/// short for the kernel's loop: the 3-channel stem ran 1.2-1.3x slower than oneDNN's (an AMD EPYC
/// Zen 5 held to AVX2, session 33).
const MIN_IN_CHANNELS_3X3: i64 = 16;

/// Whether a convolution of this weight and geometry takes this path: fp32 on the CPU, no
/// groups, at least [`MIN_OUT_CHANNELS`] out, and 1x1 stride 1 without padding or 3x3 stride 1 or
/// 2 with padding 1 and at least [`MIN_IN_CHANNELS_3X3`] in.
pub(super) fn applies(weight: &Tensor, spec: &ConvSpec) -> bool {
    let size = weight.size();
    let shape = match size[..] {
        [c2, _, 1, 1] => c2 >= MIN_OUT_CHANNELS && spec.stride == [1, 1] && spec.padding == [0, 0],
        [c2, c1, 3, 3] => {
            c2 >= MIN_OUT_CHANNELS
                && c1 >= MIN_IN_CHANNELS_3X3
                && (spec.stride == [1, 1] || spec.stride == [2, 2])
                && spec.padding == [1, 1]
        }
        _ => false,
    };
    shape && spec.groups == 1 && weight.device() == Device::Cpu && weight.kind() == Kind::Float
}

/// A folded convolution (+ SiLU) on the product kernel.
#[derive(Debug)]
pub(super) struct NhwcConv {
    /// `(taps c1, c2)`: row `t c1 + i` holds input channel `i` of tap `t` (`ky 3 + kx`).
    u: Packed,
    c1: usize,
    /// 1 or 3.
    k: usize,
    stride: usize,
    silu: bool,
}

impl NhwcConv {
    /// The packed weights (`[c2, c1, k, k]`, fp32, CPU) and bias; `None` where [`applies`] does not.
    pub(super) fn new(weight: &Tensor, bias: Option<&Tensor>, spec: &ConvSpec) -> Option<Self> {
        if !applies(weight, spec) {
            return None;
        }
        let size = weight.size();
        let (c2, c1, k) = (size[0] as usize, size[1] as usize, size[2] as usize);
        // [c2, c1, ky, kx] -> [ky, kx, c1, c2]
        let w = super::conv::host_f32(&weight.permute([2, 3, 1, 0]));
        let bias = bias.map(super::conv::host_f32);
        if bias.as_ref().is_some_and(|b| b.len() != c2) {
            return None;
        }
        Some(Self {
            u: Packed::new(&w, 1, k * k * c1, c2, bias.as_deref()),
            c1,
            k,
            stride: spec.stride[0] as usize,
            silu: spec.silu,
        })
    }

    /// `conv(x) (+ SiLU)` for an fp32 CPU input `(B, c1, H, W)` in any memory format, the result
    /// channels-last, on libtorch's intra-op threads; `None` for another dtype, device or channel
    /// count.
    pub(super) fn forward(&self, x: &Tensor) -> Option<Tensor> {
        self.forward_on(x, tch::get_num_threads().max(1) as usize)
    }

    /// [`Self::forward`] on `threads` threads.
    fn forward_on(&self, x: &Tensor, threads: usize) -> Option<Tensor> {
        let nhwc = nhwc_input(x, self.c1)?;
        let ([n, h, w], input, px) = (nhwc.dims, nhwc.data(), nhwc.px());
        let (c1, c2) = (self.c1, self.u.c2());
        let (ho, wo) = if self.k == 1 {
            (h, w)
        } else {
            ((h - 1) / self.stride + 1, (w - 1) / self.stride + 1)
        };
        let out = Tensor::empty([n as i64, ho as i64, wo as i64, c2 as i64], (Kind::Float, Device::Cpu));
        // SAFETY: `out` was just allocated, contiguous, n ho wo c2 floats; nothing else sees it.
        let out_host = unsafe { std::slice::from_raw_parts_mut(out.data_ptr() as *mut f32, n * ho * wo * c2) };
        let kernel = gemm::Kernel::for_this_cpu();
        if self.k == 1 {
            // one product over all pixels, in blocks that fit L1
            let pixels = n * h * w;
            gemm::matmul(kernel, &self.u, (input, px), pixels, out_host, self.silu, threads);
        } else {
            let padded = pad1(input, px, [n, h, w], c1);
            // SAFETY: as above, for `spatial`.
            unsafe { self.spatial(kernel, &padded, [n, h + 2, w + 2], [ho, wo], out_host, threads) };
        }
        Some(out.permute([0, 3, 1, 2]))
    }

    /// The 3x3 convolution over the zero-padded input `(n, hp, wp, c1)`: nine taps, one product
    /// over the output pixels in the loop order [`gemm::product`] picks.
    ///
    /// # Safety
    /// `kernel` runs on this CPU.
    unsafe fn spatial(
        &self,
        kernel: gemm::Kernel,
        padded: &[f32],
        [n, hp, wp]: [usize; 3],
        [ho, wo]: [usize; 2],
        out: &mut [f32],
        threads: usize,
    ) {
        let (c1, c2, s) = (self.c1, self.u.c2(), self.stride);
        assert!(
            padded.len() == n * hp * wp * c1 && out.len() == n * ho * wo * c2,
            "buffer sizes"
        );
        assert!(
            (ho - 1) * s + 3 <= hp && (wo - 1) * s + 3 <= wp,
            "the taps stay inside the padding"
        );
        let taps: [usize; 9] = std::array::from_fn(|t| ((t / 3) * wp + t % 3) * c1);
        // output pixels in order over images, rows and columns; the top-left input of pixel p is
        // padded (b, y s, x s)
        let a_of = |p: usize| {
            let (b, y, x) = (p / (ho * wo), (p / wo) % ho, p % wo);
            padded.as_ptr().wrapping_add(((b * hp + y * s) * wp + x * s) * c1)
        };
        let sizes = (padded.len() * 4, gemm::block_rows(c1));
        // SAFETY: the taps of every output pixel stay inside its padded image (checked above);
        // `out` holds every output pixel's c2 floats and is borrowed mutably.
        unsafe {
            gemm::product(
                kernel,
                &self.u,
                &a_of,
                &taps,
                n * ho * wo,
                sizes,
                out.as_mut_ptr(),
                self.silu,
                threads,
            );
        }
    }
}

/// A 2x2 stride-2 transposed convolution (the mask prototypes' upsampling, `Proto`) on the
/// product kernel: each input pixel gives its own 2x2 block of output pixels, one product per
/// position `(dy, dx)` of the block, written straight into the interleaved NHWC output (rows of
/// one image row at an output stride of two pixels). For 64 channels at 28x28 it took 0.34-0.40 ms
/// against libtorch's 0.47-0.51 ms (one thread, an AMD EPYC Zen 5 held to AVX2, session 34).
#[derive(Debug)]
pub(super) struct NhwcUpsample2x2 {
    /// Four groups (`dy 2 + dx`) of `(c1, c2)`.
    u: Packed,
    c1: usize,
}

impl NhwcUpsample2x2 {
    /// From a transposed convolution's weight `[c1, c2, 2, 2]` (PyTorch's layout: input channels
    /// first) and bias, fp32 on the CPU, with at least [`MIN_OUT_CHANNELS`] out; `None` otherwise.
    /// The caller checks stride 2, no padding, no groups.
    pub(super) fn new(weight: &Tensor, bias: Option<&Tensor>) -> Option<Self> {
        let size = weight.size();
        let [c1, c2, 2, 2] = size[..] else {
            return None;
        };
        if c2 < MIN_OUT_CHANNELS || weight.device() != Device::Cpu || weight.kind() != Kind::Float {
            return None;
        }
        let (c1, c2) = (c1 as usize, c2 as usize);
        // [c1, c2, dy, dx] -> [dy, dx, c1, c2]
        let w = super::conv::host_f32(&weight.permute([2, 3, 0, 1]));
        let bias = bias.map(super::conv::host_f32);
        if bias.as_ref().is_some_and(|b| b.len() != c2) {
            return None;
        }
        Some(Self {
            u: Packed::new(&w, 4, c1, c2, bias.as_deref()),
            c1,
        })
    }

    /// The transposed convolution of an fp32 CPU input `(B, c1, H, W)` in any memory format:
    /// `(B, c2, 2H, 2W)` channels-last, on libtorch's intra-op threads; `None` for another dtype,
    /// device or channel count.
    pub(super) fn forward(&self, x: &Tensor) -> Option<Tensor> {
        self.forward_on(x, tch::get_num_threads().max(1) as usize)
    }

    fn forward_on(&self, x: &Tensor, threads: usize) -> Option<Tensor> {
        let nhwc = nhwc_input(x, self.c1)?;
        let ([n, h, w], input, px) = (nhwc.dims, nhwc.data(), nhwc.px());
        let c2 = self.u.c2();
        let out = Tensor::empty(
            [n as i64, 2 * h as i64, 2 * w as i64, c2 as i64],
            (Kind::Float, Device::Cpu),
        );
        let out_ptr = crate::util::omp::SharedMut(out.data_ptr() as *mut f32);
        let kernel = gemm::Kernel::for_this_cpu();
        // one input row (b, y) per item: it writes output rows 2y and 2y + 1 of image b
        crate::util::omp::parallel_for(n * h, threads, &|rows| {
            for row in rows {
                let a = input[row * w * px..].as_ptr();
                for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let (b, y) = (row / h, row % h);
                    let start = ((b * 2 * h + 2 * y + dy) * 2 * w + dx) * c2;
                    // SAFETY: input row `row` holds w pixels `px` apart; output pixel (2y + dy, 2x + dx)
                    // of image b is at start + x 2 c2, inside the freshly allocated `out`; the
                    // items write disjoint output rows; `kernel` runs on this CPU.
                    unsafe {
                        let c = out_ptr.get().add(start);
                        gemm::sweep(
                            kernel,
                            &self.u,
                            dy * 2 + dx,
                            |r| a.add(r * px),
                            &[0],
                            w,
                            (c, 2 * c2),
                            true,
                            gemm::Order::RowBlocks,
                        );
                    }
                }
            }
        });
        Some(out.permute([0, 3, 1, 2]))
    }
}

/// An input our kernels accept ([`nhwc_input`]): an NHWC fp32 CPU tensor whose `B H W` pixels
/// start [`NhwcInput::px`] floats apart, each its `c` channels in a row, and its `[B, H, W]`.
pub(super) struct NhwcInput {
    tensor: Tensor,
    pub(super) dims: [usize; 3],
    c: usize,
    px: usize,
}

impl NhwcInput {
    /// From the first pixel's first channel to the last one's last: pixel `p`, channel `i` at
    /// `p px + i`. Between pixels lie other tensors' channels where `px > c`: read only those
    /// of each pixel.
    pub(super) fn data(&self) -> &[f32] {
        let [n, h, w] = self.dims;
        // SAFETY: the `B H W` pixels of `tensor`, an fp32 CPU tensor, start `px` floats apart
        // from its data pointer and hold `c` adjacent floats each (`nhwc_input`), so the span is
        // inside its storage; it lives as long as `self`, and no one writes it meanwhile (the
        // floats of other tensors between pixels are only never read through this slice).
        unsafe { std::slice::from_raw_parts(self.tensor.data_ptr() as *const f32, (n * h * w - 1) * self.px + self.c) }
    }

    /// Floats from one pixel to the next: the channels where the input was contiguous NHWC.
    pub(super) fn px(&self) -> usize {
        self.px
    }
}

/// `x` `(B, c1, H, W)` as NHWC fp32 on the CPU with its pixels evenly spaced and its `[B, H, W]`:
/// a view where `x` is channels-last already, also where it is a slice of a wider channels-last
/// map's channels (a `chunk` or `split`, as the C3k2 blocks take), else a contiguous NHWC copy;
/// `None` for another device, dtype, rank or channel count, and for an empty tensor (nothing to
/// compute: the caller's convolution gives the empty result). The one check of what our kernels
/// accept, here and in the Winograd layers. The slices saved 11 copies (0.53 MB) a frame of
/// SRG-YOLO11n-seg at 224 px.
pub(super) fn nhwc_input(x: &Tensor, c1: usize) -> Option<NhwcInput> {
    let size = x.size();
    if x.device() != Device::Cpu || x.kind() != Kind::Float || size.len() != 4 || size[1] as usize != c1 {
        return None;
    }
    let (n, h, w) = (size[0] as usize, size[2] as usize, size[3] as usize);
    if n == 0 || h == 0 || w == 0 {
        return None;
    }
    let view = x.permute([0, 2, 3, 1]);
    let px = evenly_spaced_pixels(&view.size(), &view.stride());
    let (tensor, px) = match px {
        Some(px) => (view, px),
        None => (view.contiguous(), c1),
    };
    Some(NhwcInput {
        tensor,
        dims: [n, h, w],
        c: c1,
        px,
    })
}

/// The pixel stride (floats) of an NHWC view of `size` and `stride` whose channels are adjacent
/// and whose pixels lie at one stride of at least the channels, so that pixel `p` of the flattened
/// `B H W` starts at `p stride`; `None` for any other layout. Size-one dimensions take any stride.
fn evenly_spaced_pixels(size: &[i64], stride: &[i64]) -> Option<usize> {
    let [n, h, w, c] = size[..] else { return None };
    let [sn, sh, sw, sc] = stride[..] else { return None };
    let px = if w > 1 {
        sw
    } else if h > 1 {
        sh
    } else {
        sn.max(c)
    };
    let ok = (sc == 1 || c == 1)
        && px >= c
        && (w == 1 || sw == px)
        && (h == 1 || sh == w * px)
        && (n == 1 || sn == h * w * px);
    ok.then_some(px as usize)
}

/// The NHWC `input` `(n, h, w, c)`, its pixels `px` floats apart ([`NhwcInput::data`]), with a
/// border of one zero pixel, contiguous: `(n, h + 2, w + 2, c)`. Each float is written once (the
/// zero border only, not the whole buffer first).
fn pad1(input: &[f32], px: usize, [n, h, w]: [usize; 3], c: usize) -> Vec<f32> {
    let (hp, wp) = (h + 2, w + 2);
    let mut out = Vec::with_capacity(n * hp * wp * c);
    let zeros = |out: &mut Vec<f32>, k: usize| out.extend(std::iter::repeat_n(0f32, k));
    for b in 0..n {
        zeros(&mut out, wp * c);
        for y in 0..h {
            zeros(&mut out, c);
            let row = (b * h + y) * w;
            if px == c {
                out.extend_from_slice(&input[row * c..(row + w) * c]);
            } else {
                for p in row..row + w {
                    out.extend_from_slice(&input[p * px..p * px + c]);
                }
            }
            zeros(&mut out, c);
        }
        zeros(&mut out, wp * c);
    }
    debug_assert_eq!(out.len(), n * hp * wp * c);
    out
}

/// `x` `(B, c, H, W)` as the channels `5..5 + c` of a channels-last map of `c + 10` (other
/// values around it): the layout of a `chunk` of a wider map, which [`nhwc_input`] takes as it is.
#[cfg(test)]
pub(super) fn channels_of_a_wider_map(x: &Tensor) -> Tensor {
    let size = x.size();
    let around = Tensor::randn([size[0], 5, size[2], size[3]], (Kind::Float, Device::Cpu));
    let wide = super::conv::to_channels_last(&Tensor::cat(&[&around, x, &around], 1));
    wide.narrow(1, 5, size[1])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Channel slices of channels-last maps are taken as they are (pixels `c + 10` apart), other
    /// layouts copied to contiguous NHWC; the pixel spacing rule on its own, size-one dimensions
    /// included.
    #[test]
    fn inputs_are_views_where_the_pixels_are_evenly_spaced() {
        let x = Tensor::randn([2, 6, 3, 4], (Kind::Float, Device::Cpu));
        let slice = channels_of_a_wider_map(&x);
        let input = nhwc_input(&slice, 6).expect("fp32 CPU input");
        assert_eq!((input.px(), input.data().len()), (16, (2 * 3 * 4 - 1) * 16 + 6));
        assert_eq!(
            input.data()[16 * 5 + 2],
            x.double_value(&[0, 2, 1, 1]) as f32,
            "pixel (0, 1, 1)"
        );
        for copied in [x.shallow_clone(), x.narrow(3, 1, 3)] {
            let input = nhwc_input(&copied, 6).expect("fp32 CPU input");
            assert_eq!(input.px(), 6, "{:?} is copied", copied.stride());
        }
        assert_eq!(evenly_spaced_pixels(&[2, 3, 4, 6], &[192, 64, 16, 1]), Some(16));
        assert_eq!(evenly_spaced_pixels(&[1, 1, 1, 6], &[7, 7, 7, 1]), Some(7));
        assert_eq!(
            evenly_spaced_pixels(&[2, 3, 4, 6], &[192, 60, 16, 1]),
            None,
            "rows padded"
        );
        assert_eq!(evenly_spaced_pixels(&[2, 3, 4, 6], &[72, 1, 18, 3]), None, "NCHW");
        assert_eq!(
            evenly_spaced_pixels(&[1, 3, 4, 6], &[72, 16, 4, 1]),
            None,
            "pixels overlap"
        );
    }

    fn spec(stride: i64, padding: i64, silu: bool) -> ConvSpec {
        ConvSpec {
            stride: [stride; 2],
            padding: [padding; 2],
            groups: 1,
            silu,
        }
    }

    /// Against ATen's convolution (+ SiLU) for every geometry taken, odd sizes and channel counts
    /// (partial panels, remainders of a register block), batch 2, NCHW and channels-last inputs,
    /// on one thread and a team of three; and the portable kernel's bits against every other's.
    #[test]
    fn matches_aten_for_1x1_and_3x3_stride_1_and_2() {
        let _g = tch::no_grad_guard();
        tch::manual_seed(7);
        for &(c1, c2, k, s, h, w) in &[
            (16, 16, 3, 2, 17, 12),
            (24, 40, 1, 1, 5, 7),
            (3, 16, 1, 1, 9, 11),
            (16, 24, 3, 1, 9, 11),
            (19, 33, 3, 2, 10, 9),
            (64, 32, 1, 1, 14, 14),
            (64, 40, 3, 2, 14, 14),
        ] {
            let p = k / 2;
            let x = Tensor::randn([2, c1, h, w], (Kind::Float, Device::Cpu));
            let wt = Tensor::randn([c2, c1, k, k], (Kind::Float, Device::Cpu)) * 0.2;
            let b = Tensor::randn([c2], (Kind::Float, Device::Cpu));
            for silu in [false, true] {
                let sp = spec(s, p, silu);
                let conv = NhwcConv::new(&wt, Some(&b), &sp).expect("a geometry this path takes");
                let mut want = x.conv2d(&wt, Some(&b), [s, s], [p, p], [1, 1], 1);
                if silu {
                    want = want.silu();
                }
                for (input, threads) in [
                    (x.shallow_clone(), 1),
                    (super::super::conv::to_channels_last(&x), 3),
                    (channels_of_a_wider_map(&x), 1),
                ] {
                    let got = conv.forward_on(&input, threads).expect("fp32 CPU input");
                    assert_eq!(got.size(), want.size(), "{c1}->{c2} k{k} s{s}");
                    assert_eq!(got.stride()[1], 1, "channels-last out");
                    let err = (&got - &want).abs().max().double_value(&[]);
                    assert!(err < 1e-4, "{c1}->{c2} k{k} s{s} {h}x{w}: max error {err}");
                }
                let empty = Tensor::zeros([0, c1, h, w], (Kind::Float, Device::Cpu));
                assert!(conv.forward_on(&empty, 1).is_none(), "an empty batch goes to ATen");
            }
        }
    }

    /// Against ATen's transposed convolution: odd sizes, batch 2, channel counts that leave a
    /// partial panel and partial register blocks, NCHW and channels-last inputs, one thread and
    /// a team of three.
    #[test]
    fn upsampling_matches_atens_transposed_convolution() {
        let _g = tch::no_grad_guard();
        tch::manual_seed(9);
        for &(c1, c2, h, w) in &[(64, 64, 7, 9), (5, 20, 3, 13), (16, 33, 1, 1)] {
            let x = Tensor::randn([2, c1, h, w], (Kind::Float, Device::Cpu));
            let wt = Tensor::randn([c1, c2, 2, 2], (Kind::Float, Device::Cpu)) * 0.2;
            let b = Tensor::randn([c2], (Kind::Float, Device::Cpu));
            let want = x.conv_transpose2d(&wt, Some(&b), [2, 2], [0, 0], [0, 0], 1, [1, 1]);
            let up = NhwcUpsample2x2::new(&wt, Some(&b)).expect("a 2x2 fp32 weight");
            for (input, threads) in [
                (x.shallow_clone(), 1),
                (super::super::conv::to_channels_last(&x), 3),
                (channels_of_a_wider_map(&x), 1),
            ] {
                let got = up.forward_on(&input, threads).expect("fp32 CPU input");
                assert_eq!(got.size(), want.size());
                let err = (&got - &want).abs().max().double_value(&[]);
                assert!(err < 1e-4, "{c1}->{c2} {h}x{w}: max error {err}");
            }
        }
        let narrow = Tensor::zeros([8, 8, 2, 2], (Kind::Float, Device::Cpu));
        assert!(NhwcUpsample2x2::new(&narrow, None).is_none(), "under one panel out");
    }

    #[test]
    fn every_kernel_gives_the_portable_bits() {
        let _g = tch::no_grad_guard();
        tch::manual_seed(8);
        let x = super::super::conv::host_f32(&Tensor::randn([1, 7, 9, 5], (Kind::Float, Device::Cpu)));
        let wt = Tensor::randn([20, 5, 3, 3], (Kind::Float, Device::Cpu));
        // (5 input channels: below what `applies` takes, built directly to reach every remainder)
        let conv = NhwcConv {
            u: Packed::new(
                &super::super::conv::host_f32(&wt.permute([2, 3, 1, 0])),
                1,
                45,
                20,
                None,
            ),
            c1: 5,
            k: 3,
            stride: 2,
            silu: true,
        };
        let padded = pad1(&x, 5, [1, 7, 9], 5);
        let run = |kernel| {
            let mut out = vec![0f32; 4 * 5 * 20];
            // SAFETY: `Kernel::all_here` lists the kernels this CPU runs.
            unsafe { conv.spatial(kernel, &padded, [1, 9, 11], [4, 5], &mut out, 2) };
            out.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        let kernels = gemm::Kernel::all_here();
        let want = run(kernels[0].1);
        for (name, kernel) in &kernels[1..] {
            assert_eq!(run(*kernel), want, "{name}");
        }
    }

    #[test]
    fn applies_to_dense_1x1_and_3x3_only() {
        let w = |c2: i64, c1: i64, k: i64| Tensor::zeros([c2, c1, k, k], (Kind::Float, Device::Cpu));
        assert!(applies(&w(32, 16, 3), &spec(2, 1, true)));
        assert!(applies(&w(32, 64, 1), &spec(1, 0, false)));
        assert!(applies(&w(32, 3, 1), &spec(1, 0, false)));
        assert!(!applies(&w(16, 3, 3), &spec(2, 1, true)), "the 3-channel stem");
        assert!(!applies(&w(8, 16, 3), &spec(1, 1, true)), "under one panel out");
        assert!(!applies(&w(32, 64, 1), &spec(2, 0, false)), "1x1 stride 2");
        assert!(!applies(&w(32, 64, 3), &spec(1, 0, false)), "3x3 without padding");
        assert!(!applies(&w(32, 32, 5), &spec(1, 2, false)));
        assert!(
            !applies(
                &w(32, 1, 3),
                &ConvSpec {
                    groups: 32,
                    ..spec(1, 1, true)
                }
            ),
            "depthwise"
        );
        assert!(!applies(&w(32, 32, 1).to_kind(Kind::BFloat16), &spec(1, 0, false)));
    }
}
