//! Detection and segmentation metrics as Ultralytics 8.3.0's validator computes them — greedy
//! class-aware matching at IoU 0.50:0.05:0.95, 101-point AP, precision / recall at the best
//! smoothed mean F1 — for boxes and masks, plus the paper's semantic mIoU and mDice from per-class
//! mask unions.
//!
//! **Frames.** Ultralytics compares boxes in source-image pixels and masks at prototype resolution
//! (`imgsz / 4`, letterboxed frame) in validation; [`Evaluator`] takes whatever frame the caller
//! gives (boxes of predictions and GT in one frame, masks in one frame) — feed it those two for
//! parity. GT masks of another size are resized to the prediction masks' size bilinearly and
//! thresholded at 0.5, as Ultralytics does.
//!
//! **Semantic metrics.** mIoU and mDice are computed per class from the pixel counts accumulated
//! over the whole dataset (`IoU_c = ΣI / Σ(P + G - I)`, `Dice_c = 2ΣI / Σ(P + G)`), where `P` is the
//! union of the class's predicted masks with confidence `>= semantic_conf` (0.25, the predict
//! threshold, not the 0.001 of the AP sweep) and `G` the union of its GT masks; the means run over
//! the classes with `P + G > 0`.
//!
//! **Ties.** Where NumPy's unstable quicksort orders equal values arbitrarily (detections of equal
//! confidence, matches of equal IoU), ties are broken stably here (input order), which equals
//! NumPy's result for up to 16 elements.
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Number of IoU thresholds (0.50, 0.55, …, 0.95).
pub const NUM_IOU: usize = 10;

/// The IoU thresholds as Ultralytics holds them: `torch.linspace(0.5, 0.95, 10)` in fp32.
pub(super) fn iou_thresholds() -> [f32; NUM_IOU] {
    let v: Vec<f32> = Vec::try_from(Tensor::linspace(0.5, 0.95, NUM_IOU as i64, (Kind::Float, Device::Cpu)))
        .expect("linspace converts to Vec<f32>");
    let mut out = [0.0; NUM_IOU];
    out.copy_from_slice(&v);
    out
}

/// Pairwise box IoU `(M, N)` row-major (GT rows), fp32 as Ultralytics' `box_iou`:
/// `inter / (area_gt + area_pred - inter + 1e-7)`.
pub(super) fn box_iou(gt_xyxy: &[[f32; 4]], pred_xyxy: &[[f32; 4]]) -> Vec<f32> {
    let mut out = Vec::with_capacity(gt_xyxy.len() * pred_xyxy.len());
    for a in gt_xyxy {
        for b in pred_xyxy {
            let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
            let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
            let inter = w * h;
            let area_a = (a[2] - a[0]) * (a[3] - a[1]);
            let area_b = (b[2] - b[0]) * (b[3] - b[1]);
            out.push(inter / (area_a + area_b - inter + 1e-7));
        }
    }
    out
}

/// Pairwise mask IoU `(M, N)` (fp32, GT rows) of masks `(M, H, W)` and `(N, H, W)` (nonzero =
/// inside): `inter / (area_gt + area_pred - inter + 1e-7)`.
pub(super) fn mask_iou(gt_masks: &Tensor, pred_masks: &Tensor) -> Tensor {
    let m = gt_masks.size()[0];
    let n = pred_masks.size()[0];
    let g = gt_masks.ne(0).to_kind(Kind::Float).view([m, -1]);
    let p = pred_masks.ne(0).to_kind(Kind::Float).view([n, -1]);
    let inter = g.matmul(&p.transpose(0, 1)).clamp_min(0.0);
    let union = g.sum_dim_intlist([1].as_slice(), false, Kind::Float).unsqueeze(1)
        + p.sum_dim_intlist([1].as_slice(), false, Kind::Float).unsqueeze(0)
        - &inter;
    inter / (union + 1e-7)
}

/// Ultralytics' greedy matching of detections to GT: per threshold, class-matched pairs with
/// `IoU >= threshold`, sorted by IoU descending, one GT per detection (its best), then one
/// detection per GT (the lowest-indexed, i.e. the most confident after NMS). `iou` is `(M, N)`
/// row-major, GT rows. Returns `correct[d][t]`.
pub fn match_predictions(pred_classes: &[i64], gt_classes: &[i64], iou: &[f32]) -> Vec<[bool; NUM_IOU]> {
    let (m, n) = (gt_classes.len(), pred_classes.len());
    assert_eq!(iou.len(), m * n, "iou must be (M, N)");
    let mut correct = vec![[false; NUM_IOU]; n];
    for (t, &thr) in iou_thresholds().iter().enumerate() {
        let mut matches: Vec<(usize, usize)> = Vec::new(); // (gt, det), row-major like np.nonzero
        for (l, &gc) in gt_classes.iter().enumerate() {
            for (d, &pc) in pred_classes.iter().enumerate() {
                let v = if gc == pc { iou[l * n + d] } else { 0.0 };
                if v >= thr {
                    matches.push((l, d));
                }
            }
        }
        if matches.len() > 1 {
            let value = |&(l, d): &(usize, usize)| iou[l * n + d];
            matches.sort_by(|a, b| value(a).partial_cmp(&value(b)).unwrap_or(std::cmp::Ordering::Equal));
            matches.reverse(); // descending; ties in reverse input order (argsort()[::-1])
            let mut best_gt_of_det: Vec<Option<usize>> = vec![None; n];
            for &(l, d) in &matches {
                best_gt_of_det[d].get_or_insert(l);
            }
            let mut gt_taken = vec![false; m];
            for (d, l) in best_gt_of_det.iter().enumerate() {
                if let Some(l) = *l {
                    if !gt_taken[l] {
                        gt_taken[l] = true;
                        correct[d][t] = true;
                    }
                }
            }
        } else if let Some(&(_, d)) = matches.first() {
            correct[d][t] = true;
        }
    }
    correct
}

/// `np.interp(x, xp, fp, left, right)` for non-decreasing `xp` (NumPy's algorithm: the last `j`
/// with `xp[j] <= x`, exact hits return `fp[j]`).
pub(super) fn interp(x: f64, xp: &[f64], fp: &[f64], left: f64, right: f64) -> f64 {
    let n = xp.len();
    if n == 0 || x.is_nan() {
        return f64::NAN;
    }
    if n == 1 {
        return if x < xp[0] {
            left
        } else if x > xp[0] {
            right
        } else {
            fp[0]
        };
    }
    if x > xp[n - 1] {
        return right;
    }
    if x < xp[0] {
        return left;
    }
    let j = xp.partition_point(|&v| v <= x) - 1;
    if j == n - 1 || xp[j] == x {
        return fp[j];
    }
    let slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
    let y = slope * (x - xp[j]) + fp[j];
    if !y.is_nan() {
        return y;
    }
    let y = slope * (x - xp[j + 1]) + fp[j + 1];
    if y.is_nan() && fp[j] == fp[j + 1] {
        fp[j]
    } else {
        y
    }
}

/// `np.linspace(0, 1, num)`: `i * (1 / (num - 1))`, the last point exactly 1.
pub(super) fn linspace01(num: usize) -> Vec<f64> {
    let step = 1.0 / (num - 1) as f64;
    let mut v: Vec<f64> = (0..num).map(|i| i as f64 * step).collect();
    if let Some(last) = v.last_mut() {
        *last = 1.0;
    }
    v
}

/// NumPy's pairwise float sum (`np.add.reduce`) for arrays of up to 128 elements: 8 accumulators
/// over the blocks of 8, combined pairwise, then the remainder in order.
fn numpy_sum(a: &[f64]) -> f64 {
    if a.len() < 8 {
        return a.iter().fold(0.0, |s, v| s + v);
    }
    if a.len() > 128 {
        let half = (a.len() / 2) & !7;
        return numpy_sum(&a[..half]) + numpy_sum(&a[half..]);
    }
    let mut r = [0.0f64; 8];
    r.copy_from_slice(&a[..8]);
    let full = a.len() - a.len() % 8;
    for chunk in a[8..full].chunks_exact(8) {
        for (acc, v) in r.iter_mut().zip(chunk) {
            *acc += v;
        }
    }
    let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for v in &a[full..] {
        res += v;
    }
    res
}

/// Average precision of one recall / precision curve (Ultralytics `compute_ap`): sentinels
/// `(0, 1)` and `(1, 0)`, monotone precision envelope, 101-point interpolation, trapezoid rule.
pub(super) fn compute_ap(recall: &[f64], precision: &[f64]) -> f64 {
    let mut mrec = Vec::with_capacity(recall.len() + 2);
    mrec.push(0.0);
    mrec.extend_from_slice(recall);
    mrec.push(1.0);
    let mut mpre = Vec::with_capacity(precision.len() + 2);
    mpre.push(1.0);
    mpre.extend_from_slice(precision);
    mpre.push(0.0);
    for i in (0..mpre.len() - 1).rev() {
        mpre[i] = mpre[i].max(mpre[i + 1]);
    }
    let x = linspace01(101);
    let y: Vec<f64> = x
        .iter()
        .map(|&xi| interp(xi, &mrec, &mpre, mpre[0], mpre[mpre.len() - 1]))
        .collect();
    let terms: Vec<f64> = (0..x.len() - 1)
        .map(|i| (x[i + 1] - x[i]) * (y[i + 1] + y[i]) / 2.0)
        .collect();
    numpy_sum(&terms)
}

/// Box filter of fraction `f` with edge padding (Ultralytics `smooth`).
pub(super) fn smooth(y: &[f64], f: f64) -> Vec<f64> {
    let nf = ((y.len() as f64 * f * 2.0).round_ties_even() as usize) / 2 + 1;
    let pad = nf / 2;
    let (first, last) = (y[0], y[y.len() - 1]);
    let mut yp = vec![first; pad];
    yp.extend_from_slice(y);
    yp.extend(std::iter::repeat_n(last, pad));
    let w = 1.0 / nf as f64;
    (0..y.len())
        .map(|k| yp[k..k + nf].iter().fold(0.0, |s, v| s + v * w))
        .collect()
}

/// AP and operating point of one class (Ultralytics `ap_per_class`, per class present in GT).
#[derive(Debug, Clone, PartialEq)]
pub struct ClassAp {
    pub class_id: i64,
    /// GT instances of the class.
    pub num_targets: usize,
    /// AP at each IoU threshold.
    pub ap: [f64; NUM_IOU],
    /// Precision, recall and F1 at the confidence of the best smoothed mean F1 (shared by all classes).
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

/// Per-class AP, precision and recall over all detections of a dataset, for the classes present in
/// `target_cls` (ascending). `tp[d][t]`: detection `d` is a true positive at threshold `t`.
pub fn ap_per_class(tp: &[[bool; NUM_IOU]], conf: &[f64], pred_cls: &[i64], target_cls: &[i64]) -> Vec<ClassAp> {
    const EPS: f64 = 1e-16;
    let mut order: Vec<usize> = (0..conf.len()).collect();
    order.sort_by(|&a, &b| conf[b].partial_cmp(&conf[a]).unwrap_or(std::cmp::Ordering::Equal));

    let mut classes: Vec<i64> = target_cls.to_vec();
    classes.sort_unstable();
    classes.dedup();
    let counts: Vec<usize> = classes
        .iter()
        .map(|c| target_cls.iter().filter(|t| *t == c).count())
        .collect();

    let x = linspace01(1000);
    let mut p_curve = vec![vec![0.0; x.len()]; classes.len()];
    let mut r_curve = vec![vec![0.0; x.len()]; classes.len()];
    let mut aps = vec![[0.0; NUM_IOU]; classes.len()];
    for (ci, &c) in classes.iter().enumerate() {
        let idx: Vec<usize> = order.iter().copied().filter(|&i| pred_cls[i] == c).collect();
        let n_l = counts[ci];
        if idx.is_empty() || n_l == 0 {
            continue;
        }
        let neg_conf: Vec<f64> = idx.iter().map(|&i| -conf[i]).collect();
        let mut recall = vec![[0.0; NUM_IOU]; idx.len()];
        let mut precision = vec![[0.0; NUM_IOU]; idx.len()];
        let mut tpc = [0u64; NUM_IOU];
        for (k, &i) in idx.iter().enumerate() {
            for t in 0..NUM_IOU {
                tpc[t] += u64::from(tp[i][t]);
                let fpc = (k as u64 + 1) - tpc[t];
                recall[k][t] = tpc[t] as f64 / (n_l as f64 + EPS);
                precision[k][t] = tpc[t] as f64 / (tpc[t] + fpc) as f64;
            }
        }
        let r0: Vec<f64> = recall.iter().map(|r| r[0]).collect();
        let p0: Vec<f64> = precision.iter().map(|p| p[0]).collect();
        for (j, &xj) in x.iter().enumerate() {
            r_curve[ci][j] = interp(-xj, &neg_conf, &r0, 0.0, r0[r0.len() - 1]);
            p_curve[ci][j] = interp(-xj, &neg_conf, &p0, 1.0, p0[p0.len() - 1]);
        }
        for t in 0..NUM_IOU {
            let r: Vec<f64> = recall.iter().map(|v| v[t]).collect();
            let p: Vec<f64> = precision.iter().map(|v| v[t]).collect();
            aps[ci][t] = compute_ap(&r, &p);
        }
    }

    let f1_curve: Vec<Vec<f64>> = p_curve
        .iter()
        .zip(&r_curve)
        .map(|(p, r)| p.iter().zip(r).map(|(p, r)| 2.0 * p * r / (p + r + EPS)).collect())
        .collect();
    let best = if classes.is_empty() {
        0
    } else {
        let mean: Vec<f64> = (0..x.len())
            .map(|j| numpy_sum(&f1_curve.iter().map(|row| row[j]).collect::<Vec<_>>()) / classes.len() as f64)
            .collect();
        let smoothed = smooth(&mean, 0.1);
        smoothed
            .iter()
            .enumerate()
            .fold(0, |best, (j, &v)| if v > smoothed[best] { j } else { best })
    };
    classes
        .iter()
        .enumerate()
        .map(|(ci, &class_id)| ClassAp {
            class_id,
            num_targets: counts[ci],
            ap: aps[ci],
            precision: p_curve[ci][best],
            recall: r_curve[ci][best],
            f1: f1_curve[ci][best],
        })
        .collect()
}

/// Dataset summary of one task (boxes or masks).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(super) struct TaskSummary {
    pub map50: f64,
    pub map50_95: f64,
    pub precision: f64,
    pub recall: f64,
}

impl TaskSummary {
    /// Means over the classes present in GT (Ultralytics `Metric.mean_results`).
    pub(super) fn from_classes(classes: &[ClassAp]) -> Self {
        if classes.is_empty() {
            return Self::default();
        }
        let n = classes.len() as f64;
        let all: Vec<f64> = classes.iter().flat_map(|c| c.ap).collect();
        Self {
            map50: classes.iter().map(|c| c.ap[0]).sum::<f64>() / n,
            map50_95: all.iter().sum::<f64>() / all.len() as f64,
            precision: classes.iter().map(|c| c.precision).sum::<f64>() / n,
            recall: classes.iter().map(|c| c.recall).sum::<f64>() / n,
        }
    }

    /// Ultralytics' fitness of one task: `0.1 mAP50 + 0.9 mAP50-95`.
    pub(super) fn fitness(&self) -> f64 {
        0.1 * self.map50 + 0.9 * self.map50_95
    }
}

/// Inputs an [`Evaluator`] cannot use (caused by the caller's data).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EvalError {
    #[error("{what} has shape {got:?}, expected {expected}")]
    Shape {
        what: &'static str,
        got: Vec<i64>,
        expected: String,
    },
    #[error("{what} {index} has class {class_id}, not a class below {num_classes}")]
    ClassId {
        what: &'static str,
        index: usize,
        class_id: i64,
        num_classes: usize,
    },
    #[error("prediction and GT masks differ in size: {pred:?} vs {gt:?}")]
    SemanticSize { pred: Vec<i64>, gt: Vec<i64> },
}

/// Settings of an [`Evaluator`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    pub num_classes: usize,
    /// Class names for the report (optional; index = class id).
    #[serde(default)]
    pub class_names: Vec<String>,
    /// Minimum confidence of the predicted masks united for mIoU / mDice (default 0.25).
    #[serde(default = "default_semantic_conf")]
    pub semantic_conf: f64,
}

fn default_semantic_conf() -> f64 {
    0.25
}

impl EvalConfig {
    pub fn new(num_classes: usize) -> Self {
        Self {
            num_classes,
            class_names: Vec::new(),
            semantic_conf: default_semantic_conf(),
        }
    }
}

/// Predictions of one image.
#[derive(Debug, Clone, Copy)]
pub struct Predictions<'a> {
    /// `(N, >= 6)` rows `[x1, y1, x2, y2, conf, cls, …]` (NMS output), sorted by conf descending.
    pub detections: &'a Tensor,
    /// `(N, h, w)` masks (nonzero = inside).
    pub masks: &'a Tensor,
}

/// Ground truth of one image.
#[derive(Debug, Clone, Copy)]
pub struct GroundTruth<'a> {
    /// `(M, 4)` xyxy boxes, in the frame of the predicted boxes.
    pub boxes_xyxy: &'a Tensor,
    /// Class id of each instance.
    pub classes: &'a [i64],
    /// `(M, h', w')` masks (nonzero = inside); resized to the predicted masks' size if different.
    pub masks: &'a Tensor,
}

#[derive(Debug, Clone, Copy)]
struct PredStat {
    conf: f64,
    cls: i64,
    tp_box: [bool; NUM_IOU],
    tp_mask: [bool; NUM_IOU],
}

#[derive(Debug, Clone, Copy, Default)]
struct PixelCounts {
    inter: u64,
    pred: u64,
    gt: u64,
}

/// Accumulates per-image predictions against GT; [`Evaluator::finish`] gives the metrics.
#[derive(Debug, Clone)]
pub struct Evaluator {
    cfg: EvalConfig,
    stats: Vec<PredStat>,
    target_cls: Vec<i64>,
    images_per_class: Vec<usize>,
    pixels: Vec<PixelCounts>,
    images: usize,
    failures: crate::seg::failures::FailureCounts,
}

fn to_vec_f32(t: &Tensor) -> Vec<f32> {
    Vec::try_from(t.to_kind(Kind::Float).to_device(Device::Cpu).contiguous().view([-1]))
        .expect("a Float tensor converts to Vec<f32>")
}

fn boxes_of(t: &Tensor) -> Vec<[f32; 4]> {
    to_vec_f32(&t.narrow(1, 0, 4))
        .chunks_exact(4)
        .map(|b| [b[0], b[1], b[2], b[3]])
        .collect()
}

impl Evaluator {
    pub fn new(cfg: EvalConfig) -> Self {
        let nc = cfg.num_classes;
        Self {
            cfg,
            stats: Vec::new(),
            target_cls: Vec::new(),
            images_per_class: vec![0; nc],
            pixels: vec![PixelCounts::default(); nc],
            images: 0,
            failures: crate::seg::failures::FailureCounts::new(nc),
        }
    }

    /// Adds one image's failure-mode data ([`crate::seg::failures::FailureCounts::add_image`]): the GT
    /// classes, the confident detections' classes and their `(M, N)` mask IoU.
    pub fn add_failures(&mut self, gt_classes: &[i64], pred_classes: &[i64], iou: &[f32]) {
        self.failures.add_image(gt_classes, pred_classes, iou);
    }

    pub fn config(&self) -> &EvalConfig {
        &self.cfg
    }

    /// Adds one image to both the AP statistics and the semantic counts (the latter from the same
    /// masks: predictions with `conf >= semantic_conf` united per class, vs the GT unions).
    pub fn add_image(&mut self, pred: &Predictions<'_>, gt: &GroundTruth<'_>) -> Result<(), EvalError> {
        let (pred_cls, gt_masks) = self.add_instances_inner(pred, gt)?;
        let nc = self.cfg.num_classes as i64;
        let (_, h, w) = pred.masks.size3().expect("checked by add_instances");
        let conf = pred.detections.select(1, 4).to_kind(Kind::Double);
        let keep = conf.ge(self.cfg.semantic_conf);
        let pred_u = unions(&pred_cls, pred.masks, Some(&keep), nc, h, w);
        let gt_u = unions(gt.classes, &gt_masks, None, nc, h, w);
        self.add_semantic(&pred_u, &gt_u)
    }

    /// Adds one image to the AP statistics only.
    pub fn add_instances(&mut self, pred: &Predictions<'_>, gt: &GroundTruth<'_>) -> Result<(), EvalError> {
        self.add_instances_inner(pred, gt).map(|_| ())
    }

    /// Adds one image's semantic masks: per-class unions `(nc, H, W)` of predictions and of GT.
    pub fn add_semantic(&mut self, pred_unions: &Tensor, gt_unions: &Tensor) -> Result<(), EvalError> {
        let nc = self.cfg.num_classes as i64;
        let ok = |t: &Tensor| matches!(t.size3(), Ok((c, _, _)) if c == nc);
        if !ok(pred_unions) || !ok(gt_unions) || pred_unions.size() != gt_unions.size() {
            return Err(EvalError::SemanticSize {
                pred: pred_unions.size(),
                gt: gt_unions.size(),
            });
        }
        let p = pred_unions.ne(0).to_device(Device::Cpu);
        let g = gt_unions.ne(0).to_device(Device::Cpu);
        let count = |t: &Tensor| -> Vec<i64> {
            Vec::try_from(t.sum_dim_intlist([1, 2].as_slice(), false, Kind::Int64)).expect("Int64 counts")
        };
        let (inter, pc, gc) = (count(&p.logical_and(&g)), count(&p), count(&g));
        for (c, px) in self.pixels.iter_mut().enumerate() {
            px.inter += inter[c] as u64;
            px.pred += pc[c] as u64;
            px.gt += gc[c] as u64;
        }
        Ok(())
    }

    /// Validates and records one image; returns the predicted classes and the GT masks at the
    /// predicted masks' resolution.
    fn add_instances_inner(
        &mut self,
        pred: &Predictions<'_>,
        gt: &GroundTruth<'_>,
    ) -> Result<(Vec<i64>, Tensor), EvalError> {
        let nc = self.cfg.num_classes;
        let shape = |what, t: &Tensor, expected: String| EvalError::Shape {
            what,
            got: t.size(),
            expected,
        };
        let n = match pred.detections.size2() {
            Ok((n, c)) if c >= 6 => n,
            _ => return Err(shape("detections", pred.detections, "(N, >= 6)".into())),
        };
        let (h, w) = match pred.masks.size3() {
            Ok((m, h, w)) if m == n => (h, w),
            _ => return Err(shape("prediction masks", pred.masks, format!("({n}, H, W)"))),
        };
        let m = gt.classes.len() as i64;
        if gt.boxes_xyxy.size() != [m, 4] {
            return Err(shape("GT boxes", gt.boxes_xyxy, format!("({m}, 4)")));
        }
        let gt_masks = match gt.masks.size3() {
            Ok((gm, gh, gw)) if gm == m => {
                if (gh, gw) == (h, w) || m == 0 {
                    gt.masks.ne(0)
                } else {
                    gt.masks
                        .ne(0)
                        .to_kind(Kind::Float)
                        .unsqueeze(0)
                        .upsample_bilinear2d([h, w], false, None, None)
                        .squeeze_dim(0)
                        .gt(0.5)
                }
            }
            _ => return Err(shape("GT masks", gt.masks, format!("({m}, H, W)"))),
        };
        let gt_masks = if m == 0 {
            Tensor::zeros([0, h, w], (Kind::Bool, pred.masks.device()))
        } else {
            gt_masks
        };
        for (index, &class_id) in gt.classes.iter().enumerate() {
            if !(0..nc as i64).contains(&class_id) {
                return Err(EvalError::ClassId {
                    what: "GT instance",
                    index,
                    class_id,
                    num_classes: nc,
                });
            }
        }
        let rows = if n == 0 {
            Vec::new()
        } else {
            to_vec_f32(&pred.detections.narrow(1, 4, 2))
        };
        let mut pred_cls = Vec::with_capacity(n as usize);
        for (index, pair) in rows.chunks_exact(2).enumerate() {
            let class_id = pair[1].round() as i64;
            if !pair[1].is_finite() || !(0..nc as i64).contains(&class_id) {
                return Err(EvalError::ClassId {
                    what: "detection",
                    index,
                    class_id,
                    num_classes: nc,
                });
            }
            pred_cls.push(class_id);
        }

        self.images += 1;
        self.target_cls.extend_from_slice(gt.classes);
        let mut present = vec![false; nc];
        for &c in gt.classes {
            present[c as usize] = true;
        }
        for (count, p) in self.images_per_class.iter_mut().zip(present) {
            *count += usize::from(p);
        }
        if n == 0 {
            return Ok((pred_cls, gt_masks));
        }
        let (tp_box, tp_mask) = if m > 0 {
            let biou = box_iou(&boxes_of(gt.boxes_xyxy), &boxes_of(pred.detections));
            let miou = to_vec_f32(&mask_iou(&gt_masks, pred.masks));
            (
                match_predictions(&pred_cls, gt.classes, &biou),
                match_predictions(&pred_cls, gt.classes, &miou),
            )
        } else {
            (vec![[false; NUM_IOU]; n as usize], vec![[false; NUM_IOU]; n as usize])
        };
        for (k, &cls) in pred_cls.iter().enumerate() {
            let conf = f64::from(rows[2 * k]);
            self.stats.push(PredStat {
                conf,
                cls,
                tp_box: tp_box[k],
                tp_mask: tp_mask[k],
            });
        }
        Ok((pred_cls, gt_masks))
    }

    /// The metrics of everything added so far.
    pub fn finish(&self) -> SegMetrics {
        let nc = self.cfg.num_classes;
        let conf: Vec<f64> = self.stats.iter().map(|s| s.conf).collect();
        let cls: Vec<i64> = self.stats.iter().map(|s| s.cls).collect();
        let tp_box: Vec<[bool; NUM_IOU]> = self.stats.iter().map(|s| s.tp_box).collect();
        let tp_mask: Vec<[bool; NUM_IOU]> = self.stats.iter().map(|s| s.tp_mask).collect();
        // Ultralytics computes nothing (all zeros) unless some box is a true positive.
        let any_tp = tp_box.iter().any(|t| t.iter().any(|&b| b));
        let zeros = |classes: &[i64]| -> Vec<ClassAp> {
            classes
                .iter()
                .map(|&class_id| ClassAp {
                    class_id,
                    num_targets: self.target_cls.iter().filter(|&&t| t == class_id).count(),
                    ap: [0.0; NUM_IOU],
                    precision: 0.0,
                    recall: 0.0,
                    f1: 0.0,
                })
                .collect()
        };
        let (boxes, masks) = if any_tp {
            (
                ap_per_class(&tp_box, &conf, &cls, &self.target_cls),
                ap_per_class(&tp_mask, &conf, &cls, &self.target_cls),
            )
        } else {
            let mut present: Vec<i64> = self.target_cls.clone();
            present.sort_unstable();
            present.dedup();
            (zeros(&present), zeros(&present))
        };
        let box_sum = TaskSummary::from_classes(&boxes);
        let mask_sum = TaskSummary::from_classes(&masks);

        let semantic: Vec<(Option<f64>, Option<f64>)> = self
            .pixels
            .iter()
            .map(|px| {
                let total = px.pred + px.gt;
                if total == 0 {
                    (None, None)
                } else {
                    let i = px.inter as f64;
                    (Some(i / (total as f64 - i)), Some(2.0 * i / total as f64))
                }
            })
            .collect();
        let mean = |v: Vec<f64>| {
            if v.is_empty() {
                None
            } else {
                Some(v.iter().sum::<f64>() / v.len() as f64)
            }
        };
        let miou = mean(semantic.iter().filter_map(|s| s.0).collect());
        let mdice = mean(semantic.iter().filter_map(|s| s.1).collect());

        let per_class = (0..nc)
            .map(|c| {
                let b = boxes.iter().find(|a| a.class_id == c as i64);
                let m = masks.iter().find(|a| a.class_id == c as i64);
                let ap50_95 = |a: &ClassAp| a.ap.iter().sum::<f64>() / NUM_IOU as f64;
                ClassMetrics {
                    class_id: c,
                    name: self.cfg.class_names.get(c).cloned(),
                    images: self.images_per_class[c],
                    instances: self.target_cls.iter().filter(|&&t| t == c as i64).count(),
                    box_ap50: b.map(|a| a.ap[0]),
                    box_ap50_95: b.map(ap50_95),
                    mask_ap50: m.map(|a| a.ap[0]),
                    mask_ap50_95: m.map(ap50_95),
                    box_precision: b.map(|a| a.precision),
                    box_recall: b.map(|a| a.recall),
                    mask_precision: m.map(|a| a.precision),
                    mask_recall: m.map(|a| a.recall),
                    iou: semantic[c].0,
                    dice: semantic[c].1,
                }
            })
            .collect();
        SegMetrics {
            headline: HeadlineMetrics {
                mask_map50: mask_sum.map50,
                mask_map50_95: mask_sum.map50_95,
                box_map50: box_sum.map50,
                box_map50_95: box_sum.map50_95,
                precision: mask_sum.precision,
                recall: mask_sum.recall,
                miou,
                mdice,
                fitness: box_sum.fitness() + mask_sum.fitness(),
            },
            box_precision: box_sum.precision,
            box_recall: box_sum.recall,
            images: self.images,
            instances: self.target_cls.len(),
            per_class,
            failures: self.failures.clone(),
        }
    }
}

/// Per-class unions `(nc, H, W)` Bool of masks `(N, H, W)` of classes `classes`, optionally only
/// the rows where `keep` is true.
fn unions(classes: &[i64], masks: &Tensor, keep: Option<&Tensor>, nc: i64, h: i64, w: i64) -> Tensor {
    let n = classes.len() as i64;
    if n == 0 {
        return Tensor::zeros([nc, h, w], (Kind::Bool, masks.device()));
    }
    let one_hot = Tensor::from_slice(classes)
        .to_device(masks.device())
        .one_hot(nc)
        .to_kind(Kind::Float); // [N, nc]
    let one_hot = match keep {
        Some(keep) => one_hot * keep.to_kind(Kind::Float).unsqueeze(1),
        None => one_hot,
    };
    let counts = one_hot
        .transpose(0, 1)
        .matmul(&masks.ne(0).to_kind(Kind::Float).view([n, h * w]));
    counts.gt(0.0).view([nc, h, w])
}

/// Metrics of one class (`None` where undefined: AP without GT instances, IoU without pixels).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassMetrics {
    pub class_id: usize,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub name: Option<String>,
    /// Images with at least one GT instance of the class.
    pub images: usize,
    /// GT instances of the class.
    pub instances: usize,
    #[serde(rename = "box.AP50")]
    pub box_ap50: Option<f64>,
    #[serde(rename = "box.AP50_95")]
    pub box_ap50_95: Option<f64>,
    #[serde(rename = "mask.AP50")]
    pub mask_ap50: Option<f64>,
    #[serde(rename = "mask.AP50_95")]
    pub mask_ap50_95: Option<f64>,
    #[serde(rename = "box.precision")]
    pub box_precision: Option<f64>,
    #[serde(rename = "box.recall")]
    pub box_recall: Option<f64>,
    #[serde(rename = "mask.precision")]
    pub mask_precision: Option<f64>,
    #[serde(rename = "mask.recall")]
    pub mask_recall: Option<f64>,
    #[serde(rename = "IoU")]
    pub iou: Option<f64>,
    #[serde(rename = "Dice")]
    pub dice: Option<f64>,
}

/// The headline numbers of an evaluation: what `eval-seg` reports first and what a training run
/// records per validated epoch (`metrics.json`, `metrics.csv`). `precision` and `recall` are the
/// mask ones (Ultralytics `metrics/precision(M)`); means run over the classes present in GT.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeadlineMetrics {
    #[serde(rename = "mask.mAP50")]
    pub mask_map50: f64,
    #[serde(rename = "mask.mAP50_95")]
    pub mask_map50_95: f64,
    #[serde(rename = "box.mAP50")]
    pub box_map50: f64,
    #[serde(rename = "box.mAP50_95")]
    pub box_map50_95: f64,
    pub precision: f64,
    pub recall: f64,
    /// Semantic mIoU over the classes with pixels (`null` when no semantic data was added).
    #[serde(rename = "mIoU")]
    pub miou: Option<f64>,
    #[serde(rename = "mDice")]
    pub mdice: Option<f64>,
    /// `0.1 mAP50 + 0.9 mAP50-95` of boxes plus the same of masks (Ultralytics' model selection).
    pub fitness: f64,
}

/// Dataset metrics (the JSON of `usview eval-seg`): the headline numbers, flattened into the same
/// JSON object, and the rest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegMetrics {
    #[serde(flatten)]
    pub headline: HeadlineMetrics,
    #[serde(rename = "box.precision")]
    pub box_precision: f64,
    #[serde(rename = "box.recall")]
    pub box_recall: f64,
    pub images: usize,
    pub instances: usize,
    pub per_class: Vec<ClassMetrics>,
    /// The paper's failure modes on the confident detections ([`crate::seg::failures::FailureCounts`]);
    /// empty when the caller added no failure data.
    #[serde(default)]
    pub failures: crate::seg::failures::FailureCounts,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn thresholds_are_the_fp32_linspace() {
        let t = iou_thresholds();
        assert_eq!(t[0], 0.5);
        assert_eq!(t[9], 0.95);
        assert!((t[1] - 0.55).abs() < 1e-7);
    }

    #[test]
    fn interp_follows_numpy() {
        let xp = [0.0, 1.0, 1.0, 2.0];
        let fp = [0.0, 10.0, 20.0, 40.0];
        assert_eq!(interp(-1.0, &xp, &fp, -5.0, 99.0), -5.0);
        assert_eq!(interp(3.0, &xp, &fp, -5.0, 99.0), 99.0);
        assert_eq!(interp(0.5, &xp, &fp, -5.0, 99.0), 5.0);
        assert_eq!(
            interp(1.0, &xp, &fp, -5.0, 99.0),
            20.0,
            "exact hit on a duplicate: the last one"
        );
        assert_eq!(interp(1.5, &xp, &fp, -5.0, 99.0), 30.0);
        assert_eq!(interp(2.0, &xp, &fp, -5.0, 99.0), 40.0);
        assert_eq!(interp(0.3, &[0.3], &[7.0], 1.0, 2.0), 7.0);
    }

    /// A perfect detector. Ultralytics' sentinel `(recall 1, precision 0)` makes the 101st sample 0
    /// (NumPy's `interp` returns the last duplicate at `x = 1`), so perfect AP is
    /// `0.99 * 1 + 0.01 * (1 + 0) / 2 = 0.995`, not 1.
    #[test]
    fn perfect_predictions_give_ap_0995() {
        let tp = vec![[true; NUM_IOU]; 3];
        let res = ap_per_class(&tp, &[0.9, 0.8, 0.7], &[0, 0, 1], &[0, 0, 1]);
        assert_eq!(res.len(), 2);
        for c in &res {
            assert!(c.ap.iter().all(|&a| close(a, 0.995)), "{c:?}");
            assert!(close(c.precision, 1.0) && close(c.recall, 1.0), "{c:?}");
        }
    }

    /// One GT, a false positive ranked above the true positive: the envelope is 1/2 on [0, 1)
    /// and 0 at recall 1: AP = 0.99 * 0.5 + 0.01 * 0.25 = 0.4975. Ranked below the true positive
    /// the false positive costs nothing (0.995).
    #[test]
    fn false_positive_at_higher_confidence() {
        let mut tp = vec![[false; NUM_IOU]; 2];
        tp[1] = [true; NUM_IOU];
        let res = ap_per_class(&tp, &[0.9, 0.8], &[0, 0], &[0]);
        assert!(close(res[0].ap[0], 0.4975), "{:?}", res[0].ap);
        let mut tp2 = vec![[false; NUM_IOU]; 2];
        tp2[0] = [true; NUM_IOU];
        let res2 = ap_per_class(&tp2, &[0.9, 0.8], &[0, 0], &[0]);
        assert!(close(res2[0].ap[0], 0.995));
    }

    /// Two GTs, one found: envelope 1 up to recall 1/2, then linear to the sentinel 0 at recall 1:
    /// AP = 0.5 + 0.25 = 0.75 (the trapezoid rule is exact on these linear pieces).
    #[test]
    fn missed_gt() {
        let tp = vec![[true; NUM_IOU]];
        let res = ap_per_class(&tp, &[0.9], &[0], &[0, 0]);
        assert!(close(res[0].ap[0], 0.75), "{:?}", res[0].ap);
        assert!(
            close(res[0].recall, 0.5) && close(res[0].precision, 1.0),
            "{:?}",
            res[0]
        );
        // a class with GT but no prediction has AP 0 and counts in the mean (class 0: one GT, found)
        let res = ap_per_class(&tp, &[0.9], &[0], &[0, 1]);
        assert_eq!(res[1].ap, [0.0; NUM_IOU]);
        let s = TaskSummary::from_classes(&res);
        assert!(close(s.map50, (0.995 + 0.0) / 2.0) && close(s.precision, 0.5), "{s:?}");
    }

    #[test]
    fn matching_is_class_aware_unique_and_greedy() {
        // GT 0 (class 0), GT 1 (class 1); det 0 class 0 IoU .92 with GT 0; det 1 class 0 IoU .8 with
        // GT 0 (duplicate → FP); det 2 class 0 overlapping GT 1 of the other class (→ FP); det 3
        // class 1 with IoU .6 on GT 1 (TP below 0.65 only).
        let iou = [0.92, 0.8, 0.0, 0.0, /* GT 1 */ 0.0, 0.0, 0.97, 0.6];
        let c = match_predictions(&[0, 0, 0, 1], &[0, 1], &iou);
        assert_eq!(
            c[0],
            [true, true, true, true, true, true, true, true, true, false],
            "IoU 0.92: up to 0.90"
        );
        assert!(c[1].iter().all(|&b| !b), "duplicate of a matched GT");
        assert!(c[2].iter().all(|&b| !b), "class mismatch");
        assert!(c[3][0] && c[3][2] && !c[3][3], "IoU 0.6 passes 0.50, 0.55, 0.60");
    }

    #[test]
    fn box_and_mask_iou() {
        let v = box_iou(
            &[[0.0, 0.0, 10.0, 10.0]],
            &[[5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0]],
        );
        assert!((v[0] - 1.0 / 3.0).abs() < 1e-6 && v[1] == 0.0);
        let a = Tensor::from_slice(&[1u8, 1, 0, 0]).view([1, 2, 2]);
        let b = Tensor::from_slice(&[1u8, 0, 1, 0, 0, 0, 1, 1]).view([2, 2, 2]);
        let m = Vec::<f32>::try_from(mask_iou(&a, &b).view([-1])).unwrap();
        assert!((m[0] - 1.0 / 3.0).abs() < 1e-6 && m[1] == 0.0, "{m:?}");
    }

    fn rect_masks(rects: &[[i64; 4]], h: i64, w: i64) -> Tensor {
        let m = Tensor::zeros([rects.len() as i64, h, w], (Kind::Bool, Device::Cpu));
        for (i, r) in rects.iter().enumerate() {
            let _ = m
                .get(i as i64)
                .narrow(0, r[1], r[3] - r[1])
                .narrow(1, r[0], r[2] - r[0])
                .fill_(1);
        }
        m
    }

    fn dets(rows: &[[f32; 6]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_slice(&flat).view([rows.len() as i64, 6])
    }

    #[test]
    fn evaluator_perfect_image_and_json_keys() {
        let rects = [[2, 2, 10, 10], [12, 4, 20, 14]];
        let masks = rect_masks(&rects, 24, 24);
        let gt_boxes = Tensor::from_slice(&[2.0f32, 2., 10., 10., 12., 4., 20., 14.]).view([2, 4]);
        let d = dets(&[[2., 2., 10., 10., 0.9, 0.], [12., 4., 20., 14., 0.8, 1.]]);
        let mut ev = Evaluator::new(EvalConfig {
            class_names: vec!["RV".into(), "LV".into()],
            ..EvalConfig::new(3)
        });
        let pred = Predictions {
            detections: &d,
            masks: &masks,
        };
        let gt = GroundTruth {
            boxes_xyxy: &gt_boxes,
            classes: &[0, 1],
            masks: &masks,
        };
        ev.add_image(&pred, &gt).unwrap();
        let m = ev.finish();
        for v in [
            m.headline.mask_map50,
            m.headline.mask_map50_95,
            m.headline.box_map50,
            m.headline.box_map50_95,
        ] {
            assert!(close(v, 0.995), "{m:?}");
        }
        assert!(
            close(m.headline.precision, 1.0) && close(m.headline.recall, 1.0),
            "{m:?}"
        );
        assert_eq!((m.headline.miou, m.headline.mdice), (Some(1.0), Some(1.0)));
        assert_eq!(m.per_class[2].box_ap50, None, "class 2 has no GT");
        assert_eq!(m.per_class[2].iou, None);
        let json = serde_json::to_value(&m).unwrap();
        for key in [
            "mask.mAP50",
            "mask.mAP50_95",
            "box.mAP50",
            "box.mAP50_95",
            "precision",
            "recall",
            "mIoU",
            "mDice",
        ] {
            assert!(json[key].is_number(), "{key} in {json}");
        }
        assert_eq!(json["per_class"][1]["name"], "LV");
        assert!(json["per_class"][0]["mask.AP50"].is_number());
    }

    #[test]
    fn evaluator_counts_false_positives_and_misses() {
        let gt_masks = rect_masks(&[[2, 2, 10, 10]], 16, 16);
        let gt_boxes = Tensor::from_slice(&[2.0f32, 2., 10., 10.]).view([1, 4]);
        // image 1: a confident FP elsewhere, then the TP
        let pm = rect_masks(&[[11, 11, 15, 15], [2, 2, 10, 10]], 16, 16);
        let d = dets(&[[11., 11., 15., 15., 0.9, 0.], [2., 2., 10., 10., 0.8, 0.]]);
        let mut ev = Evaluator::new(EvalConfig::new(1));
        let gt = GroundTruth {
            boxes_xyxy: &gt_boxes,
            classes: &[0],
            masks: &gt_masks,
        };
        ev.add_image(
            &Predictions {
                detections: &d,
                masks: &pm,
            },
            &gt,
        )
        .unwrap();
        let m = ev.finish();
        assert!(
            close(m.headline.box_map50, 0.4975) && close(m.headline.mask_map50, 0.4975),
            "{m:?}"
        );
        // semantic: predicted union 16 + 64 px, GT 64 px, intersection 64 → IoU 64/80, Dice 128/144
        assert!(
            close(m.headline.miou.unwrap(), 0.8) && close(m.headline.mdice.unwrap(), 128.0 / 144.0),
            "{m:?}"
        );
        // image 2: the object is missed (no detection): recall reaches 1/2 at precision 1/2,
        // envelope 1/2 up to recall 1/2, then linear to 0: AP = 0.25 + 0.125
        let none = Tensor::zeros([0, 6], (Kind::Float, Device::Cpu));
        let no_masks = Tensor::zeros([0, 16, 16], (Kind::Bool, Device::Cpu));
        ev.add_image(
            &Predictions {
                detections: &none,
                masks: &no_masks,
            },
            &gt,
        )
        .unwrap();
        let m2 = ev.finish();
        assert_eq!(m2.instances, 2);
        assert!(close(m2.headline.box_map50, 0.375), "{m2:?}");
        // errors name the problem
        let bad = GroundTruth {
            boxes_xyxy: &gt_boxes,
            classes: &[3],
            masks: &gt_masks,
        };
        assert!(matches!(
            ev.add_image(
                &Predictions {
                    detections: &none,
                    masks: &no_masks
                },
                &bad
            ),
            Err(EvalError::ClassId { .. })
        ));
    }

    #[test]
    fn no_true_positive_means_zero_metrics() {
        let gt_masks = rect_masks(&[[2, 2, 6, 6]], 16, 16);
        let gt_boxes = Tensor::from_slice(&[2.0f32, 2., 6., 6.]).view([1, 4]);
        let pm = rect_masks(&[[10, 10, 14, 14]], 16, 16);
        let d = dets(&[[10., 10., 14., 14., 0.9, 0.]]);
        let mut ev = Evaluator::new(EvalConfig::new(1));
        let gt = GroundTruth {
            boxes_xyxy: &gt_boxes,
            classes: &[0],
            masks: &gt_masks,
        };
        ev.add_instances(
            &Predictions {
                detections: &d,
                masks: &pm,
            },
            &gt,
        )
        .unwrap();
        let m = ev.finish();
        assert_eq!(
            (m.headline.box_map50, m.headline.mask_map50_95, m.headline.precision),
            (0.0, 0.0, 0.0)
        );
        assert_eq!(m.headline.miou, None, "no semantic data added");
        assert_eq!(m.per_class[0].box_ap50, Some(0.0));
    }
}
