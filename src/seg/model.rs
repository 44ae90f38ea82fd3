//! The YOLO11-seg graph (Ultralytics layers 0-23, state-dict paths `model.{i}.…`), with a slot
//! for one optional module per neck level (P3, P4, P5) between the neck and the Segment head.
use super::attention::C2Psa;
use super::blocks::{C3k2, Sppf};
use super::config::SegModelConfig;
use super::conv::{Conv, FoldBn, InferLayout};
use super::head::{SegOutput, Segment, NUM_MASKS, STRIDES};
use super::neck::NeckModule;
pub use super::neck::{NeckLevel, NeckOp};
use tch::nn;
use tch::Tensor;

/// YOLO11-seg: backbone (layers 0-10), PAN neck (11-22) and Segment head (23).
#[derive(Debug)]
pub struct YoloSeg {
    cfg: SegModelConfig,
    /// Numeric layout after [`YoloSeg::prepare_inference`] (`None`: as built, trainable).
    inference: Option<InferLayout>,
    levels: [NeckLevel; 3],
    // backbone
    l0: Conv,
    l1: Conv,
    l2: C3k2,
    l3: Conv,
    l4: C3k2,
    l5: Conv,
    l6: C3k2,
    l7: Conv,
    l8: C3k2,
    l9: Sppf,
    l10: C2Psa,
    // neck (11, 14 upsample; 12, 15, 18, 21 concat: no weights)
    l13: C3k2,
    l16: C3k2,
    l17: Conv,
    l19: C3k2,
    l20: Conv,
    l22: C3k2,
    neck_modules: [Option<NeckModule>; 3],
    head: Segment,
}

impl YoloSeg {
    /// Builds the model `cfg` describes under `p` (pass `vs.root()` for Ultralytics names): plain
    /// YOLO11-seg, or SRG-YOLO when `cfg.srg` is set (SRG variables under `srg.{0,1,2}`).
    ///
    /// # Panics
    /// If `cfg` does not [`validate`](SegModelConfig::validate): validate user configs first.
    pub fn new(p: &nn::Path, cfg: &SegModelConfig) -> Self {
        match &cfg.srg {
            Some(srg) => Self::with_neck_modules(p, cfg, crate::seg::srg::srg_neck_modules(srg)),
            None => Self::with_neck_modules(p, cfg, |_, _| None),
        }
    }

    /// Builds the model and, for each neck level, the module `build(p, level)` returns (e.g. the
    /// SRG module); `p` is the model's root path, so the module chooses its own variable names.
    pub fn with_neck_modules(
        p: &nn::Path,
        cfg: &SegModelConfig,
        mut build: impl FnMut(&nn::Path, &NeckLevel) -> Option<NeckModule>,
    ) -> Self {
        if let Err(e) = cfg.validate() {
            panic!("invalid SegModelConfig: {e}");
        }
        let mult = cfg.scale.multiples();
        let ch = |c: i64| mult.channels(c);
        let n2 = mult.repeats(2);
        let c3k = |yaml: bool| yaml || cfg.scale.forces_c3k();
        let m = |i: usize| p / "model" / i;
        let nc = cfg.num_classes as i64;
        let c3k2 = |i, c1, c2, yaml_c3k, e| C3k2::new(&m(i), c1, c2, n2, c3k(yaml_c3k), e, true);

        let (c0, c1, c2, c3) = (ch(64), ch(128), ch(256), ch(256));
        let (c4, c5, c6, c7) = (ch(512), ch(512), ch(512), ch(1024));
        let (c8, c9, c10) = (ch(1024), ch(1024), ch(1024));
        let (c13, c16, c17, c19, c20, c22) = (ch(512), ch(256), ch(256), ch(512), ch(512), ch(1024));
        let levels = [
            NeckLevel {
                index: 0,
                channels: c16,
                stride: STRIDES[0],
            },
            NeckLevel {
                index: 1,
                channels: c19,
                stride: STRIDES[1],
            },
            NeckLevel {
                index: 2,
                channels: c22,
                stride: STRIDES[2],
            },
        ];
        Self {
            cfg: cfg.clone(),
            inference: None,
            levels,
            l0: Conv::new(&m(0), cfg.in_channels as i64, c0, 3, 2),
            l1: Conv::new(&m(1), c0, c1, 3, 2),
            l2: c3k2(2, c1, c2, false, 0.25),
            l3: Conv::new(&m(3), c2, c3, 3, 2),
            l4: c3k2(4, c3, c4, false, 0.25),
            l5: Conv::new(&m(5), c4, c5, 3, 2),
            l6: c3k2(6, c5, c6, true, 0.5),
            l7: Conv::new(&m(7), c6, c7, 3, 2),
            l8: c3k2(8, c7, c8, true, 0.5),
            l9: Sppf::new(&m(9), c8, c9, 5),
            l10: C2Psa::new(&m(10), c9, c10, n2, 0.5),
            l13: c3k2(13, c10 + c6, c13, false, 0.5),
            l16: c3k2(16, c13 + c4, c16, false, 0.5),
            l17: Conv::new(&m(17), c16, c17, 3, 2),
            l19: c3k2(19, c17 + c13, c19, false, 0.5),
            l20: Conv::new(&m(20), c19, c20, 3, 2),
            l22: c3k2(22, c20 + c10, c22, true, 0.5),
            neck_modules: [build(p, &levels[0]), build(p, &levels[1]), build(p, &levels[2])],
            head: Segment::new(&m(23), nc, NUM_MASKS, ch(256), [c16, c19, c22]),
        }
    }

    pub fn config(&self) -> &SegModelConfig {
        &self.cfg
    }

    /// Turns the model into an inference model: batch norms folded into the convolutions, every
    /// variable of `vs` (the model's VarStore) converted to `layout`. [`YoloSeg::infer`] then
    /// feeds inputs in that layout. Irreversible: reload the weights to train again.
    pub fn prepare_inference(&mut self, vs: &nn::VarStore, layout: InferLayout) {
        self.fold_bn(&layout);
        convert_var_store(vs, &layout);
        for m in self.neck_modules.iter_mut().flatten() {
            m.prepare_inference(&layout);
        }
        self.inference = Some(layout);
    }

    /// The layout set by [`YoloSeg::prepare_inference`], if any.
    pub fn inference_layout(&self) -> Option<InferLayout> {
        self.inference
    }

    /// Inference forward pass: `xs` (fp32, any layout) converted to the model's layout, eval
    /// mode, no autograd; every output returned as contiguous fp32 (decode, NMS and masks run in
    /// fp32 whatever the model's dtype: bf16 box decoding would cost about a pixel).
    pub fn infer(&self, xs: &Tensor) -> SegOutput {
        let layout = self.inference.unwrap_or(InferLayout::FP32);
        tch::no_grad(|| self.forward_t(&layout.apply(xs), false)).into_fp32()
    }

    /// Folds every batch norm into its convolution and converts the folded weights to `layout`
    /// (inference only; see `FoldBn`). The other variables (prediction convs, the DFL, the
    /// neck modules) stay in the VarStore: convert them with `convert_var_store` to the same
    /// layout. [`crate::seg::Segmenter`] does both.
    pub fn fold_bn(&mut self, layout: &InferLayout) {
        for c in [
            &mut self.l0,
            &mut self.l1,
            &mut self.l3,
            &mut self.l5,
            &mut self.l7,
            &mut self.l17,
            &mut self.l20,
        ] {
            c.fold_bn(layout);
        }
        for c in [
            &mut self.l2,
            &mut self.l4,
            &mut self.l6,
            &mut self.l8,
            &mut self.l13,
            &mut self.l16,
            &mut self.l19,
            &mut self.l22,
        ] {
            c.fold_bn(layout);
        }
        self.l9.fold_bn(layout);
        self.l10.fold_bn(layout);
        self.head.fold_bn(layout);
    }

    /// The three neck outputs (layers 16, 19, 22) the head reads.
    pub fn neck_levels(&self) -> [NeckLevel; 3] {
        self.levels
    }

    pub fn head(&self) -> &Segment {
        &self.head
    }

    /// Backbone + neck: `(B, in_channels, H, W)`, H and W multiples of 32 →
    /// `[P3 (B, c16, H/8, W/8), P4 (B, c19, H/16, W/16), P5 (B, c22, H/32, W/32)]`
    /// (outputs of layers 16, 19, 22, before any neck module).
    pub fn neck_t(&self, xs: &Tensor, train: bool) -> [Tensor; 3] {
        let (_, _, h, w) = xs.size4().expect("YoloSeg expects (B, C, H, W) input");
        assert!(
            h % 32 == 0 && w % 32 == 0,
            "YoloSeg input {h}x{w} must be a multiple of 32 (letterbox first)"
        );
        let x = xs
            .apply_t(&self.l0, train)
            .apply_t(&self.l1, train)
            .apply_t(&self.l2, train); // [B, c2, H/4, W/4]
        let x4 = x.apply_t(&self.l3, train).apply_t(&self.l4, train); // [B, c4, H/8, W/8]
        let x6 = x4.apply_t(&self.l5, train).apply_t(&self.l6, train); // [B, c6, H/16, W/16]
        let x10 = x6
            .apply_t(&self.l7, train)
            .apply_t(&self.l8, train)
            .apply_t(&self.l9, train)
            .apply_t(&self.l10, train); // [B, c10, H/32, W/32]
        let x13 = Tensor::cat(&[up2(&x10), x6], 1).apply_t(&self.l13, train); // [B, c13, H/16, W/16]
        let x16 = Tensor::cat(&[up2(&x13), x4], 1).apply_t(&self.l16, train); // [B, c16, H/8, W/8]
        let x19 = Tensor::cat(&[x16.apply_t(&self.l17, train), x13], 1).apply_t(&self.l19, train); // [B, c19, H/16, W/16]
        let x22 = Tensor::cat(&[x19.apply_t(&self.l20, train), x10], 1).apply_t(&self.l22, train); // [B, c22, H/32, W/32]
        [x16, x19, x22]
    }

    /// Applies the per-level neck modules (identity where none) to `[P3, P4, P5]`.
    pub fn refine_t(&self, feats: [Tensor; 3], train: bool) -> [Tensor; 3] {
        let [p3, p4, p5] = feats;
        let apply = |x: Tensor, m: &Option<NeckModule>| match m {
            Some(m) => m.forward_t(&x, train),
            None => x,
        };
        [
            apply(p3, &self.neck_modules[0]),
            apply(p4, &self.neck_modules[1]),
            apply(p5, &self.neck_modules[2]),
        ]
    }

    /// Segment head on `[P3, P4, P5]` → raw outputs.
    pub fn head_t(&self, feats: &[Tensor; 3], train: bool) -> SegOutput {
        self.head.forward_t(feats, train)
    }

    /// Full forward: neck → per-level modules → head. `(B, in_channels, H, W)` →
    /// [`SegOutput`] with `box_dist (B, 64, A)`, `cls_logits (B, nc, A)`, `mask_coeffs (B, 32, A)`,
    /// `proto (B, 32, H/4, W/4)`, `A = HW/64 + HW/256 + HW/1024`. The same tensors in train and
    /// eval mode (`train` switches batch norm); see [`super::decode_predictions`] for inference.
    pub fn forward_t(&self, xs: &Tensor, train: bool) -> SegOutput {
        let feats = self.refine_t(self.neck_t(xs, train), train);
        self.head_t(&feats, train)
    }
}

/// Converts every floating-point variable of `vs` to `layout` in place (dtype; 4-d weights to
/// channels-last when asked), so the modules that hold them see the change.
pub(super) fn convert_var_store(vs: &nn::VarStore, layout: &InferLayout) {
    let _guard = tch::no_grad_guard();
    for (_, mut v) in vs.variables() {
        if v.is_floating_point() {
            let new = layout.apply(&v);
            v.set_data(&new);
        }
    }
}

/// Nearest-neighbour ×2 upsampling (layers 11, 14).
fn up2(xs: &Tensor) -> Tensor {
    let (_, _, h, w) = xs.size4().expect("upsample expects (B, C, H, W)");
    xs.upsample_nearest2d([2 * h, 2 * w], 2.0, 2.0)
}

/// Parameter count as PyTorch's `model.parameters()` counts it: every variable except batch-norm
/// running statistics (so the frozen DFL weights count).
pub fn count_parameters(vs: &nn::VarStore) -> i64 {
    vs.variables()
        .iter()
        .filter(|(name, _)| !(name.ends_with(".running_mean") || name.ends_with(".running_var")))
        .map(|(_, t)| t.numel() as i64)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seg::head::{class_bias_init, BOX_BIAS_INIT};
    use crate::seg::{decode_predictions, Scale};
    use tch::{Device, Kind};

    fn build(cfg: &SegModelConfig) -> (nn::VarStore, YoloSeg) {
        let vs = nn::VarStore::new(Device::Cpu);
        let model = YoloSeg::new(&vs.root(), cfg);
        (vs, model)
    }

    #[test]
    fn parameter_counts_match_ultralytics() {
        let expected = [
            (Scale::N, 2_876_848),
            (Scale::S, 10_113_248),
            (Scale::M, 22_420_896),
            (Scale::L, 27_678_368),
            (Scale::X, 62_142_656),
        ];
        for (scale, want) in expected {
            let (vs, _) = build(&SegModelConfig::with_scale(scale, 80));
            assert_eq!(count_parameters(&vs), want, "{scale:?}");
        }
    }

    #[test]
    fn state_dict_names_follow_ultralytics() {
        let (vs, _) = build(&SegModelConfig::n(7));
        let vars = vs.variables();
        for name in [
            "model.0.conv.weight",
            "model.0.bn.running_var",
            "model.2.m.0.cv1.conv.weight",
            "model.6.m.0.m.1.cv2.bn.bias",
            "model.10.m.0.attn.qkv.conv.weight",
            "model.10.m.0.ffn.1.bn.weight",
            "model.23.cv2.0.0.conv.weight",
            "model.23.cv2.2.2.bias",
            "model.23.cv3.1.0.0.conv.weight",
            "model.23.cv3.1.1.1.bn.weight",
            "model.23.cv3.0.2.weight",
            "model.23.cv4.2.2.weight",
            "model.23.proto.upsample.weight",
            "model.23.proto.cv3.conv.weight",
            "model.23.dfl.conv.weight",
        ] {
            assert!(vars.contains_key(name), "missing {name}");
        }
        assert!(vars.keys().all(|k| !k.contains("__")), "a path was created twice");
        assert_eq!(vars["model.23.dfl.conv.weight"].size(), vec![1, 16, 1, 1]);
        assert_eq!(vars["model.23.cv3.0.0.0.conv.weight"].size(), vec![64, 1, 3, 3]);
    }

    #[test]
    fn output_shapes_square_and_non_square() {
        let (_vs, model) = build(&SegModelConfig::n(7));
        for (b, h, w) in [(2, 256, 256), (1, 160, 224)] {
            let x = Tensor::rand([b, 3, h, w], (Kind::Float, Device::Cpu));
            let out = tch::no_grad(|| model.forward_t(&x, false));
            let a = (h / 8) * (w / 8) + (h / 16) * (w / 16) + (h / 32) * (w / 32);
            assert_eq!(out.box_dist.size(), vec![b, 64, a]);
            assert_eq!(out.cls_logits.size(), vec![b, 7, a]);
            assert_eq!(out.mask_coeffs.size(), vec![b, 32, a]);
            assert_eq!(out.proto.size(), vec![b, 32, h / 4, w / 4]);
            assert_eq!(out.feature_sizes, [(h / 8, w / 8), (h / 16, w / 16), (h / 32, w / 32)]);
            assert_eq!(out.strides, [8, 16, 32]);
            assert_eq!(out.num_anchors(), a);
            let y = decode_predictions(&out);
            assert_eq!(y.size(), vec![b, 4 + 7 + 32, a]);
        }
    }

    #[test]
    fn head_bias_init() {
        let (vs, _) = build(&SegModelConfig::n(7));
        let vars = vs.variables();
        for (i, stride) in STRIDES.iter().enumerate() {
            let bx = &vars[&format!("model.23.cv2.{i}.2.bias")];
            assert_eq!(bx.size(), vec![64]);
            assert!(bx.eq(BOX_BIAS_INIT).all().int64_value(&[]) == 1);
            let cls = &vars[&format!("model.23.cv3.{i}.2.bias")];
            let want = (5.0f64 / 7.0 / (640.0 / *stride as f64).powi(2)).ln();
            assert!((class_bias_init(7, *stride) - want).abs() < 1e-12);
            let max_err = (cls - want).abs().max().double_value(&[]);
            assert!(max_err < 1e-6, "level {i}: {max_err}");
        }
        // mask-coefficient bias keeps PyTorch's default U(±1/sqrt(fan_in)), fan_in = c4 = 32 for n
        let mc = &vars["model.23.cv4.0.2.bias"];
        assert!(mc.abs().max().double_value(&[]) <= 1.0 / 32f64.sqrt());
        assert!(mc.abs().max().double_value(&[]) > 0.0);
    }

    #[test]
    fn neck_modules_see_each_level() {
        #[derive(Debug)]
        struct Scale2;
        impl tch::nn::ModuleT for Scale2 {
            fn forward_t(&self, xs: &Tensor, _train: bool) -> Tensor {
                xs * 2.0
            }
        }
        impl NeckOp for Scale2 {}
        let cfg = SegModelConfig::n(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut seen = Vec::new();
        let model = YoloSeg::with_neck_modules(&vs.root(), &cfg, |_, level| {
            seen.push(*level);
            (level.index == 1).then(|| Box::new(Scale2) as NeckModule)
        });
        assert_eq!(
            seen.iter().map(|l| (l.channels, l.stride)).collect::<Vec<_>>(),
            [(64, 8), (128, 16), (256, 32)]
        );
        let x = Tensor::rand([1, 3, 64, 64], (Kind::Float, Device::Cpu));
        tch::no_grad(|| {
            let feats = model.neck_t(&x, false);
            let refined = model.refine_t(model.neck_t(&x, false), false);
            assert!(refined[0].equal(&feats[0]) && refined[2].equal(&feats[2]));
            assert!(refined[1].equal(&(&feats[1] * 2.0)));
        });
    }

    #[test]
    fn grey_input_channels() {
        let cfg = SegModelConfig {
            in_channels: 1,
            ..SegModelConfig::n(7)
        };
        let (vs, model) = build(&cfg);
        assert_eq!(vs.variables()["model.0.conv.weight"].size(), vec![16, 1, 3, 3]);
        let out = tch::no_grad(|| model.forward_t(&Tensor::rand([1, 1, 64, 96], (Kind::Float, Device::Cpu)), false));
        assert_eq!(out.proto.size(), vec![1, 32, 16, 24]);
    }

    #[test]
    fn train_forward_backpropagates_to_every_trainable_variable_but_not_dfl() {
        let (vs, model) = build(&SegModelConfig::n(2));
        let x = Tensor::rand([2, 3, 64, 64], (Kind::Float, Device::Cpu));
        let out = model.forward_t(&x, true);
        let loss = out.box_dist.mean(Kind::Float)
            + out.cls_logits.mean(Kind::Float)
            + out.mask_coeffs.mean(Kind::Float)
            + out.proto.mean(Kind::Float);
        loss.backward();
        let trainable = vs.trainable_variables();
        assert!(trainable.iter().all(|t| t.grad().defined()));
        let vars = vs.variables();
        let dfl = &vars["model.23.dfl.conv.weight"];
        assert!(!dfl.requires_grad());
        let n_trainable: i64 = trainable.iter().map(|t| t.numel() as i64).sum();
        assert_eq!(n_trainable + 16, count_parameters(&vs));
    }

    #[test]
    fn bf16_forward_runs_and_decode_is_fp32() {
        let (mut vs, model) = build(&SegModelConfig::n(7));
        vs.bfloat16();
        let x = Tensor::rand([1, 3, 64, 96], (Kind::BFloat16, Device::Cpu));
        let out = tch::no_grad(|| model.forward_t(&x, false));
        assert_eq!(out.proto.kind(), Kind::BFloat16);
        let y = decode_predictions(&out);
        assert_eq!(y.kind(), Kind::Float);
        assert_eq!(y.size(), vec![1, 4 + 7 + 32, 96 + 24 + 6]);
        assert!(y.isfinite().all().int64_value(&[]) == 1);
    }

    /// Gives every batch norm non-trivial statistics and affine parameters (fresh models have
    /// mean 0, var 1, weight 1, bias 0, which would make a BN fold trivially right).
    fn randomise_batch_norms(vs: &nn::VarStore) {
        tch::manual_seed(7);
        tch::no_grad(|| {
            for (name, mut v) in vs.variables() {
                if name.contains(".bn.") {
                    let r = Tensor::rand_like(&v);
                    let new = if name.ends_with("running_var") {
                        r * 1.5 + 0.25
                    } else if name.ends_with("weight") {
                        r + 0.5
                    } else {
                        (r - 0.5) * 0.4
                    };
                    v.copy_(&new);
                }
            }
        });
    }

    fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
        let d = (a - b).abs().max().double_value(&[]);
        d / b.abs().max().double_value(&[]).max(1e-12)
    }

    #[test]
    fn folded_inference_matches_the_trained_model_plain_and_srg() {
        for srg in [None, Some(crate::seg::SrgConfig::default())] {
            let cfg = SegModelConfig::n(3).with_imgsz(64).with_srg(srg.clone());
            let x = Tensor::rand([2, 3, 64, 96], (Kind::Float, Device::Cpu));
            let (vs, model) = build(&cfg);
            randomise_batch_norms(&vs);
            let exact = model.infer(&x);
            // our kernels wherever they run (on an AVX-512 CPU beside oneDNN's path, a candidate of
            // `--precision auto`: src/seg/auto.rs)
            let ours = InferLayout::our_kernels().map(|l| (l, 1e-4));
            for (layout, tol) in ours.into_iter().chain([
                (InferLayout::FP32, 1e-4),
                // ATen's convolutions and the prepacked oneDNN path, whichever this CPU defaults to
                (
                    InferLayout::channels_last(Kind::Float, Device::Cpu).with_prepacking(),
                    1e-4,
                ),
                // what this CPU kind takes (held to AVX2: Winograd beside the kept primitives)
                (InferLayout::channels_last(Kind::Float, Device::Cpu), 1e-4),
                // ATen's convolutions, the 3x3 stride-1 ones in Winograd form where available
                (
                    InferLayout::channels_last(Kind::Float, Device::Cpu).without_prepacking(),
                    1e-4,
                ),
                (
                    InferLayout::channels_last(Kind::Float, Device::Cpu)
                        .without_prepacking()
                        .without_winograd(),
                    1e-4,
                ),
                (
                    InferLayout::channels_last(Kind::BFloat16, Device::Cpu).with_prepacking(),
                    0.1,
                ),
                (
                    InferLayout::channels_last(Kind::BFloat16, Device::Cpu).without_prepacking(),
                    0.1,
                ),
            ]) {
                let (mut vs2, mut m2) = build(&cfg);
                vs2.copy(&vs).unwrap();
                m2.prepare_inference(&vs2, layout);
                let got = m2.infer(&x);
                for (name, a, b) in [
                    ("box", &got.box_dist, &exact.box_dist),
                    ("cls", &got.cls_logits, &exact.cls_logits),
                    ("coeffs", &got.mask_coeffs, &exact.mask_coeffs),
                    ("proto", &got.proto, &exact.proto),
                ] {
                    assert_eq!(a.kind(), Kind::Float);
                    // (the prototypes keep the network's layout: NCHW or dense channels-last)
                    let channels_last = || a.stride() == crate::seg::to_channels_last(a).stride();
                    assert!(
                        a.is_contiguous() || (name == "proto" && channels_last()),
                        "{name} must come out contiguous ({:?})",
                        a.stride()
                    );
                    let e = rel_err(a, b);
                    assert!(
                        e < tol,
                        "srg {} {layout:?} {name}: rel err {e:.2e} >= {tol}",
                        srg.is_some()
                    );
                }
            }
        }
    }
}
