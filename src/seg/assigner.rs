//! Task-aligned assignment of ground-truth boxes to anchors (TOOD; Ultralytics 8.3.0
//! `TaskAlignedAssigner`): candidate test, alignment metric `score^alpha * CIoU^beta`, top-k anchors
//! per GT, conflicts resolved by highest IoU, and normalised soft class targets.
//!
//! The tensor program follows Ultralytics' operation for operation (same shapes, same masked
//! subsets), so that ties in `topk` / `argmax` break the same way as in PyTorch.
use tch::{Kind, Tensor};

/// Complete IoU of boxes `[x1, y1, x2, y2]` along the last dimension (broadcast), `(.., 4) → (.., 1)`,
/// exactly as Ultralytics' `bbox_iou(box1, box2, xywh=False, CIoU=True, eps)`: heights get `+ eps`,
/// the aspect term's `alpha` carries no gradient. Not symmetric in floating point: keep the
/// argument order of the reference (assigner: GT first; box loss: prediction first).
pub(super) fn bbox_ciou(box1: &Tensor, box2: &Tensor, eps: f64) -> Tensor {
    let b1 = box1.chunk(4, -1);
    let b2 = box2.chunk(4, -1);
    let (b1_x1, b1_y1, b1_x2, b1_y2) = (&b1[0], &b1[1], &b1[2], &b1[3]);
    let (b2_x1, b2_y1, b2_x2, b2_y2) = (&b2[0], &b2[1], &b2[2], &b2[3]);
    let w1 = b1_x2 - b1_x1;
    let h1 = b1_y2 - b1_y1 + eps;
    let w2 = b2_x2 - b2_x1;
    let h2 = b2_y2 - b2_y1 + eps;

    let inter = (b1_x2.minimum(b2_x2) - b1_x1.maximum(b2_x1)).clamp_min(0.0)
        * (b1_y2.minimum(b2_y2) - b1_y1.maximum(b2_y1)).clamp_min(0.0);
    let union = &w1 * &h1 + &w2 * &h2 - &inter + eps;
    let iou = inter / union;

    let cw = b1_x2.maximum(b2_x2) - b1_x1.minimum(b2_x1); // enclosing box width
    let ch = b1_y2.maximum(b2_y2) - b1_y1.minimum(b2_y1);
    let c2 = cw.pow_tensor_scalar(2) + ch.pow_tensor_scalar(2) + eps; // enclosing diagonal²
    let rho2 = ((b2_x1 + b2_x2 - b1_x1 - b1_x2).pow_tensor_scalar(2)
        + (b2_y1 + b2_y2 - b1_y1 - b1_y2).pow_tensor_scalar(2))
        / 4.0; // centre distance²
    let v = ((w2 / h2).atan() - (w1 / h1).atan()).pow_tensor_scalar(2) * (4.0 / std::f64::consts::PI.powi(2));
    let alpha = tch::no_grad(|| &v / (&v - &iou + (1.0 + eps)));
    iou - (rho2 / c2 + v * alpha)
}

/// Hyper-parameters of the task-aligned assigner (Ultralytics' segmentation loss values by default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskAlignedAssigner {
    /// Anchors kept per GT by alignment metric (10).
    pub topk: i64,
    /// Exponent of the class score in the metric (0.5).
    pub alpha: f64,
    /// Exponent of the CIoU in the metric (6.0).
    pub beta: f64,
    /// Margin of the candidate test and normaliser guard (1e-9).
    pub eps: f64,
}

impl Default for TaskAlignedAssigner {
    fn default() -> Self {
        Self {
            topk: 10,
            alpha: 0.5,
            beta: 6.0,
            eps: 1e-9,
        }
    }
}

/// What the assigner gives each anchor (`B` images, `A` anchors, `nc` classes).
#[derive(Debug)]
pub struct Assignment {
    /// `(B, A)` Int64 class of the assigned GT (0 where not foreground; `nc` when there is no GT slot).
    pub target_labels: Tensor,
    /// `(B, A, 4)` xyxy box of the assigned GT, in the units of the GT boxes (pixels).
    pub target_bboxes: Tensor,
    /// `(B, A, nc)` soft class targets: one-hot × normalised alignment metric; 0 off foreground.
    pub target_scores: Tensor,
    /// `(B, A)` Bool: the anchor is foreground (assigned to a GT).
    pub fg_mask: Tensor,
    /// `(B, A)` Int64 index of the assigned GT slot (0 where not foreground).
    pub target_gt_idx: Tensor,
}

impl TaskAlignedAssigner {
    /// Assigns GT boxes to anchors (no gradient).
    ///
    /// # Shapes
    /// - `pd_scores`: `(B, A, nc)` predicted class probabilities (sigmoid, detached)
    /// - `pd_bboxes`: `(B, A, 4)` decoded xyxy boxes, pixels
    /// - `anc_points`: `(A, 2)` anchor centres `[x, y]`, pixels
    /// - `gt_labels`: `(B, M, 1)` Int64 classes (padding slots any valid class, e.g. 0)
    /// - `gt_bboxes`: `(B, M, 4)` xyxy boxes, pixels (padding slots 0)
    /// - `mask_gt`: `(B, M, 1)` Float, 1 for real GT slots, 0 for padding
    pub fn assign(
        &self,
        pd_scores: &Tensor,
        pd_bboxes: &Tensor,
        anc_points: &Tensor,
        gt_labels: &Tensor,
        gt_bboxes: &Tensor,
        mask_gt: &Tensor,
    ) -> Assignment {
        tch::no_grad(|| self.assign_no_grad(pd_scores, pd_bboxes, anc_points, gt_labels, gt_bboxes, mask_gt))
    }

    fn assign_no_grad(
        &self,
        pd_scores: &Tensor,
        pd_bboxes: &Tensor,
        anc_points: &Tensor,
        gt_labels: &Tensor,
        gt_bboxes: &Tensor,
        mask_gt: &Tensor,
    ) -> Assignment {
        let (bs, na, nc) = pd_scores.size3().expect("pd_scores must be (B, A, nc)");
        let n_max = gt_bboxes.size()[1];
        let device = pd_scores.device();
        if n_max == 0 {
            return Assignment {
                target_labels: Tensor::full([bs, na], nc, (Kind::Int64, device)),
                target_bboxes: pd_bboxes.zeros_like(),
                target_scores: pd_scores.zeros_like(),
                fg_mask: Tensor::zeros([bs, na], (Kind::Bool, device)),
                target_gt_idx: Tensor::zeros([bs, na], (Kind::Int64, device)),
            };
        }

        // (1)-(3): candidates, metric, top-k → positive mask (B, M, A)
        let mask_in_gts = candidates_in_gts(anc_points, gt_bboxes, self.eps); // Float (B, M, A)
        let metric_mask = (&mask_in_gts * mask_gt).to_kind(Kind::Bool);
        let (align_metric, overlaps) = self.box_metrics(pd_scores, pd_bboxes, gt_labels, gt_bboxes, &metric_mask);
        let mask_topk = self.topk_candidates(&align_metric, mask_gt);
        let mask_pos = mask_topk * &mask_in_gts * mask_gt;

        // (4): one GT per anchor, the one of highest IoU where several claim it
        let (target_gt_idx, fg_mask, mask_pos) = highest_overlaps(&mask_pos, &overlaps, n_max);

        // (5): targets, scaled per GT by metric * max IoU / max metric
        let (target_labels, target_bboxes, target_scores) =
            targets(gt_labels, gt_bboxes, &target_gt_idx, &fg_mask, nc, n_max);
        let align_metric = align_metric * &mask_pos;
        let pos_align_metrics = align_metric.amax([-1].as_slice(), true); // (B, M, 1)
        let pos_overlaps = (&overlaps * &mask_pos).amax([-1].as_slice(), true); // (B, M, 1)
        let norm_align_metric = (align_metric * pos_overlaps / (pos_align_metrics + self.eps))
            .amax([-2].as_slice(), false)
            .unsqueeze(-1); // (B, A, 1)
        let target_scores = target_scores * norm_align_metric;

        Assignment {
            target_labels,
            target_bboxes,
            target_scores,
            fg_mask: fg_mask.gt(0.0),
            target_gt_idx,
        }
    }

    /// `(align_metric, overlaps)`, both `(B, M, A)`, zero outside `mask` (candidate and real GT).
    fn box_metrics(
        &self,
        pd_scores: &Tensor,
        pd_bboxes: &Tensor,
        gt_labels: &Tensor,
        gt_bboxes: &Tensor,
        mask: &Tensor,
    ) -> (Tensor, Tensor) {
        let (bs, na, _) = pd_scores.size3().expect("pd_scores must be (B, A, nc)");
        let n_max = gt_bboxes.size()[1];
        // score of the GT's class at every anchor: (B, nc, A) gathered by (B, M, A) labels
        let labels = gt_labels.to_kind(Kind::Int64).expand([bs, n_max, na], false);
        let scores = pd_scores.permute([0, 2, 1]).gather(1, &labels, false);
        let bbox_scores = scores.zeros_like().masked_scatter(mask, &scores.masked_select(mask));

        // CIoU on the masked pairs only, as the reference does
        let mask4 = mask.unsqueeze(-1);
        let pd = pd_bboxes
            .unsqueeze(1)
            .expand([bs, n_max, na, 4], false)
            .masked_select(&mask4)
            .view([-1, 4]);
        let gt = gt_bboxes
            .unsqueeze(2)
            .expand([bs, n_max, na, 4], false)
            .masked_select(&mask4)
            .view([-1, 4]);
        let iou = bbox_ciou(&gt, &pd, 1e-7).squeeze_dim(-1).clamp_min(0.0);
        let overlaps =
            Tensor::zeros([bs, n_max, na], (pd_bboxes.kind(), pd_bboxes.device())).masked_scatter(mask, &iou);

        let align_metric = bbox_scores.pow_tensor_scalar(self.alpha) * overlaps.pow_tensor_scalar(self.beta);
        (align_metric, overlaps)
    }

    /// `(B, M, A)` Float: 1 at the `topk` anchors of highest metric of each real GT.
    fn topk_candidates(&self, metrics: &Tensor, mask_gt: &Tensor) -> Tensor {
        let na = metrics.size()[2];
        let k = self.topk.min(na);
        let (_, topk_idxs) = metrics.topk(k, -1, true, true); // (B, M, k)
        let topk_mask = mask_gt.expand([-1, -1, k], false).to_kind(Kind::Bool);
        let topk_idxs = topk_idxs.masked_fill(&topk_mask.logical_not(), 0);
        let mut count = Tensor::zeros(metrics.size(), (Kind::Int8, metrics.device()));
        let ones = Tensor::ones(
            [metrics.size()[0], metrics.size()[1], 1],
            (Kind::Int8, metrics.device()),
        );
        for i in 0..k {
            let _ = count.scatter_add_(-1, &topk_idxs.narrow(-1, i, 1), &ones);
        }
        // padding slots put all k indices on anchor 0: a count > 1 is not a candidate
        let count = count.masked_fill(&count.gt(1), 0);
        count.to_kind(metrics.kind())
    }
}

/// `(B, M, A)` Float: anchor centre strictly inside the GT box (every side distance > `eps`).
pub(super) fn candidates_in_gts(xy_centers: &Tensor, gt_bboxes: &Tensor, eps: f64) -> Tensor {
    let na = xy_centers.size()[0];
    let (bs, n_boxes, _) = gt_bboxes.size3().expect("gt_bboxes must be (B, M, 4)");
    let corners = gt_bboxes.view([-1, 1, 4]).chunk(2, 2); // lt, rb: (B*M, 1, 2)
    let xy = xy_centers.unsqueeze(0);
    let deltas = Tensor::cat(&[&xy - &corners[0], &corners[1] - &xy], 2).view([bs, n_boxes, na, 4]);
    deltas.amin([3].as_slice(), false).gt(eps).to_kind(gt_bboxes.kind())
}

/// Resolves anchors claimed by several GTs: keep the GT of highest overlap (over all GTs).
/// Returns `(target_gt_idx (B, A) Int64, fg (B, A) Float, mask_pos (B, M, A) Float)`.
fn highest_overlaps(mask_pos: &Tensor, overlaps: &Tensor, n_max: i64) -> (Tensor, Tensor, Tensor) {
    let fg = mask_pos.sum_dim_intlist([-2].as_slice(), false, mask_pos.kind()); // (B, A)
    let multi = fg.unsqueeze(1).gt(1.0).expand([-1, n_max, -1], false);
    let max_overlaps_idx = overlaps.argmax(1, false); // (B, A)
    let is_max = mask_pos
        .zeros_like()
        .scatter_value(1, &max_overlaps_idx.unsqueeze(1), 1.0);
    let mask_pos = is_max.where_self(&multi, mask_pos);
    let fg = mask_pos.sum_dim_intlist([-2].as_slice(), false, mask_pos.kind());
    let target_gt_idx = mask_pos.argmax(-2, false);
    (target_gt_idx, fg, mask_pos)
}

/// Labels `(B, A)`, boxes `(B, A, 4)` and one-hot scores `(B, A, nc)` (Int64) of the assigned GTs.
fn targets(
    gt_labels: &Tensor,
    gt_bboxes: &Tensor,
    target_gt_idx: &Tensor,
    fg: &Tensor,
    nc: i64,
    n_max: i64,
) -> (Tensor, Tensor, Tensor) {
    let (bs, na) = target_gt_idx.size2().expect("target_gt_idx must be (B, A)");
    let device = target_gt_idx.device();
    let batch_ind = Tensor::arange(bs, (Kind::Int64, device)).unsqueeze(-1);
    let flat_idx = (target_gt_idx + batch_ind * n_max).view([-1]);
    let target_labels = gt_labels
        .to_kind(Kind::Int64)
        .view([-1])
        .index_select(0, &flat_idx)
        .view([bs, na])
        .clamp_min(0);
    let target_bboxes = gt_bboxes.view([-1, 4]).index_select(0, &flat_idx).view([bs, na, 4]);
    let one_hot =
        Tensor::zeros([bs, na, nc], (Kind::Int64, device)).scatter_value(2, &target_labels.unsqueeze(-1), 1.0);
    let fg_scores_mask = fg.unsqueeze(-1).gt(0.0).expand([bs, na, nc], false);
    let target_scores = one_hot.where_scalarother(&fg_scores_mask, 0);
    (target_labels, target_bboxes, target_scores)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    #[test]
    fn ciou_of_identical_boxes_is_one_and_of_distant_boxes_negative() {
        let a = t(&[0.0, 0.0, 10.0, 20.0], &[1, 4]);
        let same = bbox_ciou(&a, &a, 1e-7).double_value(&[0, 0]);
        assert!((same - 1.0).abs() < 1e-6, "{same}");
        let far = bbox_ciou(&a, &t(&[100.0, 100.0, 110.0, 120.0], &[1, 4]), 1e-7).double_value(&[0, 0]);
        assert!(far < 0.0, "{far}");
        // Closed form for two equal-shaped boxes shifted by 5 px in x: IoU 5*20/(400-100) = 1/3,
        // rho² = 25, c² = 15² + 20² = 625, v = 0.
        let shifted = bbox_ciou(&a, &t(&[5.0, 0.0, 15.0, 20.0], &[1, 4]), 0.0).double_value(&[0, 0]);
        assert!((shifted - (1.0 / 3.0 - 25.0 / 625.0)).abs() < 1e-6, "{shifted}");
    }

    #[test]
    fn candidates_are_strictly_inside() {
        let anchors = t(&[4.0, 4.0, 12.0, 4.0, 10.0, 10.0], &[3, 2]);
        let gt = t(&[0.0, 0.0, 10.0, 10.0], &[1, 1, 4]);
        let m: Vec<f32> = candidates_in_gts(&anchors, &gt, 1e-9).view([-1]).try_into().unwrap();
        assert_eq!(m, vec![1.0, 0.0, 0.0]); // on the border is outside
    }

    /// One GT, anchors inside it; the three best-aligned anchors (topk 3) become foreground with
    /// target scores normalised so that the best one gets the GT's best IoU.
    #[test]
    fn top_k_foreground_and_normalised_scores() {
        let assigner = TaskAlignedAssigner {
            topk: 3,
            ..Default::default()
        };
        let na = 6;
        let anchors = t(
            &[2.0, 2.0, 6.0, 2.0, 10.0, 2.0, 2.0, 6.0, 6.0, 6.0, 30.0, 30.0],
            &[na, 2],
        );
        let gt_box = [0.0f32, 0.0, 12.0, 8.0];
        // predictions: the GT box jittered by an amount growing with the anchor index
        let mut boxes = Vec::new();
        for i in 0..na {
            let d = i as f32;
            boxes.extend_from_slice(&[gt_box[0] + d, gt_box[1], gt_box[2] + d, gt_box[3]]);
        }
        let pd_bboxes = t(&boxes, &[1, na, 4]);
        let pd_scores = Tensor::full([1, na, 2], 0.5, (Kind::Float, Device::Cpu));
        let out = assigner.assign(
            &pd_scores,
            &pd_bboxes,
            &anchors,
            &Tensor::from_slice(&[1i64]).view([1, 1, 1]),
            &t(&gt_box, &[1, 1, 4]),
            &Tensor::ones([1, 1, 1], (Kind::Float, Device::Cpu)),
        );
        let fg: Vec<bool> = out.fg_mask.view([-1]).try_into().unwrap();
        assert_eq!(fg, vec![true, true, true, false, false, false]);
        let scores: Vec<f32> = out.target_scores.select(2, 1).view([-1]).try_into().unwrap();
        assert!(
            (scores[0] - 1.0).abs() < 1e-5,
            "best anchor: CIoU 1 → score 1, got {scores:?}"
        );
        assert!(
            scores[1] > scores[2] && scores[2] > 0.0 && scores[3] == 0.0,
            "{scores:?}"
        );
        let cls0: f64 = out.target_scores.select(2, 0).sum(Kind::Float).double_value(&[]);
        assert_eq!(cls0, 0.0);
        let labels: Vec<i64> = out.target_labels.view([-1]).try_into().unwrap();
        assert_eq!(&labels[..3], &[1, 1, 1]);
    }

    /// An anchor inside two GTs goes to the one its prediction overlaps most.
    #[test]
    fn conflicts_go_to_the_highest_iou() {
        let assigner = TaskAlignedAssigner::default();
        let anchors = t(&[5.0, 5.0], &[1, 2]);
        let pd_bboxes = t(&[0.0, 0.0, 10.0, 10.0], &[1, 1, 4]);
        let pd_scores = Tensor::full([1, 1, 1], 0.9, (Kind::Float, Device::Cpu));
        let gts = t(&[0.0, 0.0, 20.0, 20.0, 1.0, 1.0, 10.0, 10.0], &[1, 2, 4]);
        let out = assigner.assign(
            &pd_scores,
            &pd_bboxes,
            &anchors,
            &Tensor::zeros([1, 2, 1], (Kind::Int64, Device::Cpu)),
            &gts,
            &Tensor::ones([1, 2, 1], (Kind::Float, Device::Cpu)),
        );
        assert_eq!(out.target_gt_idx.int64_value(&[0, 0]), 1);
        assert!(out.fg_mask.int64_value(&[0, 0]) == 1);
    }

    #[test]
    fn no_gt_slots_gives_background_everywhere() {
        let out = TaskAlignedAssigner::default().assign(
            &Tensor::rand([2, 5, 3], (Kind::Float, Device::Cpu)),
            &Tensor::rand([2, 5, 4], (Kind::Float, Device::Cpu)),
            &Tensor::rand([5, 2], (Kind::Float, Device::Cpu)),
            &Tensor::zeros([2, 0, 1], (Kind::Int64, Device::Cpu)),
            &Tensor::zeros([2, 0, 4], (Kind::Float, Device::Cpu)),
            &Tensor::zeros([2, 0, 1], (Kind::Float, Device::Cpu)),
        );
        assert_eq!(out.target_labels.int64_value(&[1, 4]), 3);
        assert_eq!(out.fg_mask.sum(Kind::Int64).int64_value(&[]), 0);
        assert_eq!(out.target_scores.size(), vec![2, 5, 3]);
    }
}
