//! Post-processing of YOLO11-seg outputs (Ultralytics 8.3.0 behaviour): hand-written NMS, mask
//! decoding from prototypes, letterbox and its inverse, and per-class maps (0 background,
//! `1 + class id`) for [`crate::anatomy::FeatureExtractor::from_class_map`].
//!
//! **Mask decoding** ([`MaskMode`]): Ultralytics 8.3.0's predictor crops the mask logits to the box
//! at prototype resolution, upsamples them bilinearly to the input size and thresholds at logit 0
//! ([`MaskMode::CropThenUpsample`], our default, the release whose YOLO11 results are published);
//! 8.4 upsamples first and crops at input resolution (cleaner box edges,
//! [`MaskMode::UpsampleThenCrop`]); the validator scores masks at prototype resolution
//! ([`MaskMode::Proto`], what mask mAP uses).
use super::decode::decode_predictions;
use super::head::SegOutput;
use super::loss::crop_mask;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Errors from post-processing inputs (shapes and settings supplied by the caller).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PostprocessError {
    #[error("predictions have shape {got:?}, expected (B, 4 + {num_classes} + masks, A)")]
    PredictionShape { got: Vec<i64>, num_classes: usize },
    #[error("detections have shape {got:?}, expected (N, 6 + {num_masks}) rows [x1, y1, x2, y2, conf, cls, coeffs]")]
    DetectionShape { got: Vec<i64>, num_masks: i64 },
    #[error("masks have shape {got:?}, expected ({expected}, H, W)")]
    MaskShape { got: Vec<i64>, expected: i64 },
    #[error("prototypes have shape {got:?}, expected (masks, H, W)")]
    ProtoShape { got: Vec<i64> },
    #[error("detection {index} has class {class_id}, not a class below {num_classes}")]
    ClassId {
        index: usize,
        class_id: i64,
        num_classes: i64,
    },
    #[error("{name} = {value} is outside [0, 1]")]
    Threshold { name: &'static str, value: f64 },
    #[error("image size {got:?} must be positive")]
    ImageSize { got: (i64, i64) },
    #[error("image has shape {got:?}, expected (C, H, W) or (B, C, H, W) with H, W = {expected:?}")]
    ImageShape { got: Vec<i64>, expected: (i64, i64) },
}

/// NMS settings (Ultralytics names in brackets).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NmsConfig {
    /// Minimum class score of a candidate (`conf`: 0.25 predict, 0.001 val).
    pub conf_threshold: f64,
    /// IoU above which the lower-scored box of a class is suppressed (`iou`: 0.7).
    pub iou_threshold: f64,
    /// Detections kept per image (`max_det`: 300).
    pub max_det: usize,
    /// Candidates entering NMS, the highest scored (`max_nms`: 30,000).
    pub max_candidates: usize,
    /// One row per (box, class) above the threshold instead of the best class only (val: true).
    pub multi_label: bool,
    /// Suppress across classes (`agnostic_nms`: false).
    pub agnostic: bool,
    /// Class offset of the boxes in pixels that keeps classes apart (`max_wh`: 7680).
    pub class_offset_px: f64,
}

impl Default for NmsConfig {
    fn default() -> Self {
        Self::predict()
    }
}

impl NmsConfig {
    /// Ultralytics' predict settings: conf 0.25, IoU 0.7, best class only.
    pub fn predict() -> Self {
        Self {
            conf_threshold: 0.25,
            iou_threshold: 0.7,
            max_det: 300,
            max_candidates: 30_000,
            multi_label: false,
            agnostic: false,
            class_offset_px: 7680.0,
        }
    }

    /// Ultralytics' validation settings: conf 0.001, IoU 0.7, multi-label (what mAP is measured with).
    pub fn val() -> Self {
        Self {
            conf_threshold: 0.001,
            multi_label: true,
            ..Self::predict()
        }
    }

    fn validate(&self) -> Result<(), PostprocessError> {
        for (name, value) in [
            ("conf_threshold", self.conf_threshold),
            ("iou_threshold", self.iou_threshold),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(PostprocessError::Threshold { name, value });
            }
        }
        Ok(())
    }
}

/// Indices of the boxes kept by greedy NMS, highest score first (torchvision `nms` semantics):
/// scores sorted descending (stable), a box is suppressed when its IoU with a kept box is
/// `> iou_threshold`; IoU in f32 as `inter / (area_i + area_j - inter)`. Stops after `max_keep`
/// boxes (the first `max_keep` of the full result).
pub(super) fn nms_indices(boxes_xyxy: &[[f32; 4]], scores: &[f32], iou_threshold: f64, max_keep: usize) -> Vec<usize> {
    let n = boxes_xyxy.len().min(scores.len());
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| scores[b].partial_cmp(&scores[a]).unwrap_or(std::cmp::Ordering::Equal));
    let areas: Vec<f32> = boxes_xyxy[..n].iter().map(|b| (b[2] - b[0]) * (b[3] - b[1])).collect();
    let mut suppressed = vec![false; n];
    let mut keep = Vec::new();
    for (pos, &i) in order.iter().enumerate() {
        if keep.len() >= max_keep {
            break;
        }
        if suppressed[i] {
            continue;
        }
        keep.push(i);
        let bi = boxes_xyxy[i];
        for &j in &order[pos + 1..] {
            if suppressed[j] {
                continue;
            }
            let bj = boxes_xyxy[j];
            let w = (bi[2].min(bj[2]) - bi[0].max(bj[0])).max(0.0);
            let h = (bi[3].min(bj[3]) - bi[1].max(bj[1])).max(0.0);
            let inter = w * h;
            let iou = inter / (areas[i] + areas[j] - inter);
            if f64::from(iou) > iou_threshold {
                suppressed[j] = true;
            }
        }
    }
    keep
}

/// `[cx, cy, w, h]` → `[x1, y1, x2, y2]` along the last dimension.
fn xywh_to_xyxy(xywh: &Tensor) -> Tensor {
    let xy = xywh.narrow(-1, 0, 2);
    let half_wh = xywh.narrow(-1, 2, 2) / 2.0;
    Tensor::cat(&[&xy - &half_wh, &xy + &half_wh], -1)
}

/// Non-maximum suppression of inference predictions, class-aware through a per-class box offset.
///
/// # Shapes
/// `pred`: `(B, 4 + nc + nm, A)` from [`decode_predictions`] (xywh input pixels, sigmoid scores,
/// raw coefficients) → per image `(N, 6 + nm)` rows `[x1, y1, x2, y2, conf, cls, coeffs…]` in fp32,
/// sorted by `conf` descending, `N <= max_det`. Unlike Ultralytics there is no time limit.
pub(super) fn nms(pred: &Tensor, num_classes: usize, cfg: &NmsConfig) -> Result<Vec<Tensor>, PostprocessError> {
    cfg.validate()?;
    let nc = num_classes as i64;
    let shape_err = || PostprocessError::PredictionShape {
        got: pred.size(),
        num_classes,
    };
    let (bs, ch, _) = pred.size3().map_err(|_| shape_err())?;
    if nc == 0 || ch < 4 + nc {
        return Err(shape_err());
    }
    let nm = ch - 4 - nc;
    let pred = pred.to_kind(Kind::Float).transpose(1, 2); // [B, A, 4 + nc + nm]
    let conf = cfg.conf_threshold;
    let mut out = Vec::with_capacity(bs as usize);
    for i in 0..bs {
        let x = pred.get(i);
        let candidates = x.narrow(1, 4, nc).amax([1].as_slice(), false).gt(conf);
        let x = x.index_select(0, &candidates.nonzero().squeeze_dim(1)); // [n, ch]
        let boxes = xywh_to_xyxy(&x.narrow(1, 0, 4));
        let scores = x.narrow(1, 4, nc);
        let coeffs = x.narrow(1, 4 + nc, nm);
        let rows = if cfg.multi_label && nc > 1 {
            let above = scores.gt(conf);
            let ij = above.nonzero(); // [k, 2] row-major (box, class)
            let (bi, cj) = (ij.select(1, 0), ij.select(1, 1));
            Tensor::cat(
                &[
                    boxes.index_select(0, &bi),
                    scores.masked_select(&above).unsqueeze(1),
                    cj.to_kind(Kind::Float).unsqueeze(1),
                    coeffs.index_select(0, &bi),
                ],
                1,
            )
        } else {
            let (best, cls) = scores.max_dim(1, true);
            let keep = best.view([-1]).gt(conf).nonzero().squeeze_dim(1);
            Tensor::cat(&[boxes, best, cls.to_kind(Kind::Float), coeffs], 1).index_select(0, &keep)
        };
        out.push(suppress(rows, cfg));
    }
    Ok(out)
}

/// NMS over the candidate rows `(n, 6 + nm)` of one image.
fn suppress(rows: Tensor, cfg: &NmsConfig) -> Tensor {
    let n = rows.size()[0];
    if n == 0 {
        return rows;
    }
    let rows = if n as usize > cfg.max_candidates {
        let order = rows
            .select(1, 4)
            .argsort_stable(true, 0, true)
            .narrow(0, 0, cfg.max_candidates as i64);
        rows.index_select(0, &order)
    } else {
        rows
    };
    let offset = if cfg.agnostic { 0.0 } else { cfg.class_offset_px };
    let boxes = rows.narrow(1, 0, 4) + rows.narrow(1, 5, 1) * offset;
    let boxes: Vec<f32> =
        Vec::try_from(boxes.to_device(Device::Cpu).contiguous().view([-1])).expect("fp32 boxes convert to Vec<f32>");
    let scores: Vec<f32> =
        Vec::try_from(rows.select(1, 4).to_device(Device::Cpu).contiguous()).expect("fp32 scores convert to Vec<f32>");
    let boxes: Vec<[f32; 4]> = boxes.chunks_exact(4).map(|b| [b[0], b[1], b[2], b[3]]).collect();
    let keep: Vec<i64> = nms_indices(&boxes, &scores, cfg.iou_threshold, cfg.max_det)
        .into_iter()
        .map(|k| k as i64)
        .collect();
    rows.index_select(0, &Tensor::from_slice(&keep).to_device(rows.device()))
}

/// How instance masks are decoded from prototypes (see the module notes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskMode {
    /// At prototype resolution (input / 4), cropped there: what Ultralytics' validator scores.
    Proto,
    /// Ultralytics 8.3.0 predict: crop at prototype resolution, bilinear to the input size, threshold.
    #[default]
    CropThenUpsample,
    /// Ultralytics 8.4: bilinear to the input size, crop at input resolution, threshold.
    UpsampleThenCrop,
}

/// Binary instance masks of detections.
///
/// # Shapes
/// `proto`: `(nm, Hm, Wm)` prototypes of one image; `dets`: `(N, 6 + nm)` rows from [`nms`] (boxes
/// in input pixels); `input_hw` the network input size → `(N, Hm, Wm)` ([`MaskMode::Proto`]) or
/// `(N, H, W)` Bool, `true` where the mask logit `coeffs · proto` is `> 0` inside the box.
pub(super) fn decode_masks(
    proto: &Tensor,
    dets: &Tensor,
    input_hw: (i64, i64),
    mode: MaskMode,
) -> Result<Tensor, PostprocessError> {
    let (nm, mh, mw) = proto
        .size3()
        .map_err(|_| PostprocessError::ProtoShape { got: proto.size() })?;
    let (n, cols) = dets.size2().map_err(|_| PostprocessError::DetectionShape {
        got: dets.size(),
        num_masks: nm,
    })?;
    if cols != 6 + nm {
        return Err(PostprocessError::DetectionShape {
            got: dets.size(),
            num_masks: nm,
        });
    }
    let (ih, iw) = input_hw;
    if ih <= 0 || iw <= 0 {
        return Err(PostprocessError::ImageSize { got: input_hw });
    }
    let out_hw = if mode == MaskMode::Proto { (mh, mw) } else { (ih, iw) };
    if n == 0 {
        return Ok(Tensor::zeros([0, out_hw.0, out_hw.1], (Kind::Bool, proto.device())));
    }
    let dets = dets.to_kind(Kind::Float);
    let coeffs = dets.narrow(1, 6, nm);
    let boxes = dets.narrow(1, 0, 4);
    let logits = coeffs
        .matmul(&proto.to_kind(Kind::Float).reshape([nm, -1]))
        .view([n, mh, mw]);
    let up = |m: &Tensor| {
        m.unsqueeze(0)
            .upsample_bilinear2d([ih, iw], false, None, None)
            .squeeze_dim(0)
    };
    let masks = match mode {
        MaskMode::Proto | MaskMode::CropThenUpsample => {
            let (rw, rh) = (mw as f32 / iw as f32, mh as f32 / ih as f32);
            let ratio = Tensor::from_slice(&[rw, rh, rw, rh]).to_device(dets.device());
            let cropped = crop_mask(&logits, &(boxes * ratio));
            if mode == MaskMode::Proto {
                cropped
            } else {
                up(&cropped)
            }
        }
        MaskMode::UpsampleThenCrop => crop_mask(&up(&logits), &boxes),
    };
    Ok(masks.gt(0.0))
}

/// Detections and masks of one image.
#[derive(Debug)]
pub(super) struct ImageDetections {
    /// `(N, 6 + 32)` rows `[x1, y1, x2, y2, conf, cls, coeffs…]`, input pixels, by score descending.
    pub detections: Tensor,
    /// `(N, H, W)` Bool masks (prototype or input resolution, by [`MaskMode`]).
    pub masks: Tensor,
}

/// Model outputs → per image NMS detections and decoded masks (network-input frame).
pub(super) fn postprocess(
    out: &SegOutput,
    cfg: &NmsConfig,
    mode: MaskMode,
) -> Result<Vec<ImageDetections>, PostprocessError> {
    let nc = out.cls_logits.size().get(1).copied().unwrap_or(0).max(0) as usize;
    let pred = decode_predictions(out);
    let (p3_h, p3_w) = out.feature_sizes[0];
    let input_hw = (p3_h * out.strides[0], p3_w * out.strides[0]);
    nms(&pred, nc, cfg)?
        .into_iter()
        .enumerate()
        .map(|(i, detections)| {
            let masks = decode_masks(&out.proto.get(i as i64), &detections, input_hw, mode)?;
            Ok(ImageDetections { detections, masks })
        })
        .collect()
}

/// Per-class map of one image `(H, W)` Uint8: 0 background, `1 + class id` where an instance of
/// that class covers the pixel; where instances overlap, the highest score wins.
///
/// # Shapes
/// `dets (N, >= 6)` rows `[x1, y1, x2, y2, conf, cls, …]`, `masks (N, H, W)` (nonzero = inside).
pub fn class_map(dets: &Tensor, masks: &Tensor) -> Result<Tensor, PostprocessError> {
    let (n, h, w) = check_masks(dets, masks)?;
    let classes = detection_class_ids(dets, 255)?;
    if n == 0 {
        return Ok(Tensor::zeros([h, w], (Kind::Uint8, masks.device())));
    }
    let inside = masks.ne(0);
    let scores = dets.select(1, 4).to_kind(Kind::Float).view([n, 1, 1]);
    let score_map = scores.where_self(
        &inside,
        &Tensor::full([], f64::NEG_INFINITY, (Kind::Float, masks.device())),
    );
    let (_, best) = score_map.max_dim(0, false); // [H, W]
    let codes = Tensor::from_slice(&classes.iter().map(|&c| c + 1).collect::<Vec<i64>>()).to_device(masks.device());
    let map = codes.index_select(0, &best.view([-1])).view([h, w]);
    Ok(map.where_scalarother(&inside.any_dim(0, false), 0).to_kind(Kind::Uint8))
}

/// [`class_map`] on host memory: `masks` `(N, H W)` row-major (nonzero = inside), `scores` and
/// `class_ids` `(N,)` with ids in `0..255` → the `(H W)` map (0 background, `1 + class id`; where
/// instances overlap the highest score wins, ties to the lower index). One pass per instance.
///
/// # Panics
/// If the lengths disagree or an id is outside `0..255` (use [`detection_class_ids`]).
pub(super) fn class_map_host(scores: &[f32], class_ids: &[i64], masks: &[u8], hw: usize) -> Vec<u8> {
    assert_eq!(scores.len(), class_ids.len(), "one score per class id");
    assert_eq!(masks.len(), scores.len() * hw, "masks must be (N, H W)");
    let mut order: Vec<usize> = (0..scores.len()).collect();
    // stable, highest first; painted lowest first so the highest (then the lowest index) stays
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let mut map = vec![0u8; hw];
    for &i in order.iter().rev() {
        let code = u8::try_from(class_ids[i] + 1).expect("class id in 0..255");
        for (m, &inside) in map.iter_mut().zip(&masks[i * hw..(i + 1) * hw]) {
            if inside != 0 {
                *m = code;
            }
        }
    }
    map
}

/// Per-class unions of instance masks `(nc, H, W)` Bool (a pixel may belong to several classes).
pub(super) fn class_unions(dets: &Tensor, masks: &Tensor, num_classes: usize) -> Result<Tensor, PostprocessError> {
    let (n, h, w) = check_masks(dets, masks)?;
    let nc = num_classes as i64;
    let classes = detection_class_ids(dets, nc)?;
    if n == 0 {
        return Ok(Tensor::zeros([nc, h, w], (Kind::Bool, masks.device())));
    }
    let one_hot = Tensor::from_slice(&classes)
        .to_device(masks.device())
        .one_hot(nc)
        .to_kind(Kind::Float); // [N, nc]
    let counts = one_hot
        .transpose(0, 1)
        .matmul(&masks.ne(0).to_kind(Kind::Float).view([n, h * w])); // [nc, HW]
    Ok(counts.gt(0.0).view([nc, h, w]))
}

fn check_masks(dets: &Tensor, masks: &Tensor) -> Result<(i64, i64, i64), PostprocessError> {
    let (n, cols) = dets.size2().map_err(|_| PostprocessError::DetectionShape {
        got: dets.size(),
        num_masks: 0,
    })?;
    if cols < 6 {
        return Err(PostprocessError::DetectionShape {
            got: dets.size(),
            num_masks: 0,
        });
    }
    match masks.size3() {
        Ok((m, h, w)) if m == n => Ok((n, h, w)),
        _ => Err(PostprocessError::MaskShape {
            got: masks.size(),
            expected: n,
        }),
    }
}

/// Class ids of detection rows `(N, >= 6)`, each checked to lie in `0..num_classes`.
pub(super) fn detection_class_ids(dets: &Tensor, num_classes: i64) -> Result<Vec<i64>, PostprocessError> {
    let raw: Vec<f32> = Vec::try_from(
        dets.select(1, 5)
            .to_kind(Kind::Float)
            .to_device(Device::Cpu)
            .contiguous(),
    )
    .expect("fp32 classes convert to Vec<f32>");
    raw.iter()
        .enumerate()
        .map(|(index, &c)| {
            let class_id = c.round() as i64;
            if c.is_finite() && (0..num_classes).contains(&class_id) {
                Ok(class_id)
            } else {
                Err(PostprocessError::ClassId {
                    index,
                    class_id,
                    num_classes,
                })
            }
        })
        .collect()
}

/// Ultralytics' letterbox: scale by `min(th/h, tw/w)` (optionally never up), resize bilinearly,
/// pad with grey 114 split evenly (the odd pixel at the bottom / right). Maps boxes and masks
/// between the source image and the network input.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Letterbox {
    /// Source image `(height, width)`.
    pub src_hw: (i64, i64),
    /// Network input `(height, width)`.
    pub dst_hw: (i64, i64),
    /// Source → input scale factor.
    pub scale: f64,
    /// Size of the resized image inside the input, `round(src * scale)`.
    pub resized_hw: (i64, i64),
    /// Rows of padding above the resized image.
    pub pad_top: i64,
    /// Columns of padding left of the resized image.
    pub pad_left: i64,
}

/// Grey value of the letterbox padding (0..255).
pub(super) const LETTERBOX_FILL: f64 = 114.0;

impl Letterbox {
    /// Geometry of letterboxing `src_hw` into `dst_hw`; `scale_up: false` never enlarges (Ultralytics
    /// validation), `true` always fits (prediction).
    pub fn new(src_hw: (i64, i64), dst_hw: (i64, i64), scale_up: bool) -> Result<Self, PostprocessError> {
        for hw in [src_hw, dst_hw] {
            if hw.0 <= 0 || hw.1 <= 0 {
                return Err(PostprocessError::ImageSize { got: hw });
            }
        }
        let mut scale = (dst_hw.0 as f64 / src_hw.0 as f64).min(dst_hw.1 as f64 / src_hw.1 as f64);
        if !scale_up {
            scale = scale.min(1.0);
        }
        let resized_hw = (
            ((src_hw.0 as f64 * scale).round_ties_even() as i64).min(dst_hw.0),
            ((src_hw.1 as f64 * scale).round_ties_even() as i64).min(dst_hw.1),
        );
        let dh = (dst_hw.0 - resized_hw.0) as f64 / 2.0;
        let dw = (dst_hw.1 - resized_hw.1) as f64 / 2.0;
        let pad_top = (dh - 0.1).round_ties_even() as i64;
        let pad_left = (dw - 0.1).round_ties_even() as i64;
        Ok(Self {
            src_hw,
            dst_hw,
            scale,
            resized_hw,
            pad_top,
            pad_left,
        })
    }

    /// Letterboxes `image` `(C, H, W)` or `(B, C, H, W)` with values 0..255 (any numeric kind) into a
    /// Float input `(…, C, th, tw)` in `[0, 1]`. Integer images are rounded after resizing, as
    /// OpenCV does for 8-bit images.
    pub fn apply(&self, image: &Tensor) -> Result<Tensor, PostprocessError> {
        let size = image.size();
        let shape_err = || PostprocessError::ImageShape {
            got: image.size(),
            expected: self.src_hw,
        };
        if !(size.len() == 3 || size.len() == 4) || size[size.len() - 2..] != [self.src_hw.0, self.src_hw.1] {
            return Err(shape_err());
        }
        let batched = if size.len() == 3 {
            image.unsqueeze(0)
        } else {
            image.shallow_clone()
        };
        let integer = !matches!(image.kind(), Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16);
        let mut x = batched.to_kind(Kind::Float);
        if self.resized_hw != self.src_hw {
            x = x.upsample_bilinear2d([self.resized_hw.0, self.resized_hw.1], false, None, None);
            if integer {
                x = x.round().clamp(0.0, 255.0);
            }
        }
        let (b, c) = (x.size()[0], x.size()[1]);
        let out = Tensor::full(
            [b, c, self.dst_hw.0, self.dst_hw.1],
            LETTERBOX_FILL,
            (Kind::Float, x.device()),
        );
        out.narrow(2, self.pad_top, self.resized_hw.0)
            .narrow(3, self.pad_left, self.resized_hw.1)
            .copy_(&x);
        let out = out / 255.0;
        Ok(if size.len() == 3 { out.squeeze_dim(0) } else { out })
    }

    /// The padding offsets as an xyxy row `[left, top, left, top]`.
    fn pad_xyxy(&self, device: tch::Device) -> Tensor {
        let (l, t) = (self.pad_left as f32, self.pad_top as f32);
        Tensor::from_slice(&[l, t, l, t]).to_device(device)
    }

    /// Boxes `(N, >= 4)` xyxy in input pixels → `(N, 4)` in source pixels, clipped to the source
    /// image (Ultralytics `scale_boxes`).
    pub fn boxes_to_source(&self, boxes: &Tensor) -> Tensor {
        let pad = self.pad_xyxy(boxes.device());
        let b = (boxes.narrow(1, 0, 4).to_kind(Kind::Float) - pad) / self.scale;
        let (h, w) = (self.src_hw.0 as f64, self.src_hw.1 as f64);
        let x = b
            .index_select(1, &Tensor::from_slice(&[0i64, 2]).to_device(b.device()))
            .clamp(0.0, w);
        let y = b
            .index_select(1, &Tensor::from_slice(&[1i64, 3]).to_device(b.device()))
            .clamp(0.0, h);
        Tensor::stack(&[x.select(1, 0), y.select(1, 0), x.select(1, 1), y.select(1, 1)], 1)
    }

    /// One box xyxy in input pixels → source pixels, clipped: [`Letterbox::boxes_to_source`] on
    /// the host (the same f32 steps).
    pub fn box_to_source(&self, b: [f32; 4]) -> [f32; 4] {
        let (l, t, scale) = (self.pad_left as f32, self.pad_top as f32, self.scale as f32);
        let (h, w) = (self.src_hw.0 as f32, self.src_hw.1 as f32);
        [
            ((b[0] - l) / scale).clamp(0.0, w),
            ((b[1] - t) / scale).clamp(0.0, h),
            ((b[2] - l) / scale).clamp(0.0, w),
            ((b[3] - t) / scale).clamp(0.0, h),
        ]
    }

    /// Whether source and input are the same frame (no resize, no padding).
    pub fn is_identity(&self) -> bool {
        self.src_hw == self.dst_hw && self.resized_hw == self.src_hw && self.pad_top == 0 && self.pad_left == 0
    }

    /// Boxes `(N, 4)` xyxy in source pixels → input pixels.
    pub fn boxes_to_input(&self, boxes: &Tensor) -> Tensor {
        let pad = self.pad_xyxy(boxes.device());
        boxes.narrow(1, 0, 4).to_kind(Kind::Float) * self.scale + pad
    }

    /// Masks `(N, th, tw)` in the input frame → `(N, h, w)` Bool in the source frame: the padding is
    /// cut off and the rest resized bilinearly, thresholded at 0.5 (Ultralytics `scale_image`).
    pub fn masks_to_source(&self, masks: &Tensor) -> Result<Tensor, PostprocessError> {
        match masks.size3() {
            Ok((_, h, w)) if (h, w) == self.dst_hw => {}
            _ => {
                return Err(PostprocessError::ImageShape {
                    got: masks.size(),
                    expected: self.dst_hw,
                })
            }
        }
        let n = masks.size()[0];
        if n == 0 {
            // no detection: libtorch's resize refuses an empty batch, and there is nothing to resize
            return Ok(Tensor::zeros(
                [0, self.src_hw.0, self.src_hw.1],
                (Kind::Bool, masks.device()),
            ));
        }
        let inner = masks
            .narrow(1, self.pad_top, self.resized_hw.0)
            .narrow(2, self.pad_left, self.resized_hw.1);
        if self.resized_hw == self.src_hw {
            return Ok(if inner.kind() == Kind::Bool {
                inner.contiguous()
            } else {
                inner.gt(0.5)
            });
        }
        let resized = inner.to_kind(Kind::Float).unsqueeze(0).upsample_bilinear2d(
            [self.src_hw.0, self.src_hw.1],
            false,
            None,
            None,
        );
        Ok(resized.squeeze_dim(0).gt(0.5))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `(B = 1, 4 + nc + nm, A)` predictions from rows `[cx, cy, w, h, scores…, coeffs…]`.
    fn pred(rows: &[&[f32]]) -> Tensor {
        let a = rows.len() as i64;
        let ch = rows[0].len() as i64;
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        Tensor::from_slice(&flat).view([a, ch]).transpose(0, 1).unsqueeze(0)
    }

    fn values(t: &Tensor) -> Vec<f32> {
        Vec::try_from(t.to_kind(Kind::Float).contiguous().view([-1])).unwrap()
    }

    #[test]
    fn overlapping_boxes_of_one_class_keep_the_best() {
        // two heavily overlapping boxes (IoU 0.82) of class 0, no mask coefficients
        let p = pred(&[&[50.0, 50.0, 40.0, 40.0, 0.9, 0.1], &[52.0, 50.0, 40.0, 40.0, 0.8, 0.1]]);
        let out = nms(&p, 2, &NmsConfig::predict()).unwrap();
        assert_eq!(out[0].size(), vec![1, 6]);
        assert_eq!(values(&out[0]), vec![30.0, 30.0, 70.0, 70.0, 0.9, 0.0]);
    }

    #[test]
    fn overlapping_boxes_of_different_classes_are_both_kept_by_score() {
        let p = pred(&[&[50.0, 50.0, 40.0, 40.0, 0.1, 0.8], &[52.0, 50.0, 40.0, 40.0, 0.9, 0.1]]);
        let out = nms(&p, 2, &NmsConfig::predict()).unwrap();
        let v = values(&out[0]);
        assert_eq!(out[0].size(), vec![2, 6]);
        assert_eq!((v[4], v[5], v[10], v[11]), (0.9, 0.0, 0.8, 1.0), "{v:?}");
        // class-agnostic NMS merges them
        let agnostic = nms(
            &p,
            2,
            &NmsConfig {
                agnostic: true,
                ..NmsConfig::predict()
            },
        )
        .unwrap();
        assert_eq!(agnostic[0].size()[0], 1);
    }

    #[test]
    fn thresholds_max_det_and_multi_label() {
        let p = pred(&[
            &[10.0, 10.0, 4.0, 4.0, 0.2, 0.6],  // best class 1
            &[50.0, 50.0, 4.0, 4.0, 0.1, 0.05], // below 0.25
            &[90.0, 90.0, 4.0, 4.0, 0.7, 0.3],
        ]);
        let out = nms(&p, 2, &NmsConfig::predict()).unwrap();
        assert_eq!(values(&out[0].select(1, 4)), vec![0.7, 0.6]);
        let one = nms(
            &p,
            2,
            &NmsConfig {
                max_det: 1,
                ..NmsConfig::predict()
            },
        )
        .unwrap();
        assert_eq!(one[0].size()[0], 1);
        // val: every (box, class) above 0.001 is a row: 2 + 2 + 2
        let val = nms(&p, 2, &NmsConfig::val()).unwrap();
        assert_eq!(values(&val[0].select(1, 4)), vec![0.7, 0.6, 0.3, 0.2, 0.1, 0.05]);
        assert!(matches!(
            nms(
                &p,
                2,
                &NmsConfig {
                    iou_threshold: 1.5,
                    ..NmsConfig::predict()
                }
            ),
            Err(PostprocessError::Threshold { .. })
        ));
        assert!(matches!(
            nms(&p, 5, &NmsConfig::predict()),
            Err(PostprocessError::PredictionShape { .. })
        ));
    }

    #[test]
    fn nms_indices_suppress_only_above_the_threshold() {
        let boxes = [[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 5.0], [20.0, 20.0, 30.0, 30.0]];
        // IoU(0, 1) = 0.5 exactly: kept at threshold 0.5, suppressed at 0.4
        assert_eq!(nms_indices(&boxes, &[0.5, 0.9, 0.7], 0.5, 300), vec![1, 2, 0]);
        assert_eq!(nms_indices(&boxes, &[0.5, 0.9, 0.7], 0.4, 300), vec![1, 2]);
        assert_eq!(nms_indices(&boxes, &[0.5, 0.9, 0.7], 0.5, 2), vec![1, 2]);
    }

    #[test]
    fn host_box_to_source_equals_the_tensor_form() {
        // a letterbox that scales and pads (a 100 x 60 frame into 64 x 64), boxes in and beyond it
        let lb = Letterbox::new((100, 60), (64, 64), true).unwrap();
        assert!(!lb.is_identity());
        let boxes = [
            [0.0f32, 0.0, 64.0, 64.0],
            [10.3, 5.7, 40.2, 33.9],
            [-5.0, 20.0, 70.0, 63.5],
        ];
        let flat: Vec<f32> = boxes.iter().flatten().copied().collect();
        let want = values(&lb.boxes_to_source(&Tensor::from_slice(&flat).view([3, 4])));
        let got: Vec<f32> = boxes.iter().flat_map(|&b| lb.box_to_source(b)).collect();
        assert_eq!(got, want);
        assert!(Letterbox::new((64, 64), (64, 64), true).unwrap().is_identity());
    }

    #[test]
    fn masks_are_cropped_to_their_box() {
        // one prototype equal to 1 everywhere; coefficient 1 → logit 1 inside the box
        let proto = Tensor::ones([1, 4, 4], (Kind::Float, Device::Cpu));
        let det = Tensor::from_slice(&[0.0f32, 0.0, 8.0, 8.0, 0.9, 0.0, 1.0]).view([1, 7]);
        let m = decode_masks(&proto, &det, (16, 16), MaskMode::Proto).unwrap();
        assert_eq!(m.size(), vec![1, 4, 4]);
        assert_eq!(m.sum(Kind::Int64).int64_value(&[]), 4);
        let up = decode_masks(&proto, &det, (16, 16), MaskMode::UpsampleThenCrop).unwrap();
        assert_eq!(up.sum(Kind::Int64).int64_value(&[]), 64);
        let crop_up = decode_masks(&proto, &det, (16, 16), MaskMode::CropThenUpsample).unwrap();
        assert_eq!(crop_up.size(), vec![1, 16, 16]);
        // the bilinear blend with the zeroed outside stays > 0 up to the pixel centres < 9.5: 10 x 10
        assert_eq!(crop_up.sum(Kind::Int64).int64_value(&[]), 100);
        let negative = Tensor::from_slice(&[0.0f32, 0.0, 8.0, 8.0, 0.9, 0.0, -1.0]).view([1, 7]);
        assert_eq!(
            decode_masks(&proto, &negative, (16, 16), MaskMode::Proto)
                .unwrap()
                .sum(Kind::Int64)
                .int64_value(&[]),
            0
        );
        let empty = decode_masks(
            &proto,
            &Tensor::zeros([0, 7], (Kind::Float, Device::Cpu)),
            (16, 16),
            MaskMode::default(),
        );
        assert_eq!(empty.unwrap().size(), vec![0, 16, 16]);
    }

    #[test]
    fn host_class_map_equals_the_tensor_one() {
        tch::manual_seed(4);
        for n in [0i64, 1, 5, 12] {
            let (h, w) = (7i64, 9i64);
            let masks = Tensor::rand([n, h, w], (Kind::Float, Device::Cpu)).gt(0.6);
            // a few tied scores, classes 0..6
            let scores = (Tensor::randint(4, [n], (Kind::Float, Device::Cpu)) + 1.0) / 5.0;
            let classes = Tensor::randint(7, [n], (Kind::Float, Device::Cpu));
            let dets = Tensor::cat(
                &[
                    Tensor::zeros([n, 4], (Kind::Float, Device::Cpu)),
                    scores.view([n, 1]),
                    classes.view([n, 1]),
                ],
                1,
            );
            let want: Vec<u8> = Vec::try_from(class_map(&dets, &masks).unwrap().view([-1])).unwrap();
            let s: Vec<f32> = Vec::try_from(&scores).unwrap();
            let ids = detection_class_ids(&dets, 7).unwrap();
            let m: Vec<u8> = Vec::try_from(masks.to_kind(Kind::Uint8).view([-1])).unwrap();
            assert_eq!(class_map_host(&s, &ids, &m, (h * w) as usize), want, "{n} instances");
        }
    }

    #[test]
    fn class_map_highest_score_wins_and_unions_overlap() {
        let dets = Tensor::from_slice(&[0f32, 0., 4., 4., 0.6, 2., 0., 0., 4., 4., 0.9, 0.]).view([2, 6]);
        let mut m = vec![0u8; 2 * 2 * 3];
        m[..4].copy_from_slice(&[1, 1, 1, 1]); // instance 0 (class 2): first row and (1, 0)
        m[6 + 1] = 1; // instance 1 (class 0): (0, 1)
        let masks = Tensor::from_slice(&m).view([2, 2, 3]);
        let map = class_map(&dets, &masks).unwrap();
        assert_eq!(map.kind(), Kind::Uint8);
        let v: Vec<u8> = Vec::try_from(map.view([-1])).unwrap();
        assert_eq!(v, vec![3, 1, 3, 3, 0, 0]);
        assert_eq!(class_map_host(&[0.6, 0.9], &[2, 0], &m, 6), v);
        let unions = class_unions(&dets, &masks, 3).unwrap();
        assert_eq!(unions.size(), vec![3, 2, 3]);
        let counts: Vec<i64> = Vec::try_from(unions.sum_dim_intlist([1, 2].as_slice(), false, Kind::Int64)).unwrap();
        assert_eq!(counts, vec![1, 0, 4]);
        assert!(matches!(
            class_unions(&dets, &masks, 2),
            Err(PostprocessError::ClassId { index: 0, .. })
        ));
        assert!(matches!(
            class_map(&dets, &masks.narrow(0, 0, 1)),
            Err(PostprocessError::MaskShape { .. })
        ));
    }

    #[test]
    fn letterbox_round_trip() {
        let lb = Letterbox::new((100, 200), (64, 64), true).unwrap();
        assert_eq!(
            (lb.scale, lb.resized_hw, lb.pad_top, lb.pad_left),
            (0.32, (32, 64), 16, 0)
        );
        let img = Tensor::full([1, 100, 200], 255, (Kind::Uint8, Device::Cpu));
        let x = lb.apply(&img).unwrap();
        assert_eq!(x.size(), vec![1, 64, 64]);
        assert!((x.double_value(&[0, 0, 0]) - 114.0 / 255.0).abs() < 1e-6);
        assert!((x.double_value(&[0, 32, 10]) - 1.0).abs() < 1e-6);
        let boxes = Tensor::from_slice(&[10.0f32, 20.0, 110.0, 70.0]).view([1, 4]);
        let back = lb.boxes_to_source(&lb.boxes_to_input(&boxes));
        let v = values(&back);
        for (g, w) in v.iter().zip([10.0, 20.0, 110.0, 70.0]) {
            assert!((g - w).abs() < 1e-3, "{v:?}");
        }
        // clipped to the source image
        let outside = lb.boxes_to_source(&Tensor::from_slice(&[-5.0f32, 0.0, 70.0, 70.0]).view([1, 4]));
        assert_eq!(values(&outside), vec![0.0, 0.0, 200.0, 100.0]);
        let mask = Tensor::zeros([1, 64, 64], (Kind::Bool, Device::Cpu));
        let _ = mask.narrow(1, 16, 16).narrow(2, 0, 32).fill_(1); // left-top quarter of the image
        let src = lb.masks_to_source(&mask).unwrap();
        assert_eq!(src.size(), vec![1, 100, 200]);
        // 50 x 100 px less the corner, where the bilinear weights multiply to 0.66² < 0.5
        assert_eq!(src.sum(Kind::Int64).int64_value(&[]), 50 * 100 - 1);
        // no detection, at a source size other than the model's: an empty mask stack, no error
        for (h, w) in [(100, 200), (128, 128), (300, 40)] {
            let other = Letterbox::new((h, w), (64, 64), true).unwrap();
            for kind in [Kind::Bool, Kind::Float] {
                let none = other
                    .masks_to_source(&Tensor::zeros([0, 64, 64], (kind, Device::Cpu)))
                    .unwrap();
                assert_eq!(none.size(), vec![0, h, w]);
                assert_eq!(none.kind(), Kind::Bool);
            }
        }
        // odd padding: the extra pixel goes to the bottom
        let odd = Letterbox::new((33, 64), (64, 64), true).unwrap();
        assert_eq!((odd.resized_hw, odd.pad_top), ((33, 64), 15));
        assert!(Letterbox::new((0, 5), (64, 64), true).is_err());
        assert!(lb
            .apply(&Tensor::zeros([3, 10, 10], (Kind::Uint8, Device::Cpu)))
            .is_err());
    }

    #[test]
    fn never_scale_up_in_val_mode() {
        let lb = Letterbox::new((32, 48), (64, 64), false).unwrap();
        assert_eq!(
            (lb.scale, lb.resized_hw, lb.pad_top, lb.pad_left),
            (1.0, (32, 48), 16, 8)
        );
    }
}
