//! Inference convolutions through oneDNN, weights packed ahead of time and the SiLU fused.
//!
//! `conv2d` in ATen re-packs the weights into oneDNN's blocked layout on every call (106 reorders
//! per 224-px bf16 frame of SRG-YOLO, 1.9 ms of about 9.5 ms on one Zen 5 core; `ONEDNN_VERBOSE`,
//! docs/benchmarks.md), and for fp32 on one thread it sends 1x1 and small convolutions to slower
//! non-oneDNN kernels. libtorch also has the operator PyTorch's compiler uses instead,
//! `mkldnn::_convolution_pointwise`: it takes weights packed ahead of time
//! (`mkldnn_reorder_conv2d_weight`), keeps channels-last activations, and applies the activation as
//! a oneDNN post-op inside the convolution. tch does not bind that operator, but libtorch exports
//! it with a C ABI for ahead-of-time compiled models (`aoti_torch_cpu_mkldnn__convolution_pointwise`,
//! in the CPU part of libtorch's AOTInductor C shim). We look the symbol up at run time, so a libtorch
//! without it (or without oneDNN) loses only this path, and check once, on a small convolution,
//! that it gives ATen's answer before any model uses it.
//!
//! The shim's tensor handles are `at::Tensor*`, the same as tch's `C_tensor` pointers (the shim
//! allocates its result with `new at::Tensor`, which tch's `Tensor` frees with `delete`). That is
//! true of the pinned libtorch (2.13.0, README.md); the start-up check is what would catch a
//! libtorch that changed it.
//!
//! Where oneDNN's own API can be reached inside libtorch ([`super::dnnl`]), each layer runs as a
//! oneDNN primitive kept per input size and thread count instead, with the same kernels and the
//! same results, and without the operator's per-call set-up; the shim stays the fallback.
use std::ffi::{c_char, CStr};
use std::sync::{Arc, Mutex, OnceLock};
use tch::{Device, Kind, Tensor};
use torch_sys::C_tensor;

use super::dnnl::DirectConv;

/// `aoti_torch_cpu_mkldnn__convolution_pointwise`: X, W, optional bias (a pointer to a handle, or
/// null), padding, stride and dilation (each a pointer and a length), groups, the post-op's name,
/// its scalars (pointer and length), its algorithm (a pointer to a C string, or null), and the
/// result handle it writes. Returns 0 on success (an exception is printed and gives 1).
type ConvPointwise = unsafe extern "C" fn(
    x: *mut C_tensor,
    w: *mut C_tensor,
    b: *mut *mut C_tensor,
    padding: *const i64,
    padding_len: i64,
    stride: *const i64,
    stride_len: i64,
    dilation: *const i64,
    dilation_len: i64,
    groups: i64,
    attr: *const c_char,
    scalars: *const *const f64,
    scalars_len: i64,
    algorithm: *const *const c_char,
    ret0: *mut *mut C_tensor,
) -> i32;

pub(super) const SYMBOL: &CStr = c"aoti_torch_cpu_mkldnn__convolution_pointwise";

/// The shim, if this libtorch exports it.
fn shim() -> Option<ConvPointwise> {
    static SHIM: OnceLock<Option<ConvPointwise>> = OnceLock::new();
    *SHIM.get_or_init(|| {
        // SAFETY: dlsym with RTLD_DEFAULT searches the objects already loaded (libtorch_cpu is a
        // dependency of this executable); the symbol, when present, has the signature above.
        unsafe {
            let p = libc::dlsym(libc::RTLD_DEFAULT, SYMBOL.as_ptr());
            (!p.is_null()).then(|| std::mem::transmute::<*mut libc::c_void, ConvPointwise>(p))
        }
    })
}

/// The shim for `kind` (fp32 or bf16), if this libtorch exports it and it passed the start-up check
/// in that dtype. Checked per dtype: oneDNN runs bf16 convolutions only on CPUs with AVX-512 (or
/// AVX2 with VNNI and bf16 conversions), and a CPU without them must keep the fp32 path.
fn checked_shim(kind: Kind) -> Option<ConvPointwise> {
    static FP32: OnceLock<Option<ConvPointwise>> = OnceLock::new();
    static BF16: OnceLock<Option<ConvPointwise>> = OnceLock::new();
    let cell = match kind {
        Kind::Float => &FP32,
        Kind::BFloat16 => &BF16,
        _ => return None,
    };
    *cell.get_or_init(|| {
        shim().filter(|&f| {
            self_check(kind, |x, w, b, spec| {
                PackedConv::with_shim(f, w, Some(b), spec)?.try_forward(x)
            })
        })
    })
}

/// Whether convolutions in `kind` can take the prepacked path in this process (CPU only).
pub(super) fn available(kind: Kind) -> bool {
    checked_shim(kind).is_some()
}

/// Whether an `ONEDNN_MAX_CPU_ISA` value is set and names none of the `kept` levels (prefixes;
/// case as oneDNN reads it, either): oneDNN is then held below them.
fn isa_cap_below(value: Option<&str>, kept: &[&str]) -> bool {
    value.is_some_and(|isa| {
        let isa = isa.to_ascii_uppercase();
        !kept.iter().any(|k| isa.starts_with(k))
    })
}

/// Whether an `ONEDNN_MAX_CPU_ISA` value holds oneDNN below its AVX-512 kernels (`SSE41`, `AVX`,
/// `AVX2`, `AVX2_VNNI`, ...; unset, `ALL`, `AVX512_*` and `AVX10_*` do not).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn caps_below_avx512(value: Option<&str>) -> bool {
    isa_cap_below(value, &["ALL", "AVX512", "AVX10"])
}

/// Whether an `ONEDNN_MAX_CPU_ISA` value holds oneDNN below its bf16 kernels (anything under
/// `AVX512_CORE_BF16`: `AVX512_CORE`, `AVX2`, ...; unset, `ALL`, the bf16, fp16 and AMX levels and
/// `AVX10_*` do not). Held there, libtorch emulates bf16 and is several times slower than fp32.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(super) fn caps_below_bf16(value: Option<&str>) -> bool {
    isa_cap_below(
        value,
        &[
            "ALL",
            "AVX512_CORE_BF16",
            "AVX512_CORE_FP16",
            "AVX512_CORE_AMX",
            "AVX10",
        ],
    )
}

/// Whether prepacked convolutions in `kind` run as oneDNN primitives kept per layer, input size
/// and thread count (else through libtorch's operator).
pub(super) fn primitives(kind: Kind) -> bool {
    available(kind) && direct_ok(kind)
}

/// Whether oneDNN runs its AVX-512 kernels here, where the prepacked path is faster than ATen's
/// `conv2d` on every layer timed (Zen 5: SRG-YOLO's 224-px forward -17 % in bf16 and fp32,
/// docs/benchmarks.md), so inference layouts take it for every convolution
/// ([`super::InferLayout::channels_last`]). Below AVX-512 (an AVX2-only CPU, or oneDNN held to
/// AVX2 by `ONEDNN_MAX_CPU_ISA` on an AVX-512 one, the stand-in measured) the 3x3 stride-1
/// convolutions go to Winograd instead and only the kept primitives ([`super::dnnl`]) take the
/// rest: libtorch's operator was 5-8 % slower than ATen's there (oneDNN's AVX2 1x1 kernels carry
/// about 20 us more per call at 7x7 and 14x14 through it), the kept primitives with Winograd 4-7 %
/// (one thread) and 17 % (two) faster than ATen's convolutions with Winograd (session 32).
pub(super) fn profitable() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let avx512_core = std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq");
        let capped = caps_below_avx512(std::env::var("ONEDNN_MAX_CPU_ISA").ok().as_deref());
        avx512_core && !capped
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A 3x3, 2-group, stride-(2, 1) convolution with bias and SiLU on a small non-square
/// channels-last input in `kind`: `conv` (weights, bias, geometry, input) must agree with ATen's
/// `conv2d` + `silu`.
fn self_check(kind: Kind, conv: impl Fn(&Tensor, &Tensor, &Tensor, ConvSpec) -> Option<Tensor>) -> bool {
    let _guard = tch::no_grad_guard();
    let tol = if kind == Kind::Float { 1e-4 } else { 5e-2 };
    // fixed, varied values in [-1, 1] (no random generator: this must not move the caller's seed)
    let values = |n: i64, shape: &[i64]| {
        (Tensor::arange(n, (Kind::Float, Device::Cpu)) * 0.7)
            .sin()
            .view(shape)
            .to_kind(kind)
    };
    let x = super::to_channels_last(&values(4 * 9 * 7, &[1, 4, 9, 7]));
    let w = values(6 * 2 * 3 * 3, &[6, 2, 3, 3]) * 0.3;
    let b = values(6, &[6]);
    let want = x.conv2d(&w, Some(&b), [2, 1], [1, 1], [1, 1], 2).silu();
    let spec = ConvSpec {
        stride: [2, 1],
        padding: [1, 1],
        groups: 2,
        silu: true,
    };
    let Some(got) = conv(&x, &w, &b, spec) else {
        return false;
    };
    got.size() == want.size() && {
        let err = (got.to_kind(Kind::Float) - want.to_kind(Kind::Float))
            .abs()
            .max()
            .double_value(&[]);
        err < tol
    }
}

/// Whether convolutions in `kind` run as oneDNN primitives kept per layer, input size and thread
/// count ([`super::dnnl`]): oneDNN's API was found in libtorch, it passed the start-up check in `kind`,
/// and `USVIEW_ONEDNN_PRIMITIVES` is not `0` (a switch for measuring the two prepacked paths
/// against each other, docs/seg.md).
fn direct_ok(kind: Kind) -> bool {
    static FP32: OnceLock<bool> = OnceLock::new();
    static BF16: OnceLock<bool> = OnceLock::new();
    let cell = match kind {
        Kind::Float => &FP32,
        Kind::BFloat16 => &BF16,
        _ => return false,
    };
    *cell.get_or_init(|| {
        std::env::var("USVIEW_ONEDNN_PRIMITIVES").map_or(true, |v| v != "0")
            && super::dnnl::found()
            && self_check(kind, |x, w, b, spec| {
                let size: [i64; 4] = x.size().try_into().ok()?;
                super::dnnl::DirectConv::new(size, w, Some(b), spec)?.forward(x)
            })
    })
}

/// A convolution ready for the prepacked path: weights in oneDNN's blocked layout, the bias, the
/// geometry, and whether SiLU follows (fused as oneDNN's `swish` post-op).
#[derive(Debug)]
pub(super) struct PackedConv {
    shim: ConvPointwise,
    /// The weights as a oneDNN tensor in plain layout: what each packing starts from.
    plain: Tensor,
    /// Packed for no input size in particular: the fallback, and the proof at construction that
    /// libtorch packs these weights.
    generic: Tensor,
    /// Packed per input size seen (at most [`SIZES_KEPT`], the oldest dropped first): oneDNN
    /// picks its kernel, and the weight layout it wants, from the input's size. On AVX-512 the
    /// generic packing is as fast; with oneDNN capped to AVX2, a 64 -> 64 3x3 stride-2
    /// convolution at 56 px took 2.2 ms with it against 0.74 ms packed for its size (Zen 5,
    /// `ONEDNN_MAX_CPU_ISA=AVX2`), so each size gets its own. Keyed by the intra-op thread count
    /// too: a oneDNN primitive splits its work for the thread count it was created under and
    /// keeps that split, so one made at 1 thread would run on 1 thread after a switch to 2.
    sized: Mutex<Vec<(SizedKey, Sized)>>,
    /// The weights as a dense tensor (what a oneDNN primitive's packing starts from).
    dense: Tensor,
    bias: Option<Tensor>,
    spec: ConvSpec,
}

/// An input size and the intra-op thread count a [`Sized`] was made for.
type SizedKey = (Vec<i64>, i32);

/// What a [`PackedConv`] keeps for one input size.
#[derive(Debug)]
enum Sized {
    /// A oneDNN primitive with its own packed weights ([`super::dnnl`]).
    Primitive(Arc<DirectConv>),
    /// Weights packed for libtorch's pointwise-convolution operator.
    Shim(Tensor),
}

impl Clone for Sized {
    fn clone(&self) -> Self {
        match self {
            Sized::Primitive(p) => Sized::Primitive(Arc::clone(p)),
            Sized::Shim(w) => Sized::Shim(w.shallow_clone()),
        }
    }
}

/// A convolution's geometry (dilation 1) and whether SiLU follows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct ConvSpec {
    pub(super) stride: [i64; 2],
    pub(super) padding: [i64; 2],
    pub(super) groups: i64,
    pub(super) silu: bool,
}

impl ConvSpec {
    /// A 1x1 convolution, stride 1, no activation (the heads' and the SRG's biased convs).
    pub(super) const POINTWISE: ConvSpec = ConvSpec {
        stride: [1, 1],
        padding: [0, 0],
        groups: 1,
        silu: false,
    };
}

/// Input sizes (and thread counts) a [`PackedConv`] keeps weights packed for (a model runs at one
/// size; a few more cover tools that alternate, and `--threads auto` tries two counts).
const SIZES_KEPT: usize = 8;

impl PackedConv {
    /// Packs `weight` (`[c2, c1/groups, kh, kw]`, fp32 or bf16, on the CPU) for inputs of the
    /// same dtype; `None` where this path is not available or libtorch refuses the reorder.
    pub(super) fn new(weight: &Tensor, bias: Option<&Tensor>, spec: ConvSpec) -> Option<Self> {
        if weight.device() != Device::Cpu {
            return None;
        }
        Self::with_shim(checked_shim(weight.kind())?, weight, bias, spec)
    }

    fn with_shim(shim: ConvPointwise, weight: &Tensor, bias: Option<&Tensor>, spec: ConvSpec) -> Option<Self> {
        // (ATen's reorder takes a oneDNN tensor, not a dense one)
        let dense = weight.contiguous();
        let plain = dense.f_to_mkldnn(None).ok()?;
        let generic = plain
            .f_mkldnn_reorder_conv2d_weight(spec.padding, spec.stride, [1, 1], spec.groups, None::<&[i64]>)
            .ok()?;
        Some(Self {
            shim,
            plain,
            generic,
            sized: Mutex::new(Vec::new()),
            dense,
            bias: bias.map(|b| b.contiguous()),
            spec,
        })
    }

    /// What runs inputs of `size` at the current intra-op thread count, made on first sight: a
    /// oneDNN primitive where [`direct_ok`], else the weights packed for the shim (the generic
    /// packing if libtorch refuses).
    fn prepared_for(&self, size: &[i64]) -> Sized {
        let threads = tch::get_num_threads();
        let mut sized = self.sized.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((_, prepared)) = sized.iter().find(|((s, t), _)| s == size && *t == threads) {
            return prepared.clone();
        }
        let primitive = match <[i64; 4]>::try_from(size) {
            Ok(size4) if direct_ok(self.dense.kind()) => {
                DirectConv::new(size4, &self.dense, self.bias.as_ref(), self.spec)
            }
            _ => None,
        };
        let prepared = match primitive {
            Some(p) => Sized::Primitive(Arc::new(p)),
            None => Sized::Shim(
                self.plain
                    .f_mkldnn_reorder_conv2d_weight(
                        self.spec.padding,
                        self.spec.stride,
                        [1, 1],
                        self.spec.groups,
                        Some(size),
                    )
                    .unwrap_or_else(|_| self.generic.shallow_clone()),
            ),
        };
        if sized.len() >= SIZES_KEPT {
            drop(sized.remove(0));
        }
        sized.push(((size.to_vec(), threads), prepared.clone()));
        prepared
    }

    /// `conv2d` (+ SiLU) of `x` (4-d, the weights' dtype; the result is channels-last).
    ///
    /// # Panics
    /// If libtorch rejects the call (what tch's own operators do on bad input; the shim has printed
    /// the reason).
    pub(super) fn forward(&self, x: &Tensor) -> Tensor {
        self.try_forward(x)
            .expect("oneDNN prepacked convolution failed (libtorch printed why above)")
    }

    fn try_forward(&self, x: &Tensor) -> Option<Tensor> {
        let size = x.size();
        match self.prepared_for(&size) {
            // (a primitive that fails at run time leaves the call to the shim)
            Sized::Primitive(p) => p.forward(x).or_else(|| self.shim_forward(x, &self.generic)),
            Sized::Shim(w) => self.shim_forward(x, &w),
        }
    }

    /// The convolution through libtorch's pointwise-convolution operator, with `weight` packed for it.
    fn shim_forward(&self, x: &Tensor, weight: &Tensor) -> Option<Tensor> {
        let dilation = [1i64, 1];
        let attr = if self.spec.silu { c"swish" } else { c"none" };
        let mut bias = self.bias.as_ref().map(|b| b.as_ptr() as *mut C_tensor);
        let bias_ptr = bias.as_mut().map_or(std::ptr::null_mut(), |b| b as *mut *mut C_tensor);
        let mut out: *mut C_tensor = std::ptr::null_mut();
        // SAFETY: every handle is a live tensor borrowed for the call (the shim copies what it
        // keeps); the arrays outlive the call; `out` receives a new tensor that we then own.
        let rc = unsafe {
            (self.shim)(
                x.as_ptr() as *mut C_tensor,
                weight.as_ptr() as *mut C_tensor,
                bias_ptr,
                self.spec.padding.as_ptr(),
                2,
                self.spec.stride.as_ptr(),
                2,
                dilation.as_ptr(),
                2,
                self.spec.groups,
                attr.as_ptr(),
                std::ptr::null(),
                0,
                std::ptr::null(),
                &mut out,
            )
        };
        // SAFETY: on success `out` is an owned `at::Tensor*` (see the module docs)
        (rc == 0 && !out.is_null()).then(|| unsafe { Tensor::from_ptr(out) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn isa_caps_are_recognised() {
        // (value, below AVX-512, below bf16)
        for (v, avx512, bf16) in [
            (None, false, false),
            (Some("ALL"), false, false),
            (Some("avx2"), true, true),
            (Some("AVX2_VNNI"), true, true),
            (Some("AVX2_VNNI_2"), true, true),
            (Some("SSE41"), true, true),
            (Some("AVX"), true, true),
            (Some("AVX512_CORE"), false, true),
            (Some("AVX512_CORE_VNNI"), false, true),
            (Some("AVX512_CORE_BF16"), false, false),
            (Some("AVX512_CORE_FP16"), false, false),
            (Some("avx512_core_amx"), false, false),
            (Some("AVX10_1_512"), false, false),
        ] {
            assert_eq!(caps_below_avx512(v), avx512, "{v:?} against AVX-512");
            assert_eq!(caps_below_bf16(v), bf16, "{v:?} against bf16");
        }
    }

    #[test]
    fn each_thread_count_gets_its_own_primitive() {
        if !primitives(Kind::Float) {
            return;
        }
        let _guard = tch::no_grad_guard();
        let before = tch::get_num_threads();
        let x = crate::seg::to_channels_last(&Tensor::randn([1, 8, 9, 7], (Kind::Float, Device::Cpu)));
        let w = Tensor::randn([4, 8, 1, 1], (Kind::Float, Device::Cpu));
        let conv = PackedConv::new(&w, None, ConvSpec::POINTWISE).unwrap();
        let kept = || conv.sized.lock().unwrap().len();
        tch::set_num_threads(1);
        let one = conv.forward(&x);
        tch::set_num_threads(2);
        let two = conv.forward(&x);
        assert_eq!(kept(), 2, "a primitive made at 1 thread would keep running on 1");
        tch::set_num_threads(1);
        drop(conv.forward(&x));
        assert_eq!(kept(), 2, "back at 1 thread: the first one again");
        tch::set_num_threads(before);
        let err = (one - two).abs().max().double_value(&[]);
        assert!(err < 1e-5, "{err}");
    }

    #[test]
    fn packed_path_matches_aten_where_available() {
        // pip libtorch on x86-64 has oneDNN and the shim: fp32 must not skip there, nor bf16 on a
        // CPU with native bf16 (where `--precision auto` runs bf16)
        #[cfg(target_arch = "x86_64")]
        assert!(
            available(Kind::Float),
            "libtorch's oneDNN pointwise convolution was not found or failed its fp32 check"
        );
        // (ONEDNN_MAX_CPU_ISA can cap oneDNN below what the CPU has: then bf16 may not pass)
        if crate::seg::infer::cpu_has_native_bf16() && std::env::var_os("ONEDNN_MAX_CPU_ISA").is_none() {
            assert!(available(Kind::BFloat16), "the prepacked path failed its bf16 check");
        }
        let _guard = tch::no_grad_guard();
        for (kind, tol) in [(Kind::Float, 1e-4), (Kind::BFloat16, 5e-2)] {
            if !available(kind) {
                continue;
            }
            for (c1, c2, k, s, g, silu) in [(8, 16, 3, 2, 1, true), (16, 16, 3, 1, 16, false), (8, 4, 1, 1, 1, true)] {
                let x = crate::seg::to_channels_last(&Tensor::randn([1, c1, 13, 10], (kind, Device::Cpu)));
                let w = Tensor::randn([c2, c1 / g, k, k], (kind, Device::Cpu)) * 0.2;
                let b = Tensor::randn([c2], (kind, Device::Cpu));
                let p = k / 2;
                let want = x.conv2d(&w, Some(&b), [s, s], [p, p], [1, 1], g);
                let want = if silu { want.silu() } else { want };
                let got = PackedConv::new(
                    &w,
                    Some(&b),
                    ConvSpec {
                        stride: [s, s],
                        padding: [p, p],
                        groups: g,
                        silu,
                    },
                )
                .unwrap()
                .forward(&x);
                assert_eq!(got.size(), want.size());
                assert_eq!(got.kind(), kind);
                let err = (got.to_kind(Kind::Float) - want.to_kind(Kind::Float))
                    .abs()
                    .max()
                    .double_value(&[]);
                assert!(err < tol, "{kind:?} {c1}->{c2} k{k} s{s} g{g}: max err {err}");
            }
        }
        if !available(Kind::Float) {
            return;
        }
        // the pinned libtorch reaches oneDNN's own API: layers run as kept primitives there
        #[cfg(target_arch = "x86_64")]
        if std::env::var("USVIEW_ONEDNN_PRIMITIVES").map_or(true, |v| v != "0") {
            assert!(direct_ok(Kind::Float), "oneDNN primitives failed their fp32 check");
        }
        // a channel slice (what a C3k2's bottleneck reads) is no dense input: same answer
        let wide = crate::seg::to_channels_last(&Tensor::randn([1, 16, 9, 7], (Kind::Float, Device::Cpu)));
        let half = wide.narrow(1, 8, 8);
        let w = Tensor::randn([6, 8, 3, 3], (Kind::Float, Device::Cpu)) * 0.2;
        let spec = ConvSpec {
            padding: [1, 1],
            silu: true,
            ..ConvSpec::POINTWISE
        };
        let conv = PackedConv::new(&w, None, spec).unwrap();
        let want = half.conv2d(&w, None::<Tensor>, [1, 1], [1, 1], [1, 1], 1).silu();
        for _ in 0..2 {
            let err = (conv.forward(&half) - &want).abs().max().double_value(&[]);
            assert!(err < 1e-4, "channel slice: {err}");
        }
        // no bias
        let x = Tensor::randn([1, 3, 8, 8], (Kind::Float, Device::Cpu));
        let w = Tensor::randn([5, 3, 3, 3], (Kind::Float, Device::Cpu));
        let got = PackedConv::new(
            &w,
            None,
            ConvSpec {
                padding: [1, 1],
                ..ConvSpec::POINTWISE
            },
        )
        .unwrap()
        .forward(&x);
        let err = (got - x.conv2d(&w, None::<Tensor>, [1, 1], [1, 1], [1, 1], 1))
            .abs()
            .max()
            .double_value(&[]);
        assert!(err < 1e-4, "no bias: {err}");
    }
}
