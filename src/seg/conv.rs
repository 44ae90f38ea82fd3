//! The YOLO11 convolution unit (Conv2d without bias → BatchNorm → SiLU), its depthwise form, and
//! PyTorch-default initialisers (tch's defaults differ: docs/seg.md, "Training").
use super::nhwc::NhwcConv;
use super::onednn::{ConvSpec, PackedConv};
use super::winograd::Winograd;
use tch::nn::init::{FanInOut, NonLinearity, NormalOrUniform};
use tch::nn::{self, Init};
use tch::{Kind, Tensor};

/// Numeric layout of an inference model after `FoldBn::fold_bn`: the dtype of every weight and
/// activation, whether 4-d tensors use the channels-last (NHWC) memory format, which oneDNN
/// convolutions run faster in (bf16 especially), whether the convolutions take oneDNN's
/// prepacked path with the SiLU fused (`src/seg/onednn.rs`; CPU only, channels-last only),
/// whether the 3x3 stride-1 ones (and the stride-2 ones on large maps) run in Winograd form
/// instead (`src/seg/winograd/`; fp32 on the CPU, channels-last only), and whether the other
/// dense 1x1 and 3x3 ones run on our own NHWC kernels (`src/seg/nhwc.rs`; the same conditions). Where more than one applies to a layer,
/// Winograd comes first, then our kernels, then oneDNN's prepacked path, then ATen's `conv2d`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InferLayout {
    pub kind: Kind,
    pub channels_last: bool,
    pub prepacked: bool,
    pub winograd: bool,
    pub nhwc: bool,
}

impl InferLayout {
    pub const FP32: InferLayout = InferLayout {
        kind: Kind::Float,
        channels_last: false,
        prepacked: false,
        winograd: false,
        nhwc: false,
    };

    /// Channels-last in `kind` on `device`, with the fastest convolutions measured for this CPU
    /// kind (docs/benchmarks.md):
    /// - where oneDNN runs AVX-512, oneDNN's prepacked path wherever this libtorch offers it
    ///   (`src/seg/onednn.rs`);
    /// - elsewhere (AVX2-only CPUs) in fp32, the 3x3 stride-1 convolutions in Winograd form
    ///   (`src/seg/winograd/`), the other dense 1x1 and 3x3 ones on our NHWC kernels
    ///   (`src/seg/nhwc.rs`), and the rest (depthwise, narrow) through the kept oneDNN
    ///   primitives where they passed their check, else ATen's `conv2d`.
    pub fn channels_last(kind: Kind, device: tch::Device) -> InferLayout {
        let cpu = device == tch::Device::Cpu;
        let avx512 = super::onednn::profitable();
        let winograd = cpu && !avx512 && super::winograd::available(kind);
        let nhwc = winograd && super::nhwc::enabled();
        let prepacked = cpu
            && if avx512 {
                super::onednn::available(kind)
            } else {
                winograd && super::onednn::primitives(kind)
            };
        InferLayout {
            kind,
            channels_last: true,
            prepacked,
            winograd,
            nhwc,
        }
    }

    /// fp32 channels-last on our own kernels wherever the CPU has AVX2 + FMA, whatever oneDNN
    /// runs: the 3x3 convolutions in Winograd form, the other dense ones on our NHWC kernels, the
    /// rest through the kept oneDNN primitives where they passed their check. What
    /// [`InferLayout::channels_last`] gives fp32 on an AVX2-only CPU; on an AVX-512 one, a path
    /// `--precision auto` times against oneDNN's (`src/seg/auto.rs`). `None` without AVX2 + FMA
    /// or with `USVIEW_WINOGRAD=0`.
    pub fn our_kernels() -> Option<InferLayout> {
        super::winograd::available(Kind::Float).then(|| InferLayout {
            kind: Kind::Float,
            channels_last: true,
            prepacked: super::onednn::primitives(Kind::Float),
            winograd: true,
            nhwc: super::nhwc::enabled(),
        })
    }

    /// The same layout with the prepacked path on where this libtorch offers it, faster or not,
    /// and neither Winograd nor our NHWC kernels (benchmarks compare the paths on every CPU).
    pub fn with_prepacking(self) -> InferLayout {
        InferLayout {
            prepacked: super::onednn::available(self.kind),
            winograd: false,
            nhwc: false,
            ..self
        }
    }

    /// The same layout with the prepacked path and our NHWC kernels off: ATen's `conv2d` and our
    /// SiLU, the fp32 3x3 stride-1 convolutions in Winograd form where this CPU has the vector
    /// units for it.
    pub fn without_prepacking(self) -> InferLayout {
        InferLayout {
            prepacked: false,
            winograd: super::winograd::available(self.kind),
            nhwc: false,
            ..self
        }
    }

    /// The same layout without our NHWC kernels: the convolutions they took go to the prepacked
    /// path or ATen's `conv2d`.
    pub fn without_nhwc(self) -> InferLayout {
        InferLayout { nhwc: false, ..self }
    }

    /// The same layout with every convolution direct (no Winograd).
    pub fn without_winograd(self) -> InferLayout {
        InferLayout {
            winograd: false,
            ..self
        }
    }

    /// `t` converted to this layout (4-d tensors to channels-last when asked; others as they are).
    pub fn apply(&self, t: &Tensor) -> Tensor {
        let t = t.to_kind(self.kind);
        if self.channels_last && t.dim() == 4 {
            to_channels_last(&t)
        } else {
            t
        }
    }
}

/// The same 4-d tensor with channels-last strides (NHWC in memory, NCHW shape): libtorch picks
/// the memory format of a convolution from its input's and weight's strides. tch has no
/// `to(memory_format=...)`; this is the same permute-copy-permute PyTorch does.
pub fn to_channels_last(t: &Tensor) -> Tensor {
    t.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// Inference preparation: fold every eval-mode BatchNorm into the convolution before it and
/// convert the folded weights to an [`InferLayout`]. The fold is exact maths (done in fp32):
/// `W' = W * gamma / sqrt(var + eps)`, `b' = beta - mean * gamma / sqrt(var + eps)`. A folded
/// module no longer trains (its batch norm is gone): use it for inference only.
pub(super) trait FoldBn {
    fn fold_bn(&mut self, layout: &InferLayout);
}

/// PyTorch's default conv weight init, `kaiming_uniform_(a = sqrt(5))` = U(±1/sqrt(fan_in)).
pub(super) const TORCH_CONV_WEIGHT_INIT: Init = Init::Kaiming {
    dist: NormalOrUniform::Uniform,
    fan: FanInOut::FanIn,
    non_linearity: NonLinearity::ExplicitGain(0.577_350_269_189_625_8), // 1/sqrt(3)
};

/// PyTorch's default conv bias init, U(±1/sqrt(fan_in)), `fan_in = c_in/groups * k*k`.
pub(super) fn torch_conv_bias_init(fan_in: i64) -> Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform { lo: -bound, up: bound }
}

/// BatchNorm as Ultralytics sets it: eps 1e-3, momentum 0.03 (PyTorch meaning), weight 1, bias 0.
pub(super) fn yolo_batch_norm_config() -> nn::BatchNormConfig {
    nn::BatchNormConfig {
        eps: 1e-3,
        momentum: 0.03,
        ws_init: Init::Const(1.0),
        bs_init: Init::Const(0.0),
        ..Default::default()
    }
}

/// A plain biased `nn.Conv2d(c1, c2, 1)` (the heads' prediction convs) with PyTorch's default
/// init; `bias` replaces the default bias init.
pub(super) fn torch_conv2d_1x1(p: &nn::Path, c1: i64, c2: i64, bias: Option<Init>) -> Conv1x1 {
    Conv1x1::new(nn::conv2d(
        p,
        c1,
        c2,
        1,
        nn::ConvConfig {
            ws_init: TORCH_CONV_WEIGHT_INIT,
            bs_init: bias.unwrap_or_else(|| torch_conv_bias_init(c1)),
            ..Default::default()
        },
    ))
}

/// A plain biased 1x1 `nn.Conv2d` (stride 1, no activation: the heads' prediction convs, the SRG's
/// fuse and residual convs) that takes the prepacked path once prepared for inference.
#[derive(Debug)]
pub(super) struct Conv1x1 {
    pub(super) conv: nn::Conv2D,
    packed: Option<PackedConv>,
    nhwc: Option<NhwcConv>,
}

impl Conv1x1 {
    pub(super) fn new(conv: nn::Conv2D) -> Self {
        debug_assert_eq!(conv.ws.size()[2..], [1, 1], "Conv1x1 wraps 1x1 convolutions");
        Self {
            conv,
            packed: None,
            nhwc: None,
        }
    }

    /// Packs the weights as `layout` converts them, where it asks for the prepacked path. The
    /// packed copy is the module's from then on: prepare after the weights are final.
    pub(super) fn prepare_inference(&mut self, layout: &InferLayout) {
        self.packed = if layout.prepacked {
            let _guard = tch::no_grad_guard();
            let w = self.conv.ws.to_kind(layout.kind);
            let b = self.conv.bs.as_ref().map(|b| b.to_kind(layout.kind));
            PackedConv::new(&w, b.as_ref(), ConvSpec::POINTWISE)
        } else {
            None
        };
        self.nhwc = if layout.nhwc && layout.channels_last {
            let _guard = tch::no_grad_guard();
            let w = self.conv.ws.to_kind(layout.kind);
            let b = self.conv.bs.as_ref().map(|b| b.to_kind(layout.kind));
            NhwcConv::new(&w, b.as_ref(), &ConvSpec::POINTWISE)
        } else {
            None
        };
    }
}

impl nn::Module for Conv1x1 {
    fn forward(&self, xs: &Tensor) -> Tensor {
        if let Some(ys) = self.nhwc.as_ref().and_then(|c| c.forward(xs)) {
            return ys;
        }
        match &self.packed {
            Some(p) => p.forward(xs),
            None => xs.apply(&self.conv),
        }
    }
}

/// Ultralytics `Conv`: Conv2d(k, stride s, padding k/2, groups g, no bias) → BN → SiLU (or identity).
///
/// Paths: `conv.weight`, `bn.{weight,bias,running_mean,running_var}`.
#[derive(Debug)]
pub(super) struct Conv {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
    /// Stride, padding, groups and whether SiLU follows (tch keeps its conv config private; the
    /// prepacked path needs it).
    spec: ConvSpec,
    /// The batch norm lives in `conv`'s weight and bias ([`FoldBn`]).
    folded: bool,
    /// The folded convolution (+ SiLU) through oneDNN with packed weights
    /// ([`InferLayout::prepacked`]).
    packed: Option<PackedConv>,
    /// The folded fp32 3x3 convolution (+ SiLU) in Winograd form, stride 1 or 2, which takes
    /// precedence over `nhwc` and `packed` where it runs (`src/seg/winograd/`).
    winograd: Option<Winograd>,
    /// The folded fp32 convolution (+ SiLU) on our NHWC kernels, which takes precedence over
    /// `packed` (`src/seg/nhwc.rs`).
    nhwc: Option<NhwcConv>,
}

impl Conv {
    /// Conv with SiLU and no grouping.
    pub(super) fn new(p: &nn::Path, c1: i64, c2: i64, k: i64, s: i64) -> Self {
        Self::with_options(p, c1, c2, k, s, 1, true)
    }

    /// Conv with groups `g`; `act = false` leaves out the SiLU.
    pub(super) fn with_options(p: &nn::Path, c1: i64, c2: i64, k: i64, s: i64, g: i64, act: bool) -> Self {
        let cfg = nn::ConvConfig {
            stride: s,
            padding: k / 2,
            groups: g,
            bias: false,
            ws_init: TORCH_CONV_WEIGHT_INIT,
            ..Default::default()
        };
        Self {
            conv: nn::conv2d(p / "conv", c1, c2, k, cfg),
            bn: nn::batch_norm2d(p / "bn", c2, yolo_batch_norm_config()),
            spec: ConvSpec {
                stride: [s, s],
                padding: [k / 2, k / 2],
                groups: g,
                silu: act,
            },
            folded: false,
            packed: None,
            winograd: None,
            nhwc: None,
        }
    }
}

impl nn::ModuleT for Conv {
    /// `(B, c1, H, W) → (B, c2, H/s, W/s)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        if self.folded {
            debug_assert!(!train, "a BN-folded Conv is for inference only");
            if let Some(ys) = self.winograd.as_ref().and_then(|w| w.forward(xs)) {
                return ys;
            }
            if let Some(ys) = self.nhwc.as_ref().and_then(|c| c.forward(xs)) {
                return ys;
            }
            if let Some(p) = &self.packed {
                return p.forward(xs);
            }
            let ys = xs.apply(&self.conv);
            // the prepared model's own SiLU (in place, same maths to rounding: super::act);
            // the unfolded model keeps libtorch's, so `--precision exact` stays PyTorch's numerics
            return if self.spec.silu { super::act::silu_owned(ys) } else { ys };
        }
        let ys = xs.apply(&self.conv).apply_t(&self.bn, train);
        if self.spec.silu {
            ys.silu()
        } else {
            ys
        }
    }
}

impl FoldBn for Conv {
    fn fold_bn(&mut self, layout: &InferLayout) {
        if self.folded {
            return;
        }
        let _guard = tch::no_grad_guard();
        let f = |t: &Tensor| t.to_kind(Kind::Float);
        let bn = &self.bn;
        let n = bn.running_mean.size()[0];
        let opts = (Kind::Float, bn.running_mean.device());
        let gamma = bn.ws.as_ref().map(f).unwrap_or_else(|| Tensor::ones([n], opts));
        let beta = bn.bs.as_ref().map(f).unwrap_or_else(|| Tensor::zeros([n], opts));
        let scale = gamma / (f(&bn.running_var) + yolo_batch_norm_config().eps).sqrt();
        let w = f(&self.conv.ws) * scale.view([-1, 1, 1, 1]);
        let b = beta - f(&bn.running_mean) * &scale;
        self.conv.ws = layout.apply(&w);
        self.conv.bs = Some(b.to_kind(layout.kind));
        self.folded = true;
        if layout.winograd && layout.channels_last {
            if let Some(form) = super::winograd::applies(&self.conv.ws, &self.spec) {
                self.winograd = Winograd::new(form, &self.conv.ws, self.conv.bs.as_ref(), self.spec.silu);
            }
        }
        if layout.nhwc && layout.channels_last {
            self.nhwc = NhwcConv::new(&self.conv.ws, self.conv.bs.as_ref(), &self.spec);
        }
        if layout.prepacked {
            self.packed = PackedConv::new(&self.conv.ws, self.conv.bs.as_ref(), self.spec);
        }
    }
}

/// Ultralytics `DWConv`: a [`Conv`] with `groups = gcd(c1, c2)` (depthwise when c1 == c2).
/// Same paths as [`Conv`].
#[derive(Debug)]
pub(super) struct DwConv(Conv);

impl DwConv {
    pub(super) fn new(p: &nn::Path, c1: i64, c2: i64, k: i64, s: i64, act: bool) -> Self {
        Self(Conv::with_options(p, c1, c2, k, s, gcd(c1, c2), act))
    }
}

impl FoldBn for DwConv {
    fn fold_bn(&mut self, layout: &InferLayout) {
        self.0.fold_bn(layout)
    }
}

impl nn::ModuleT for DwConv {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        self.0.forward_t(xs, train)
    }
}

fn gcd(a: i64, b: i64) -> i64 {
    if b == 0 {
        a.abs()
    } else {
        gcd(b, a % b)
    }
}

/// Every element of `t` as fp32 on the host, row-major (any dtype, device, layout).
pub(crate) fn host_f32(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(
        t.to_kind(Kind::Float)
            .to_device(tch::Device::Cpu)
            .contiguous()
            .view([-1]),
    )
    .expect("an fp32 CPU tensor converts to Vec<f32>")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::ModuleT, Device, Kind};

    #[test]
    fn conv_init_matches_pytorch_default_bounds() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _c = Conv::new(&vs.root(), 64, 128, 3, 1);
        let w = vs.variables()["conv.weight"].shallow_clone();
        // The weights are f32, drawn within the bound rounded to f32 (a hair above the f64 value).
        let bound = (1.0 / ((64 * 9) as f64).sqrt()) as f32 as f64;
        let max = w.abs().max().double_value(&[]);
        assert!(max <= bound && max > 0.9 * bound, "max |w| {max} vs bound {bound}");
        let bn_w = vs.variables()["bn.weight"].shallow_clone();
        assert_eq!(bn_w.sum(Kind::Float).double_value(&[]), 128.0);
    }

    #[test]
    fn dwconv_groups_and_shape() {
        let vs = nn::VarStore::new(Device::Cpu);
        let c = DwConv::new(&vs.root(), 32, 32, 3, 2, true);
        assert_eq!(vs.variables()["conv.weight"].size(), vec![32, 1, 3, 3]);
        let y = c.forward_t(&Tensor::zeros([1, 32, 16, 12], (Kind::Float, Device::Cpu)), false);
        assert_eq!(y.size(), vec![1, 32, 8, 6]);
        assert_eq!(gcd(12, 18), 6);
    }
}
