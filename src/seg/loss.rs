//! The YOLO11-seg training loss (Ultralytics 8.3.0 `v8SegmentationLoss`): task-aligned assignment,
//! BCE class loss, CIoU + DFL box loss, prototype mask loss over overlap label maps, and the
//! Ultralytics gains, `total = (7.5 box + 7.5 seg + 0.5 cls + 1.5 dfl) * batch`.
//!
//! Everything is computed in fp32 whatever the model's dtype (the outputs are cast first; the
//! gradient flows back through the cast).
use super::assigner::{bbox_ciou, TaskAlignedAssigner};
use super::decode::anchor_points;
use super::head::{SegOutput, NUM_MASKS, REG_MAX};
use super::targets::SegTargets;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Reduction, Tensor};

/// Gains and assigner settings of the loss; defaults are Ultralytics' (`box 7.5, cls 0.5, dfl 1.5`,
/// the mask loss reusing the box gain, assigner topk 10, alpha 0.5, beta 6.0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegLossConfig {
    /// Gain of the CIoU box loss (Ultralytics `box`).
    pub box_gain: f64,
    /// Gain of the BCE class loss (`cls`).
    pub cls_gain: f64,
    /// Gain of the distribution focal loss (`dfl`).
    pub dfl_gain: f64,
    /// Gain of the mask loss; Ultralytics multiplies it by `box` too.
    pub mask_gain: f64,
    /// Assigner: anchors kept per GT.
    pub topk: i64,
    /// Assigner: class-score exponent of the alignment metric.
    pub alpha: f64,
    /// Assigner: IoU exponent of the alignment metric.
    pub beta: f64,
}

impl Default for SegLossConfig {
    fn default() -> Self {
        Self {
            box_gain: 7.5,
            cls_gain: 0.5,
            dfl_gain: 1.5,
            mask_gain: 7.5,
            topk: 10,
            alpha: 0.5,
            beta: 6.0,
        }
    }
}

/// Targets that do not fit the model output (all caused by the caller's data).
#[derive(Debug, thiserror::Error)]
pub enum SegLossError {
    #[error("model output is malformed: {0}")]
    Output(String),
    /// A model output tensor whose shape cannot be read (the libtorch error is the source).
    #[error("model output is malformed")]
    OutputTensor(#[from] tch::TchError),
    #[error("targets have {got} images, the model output {expected}")]
    BatchSize { got: usize, expected: usize },
    #[error("image {image}, instance {instance}: class id {class_id} is not below the {num_classes} classes")]
    ClassId {
        image: usize,
        instance: usize,
        class_id: usize,
        num_classes: usize,
    },
    #[error("image {image}, instance {instance}: box {box_xyxy_px:?} is not finite")]
    BoxNotFinite {
        image: usize,
        instance: usize,
        box_xyxy_px: [f32; 4],
    },
    #[error("overlap masks have shape {got:?}, expected {expected:?} (batch, prototype height, width)")]
    MaskShape { got: Vec<i64>, expected: Vec<i64> },
}

/// The loss of one batch.
#[derive(Debug)]
pub struct LossParts {
    /// `(box + seg + cls + dfl) * batch` as a scalar with gradients: call `backward()` on it.
    pub total: Tensor,
    /// Box (CIoU) loss, gain applied, detached; per batch element like Ultralytics' log.
    pub box_loss: Tensor,
    /// Mask loss, gain applied, detached.
    pub seg_loss: Tensor,
    /// Class (BCE) loss, gain applied, detached.
    pub cls_loss: Tensor,
    /// Distribution focal loss, gain applied, detached.
    pub dfl_loss: Tensor,
}

impl LossParts {
    /// `[box, seg, cls, dfl]` as numbers (Ultralytics' `loss_items` order).
    pub fn components(&self) -> [f64; 4] {
        [&self.box_loss, &self.seg_loss, &self.cls_loss, &self.dfl_loss].map(|t| t.double_value(&[]))
    }
}

/// The YOLO11-seg loss.
#[derive(Debug, Clone)]
pub struct SegLoss {
    cfg: SegLossConfig,
    assigner: TaskAlignedAssigner,
}

/// Upper clamp of the DFL targets, `reg_max - 1 - 0.01` bins.
const DFL_TARGET_MAX: f64 = (REG_MAX - 1) as f64 - 0.01;

impl SegLoss {
    pub fn new(cfg: &SegLossConfig) -> Self {
        let assigner = TaskAlignedAssigner {
            topk: cfg.topk,
            alpha: cfg.alpha,
            beta: cfg.beta,
            eps: 1e-9,
        };
        Self { cfg: *cfg, assigner }
    }

    pub fn config(&self) -> &SegLossConfig {
        &self.cfg
    }

    /// Loss of model outputs `out` (training form, see [`SegOutput`]) against `targets`.
    ///
    /// # Shapes
    /// `out.box_dist (B, 64, A)`, `out.cls_logits (B, nc, A)`, `out.mask_coeffs (B, 32, A)`,
    /// `out.proto (B, 32, Hm, Wm)`; `targets.overlap_masks (B, Hm, Wm)`, `targets.instances` B lists.
    pub fn loss(&self, out: &SegOutput, targets: &SegTargets) -> Result<LossParts, SegLossError> {
        let (bs, nc, na) = check_output(out)?;
        let device = out.cls_logits.device();
        let gt = GtTensors::new(targets, bs, nc, device)?;
        let (_, _, mask_h, mask_w) = out.proto.size4()?;
        let got = targets.overlap_masks.size();
        if got != [bs, mask_h, mask_w] {
            return Err(SegLossError::MaskShape {
                got,
                expected: vec![bs, mask_h, mask_w],
            });
        }

        let pred_scores = out.cls_logits.to_kind(Kind::Float).permute([0, 2, 1]).contiguous(); // [B, A, nc]
        let pred_distri = out.box_dist.to_kind(Kind::Float).permute([0, 2, 1]).contiguous(); // [B, A, 64]
        let pred_masks = out.mask_coeffs.to_kind(Kind::Float).permute([0, 2, 1]).contiguous(); // [B, A, 32]
        let proto = out.proto.to_kind(Kind::Float); // [B, 32, Hm, Wm]
        let (p3_h, p3_w) = out.feature_sizes[0];
        let imgsz_hw = [(p3_h * out.strides[0]) as f64, (p3_w * out.strides[0]) as f64];
        let (anchors, stride_tensor) = anchor_points(&out.feature_sizes, &out.strides, Kind::Float, device); // [A, 2], [A, 1]
        debug_assert_eq!(anchors.size()[0], na);

        let pred_bboxes = bbox_decode(&anchors, &pred_distri); // [B, A, 4] xyxy, grid units
        let assigned = self.assigner.assign(
            &pred_scores.detach().sigmoid(),
            &(pred_bboxes.detach() * &stride_tensor),
            &(&anchors * &stride_tensor),
            &gt.labels,
            &gt.bboxes,
            &gt.mask,
        );
        let target_scores_sum = assigned.target_scores.sum(Kind::Float).clamp_min(1.0);

        let cls = pred_scores
            .binary_cross_entropy_with_logits::<Tensor>(&assigned.target_scores, None, None, Reduction::None)
            .sum(Kind::Float)
            / &target_scores_sum;

        let fg_per_image = Vec::<i64>::try_from(
            assigned
                .fg_mask
                .sum_dim_intlist([1].as_slice(), false, Kind::Int64)
                .to_device(Device::Cpu),
        )?;
        let n_fg: i64 = fg_per_image.iter().sum();
        let zero_graph = || (&proto * 0.0).sum(Kind::Float) + (&pred_masks * 0.0).sum(Kind::Float);

        let (box_loss, dfl, seg) = if n_fg > 0 {
            let fg = &assigned.fg_mask;
            let target_bboxes_grid = &assigned.target_bboxes / &stride_tensor;
            let (box_loss, dfl) = bbox_loss(
                &pred_distri,
                &pred_bboxes,
                &anchors,
                &target_bboxes_grid,
                &assigned.target_scores,
                &target_scores_sum,
                fg,
            );
            let seg = mask_loss(&MaskLossInputs {
                fg,
                fg_per_image: &fg_per_image,
                overlap_masks: &targets.overlap_masks.to_device(device),
                target_gt_idx: &assigned.target_gt_idx,
                target_bboxes_px: &assigned.target_bboxes,
                proto: &proto,
                pred_masks: &pred_masks,
                imgsz_hw,
            }) / n_fg as f64;
            (box_loss, dfl, seg)
        } else {
            let zero = Tensor::zeros([], (Kind::Float, device));
            (zero.shallow_clone(), zero, zero_graph())
        };

        let box_loss = box_loss * self.cfg.box_gain;
        let seg = seg * self.cfg.mask_gain;
        let cls = cls * self.cfg.cls_gain;
        let dfl = dfl * self.cfg.dfl_gain;
        let total = Tensor::stack(&[&box_loss, &seg, &cls, &dfl], 0).sum(Kind::Float) * bs as f64;
        Ok(LossParts {
            total,
            box_loss: box_loss.detach(),
            seg_loss: seg.detach(),
            cls_loss: cls.detach(),
            dfl_loss: dfl.detach(),
        })
    }
}

/// `(B, nc, A)` of a well-formed output.
fn check_output(out: &SegOutput) -> Result<(i64, i64, i64), SegLossError> {
    let bad = |what: &str, t: &Tensor| SegLossError::Output(format!("{what} has shape {:?}", t.size()));
    let (bs, nc, na) = out.cls_logits.size3().map_err(|_| bad("cls_logits", &out.cls_logits))?;
    if out.box_dist.size() != [bs, 4 * REG_MAX, na] {
        return Err(bad("box_dist", &out.box_dist));
    }
    if out.mask_coeffs.size() != [bs, NUM_MASKS, na] {
        return Err(bad("mask_coeffs", &out.mask_coeffs));
    }
    let p = out.proto.size();
    if p.len() != 4 || p[0] != bs || p[1] != NUM_MASKS {
        return Err(bad("proto", &out.proto));
    }
    if out.num_anchors() != na {
        return Err(SegLossError::Output(format!(
            "{na} anchors but feature sizes {:?}",
            out.feature_sizes
        )));
    }
    Ok((bs, nc, na))
}

/// The targets padded to `M = max instances per image` slots, on the model's device.
struct GtTensors {
    /// `(B, M, 1)` Int64.
    labels: Tensor,
    /// `(B, M, 4)` xyxy pixels.
    bboxes: Tensor,
    /// `(B, M, 1)` Float, 1 for real slots.
    mask: Tensor,
}

impl GtTensors {
    fn new(targets: &SegTargets, bs: i64, nc: i64, device: Device) -> Result<Self, SegLossError> {
        if targets.instances.len() != bs as usize {
            return Err(SegLossError::BatchSize {
                got: targets.instances.len(),
                expected: bs as usize,
            });
        }
        let m = targets.instances.iter().map(Vec::len).max().unwrap_or(0);
        let mut labels = vec![0i64; bs as usize * m];
        let mut bboxes = vec![0f32; bs as usize * m * 4];
        let mut mask = vec![0f32; bs as usize * m];
        for (image, instances) in targets.instances.iter().enumerate() {
            for (instance, gt) in instances.iter().enumerate() {
                if gt.class_id >= nc as usize {
                    return Err(SegLossError::ClassId {
                        image,
                        instance,
                        class_id: gt.class_id,
                        num_classes: nc as usize,
                    });
                }
                if gt.box_xyxy_px.iter().any(|v| !v.is_finite()) {
                    return Err(SegLossError::BoxNotFinite {
                        image,
                        instance,
                        box_xyxy_px: gt.box_xyxy_px,
                    });
                }
                let slot = image * m + instance;
                labels[slot] = gt.class_id as i64;
                bboxes[slot * 4..slot * 4 + 4].copy_from_slice(&gt.box_xyxy_px);
                mask[slot] = 1.0;
            }
        }
        let m = m as i64;
        Ok(Self {
            labels: Tensor::from_slice(&labels).view([bs, m, 1]).to_device(device),
            bboxes: Tensor::from_slice(&bboxes).view([bs, m, 4]).to_device(device),
            mask: Tensor::from_slice(&mask).view([bs, m, 1]).to_device(device),
        })
    }
}

/// DFL logits `(B, A, 4*REG_MAX)` → xyxy boxes `(B, A, 4)` in grid units around `anchors (A, 2)`
/// (softmax over bins, expectation as a matmul with `0..REG_MAX`, like Ultralytics' `bbox_decode`).
fn bbox_decode(anchors: &Tensor, pred_distri: &Tensor) -> Tensor {
    let (b, a, c) = pred_distri.size3().expect("pred_distri is (B, A, 64)");
    let proj = Tensor::arange(REG_MAX, (Kind::Float, pred_distri.device()));
    let dist = pred_distri.view([b, a, 4, c / 4]).softmax(3, Kind::Float).matmul(&proj); // [B, A, 4]
    let lt = dist.narrow(-1, 0, 2);
    let rb = dist.narrow(-1, 2, 2);
    Tensor::cat(&[anchors - lt, anchors + rb], -1)
}

/// CIoU and DFL losses over the foreground anchors, each weighted by the anchor's target-score sum
/// and divided by the total target score. Boxes in grid units.
fn bbox_loss(
    pred_distri: &Tensor,
    pred_bboxes: &Tensor,
    anchors: &Tensor,
    target_bboxes: &Tensor,
    target_scores: &Tensor,
    target_scores_sum: &Tensor,
    fg: &Tensor,
) -> (Tensor, Tensor) {
    let fg4 = fg.unsqueeze(-1);
    let weight = target_scores
        .sum_dim_intlist([-1].as_slice(), false, Kind::Float)
        .masked_select(fg)
        .unsqueeze(-1); // [n, 1]
    let pb = pred_bboxes.masked_select(&fg4).view([-1, 4]);
    let tb = target_bboxes.masked_select(&fg4).view([-1, 4]);
    let iou = bbox_ciou(&pb, &tb, 1e-7); // [n, 1]
    let loss_iou = ((iou.neg() + 1.0) * &weight).sum(Kind::Float) / target_scores_sum;

    let target_ltrb = bbox_to_dist(anchors, target_bboxes).masked_select(&fg4).view([-1, 4]);
    let pd = pred_distri.masked_select(&fg4).view([-1, REG_MAX]); // [n*4, 16]
    let loss_dfl = (dfl_loss(&pd, &target_ltrb) * &weight).sum(Kind::Float) / target_scores_sum;
    (loss_iou, loss_dfl)
}

/// xyxy boxes `(B, A, 4)` → distances `[l, t, r, b]` from `anchors (A, 2)`, clamped to
/// `[0, REG_MAX - 1.01]`.
fn bbox_to_dist(anchors: &Tensor, bbox: &Tensor) -> Tensor {
    let x1y1 = bbox.narrow(-1, 0, 2);
    let x2y2 = bbox.narrow(-1, 2, 2);
    Tensor::cat(&[anchors - x1y1, x2y2 - anchors], -1).clamp(0.0, DFL_TARGET_MAX)
}

/// Distribution focal loss: logits `(n*4, REG_MAX)`, targets `(n, 4)` in bins → `(n, 1)`, the
/// mean over the 4 sides of `(tr - t) CE(tl) + (t - tl) CE(tr)` with `tl = floor(t)`, `tr = tl + 1`.
pub(super) fn dfl_loss(pred_dist: &Tensor, target: &Tensor) -> Tensor {
    let target = target.clamp(0.0, DFL_TARGET_MAX);
    let tl = target.to_kind(Kind::Int64);
    let tr = &tl + 1;
    let wl = &tr - &target;
    let wr = wl.neg() + 1.0;
    let ce = |t: &Tensor| -> Tensor {
        pred_dist
            .cross_entropy_loss::<Tensor>(&t.view([-1]), None, Reduction::None, -100, 0.0)
            .view_as(&tl)
    };
    (ce(&tl) * wl + ce(&tr) * wr).mean_dim([-1].as_slice(), true, Kind::Float)
}

/// Inputs of [`mask_loss`] (foreground anchors, their GTs, the prototypes and coefficients).
struct MaskLossInputs<'a> {
    /// `(B, A)` Bool.
    fg: &'a Tensor,
    fg_per_image: &'a [i64],
    /// `(B, Hm, Wm)` overlap label maps.
    overlap_masks: &'a Tensor,
    /// `(B, A)` Int64.
    target_gt_idx: &'a Tensor,
    /// `(B, A, 4)` xyxy in input pixels.
    target_bboxes_px: &'a Tensor,
    /// `(B, 32, Hm, Wm)`.
    proto: &'a Tensor,
    /// `(B, A, 32)`.
    pred_masks: &'a Tensor,
    imgsz_hw: [f64; 2],
}

/// Sum over images of [`single_mask_loss`] (not yet divided by the foreground count).
fn mask_loss(x: &MaskLossInputs<'_>) -> Tensor {
    let (_, _, mask_h, mask_w) = x.proto.size4().expect("proto is (B, 32, Hm, Wm)");
    let device = x.proto.device();
    let [h, w] = x.imgsz_hw;
    let to_unit = Tensor::from_slice(&[w as f32, h as f32, w as f32, h as f32]).to_device(device);
    let to_mask = Tensor::from_slice(&[mask_w as f32, mask_h as f32, mask_w as f32, mask_h as f32]).to_device(device);
    let tb_norm = x.target_bboxes_px / &to_unit; // [B, A, 4] in 0..1
    let wh = tb_norm.narrow(-1, 2, 2) - tb_norm.narrow(-1, 0, 2);
    let marea = wh.prod_dim_int(-1, false, Kind::Float); // [B, A]
    let mxyxy = tb_norm * &to_mask; // [B, A, 4] in mask pixels
    let overlap = x.overlap_masks.to_kind(Kind::Int64);

    let terms: Vec<Tensor> = x
        .fg_per_image
        .iter()
        .enumerate()
        .map(|(i, &n)| {
            let i = i as i64;
            if n == 0 {
                return (x.proto * 0.0).sum(Kind::Float) + (x.pred_masks * 0.0).sum(Kind::Float);
            }
            let fg_i = x.fg.get(i);
            let mask_idx = x.target_gt_idx.get(i).masked_select(&fg_i); // [n]
            let gt_mask = overlap
                .get(i)
                .unsqueeze(0)
                .eq_tensor(&(mask_idx + 1).view([-1, 1, 1]))
                .to_kind(Kind::Float); // [n, Hm, Wm]
            let coeffs = x
                .pred_masks
                .get(i)
                .masked_select(&fg_i.unsqueeze(-1))
                .view([-1, NUM_MASKS]);
            let xyxy = mxyxy.get(i).masked_select(&fg_i.unsqueeze(-1)).view([-1, 4]);
            let area = marea.get(i).masked_select(&fg_i);
            single_mask_loss(&gt_mask, &coeffs, &x.proto.get(i), &xyxy, &area)
        })
        .collect();
    // summed in image order, as the reference accumulates
    terms
        .into_iter()
        .reduce(|acc, t| acc + t)
        .unwrap_or_else(|| Tensor::zeros([], (Kind::Float, device)))
}

/// Mask loss of one image: per-pixel BCE of `coeffs (n, 32) @ proto (32, Hm, Wm)` against
/// `gt_mask (n, Hm, Wm)`, zeroed outside the GT box `xyxy (n, 4)` (mask pixels), averaged over
/// the `Hm * Wm` pixels and divided by the normalised box area `area (n)`; summed over instances.
pub(super) fn single_mask_loss(
    gt_mask: &Tensor,
    coeffs: &Tensor,
    proto: &Tensor,
    xyxy: &Tensor,
    area: &Tensor,
) -> Tensor {
    let pred_mask = Tensor::einsum("in,nhw->ihw", &[coeffs, proto], None::<i64>); // [n, Hm, Wm]
    let loss = pred_mask.binary_cross_entropy_with_logits::<Tensor>(gt_mask, None, None, Reduction::None);
    (crop_mask(&loss, xyxy).mean_dim([1, 2].as_slice(), false, Kind::Float) / area).sum(Kind::Float)
}

/// Zeroes `masks (n, H, W)` outside the boxes `(n, 4)` given in mask pixels: pixel `(r, c)` is kept
/// when `x1 <= c < x2` and `y1 <= r < y2` (pixel indices, not centres, as Ultralytics' `crop_mask`).
pub(super) fn crop_mask(masks: &Tensor, boxes: &Tensor) -> Tensor {
    let (_, h, w) = masks.size3().expect("masks are (n, H, W)");
    let b = boxes.unsqueeze(-1).chunk(4, 1); // 4 x [n, 1, 1]
    let kind = boxes.kind();
    let cols = Tensor::arange(w, (kind, masks.device())).view([1, 1, w]);
    let rows = Tensor::arange(h, (kind, masks.device())).view([1, h, 1]);
    let inside = cols.ge_tensor(&b[0]) * cols.lt_tensor(&b[2]) * rows.ge_tensor(&b[1]) * rows.lt_tensor(&b[3]);
    masks * inside
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seg::targets::GtInstance;
    use crate::seg::STRIDES;

    fn random_output(bs: i64, nc: i64, h: i64, w: i64) -> SegOutput {
        let sizes = [(h / 8, w / 8), (h / 16, w / 16), (h / 32, w / 32)];
        let a: i64 = sizes.iter().map(|(h, w)| h * w).sum();
        let opts = (Kind::Float, Device::Cpu);
        SegOutput {
            box_dist: Tensor::randn([bs, 4 * REG_MAX, a], opts),
            cls_logits: Tensor::randn([bs, nc, a], opts),
            mask_coeffs: Tensor::randn([bs, NUM_MASKS, a], opts),
            proto: Tensor::randn([bs, NUM_MASKS, h / 4, w / 4], opts),
            feature_sizes: sizes,
            strides: STRIDES,
        }
    }

    #[test]
    fn crop_keeps_pixel_indices_inside_the_box() {
        let m = Tensor::ones([1, 3, 4], (Kind::Float, Device::Cpu));
        let c = crop_mask(&m, &Tensor::from_slice(&[1.0f32, 0.5, 3.0, 2.0]).view([1, 4]));
        let v: Vec<f32> = c.view([-1]).try_into().unwrap();
        // rows r with 0.5 <= r < 2 → row 1; cols 1 <= c < 3 → cols 1, 2
        assert_eq!(v, vec![0., 0., 0., 0., 0., 1., 1., 0., 0., 0., 0., 0.]);
    }

    #[test]
    fn dfl_of_integer_target_is_cross_entropy_of_that_bin() {
        let logits = Tensor::randn([4, REG_MAX], (Kind::Float, Device::Cpu));
        let target = Tensor::from_slice(&[3.0f32, 3.0, 3.0, 3.0]).view([1, 4]);
        let got = dfl_loss(&logits, &target).double_value(&[0, 0]);
        let want = logits
            .log_softmax(-1, Kind::Float)
            .select(1, 3)
            .neg()
            .mean(Kind::Float)
            .double_value(&[]);
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    /// Without any GT only the class loss remains: BCE against zeros, summed, / max(T, 1) = 1.
    #[test]
    fn empty_batch_gives_class_loss_only_and_keeps_the_graph() {
        let out = random_output(2, 3, 64, 64);
        let targets = SegTargets {
            instances: vec![vec![], vec![]],
            overlap_masks: Tensor::zeros([2, 16, 16], (Kind::Int64, Device::Cpu)),
        };
        let parts = SegLoss::new(&SegLossConfig::default()).loss(&out, &targets).unwrap();
        let [b, s, c, d] = parts.components();
        assert_eq!((b, s, d), (0.0, 0.0, 0.0));
        let want = out
            .cls_logits
            .binary_cross_entropy_with_logits::<Tensor>(&out.cls_logits.zeros_like(), None, None, Reduction::Sum)
            .double_value(&[])
            * 0.5;
        assert!((c - want).abs() < 1e-3 * want, "{c} vs {want}");
        assert!((parts.total.double_value(&[]) - 2.0 * want).abs() < 2e-3 * want);
    }

    #[test]
    fn bad_targets_are_errors() {
        let out = random_output(1, 2, 64, 64);
        let loss = SegLoss::new(&SegLossConfig::default());
        let inst = |class_id, v: f32| GtInstance {
            class_id,
            box_xyxy_px: [1.0, 1.0, v, 20.0],
        };
        let masks = Tensor::zeros([1, 16, 16], (Kind::Int64, Device::Cpu));
        let t = |instances| SegTargets {
            instances,
            overlap_masks: masks.shallow_clone(),
        };
        assert!(matches!(
            loss.loss(&out, &t(vec![vec![inst(2, 9.0)]])),
            Err(SegLossError::ClassId { .. })
        ));
        assert!(matches!(
            loss.loss(&out, &t(vec![vec![inst(1, f32::NAN)]])),
            Err(SegLossError::BoxNotFinite { .. })
        ));
        assert!(matches!(
            loss.loss(&out, &t(vec![vec![], vec![]])),
            Err(SegLossError::BatchSize { .. })
        ));
        let wrong = SegTargets {
            instances: vec![vec![inst(1, 9.0)]],
            overlap_masks: Tensor::zeros([1, 8, 8], (Kind::Int64, Device::Cpu)),
        };
        assert!(matches!(loss.loss(&out, &wrong), Err(SegLossError::MaskShape { .. })));
        assert!(loss.loss(&out, &t(vec![vec![inst(1, 9.0)]])).is_ok());
    }
}
