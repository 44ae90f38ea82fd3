//! The predict path's decode, NMS and mask decoding for one image on the host, in plain loops.
//!
//! The tensor form ([`super::decode_predictions`], [`super::postprocess::nms`],
//! [`super::postprocess::decode_masks`]) is about forty small libtorch operations on a frame's
//! few hundred anchors: 1.3 ms at 160 px and 1.7-2.3 ms at 224-256 px on one Zen 3 core
//! (`bench seg`'s "NMS + masks", session 27), a tenth of the whole segmenter at 160 px. Here the
//! class scores are read once, only anchors above the threshold are decoded, and each kept mask is
//! formed, cropped and upsampled in one pass. The maths and the order of its steps are the tensor
//! form's (Ultralytics 8.3.0 predict: best class only, crop at prototype resolution, bilinear to
//! the input, `> 0`), so the detections agree to float rounding (tests below).
use super::head::{SegOutput, REG_MAX};
use super::postprocess::{nms_indices, NmsConfig, PostprocessError};
use super::NUM_MASKS;
use std::ops::Range;
use tch::Device;

/// One detection in network-input pixels.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct HostDetection {
    pub box_xyxy: [f32; 4],
    pub score: f32,
    pub class_id: usize,
}

/// Detections by score descending and their masks, `(N, H, W)` row-major, 1 inside.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct HostDetections {
    pub detections: Vec<HostDetection>,
    pub masks: Vec<u8>,
    pub input_hw: (usize, usize),
}

/// Whether [`postprocess_host`] computes what the tensor path would for `out` and `cfg`: one image
/// on the CPU, best class only (multi-label with one class is the same thing).
pub(super) fn applies(out: &SegOutput, cfg: &NmsConfig) -> bool {
    let nc = out.cls_logits.size().get(1).copied().unwrap_or(0);
    out.box_dist.device() == Device::Cpu && out.box_dist.size().first() == Some(&1) && (!cfg.multi_label || nc == 1)
}

fn host(t: &tch::Tensor) -> Vec<f32> {
    super::conv::host_f32(t)
}

/// The prototypes of image 0 of `proto` `(B, nm, mh, mw)`, in any memory format, as `nm` planes of
/// `mh mw` floats. Channels-last prototypes (the fast paths' layout) are read where they lie and
/// transposed here in tiles of 8 pixels by 8 channels: on one Zen 3 core 100-110 us a frame at
/// 224 px in the network, where libtorch's transposing copy (in `SegOutput::into_fp32`, until
/// session 38) and the copy to the host took 165-190 us. The values are the same.
fn proto_planes(proto: &tch::Tensor, (nm, mh, mw): (usize, usize, usize)) -> Vec<f32> {
    let image = proto.narrow(0, 0, 1);
    let hw = mh * mw;
    let channels_last = image.stride()[1..] == [1, (mw * nm) as i64, nm as i64];
    let input = if channels_last {
        super::nhwc::nhwc_input(&image, nm)
    } else {
        None
    };
    let Some(input) = input.filter(|i| i.px() == nm && nm.is_multiple_of(8)) else {
        return host(&image.get(0));
    };
    let pixels = input.data(); // pixel q's prototypes at pixels[q nm..(q + 1) nm]
    let mut planes = vec![0f32; nm * hw];
    let full = hw / 8 * 8;
    for q0 in (0..full).step_by(8) {
        for m0 in (0..nm).step_by(8) {
            let mut tile = [[0f32; 8]; 8];
            for j in 0..8 {
                let at = (q0 + j) * nm + m0;
                let px: &[f32; 8] = pixels[at..at + 8].try_into().expect("8 channels");
                for (row, &v) in tile.iter_mut().zip(px) {
                    row[j] = v;
                }
            }
            for (i, row) in tile.iter().enumerate() {
                planes[(m0 + i) * hw + q0..(m0 + i) * hw + q0 + 8].copy_from_slice(row);
            }
        }
    }
    for q in full..hw {
        for m in 0..nm {
            planes[m * hw + q] = pixels[q * nm + m];
        }
    }
    planes
}

/// `1 / (1 + exp(-x))` in f32, as libtorch's sigmoid to rounding.
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Expected DFL distance of one side: `sum_bin softmax(logits)_bin * bin`.
fn dfl_side(logits: impl Iterator<Item = f32> + Clone) -> f32 {
    let max = logits.clone().fold(f32::NEG_INFINITY, f32::max);
    let (mut sum, mut weighted) = (0f32, 0f32);
    for (bin, l) in logits.enumerate() {
        let e = (l - max).exp();
        sum += e;
        weighted += e * bin as f32;
    }
    weighted / sum
}

/// Bilinear source taps of one output index (PyTorch `upsample_bilinear2d`, `align_corners =
/// false`, no explicit scale): `(i0, i1, w0, w1)`.
fn taps(dst: usize, in_size: usize, out_size: usize) -> (usize, usize, f32, f32) {
    let scale = in_size as f32 / out_size as f32;
    let src = (scale * (dst as f32 + 0.5) - 0.5).max(0.0);
    let i0 = src as usize;
    let i1 = i0 + usize::from(i0 + 1 < in_size);
    let l1 = src - i0 as f32;
    (i0, i1, 1.0 - l1, l1)
}

/// The indices `0..len` where `pred` holds, as one range from the first to the last (empty if
/// none): `pred` must hold on an interval, as the crop and tap tests below do (taps are monotone).
fn inside(len: usize, pred: impl Fn(usize) -> bool) -> Range<usize> {
    match (0..len).position(&pred) {
        Some(first) => first..len - (0..len).rev().position(&pred).expect("one index holds"),
        None => 0..0,
    }
}

/// Taps of every input row and column ([`taps`]).
type Taps = [(usize, usize, f32, f32)];

/// `mask = bilinear(logits) > 0` over the input for `logits` `(mh, mw)` that are zero outside
/// the crop `[x1, y1, x2, y2)` (prototype pixels): an input pixel whose four taps all lie outside
/// it interpolates zero and stays 0 (`v > 0` fails), so only the pixels whose rows and columns of
/// taps reach the crop are computed, with the same values as over the whole input. `mask` starts
/// zeroed.
fn upsample_cropped(
    logits: &[f32],
    (mh, mw): (usize, usize),
    crop: [f32; 4],
    (ys, xs): (&Taps, &Taps),
    mask: &mut [u8],
) {
    let [bx1, by1, bx2, by2] = crop;
    let rows_in = inside(mh, |r| r as f32 >= by1 && (r as f32) < by2);
    let cols_in = inside(mw, |c| c as f32 >= bx1 && (c as f32) < bx2);
    let reach = |t: &(usize, usize, f32, f32), span: &Range<usize>| span.contains(&t.0) || span.contains(&t.1);
    let y_span = inside(ys.len(), |y| reach(&ys[y], &rows_in));
    let x_span = inside(xs.len(), |x| reach(&xs[x], &cols_in));
    let iw = xs.len();
    for y in y_span {
        let (y0, y1, wy0, wy1) = ys[y];
        let (r0, r1) = (&logits[y0 * mw..(y0 + 1) * mw], &logits[y1 * mw..(y1 + 1) * mw]);
        for x in x_span.clone() {
            let (x0, x1, wx0, wx1) = xs[x];
            let v = (r0[x0] * wx0 + r0[x1] * wx1) * wy0 + (r1[x0] * wx0 + r1[x1] * wx1) * wy1;
            mask[y * iw + x] = u8::from(v > 0.0);
        }
    }
}

/// Decode, NMS and masks of image 0 of `out` (call when [`applies`] holds).
pub(super) fn postprocess_host(out: &SegOutput, cfg: &NmsConfig) -> Result<HostDetections, PostprocessError> {
    let nc = out.cls_logits.size()[1] as usize;
    let a = out.num_anchors() as usize;
    let nm = NUM_MASKS as usize;
    let (proto_c, mh, mw) = out
        .proto
        .get(0)
        .size3()
        .map_err(|_| PostprocessError::ProtoShape { got: out.proto.size() })?;
    if proto_c != NUM_MASKS {
        return Err(PostprocessError::ProtoShape { got: out.proto.size() });
    }
    let (mh, mw) = (mh as usize, mw as usize);
    let (p3h, p3w) = out.feature_sizes[0];
    let (ih, iw) = ((p3h * out.strides[0]) as usize, (p3w * out.strides[0]) as usize);
    let cls = host(&out.cls_logits.get(0)); // [nc, A]
    let conf = cfg.conf_threshold as f32;

    // candidates: best class score above the threshold (anchor order, as the tensor path keeps)
    let mut cands: Vec<(usize, f32, usize)> = Vec::new(); // (anchor, score, class)
    for i in 0..a {
        let (mut best, mut best_c) = (f32::NEG_INFINITY, 0);
        for c in 0..nc {
            let s = sigmoid(cls[c * a + i]);
            if s > best {
                (best, best_c) = (s, c);
            }
        }
        if best > conf {
            cands.push((i, best, best_c));
        }
    }
    if cands.len() > cfg.max_candidates {
        cands.sort_by(|x, y| y.1.total_cmp(&x.1));
        cands.truncate(cfg.max_candidates);
    }
    let box_dist = host(&out.box_dist.get(0)); // [4 REG_MAX, A]
    let coeffs_all = host(&out.mask_coeffs.get(0)); // [nm, A]
    let reg = REG_MAX as usize;
    let mut level_start = 0usize;
    let levels: Vec<(usize, usize, usize, f32)> = out
        .feature_sizes
        .iter()
        .zip(out.strides)
        .map(|(&(h, w), s)| {
            let l = (level_start, h as usize, w as usize, s as f32);
            level_start += (h * w) as usize;
            l
        })
        .collect();
    let boxes: Vec<[f32; 4]> = cands
        .iter()
        .map(|&(i, _, _)| {
            let &(start, _, w, stride) = levels.iter().rev().find(|l| l.0 <= i).expect("anchor in a level");
            let cell = i - start;
            let (ax, ay) = ((cell % w) as f32 + 0.5, (cell / w) as f32 + 0.5);
            let d: [f32; 4] =
                std::array::from_fn(|side| dfl_side((0..reg).map(|bin| box_dist[(side * reg + bin) * a + i])));
            let (x1, y1, x2, y2) = (ax - d[0], ay - d[1], ax + d[2], ay + d[3]);
            // xyxy -> xywh in pixels -> xyxy, the tensor path's steps
            let (cx, cy) = ((x1 + x2) / 2.0 * stride, (y1 + y2) / 2.0 * stride);
            let (bw, bh) = ((x2 - x1) * stride, (y2 - y1) * stride);
            [cx - bw / 2.0, cy - bh / 2.0, cx + bw / 2.0, cy + bh / 2.0]
        })
        .collect();
    let offset = if cfg.agnostic { 0.0 } else { cfg.class_offset_px as f32 };
    let shifted: Vec<[f32; 4]> = boxes
        .iter()
        .zip(&cands)
        .map(|(b, &(_, _, c))| b.map(|v| v + c as f32 * offset))
        .collect();
    let scores: Vec<f32> = cands.iter().map(|c| c.1).collect();
    let keep = nms_indices(&shifted, &scores, cfg.iou_threshold, cfg.max_det);

    // masks: coeffs . proto at prototype resolution, cropped to the box there, bilinear to the input
    let proto = proto_planes(&out.proto, (nm, mh, mw)); // [nm, mh mw]
    let (rw, rh) = (mw as f32 / iw as f32, mh as f32 / ih as f32);
    let xs: Vec<_> = (0..iw).map(|x| taps(x, mw, iw)).collect();
    let ys: Vec<_> = (0..ih).map(|y| taps(y, mh, ih)).collect();
    let mut masks = vec![0u8; keep.len() * ih * iw];
    let mut logits = vec![0f32; mh * mw];
    let mut detections = Vec::with_capacity(keep.len());
    for (k, &j) in keep.iter().enumerate() {
        let (anchor, score, class_id) = cands[j];
        let b = boxes[j];
        logits.fill(0.0);
        for m in 0..nm {
            let c = coeffs_all[m * a + anchor];
            for (l, &p) in logits.iter_mut().zip(&proto[m * mh * mw..(m + 1) * mh * mw]) {
                *l += c * p;
            }
        }
        let (bx1, by1, bx2, by2) = (b[0] * rw, b[1] * rh, b[2] * rw, b[3] * rh);
        for (r, row) in logits.chunks_exact_mut(mw).enumerate() {
            let ry = r as f32;
            let row_in = ry >= by1 && ry < by2;
            for (col, v) in row.iter_mut().enumerate() {
                let cx = col as f32;
                if !(row_in && cx >= bx1 && cx < bx2) {
                    *v *= 0.0;
                }
            }
        }
        let mask = &mut masks[k * ih * iw..(k + 1) * ih * iw];
        upsample_cropped(&logits, (mh, mw), [bx1, by1, bx2, by2], (&ys, &xs), mask);
        detections.push(HostDetection {
            box_xyxy: b,
            score,
            class_id,
        });
    }
    Ok(HostDetections {
        detections,
        masks,
        input_hw: (ih, iw),
    })
}

#[cfg(test)]
mod tests {
    use super::super::postprocess::{postprocess, MaskMode};
    use super::*;
    use crate::seg::STRIDES;
    use tch::{Kind, Tensor};

    /// A random head output with a few confident, overlapping instances.
    fn output(seed: i64, nc: i64, h: i64, w: i64) -> SegOutput {
        tch::manual_seed(seed);
        let sizes = [(h / 8, w / 8), (h / 16, w / 16), (h / 32, w / 32)];
        let a: i64 = sizes.iter().map(|(h, w)| h * w).sum();
        let opts = (Kind::Float, Device::Cpu);
        SegOutput {
            box_dist: Tensor::randn([1, 4 * REG_MAX, a], opts) * 2.0,
            cls_logits: Tensor::randn([1, nc, a], opts) * 2.0 - 2.5,
            mask_coeffs: Tensor::randn([1, NUM_MASKS, a], opts),
            proto: Tensor::randn([1, NUM_MASKS, h / 4, w / 4], opts),
            feature_sizes: sizes,
            strides: STRIDES,
        }
    }

    fn check(out: &SegOutput, cfg: &NmsConfig) -> usize {
        assert!(applies(out, cfg));
        let want = postprocess(out, cfg, MaskMode::CropThenUpsample).unwrap().remove(0);
        let got = postprocess_host(out, cfg).unwrap();
        let n = want.detections.size()[0] as usize;
        assert_eq!(got.detections.len(), n, "same number of detections");
        let rows = host(&want.detections);
        let cols = (6 + NUM_MASKS) as usize;
        for (k, d) in got.detections.iter().enumerate() {
            let r = &rows[k * cols..(k + 1) * cols];
            for (g, w) in d.box_xyxy.iter().zip(r) {
                assert!(
                    (g - w).abs() <= 1e-3 * w.abs().max(1.0),
                    "box {k}: {:?} vs {:?}",
                    d.box_xyxy,
                    &r[..4]
                );
            }
            assert!((d.score - r[4]).abs() < 1e-6, "score {k}");
            assert_eq!(d.class_id as f32, r[5], "class {k}");
        }
        let (ih, iw) = got.input_hw;
        let want_masks: Vec<u8> = Vec::try_from(want.masks.to_kind(Kind::Uint8).view([-1])).unwrap();
        assert_eq!(want_masks.len(), n * ih * iw);
        let differ = want_masks.iter().zip(&got.masks).filter(|(a, b)| a != b).count();
        assert!(
            differ * 10_000 <= want_masks.len().max(1),
            "{differ} of {} mask pixels differ",
            want_masks.len()
        );
        n
    }

    #[test]
    fn host_path_matches_the_tensor_path() {
        let mut total = 0;
        for (seed, nc, h, w) in [(0, 7, 160, 160), (1, 7, 224, 224), (2, 3, 256, 192), (3, 1, 64, 96)] {
            let out = output(seed, nc, h, w);
            total += check(&out, &NmsConfig::predict());
            // low threshold: many candidates, NMS at work; class-agnostic; few kept
            let many = NmsConfig {
                conf_threshold: 0.05,
                ..NmsConfig::predict()
            };
            total += check(&out, &many);
            total += check(&out, &NmsConfig { agnostic: true, ..many });
            total += check(
                &out,
                &NmsConfig {
                    max_det: 3,
                    max_candidates: 20,
                    ..many
                },
            );
        }
        assert!(total > 50, "the cases exercise detections ({total})");
    }

    /// Channels-last prototypes (what the fast inference paths hand over) give the same bytes as
    /// NCHW ones, and the transpose covers a pixel count that is not a multiple of its block.
    #[test]
    fn channels_last_prototypes_give_the_same_masks() {
        let mut total = 0;
        // (60 x 44: 15 x 11 prototype pixels, not a whole number of tiles)
        for (seed, h, w) in [(4, 224, 224), (5, 60, 44)] {
            let out = output(seed, 7, h, w);
            let cfg = NmsConfig {
                conf_threshold: 0.05,
                ..NmsConfig::predict()
            };
            let nchw = postprocess_host(&out, &cfg).unwrap();
            let proto = super::super::conv::to_channels_last(&out.proto);
            assert_eq!(proto.stride()[1], 1, "the prototypes are channels-last");
            let nhwc = postprocess_host(&SegOutput { proto, ..out }, &cfg).unwrap();
            assert_eq!(nhwc, nchw);
            total += nchw.detections.len();
        }
        assert!(total > 5, "the cases have detections ({total})");
    }

    /// The cropped upsampling against the same bilinear maths over the whole input: the same
    /// bytes, for crops inside, across the edges of and outside the prototype.
    #[test]
    fn cropped_upsampling_equals_the_whole_image() {
        let (mh, mw, ih, iw) = (14, 10, 56, 40);
        let ys: Vec<_> = (0..ih).map(|y| taps(y, mh, ih)).collect();
        let xs: Vec<_> = (0..iw).map(|x| taps(x, mw, iw)).collect();
        let mut rng = crate::util::rng(21, 0);
        for crop in [
            [2.3, 1.5, 7.9, 9.2],
            [-3.0, -1.0, 4.0, 20.0],
            [0.0, 0.0, 10.0, 14.0],
            [11.0, 3.0, 12.0, 5.0],
            [5.0, 5.0, 5.0, 5.0],
        ] {
            let [bx1, by1, bx2, by2] = crop;
            let logits: Vec<f32> = (0..mh * mw)
                .map(|i| {
                    let (r, c) = ((i / mw) as f32, (i % mw) as f32);
                    let v: f32 = rand::RngExt::random_range(&mut rng, -1.0..1.0);
                    if r >= by1 && r < by2 && c >= bx1 && c < bx2 {
                        v
                    } else {
                        0.0
                    }
                })
                .collect();
            let mut got = vec![0u8; ih * iw];
            upsample_cropped(&logits, (mh, mw), crop, (&ys, &xs), &mut got);
            let want: Vec<u8> = (0..ih * iw)
                .map(|i| {
                    let ((y0, y1, wy0, wy1), (x0, x1, wx0, wx1)) = (ys[i / iw], xs[i % iw]);
                    let l = |y: usize, x: usize| logits[y * mw + x];
                    let v = (l(y0, x0) * wx0 + l(y0, x1) * wx1) * wy0 + (l(y1, x0) * wx0 + l(y1, x1) * wx1) * wy1;
                    u8::from(v > 0.0)
                })
                .collect();
            assert_eq!(got, want, "crop {crop:?}");
        }
    }

    #[test]
    fn no_candidates_no_detections() {
        let mut out = output(5, 7, 64, 64);
        out.cls_logits = out.cls_logits.zeros_like() - 20.0;
        let got = postprocess_host(&out, &NmsConfig::predict()).unwrap();
        assert!(got.detections.is_empty() && got.masks.is_empty());
        assert_eq!(got.input_hw, (64, 64));
    }

    #[test]
    fn multi_label_and_batches_stay_on_the_tensor_path() {
        let out = output(6, 7, 64, 64);
        assert!(!applies(&out, &NmsConfig::val()));
        let mut two = output(7, 7, 64, 64);
        two.cls_logits = Tensor::cat(&[&two.cls_logits, &two.cls_logits], 0);
        two.box_dist = Tensor::cat(&[&two.box_dist, &two.box_dist], 0);
        assert!(!applies(&two, &NmsConfig::predict()));
    }

    #[test]
    fn bilinear_taps_follow_pytorch() {
        // 4 -> 16: scale 0.25, src = 0.25 (dst + 0.5) - 0.5, clamped at 0, last tap repeats
        assert_eq!(taps(0, 4, 16), (0, 1, 1.0, 0.0));
        let (i0, i1, w0, w1) = taps(5, 4, 16);
        assert_eq!((i0, i1), (0, 1));
        assert!((w1 - 0.875).abs() < 1e-6 && (w0 - 0.125).abs() < 1e-6);
        assert_eq!(taps(15, 4, 16).0, 3);
        assert_eq!(taps(15, 4, 16).1, 3);
        let x = Tensor::from_slice(&[0f32, 1.0, 4.0, 9.0]).view([1, 1, 1, 4]);
        let up: Vec<f32> = Vec::try_from(x.upsample_bilinear2d([1, 16], false, None, None).view([-1])).unwrap();
        let v = [0f32, 1.0, 4.0, 9.0];
        for (dst, want) in up.iter().enumerate() {
            let (i0, i1, w0, w1) = taps(dst, 4, 16);
            assert!((v[i0] * w0 + v[i1] * w1 - want).abs() < 1e-5, "dst {dst}");
        }
    }
}
