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
        let ([n, h, w], input) = (nhwc.dims, nhwc.data());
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
            gemm::matmul(kernel, &self.u, (input, c1), pixels, (out_host, c2), self.silu, threads);
        } else {
            let padded = pad1(input, n, h, w, c1);
            // SAFETY: as above, for `spatial`.
            unsafe { self.spatial(kernel, &padded, [n, h + 2, w + 2], [ho, wo], out_host, threads) };
        }
        Some(out.permute([0, 3, 1, 2]))
    }

    /// The 3x3 convolution over the zero-padded input `(n, hp, wp, c1)`: nine taps, in blocks of
    /// output pixels that fit L1.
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
        // blocks of output pixels, in order over images, rows and columns (blocks span rows)
        let pixels = n * ho * wo;
        let tb = gemm::block_rows(c1);
        let out_ptr = super::omp::SharedMut(out.as_mut_ptr());
        super::omp::parallel_for(pixels.div_ceil(tb), threads, &|blocks| {
            for blk in blocks {
                let (p0, p1) = (blk * tb, ((blk + 1) * tb).min(pixels));
                // the top-left input of output pixel p0 + r: padded (b, y s, x s)
                let a_of = |r: usize| {
                    let p = p0 + r;
                    let (b, y, x) = (p / (ho * wo), (p / wo) % ho, p % wo);
                    padded.as_ptr().wrapping_add(((b * hp + y * s) * wp + x * s) * c1)
                };
                // SAFETY: the taps of every output pixel stay inside its padded image (checked
                // above); each part writes its own block of output pixels.
                unsafe {
                    let c = out_ptr.get().add(p0 * c2);
                    gemm::sweep(kernel, &self.u, 0, a_of, &taps, p1 - p0, c, c2, true);
                    if self.silu {
                        super::act::silu_slice(std::slice::from_raw_parts_mut(c, (p1 - p0) * c2));
                    }
                }
            }
        });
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
        let ([n, h, w], input) = (nhwc.dims, nhwc.data());
        let (c1, c2) = (self.c1, self.u.c2());
        let out = Tensor::empty(
            [n as i64, 2 * h as i64, 2 * w as i64, c2 as i64],
            (Kind::Float, Device::Cpu),
        );
        let out_ptr = super::omp::SharedMut(out.data_ptr() as *mut f32);
        let kernel = gemm::Kernel::for_this_cpu();
        // one input row (b, y) per item: it writes output rows 2y and 2y + 1 of image b
        super::omp::parallel_for(n * h, threads, &|rows| {
            for row in rows {
                let a = input[row * w * c1..].as_ptr();
                for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let (b, y) = (row / h, row % h);
                    let start = ((b * 2 * h + 2 * y + dy) * 2 * w + dx) * c2;
                    // SAFETY: input row `row` holds w c1 floats; output pixel (2y + dy, 2x + dx)
                    // of image b is at start + x 2 c2, inside the freshly allocated `out`; the
                    // items write disjoint output rows; `kernel` runs on this CPU.
                    unsafe {
                        let c = out_ptr.get().add(start);
                        gemm::sweep(
                            kernel,
                            &self.u,
                            dy * 2 + dx,
                            |r| a.add(r * c1),
                            &[0],
                            w,
                            c,
                            2 * c2,
                            true,
                        );
                    }
                }
            }
        });
        Some(out.permute([0, 3, 1, 2]))
    }
}

/// An input our kernels accept ([`nhwc_input`]): a contiguous NHWC fp32 CPU tensor and its
/// `[B, H, W]`.
pub(super) struct NhwcInput {
    tensor: Tensor,
    pub(super) dims: [usize; 3],
    c: usize,
}

impl NhwcInput {
    /// The `B H W c` floats.
    pub(super) fn data(&self) -> &[f32] {
        let [n, h, w] = self.dims;
        // SAFETY: `tensor` is a contiguous fp32 CPU tensor of n h w c elements (`nhwc_input`),
        // alive as long as `self`, and no one writes it meanwhile.
        unsafe { std::slice::from_raw_parts(self.tensor.data_ptr() as *const f32, n * h * w * self.c) }
    }
}

/// `x` `(B, c1, H, W)` as a contiguous NHWC fp32 CPU tensor (a view where it is channels-last
/// already) and its `[B, H, W]`; `None` for another device, dtype, rank or channel count, and for
/// an empty tensor (nothing to compute: the caller's convolution gives the empty result). The one
/// check of what our kernels accept, here and in the Winograd layers.
pub(super) fn nhwc_input(x: &Tensor, c1: usize) -> Option<NhwcInput> {
    let size = x.size();
    if x.device() != Device::Cpu || x.kind() != Kind::Float || size.len() != 4 || size[1] as usize != c1 {
        return None;
    }
    let (n, h, w) = (size[0] as usize, size[2] as usize, size[3] as usize);
    if n == 0 || h == 0 || w == 0 {
        return None;
    }
    Some(NhwcInput {
        tensor: x.permute([0, 2, 3, 1]).contiguous(),
        dims: [n, h, w],
        c: c1,
    })
}

/// The NHWC `input` `(n, h, w, c)` with a border of one zero pixel: `(n, h + 2, w + 2, c)`.
/// Each float is written once (the zero border only, not the whole buffer first).
fn pad1(input: &[f32], n: usize, h: usize, w: usize, c: usize) -> Vec<f32> {
    let (hp, wp) = (h + 2, w + 2);
    let mut out = Vec::with_capacity(n * hp * wp * c);
    let zeros = |out: &mut Vec<f32>, k: usize| out.extend(std::iter::repeat_n(0f32, k));
    for image in input.chunks_exact(h * w * c).take(n) {
        zeros(&mut out, wp * c);
        for row in image.chunks_exact(w * c) {
            zeros(&mut out, c);
            out.extend_from_slice(row);
            zeros(&mut out, c);
        }
        zeros(&mut out, wp * c);
    }
    debug_assert_eq!(out.len(), n * hp * wp * c);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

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
    /// on one thread and a team of three; and the portable kernel's bits against the AVX2 one's.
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
                for (input, threads) in [(x.shallow_clone(), 1), (super::super::conv::to_channels_last(&x), 3)] {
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
            for (input, threads) in [(x.shallow_clone(), 1), (super::super::conv::to_channels_last(&x), 3)] {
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
    fn portable_and_avx2_kernels_give_the_same_bits() {
        let Some(avx2) = gemm::Kernel::avx2() else {
            return;
        };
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
        let padded = pad1(&x, 1, 7, 9, 5);
        let run = |kernel| {
            let mut out = vec![0f32; 4 * 5 * 20];
            // SAFETY: `Kernel::avx2` checked the CPU.
            unsafe { conv.spatial(kernel, &padded, [1, 9, 11], [4, 5], &mut out, 2) };
            out.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(run(gemm::Kernel::portable()), run(avx2));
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
