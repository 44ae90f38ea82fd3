//! The YOLO11 Segment head: Detect (box + class branches, DFL), mask coefficients, and Proto.
use super::conv::{
    torch_conv2d_1x1, torch_conv_bias_init, Conv, Conv1x1, DwConv, FoldBn, InferLayout, TORCH_CONV_WEIGHT_INIT,
};
use super::nhwc::NhwcUpsample2x2;
use tch::nn::Init;
use tch::nn::{self, Module, ModuleT};
use tch::{Kind, Tensor};

/// DFL bins per box side (`reg_max`).
pub(super) const REG_MAX: i64 = 16;
/// Strides of the three detection levels P3, P4, P5, in input pixels.
pub const STRIDES: [i64; 3] = [8, 16, 32];
/// Number of mask prototypes / coefficients (Ultralytics `nm`).
pub const NUM_MASKS: i64 = 32;

/// The frozen integral of Distribution Focal Loss: a 1x1 conv c1→1 with weights 0..c1-1 that
/// turns per-side bin logits into expected distances. Path `conv.weight` (not trainable).
#[derive(Debug)]
pub struct Dfl {
    weight: Tensor,
    c1: i64,
}

impl Dfl {
    pub fn new(p: &nn::Path, c1: i64) -> Self {
        let w = Tensor::arange(c1, (Kind::Float, p.device())).view([1, c1, 1, 1]);
        Self {
            weight: (p / "conv").add("weight", w, false),
            c1,
        }
    }
}

impl Module for Dfl {
    /// `(B, 4*c1, A) → (B, 4, A)`: box channel = side * c1 + bin; sides l, t, r, b.
    fn forward(&self, xs: &Tensor) -> Tensor {
        let (b, _, a) = xs.size3().expect("DFL expects (B, 4*c1, A)");
        let probs = xs.view([b, 4, self.c1, a]).transpose(2, 1).softmax(1, xs.kind()); // [B, c1, 4, A]
        probs
            .conv2d(
                &self.weight.to_kind(xs.kind()),
                None::<Tensor>,
                [1, 1],
                [0, 0],
                [1, 1],
                1,
            )
            .view([b, 4, a])
    }
}

/// Mask prototypes from P3: Conv3x3 c1→c_, ConvTranspose2d(c_, c_, 2, stride 2, bias),
/// Conv3x3 c_→c_, Conv1x1 c_→c2. Paths `cv1`, `upsample`, `cv2`, `cv3`.
#[derive(Debug)]
pub(super) struct Proto {
    cv1: Conv,
    upsample: nn::ConvTranspose2D,
    /// The upsampling on our product kernel, for layouts that run the convolutions there
    /// (`InferLayout::nhwc`).
    upsample_nhwc: Option<NhwcUpsample2x2>,
    cv2: Conv,
    cv3: Conv,
}

impl Proto {
    pub(super) fn new(p: &nn::Path, c1: i64, c_: i64, c2: i64) -> Self {
        let up_cfg = nn::ConvTransposeConfig {
            stride: 2,
            ws_init: TORCH_CONV_WEIGHT_INIT,
            bs_init: torch_conv_bias_init(c_ * 4), // PyTorch: fan_in = weight.size(1) * k * k
            ..Default::default()
        };
        Self {
            cv1: Conv::new(&(p / "cv1"), c1, c_, 3, 1),
            upsample: nn::conv_transpose2d(p / "upsample", c_, c_, 2, up_cfg),
            upsample_nhwc: None,
            cv2: Conv::new(&(p / "cv2"), c_, c_, 3, 1),
            cv3: Conv::new(&(p / "cv3"), c_, c2, 1, 1),
        }
    }
}

impl FoldBn for Proto {
    fn fold_bn(&mut self, l: &InferLayout) {
        for c in [&mut self.cv1, &mut self.cv2, &mut self.cv3] {
            c.fold_bn(l);
        }
        self.upsample_nhwc = if l.nhwc && l.channels_last && l.kind == Kind::Float {
            let _guard = tch::no_grad_guard();
            NhwcUpsample2x2::new(&self.upsample.ws, self.upsample.bs.as_ref())
        } else {
            None
        };
    }
}

impl ModuleT for Proto {
    /// `(B, c1, H, W) → (B, c2, 2H, 2W)`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let x = xs.apply_t(&self.cv1, train);
        let fast = self.upsample_nhwc.as_ref().filter(|_| !train && !x.requires_grad());
        let up = fast
            .and_then(|u| u.forward(&x))
            .unwrap_or_else(|| x.apply(&self.upsample));
        up.apply_t(&self.cv2, train).apply_t(&self.cv3, train)
    }
}

/// Two 3x3 Convs and a biased 1x1 prediction conv: the box (`cv2.i`) and mask (`cv4.i`) branches.
/// Paths `0`, `1`, `2`; `bias` overrides the prediction conv's PyTorch-default bias init.
#[derive(Debug)]
struct ConvBranch {
    c0: Conv,
    c1: Conv,
    pred: Conv1x1,
}

impl ConvBranch {
    fn new(p: &nn::Path, c_in: i64, c_mid: i64, c_out: i64, bias: Option<Init>) -> Self {
        Self {
            c0: Conv::new(&(p / 0), c_in, c_mid, 3, 1),
            c1: Conv::new(&(p / 1), c_mid, c_mid, 3, 1),
            pred: torch_conv2d_1x1(&(p / 2), c_mid, c_out, bias),
        }
    }

    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        xs.apply_t(&self.c0, train).apply_t(&self.c1, train).apply(&self.pred)
    }
}

impl FoldBn for ConvBranch {
    fn fold_bn(&mut self, l: &InferLayout) {
        self.c0.fold_bn(l);
        self.c1.fold_bn(l);
        self.pred.prepare_inference(l);
    }
}

impl FoldBn for ClassBranch {
    fn fold_bn(&mut self, l: &InferLayout) {
        self.dw0.fold_bn(l);
        self.pw0.fold_bn(l);
        self.dw1.fold_bn(l);
        self.pw1.fold_bn(l);
        self.pred.prepare_inference(l);
    }
}

/// The YOLO11 class branch (`cv3.i`): [DWConv3x3 x→x, Conv1x1 x→c3], [DWConv3x3 c3→c3,
/// Conv1x1 c3→c3], biased Conv1x1 c3→nc. Paths `0.0`, `0.1`, `1.0`, `1.1`, `2`.
#[derive(Debug)]
struct ClassBranch {
    dw0: DwConv,
    pw0: Conv,
    dw1: DwConv,
    pw1: Conv,
    pred: Conv1x1,
}

impl ClassBranch {
    fn new(p: &nn::Path, c_in: i64, c3: i64, nc: i64, bias: Option<Init>) -> Self {
        Self {
            dw0: DwConv::new(&(p / 0 / 0), c_in, c_in, 3, 1, true),
            pw0: Conv::new(&(p / 0 / 1), c_in, c3, 1, 1),
            dw1: DwConv::new(&(p / 1 / 0), c3, c3, 3, 1, true),
            pw1: Conv::new(&(p / 1 / 1), c3, c3, 1, 1),
            pred: torch_conv2d_1x1(&(p / 2), c3, nc, bias),
        }
    }

    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        xs.apply_t(&self.dw0, train)
            .apply_t(&self.pw0, train)
            .apply_t(&self.dw1, train)
            .apply_t(&self.pw1, train)
            .apply(&self.pred)
    }
}

/// Initial bias of the box prediction convs (Ultralytics 8.3; 8.4 uses 2.0).
pub(super) const BOX_BIAS_INIT: f64 = 1.0;

/// Initial class bias at `stride`: `ln(5 / nc / (640/stride)^2)`, a prior of about 5 objects per
/// 640² image spread over the classes (Ultralytics keeps 640 whatever the input size).
pub(super) fn class_bias_init(nc: i64, stride: i64) -> f64 {
    (5.0 / nc as f64 / (640.0 / stride as f64).powi(2)).ln()
}

/// Raw Detect outputs, anchors of all levels concatenated (P3 first, row-major within a level).
#[derive(Debug)]
pub struct DetectOutput {
    /// `(B, 4*REG_MAX, A)` DFL logits, channel = side * REG_MAX + bin (sides l, t, r, b).
    pub box_dist: Tensor,
    /// `(B, nc, A)` class logits.
    pub cls_logits: Tensor,
    /// `(h, w)` of each level's feature map.
    pub feature_sizes: [(i64, i64); 3],
}

/// The YOLO11 Detect head over three levels: box branch `cv2.i`, class branch `cv3.i`, `dfl`.
///
/// `c2 = max(16, ch0/4, 4*REG_MAX)`, `c3 = max(ch0, min(nc, 100))`. Bias init as Ultralytics'
/// `bias_init`: box 1.0; class `ln(5 / nc / (640/stride)^2)` per level.
#[derive(Debug)]
pub struct Detect {
    cv2: Vec<ConvBranch>,
    cv3: Vec<ClassBranch>,
    dfl: Dfl,
    nc: i64,
}

impl Detect {
    pub fn new(p: &nn::Path, nc: i64, ch: [i64; 3]) -> Self {
        let c2 = 16.max(ch[0] / 4).max(4 * REG_MAX);
        let c3 = ch[0].max(nc.min(100));
        let mut cv2 = Vec::new();
        let mut cv3 = Vec::new();
        for (i, (&c, &stride)) in ch.iter().zip(STRIDES.iter()).enumerate() {
            cv2.push(ConvBranch::new(
                &(p / "cv2" / i),
                c,
                c2,
                4 * REG_MAX,
                Some(Init::Const(BOX_BIAS_INIT)),
            ));
            let cls_bias = Init::Const(class_bias_init(nc, stride));
            cv3.push(ClassBranch::new(&(p / "cv3" / i), c, c3, nc, Some(cls_bias)));
        }
        Self {
            cv2,
            cv3,
            dfl: Dfl::new(&(p / "dfl"), REG_MAX),
            nc,
        }
    }

    pub fn num_classes(&self) -> i64 {
        self.nc
    }

    /// The frozen DFL integral of this head.
    pub fn dfl(&self) -> &Dfl {
        &self.dfl
    }

    pub(crate) fn fold_bn(&mut self, l: &InferLayout) {
        self.cv2.iter_mut().for_each(|b| b.fold_bn(l));
        self.cv3.iter_mut().for_each(|b| b.fold_bn(l));
    }

    /// `[P3 (B,ch0,H/8,W/8), P4, P5] → DetectOutput`.
    pub fn forward_t(&self, feats: &[Tensor; 3], train: bool) -> DetectOutput {
        let mut boxes = Vec::with_capacity(3);
        let mut classes = Vec::with_capacity(3);
        let mut feature_sizes = [(0, 0); 3];
        for (i, x) in feats.iter().enumerate() {
            let (_, _, h, w) = x.size4().expect("Detect expects (B, C, H, W) features");
            feature_sizes[i] = (h, w);
            boxes.push(self.cv2[i].forward_t(x, train).flatten(2, 3));
            classes.push(self.cv3[i].forward_t(x, train).flatten(2, 3));
        }
        DetectOutput {
            box_dist: Tensor::cat(&boxes, 2),
            cls_logits: Tensor::cat(&classes, 2),
            feature_sizes,
        }
    }
}

/// Training-form outputs of the model (what the loss consumes); [`super::decode_predictions`]
/// turns them into inference form.
#[derive(Debug)]
pub struct SegOutput {
    /// `(B, 4*REG_MAX, A)` DFL logits, channel = side * REG_MAX + bin (sides l, t, r, b).
    pub box_dist: Tensor,
    /// `(B, nc, A)` class logits.
    pub cls_logits: Tensor,
    /// `(B, NUM_MASKS, A)` mask coefficients.
    pub mask_coeffs: Tensor,
    /// `(B, NUM_MASKS, H/4, W/4)` mask prototypes, in the memory format the network left them in
    /// (channels-last on the fast inference paths: read them with `reshape`, not `view`).
    pub proto: Tensor,
    /// `(h, w)` of the P3, P4, P5 feature maps; `A = sum h*w`.
    pub feature_sizes: [(i64, i64); 3],
    /// Strides of the three levels in input pixels ([`STRIDES`]).
    pub strides: [i64; 3],
}

impl SegOutput {
    pub fn num_anchors(&self) -> i64 {
        self.feature_sizes.iter().map(|(h, w)| h * w).sum()
    }

    /// Every output as fp32, contiguous but for the prototypes, which keep their memory format (a
    /// no-op for outputs that already are): what decoding, NMS, masks and the loss take from a
    /// bf16 or channels-last model.
    pub fn into_fp32(self) -> Self {
        let f = |t: Tensor| {
            if t.kind() == tch::Kind::Float && t.is_contiguous() {
                t
            } else {
                t.to_kind(tch::Kind::Float).contiguous()
            }
        };
        Self {
            box_dist: f(self.box_dist),
            cls_logits: f(self.cls_logits),
            mask_coeffs: f(self.mask_coeffs),
            // the prototypes keep their memory format (channels-last on the fast paths): making
            // them NCHW-contiguous here was a transposing libtorch copy of 0.13 ms a frame at 224 px
            // on one Zen 3 core, and the host post-processing reads either layout
            proto: if self.proto.kind() == tch::Kind::Float {
                self.proto
            } else {
                self.proto.to_kind(tch::Kind::Float)
            },
            ..self
        }
    }
}

/// The YOLO11 Segment head = [`Detect`] + mask-coefficient branch `cv4.i` + `Proto` on P3.
/// `c4 = max(ch0/4, nm)`. All paths relative to the head (`model.23` in the full model).
#[derive(Debug)]
pub struct Segment {
    detect: Detect,
    cv4: Vec<ConvBranch>,
    proto: Proto,
}

impl Segment {
    /// `nm` mask coefficients, `npr` prototype channels, `ch` the P3, P4, P5 channels.
    pub fn new(p: &nn::Path, nc: i64, nm: i64, npr: i64, ch: [i64; 3]) -> Self {
        let c4 = (ch[0] / 4).max(nm);
        let cv4 = ch
            .iter()
            .enumerate()
            .map(|(i, &c)| ConvBranch::new(&(p / "cv4" / i), c, c4, nm, None))
            .collect();
        Self {
            detect: Detect::new(p, nc, ch),
            cv4,
            proto: Proto::new(&(p / "proto"), ch[0], npr, nm),
        }
    }

    pub fn detect(&self) -> &Detect {
        &self.detect
    }

    pub(crate) fn fold_bn(&mut self, l: &InferLayout) {
        self.detect.fold_bn(l);
        self.cv4.iter_mut().for_each(|b| b.fold_bn(l));
        self.proto.fold_bn(l);
    }

    /// `[P3, P4, P5]` (strides 8, 16, 32) → [`SegOutput`]; same tensors in train and eval mode.
    pub fn forward_t(&self, feats: &[Tensor; 3], train: bool) -> SegOutput {
        let proto = self.proto.forward_t(&feats[0], train);
        let coeffs: Vec<Tensor> = feats
            .iter()
            .zip(&self.cv4)
            .map(|(x, branch)| branch.forward_t(x, train).flatten(2, 3))
            .collect();
        let det = self.detect.forward_t(feats, train);
        SegOutput {
            box_dist: det.box_dist,
            cls_logits: det.cls_logits,
            mask_coeffs: Tensor::cat(&coeffs, 2),
            proto,
            feature_sizes: det.feature_sizes,
            strides: STRIDES,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn proto_transpose_conv_uses_pytorch_default_bounds() {
        let vs = nn::VarStore::new(Device::Cpu);
        let proto = Proto::new(&vs.root(), 64, 64, NUM_MASKS);
        let vars = vs.variables();
        let (w, b) = (&vars["upsample.weight"], &vars["upsample.bias"]);
        assert_eq!(w.size(), vec![64, 64, 2, 2]);
        let bound = 1.0 / ((64 * 4) as f64).sqrt(); // fan_in = out_channels * k * k
        for t in [w, b] {
            let max = t.abs().max().double_value(&[]);
            assert!(max <= bound && max > 0.5 * bound, "max {max} vs bound {bound}");
        }
        let y = tch::no_grad(|| proto.forward_t(&Tensor::rand([1, 64, 5, 7], (Kind::Float, Device::Cpu)), false));
        assert_eq!(y.size(), vec![1, NUM_MASKS, 10, 14]);
    }
}
