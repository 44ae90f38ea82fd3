//! Training augmentation suited to echo, after Ultralytics' `v8_transforms`: 4-image mosaic, a
//! random affine (translate, scale, optional rotation) and a grey gain (the HSV-v gain, the only
//! HSV term that changes a grey image), plus an optional contrast jitter.
//!
//! **No horizontal flip.** A left-right flip of an apical view swaps the sides of the heart (the
//! LV appears where the RV belongs), so it would teach wrong anatomy unless the left/right labels
//! were swapped with it; usview does neither (Ultralytics' default `fliplr = 0.5` is set to 0).
//!
//! Images and instance-id maps move through one mapping: pixels bilinearly, ids by nearest
//! neighbour, so an instance cut by the border stays one instance. Boxes are re-measured after
//! the warp and Ultralytics' `box_candidates` filter drops the remains of cut instances.
use super::data::{InstanceImage, SegDataset, TrainSample, PAD_VALUE};
use crate::util::Rng;
use rand::RngExt;
use serde::{Deserialize, Serialize};

/// Augmentation settings (Ultralytics hyper-parameter names in brackets).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Probability of a 4-image mosaic (`mosaic`: 1.0).
    pub mosaic: f64,
    /// Mosaic is switched off for this many final epochs (`close_mosaic`: 10).
    pub close_mosaic: usize,
    /// Random translation as a fraction of the input side (`translate`: 0.1).
    pub translate: f64,
    /// Random scale gain, `1 ± scale` (`scale`: 0.5).
    pub scale: f64,
    /// Random rotation, `± degrees` (`degrees`: 0).
    pub degrees: f64,
    /// Grey gain, `1 ± gain` multiplies the intensities (`hsv_v`: 0.4).
    pub gain: f64,
    /// Contrast jitter around the image mean, `1 ± contrast` (no Ultralytics counterpart; 0 = off).
    pub contrast: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            mosaic: 1.0,
            close_mosaic: 10,
            translate: 0.1,
            scale: 0.5,
            degrees: 0.0,
            gain: 0.4,
            contrast: 0.0,
        }
    }
}

impl AugmentConfig {
    /// No augmentation at all (letterbox only).
    pub fn none() -> Self {
        Self {
            mosaic: 0.0,
            close_mosaic: 0,
            translate: 0.0,
            scale: 0.0,
            degrees: 0.0,
            gain: 0.0,
            contrast: 0.0,
        }
    }

    /// Checks ranges; the error names the first bad value.
    pub fn validate(&self) -> Result<(), AugmentError> {
        let checks = [
            ("mosaic", self.mosaic, 0.0, 1.0),
            ("translate", self.translate, 0.0, 0.5),
            ("scale", self.scale, 0.0, 0.95),
            ("degrees", self.degrees, 0.0, 180.0),
            ("gain", self.gain, 0.0, 1.0),
            ("contrast", self.contrast, 0.0, 1.0),
        ];
        for (name, v, lo, hi) in checks {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(AugmentError { name, value: v, lo, hi });
            }
        }
        Ok(())
    }
}

/// An augmentation setting outside its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("augment.{name} = {value} is outside [{lo}, {hi}]")]
pub struct AugmentError {
    pub name: &'static str,
    pub value: f64,
    pub lo: f64,
    pub hi: f64,
}

/// A 2-D affine map `[x', y'] = A [x, y, 1]` in pixel-centre coordinates (OpenCV's convention).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Affine(pub [[f64; 3]; 2]);

impl Affine {
    pub(super) fn identity() -> Self {
        Self([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    }

    /// Ultralytics' `random_perspective` matrix without perspective and shear:
    /// `T · R(angle, scale) · C`, `C` moving the source centre `(cx, cy)` to the origin.
    pub(super) fn centred(cx: f64, cy: f64, angle_deg: f64, scale: f64, tx: f64, ty: f64) -> Self {
        // cv2.getRotationMatrix2D(center=(0, 0), angle, scale): [[a, b], [-b, a]]
        let (s, c) = angle_deg.to_radians().sin_cos();
        let (a, b) = (scale * c, scale * s);
        Self([[a, b, tx - a * cx - b * cy], [-b, a, ty + b * cx - a * cy]])
    }

    pub(super) fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let m = &self.0;
        (m[0][0] * x + m[0][1] * y + m[0][2], m[1][0] * x + m[1][1] * y + m[1][2])
    }

    /// The inverse map (`None` when singular).
    pub(super) fn inverse(&self) -> Option<Self> {
        let m = &self.0;
        let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
        if det.abs() < 1e-12 {
            return None;
        }
        let (a, b, c, d) = (m[1][1] / det, -m[0][1] / det, -m[1][0] / det, m[0][0] / det);
        Some(Self([
            [a, b, -(a * m[0][2] + b * m[1][2])],
            [c, d, -(c * m[0][2] + d * m[1][2])],
        ]))
    }

    /// Uniform scale factor (the determinant's square root).
    pub(super) fn scale(&self) -> f64 {
        let m = &self.0;
        (m[0][0] * m[1][1] - m[0][1] * m[1][0]).abs().sqrt()
    }
}

/// Ultralytics' 4-image mosaic on a `2s x 2s` grey canvas: a centre drawn uniformly from
/// `[s/2, 3s/2]²`, the images placed top-left, top-right, bottom-left, bottom-right of it and cut
/// at the canvas edge. Images must not exceed `s` on either side.
pub(super) fn mosaic(images: [&InstanceImage; 4], s: usize, rng: &mut Rng) -> InstanceImage {
    let cs = 2 * s;
    let xc = rng.random_range(s as f64 / 2.0..1.5 * s as f64) as i64;
    let yc = rng.random_range(s as f64 / 2.0..1.5 * s as f64) as i64;
    let mut canvas = InstanceImage::blank(cs, cs);
    let mut classes = Vec::new();
    let c2 = cs as i64;
    for (i, img) in images.iter().enumerate() {
        let (w, h) = (img.width as i64, img.height as i64);
        // destination (a) and source (b) rectangles, as in Ultralytics' `_mosaic4`
        let (x1a, y1a, x2a, y2a, x1b, y1b) = match i {
            0 => {
                let (x1a, y1a) = ((xc - w).max(0), (yc - h).max(0));
                (x1a, y1a, xc, yc, w - (xc - x1a), h - (yc - y1a))
            }
            1 => {
                let (y1a, x2a) = ((yc - h).max(0), (xc + w).min(c2));
                (xc, y1a, x2a, yc, 0, h - (yc - y1a))
            }
            2 => {
                let (x1a, y2a) = ((xc - w).max(0), (yc + h).min(c2));
                (x1a, yc, xc, y2a, w - (xc - x1a), 0)
            }
            _ => (xc, yc, (xc + w).min(c2), (yc + h).min(c2), 0, 0),
        };
        let offset = classes.len() as u16;
        classes.extend(img.classes());
        let cw = (x2a - x1a) as usize;
        for r in 0..(y2a - y1a) as usize {
            let src = (y1b as usize + r) * img.width + x1b as usize;
            let dst = (y1a as usize + r) * cs + x1a as usize;
            canvas.image[dst..dst + cw].copy_from_slice(&img.image[src..src + cw]);
            for (d, &id) in canvas.ids[dst..dst + cw].iter_mut().zip(&img.ids[src..src + cw]) {
                *d = if id == 0 { 0 } else { id + offset };
            }
        }
    }
    InstanceImage::from_ids(canvas.image, canvas.ids, cs, cs, &classes)
}

/// `img` centred on an `s x s` grey canvas (Ultralytics' LetterBox for an image whose long side
/// is `s`; see [`InstanceImage::letterboxed`]).
pub(super) fn letterbox(img: &InstanceImage, s: usize) -> InstanceImage {
    img.letterboxed(s).0
}

/// Warps `src` by `m` into an `out_w x out_h` image (grey outside), pixels bilinearly and ids by
/// nearest neighbour, then keeps the instances that pass Ultralytics' `box_candidates` (warped box
/// wider and taller than 2 px, at least 1 % of the scaled source box area — the segment value —
/// and an aspect ratio below 100); the others become background.
pub(super) fn warp(src: &InstanceImage, m: &Affine, out_w: usize, out_h: usize) -> InstanceImage {
    let inv = m.inverse().unwrap_or_else(Affine::identity);
    let mut image = vec![PAD_VALUE; out_w * out_h];
    let mut ids = vec![0u16; out_w * out_h];
    let (w, h) = (src.width as i64, src.height as i64);
    for r in 0..out_h {
        for c in 0..out_w {
            let (sx, sy) = inv.apply(c as f64, r as f64);
            let (x0, y0) = (sx.floor(), sy.floor());
            let (fx, fy) = (sx - x0, sy - y0);
            let (x0, y0) = (x0 as i64, y0 as i64);
            let px = |yy: i64, xx: i64| -> f64 {
                if xx < 0 || yy < 0 || xx >= w || yy >= h {
                    PAD_VALUE as f64
                } else {
                    src.image[(yy * w + xx) as usize] as f64
                }
            };
            let v = (px(y0, x0) * (1.0 - fx) + px(y0, x0 + 1) * fx) * (1.0 - fy)
                + (px(y0 + 1, x0) * (1.0 - fx) + px(y0 + 1, x0 + 1) * fx) * fy;
            image[r * out_w + c] = v.round().clamp(0.0, 255.0) as u8;
            let (nx, ny) = (sx.round() as i64, sy.round() as i64);
            if nx >= 0 && ny >= 0 && nx < w && ny < h {
                ids[r * out_w + c] = src.ids[(ny * w + nx) as usize];
            }
        }
    }
    let warped = InstanceImage::from_ids(image, ids, out_w, out_h, &src.classes());
    let s = m.scale();
    let keep: Vec<bool> = src
        .instances
        .iter()
        .zip(&warped.instances)
        .map(|(a, b)| box_candidate(&a.box_xyxy_px, &b.box_xyxy_px, s, 0.01))
        .collect();
    drop_instances(warped, &keep)
}

/// Ultralytics' `box_candidates(box1 * scale, box2, wh_thr=2, ar_thr=100, area_thr)`.
pub(super) fn box_candidate(before: &[f32; 4], after: &[f32; 4], scale: f64, area_thr: f64) -> bool {
    let (w1, h1) = (
        (before[2] - before[0]) as f64 * scale,
        (before[3] - before[1]) as f64 * scale,
    );
    let (w2, h2) = ((after[2] - after[0]) as f64, (after[3] - after[1]) as f64);
    let eps = 1e-16;
    let ar = (w2 / (h2 + eps)).max(h2 / (w2 + eps));
    w2 > 2.0 && h2 > 2.0 && w2 * h2 / (w1 * h1 + eps) > area_thr && ar < 100.0
}

/// Removes the instances with `keep[k] == false` (their pixels become background) and renumbers.
fn drop_instances(img: InstanceImage, keep: &[bool]) -> InstanceImage {
    if keep.iter().all(|&k| k) {
        return img;
    }
    let mut remap = vec![0u16; keep.len() + 1];
    let mut classes = Vec::new();
    for (k, (&kept, inst)) in keep.iter().zip(&img.instances).enumerate() {
        if kept {
            classes.push(inst.class_id);
            remap[k + 1] = classes.len() as u16;
        }
    }
    let ids = img.ids.iter().map(|&id| remap[id as usize]).collect();
    InstanceImage::from_ids(img.image, ids, img.width, img.height, &classes)
}

/// Ultralytics' random affine for an output of `s x s`: rotation `± degrees`, scale `1 ± scale`,
/// the source centre moved to `(0.5 ± translate) s`.
pub(super) fn random_affine(src_w: usize, src_h: usize, s: usize, cfg: &AugmentConfig, rng: &mut Rng) -> Affine {
    let uni = |rng: &mut Rng, lo: f64, hi: f64| if hi > lo { rng.random_range(lo..hi) } else { lo };
    let angle = uni(rng, -cfg.degrees, cfg.degrees);
    let scale = uni(rng, 1.0 - cfg.scale, 1.0 + cfg.scale);
    let tx = uni(rng, 0.5 - cfg.translate, 0.5 + cfg.translate) * s as f64;
    let ty = uni(rng, 0.5 - cfg.translate, 0.5 + cfg.translate) * s as f64;
    Affine::centred(src_w as f64 / 2.0, src_h as f64 / 2.0, angle, scale, tx, ty)
}

/// Grey gain `1 ± gain` (Ultralytics' HSV-v LUT: `floor(clip(v * g, 0, 255))`), then a contrast
/// factor `1 ± contrast` around the image mean.
pub(super) fn gain_contrast(image: &mut [u8], cfg: &AugmentConfig, rng: &mut Rng) {
    if cfg.gain > 0.0 {
        let g = 1.0 + rng.random_range(-1.0..1.0) * cfg.gain;
        let lut: Vec<u8> = (0..256).map(|v| (v as f64 * g).clamp(0.0, 255.0) as u8).collect();
        image.iter_mut().for_each(|v| *v = lut[*v as usize]);
    }
    if cfg.contrast > 0.0 {
        let c = 1.0 + rng.random_range(-1.0..1.0) * cfg.contrast;
        let mean = image.iter().map(|&v| v as f64).sum::<f64>() / image.len().max(1) as f64;
        let lut: Vec<u8> = (0..256)
            .map(|v| ((v as f64 - mean) * c + mean).round().clamp(0.0, 255.0) as u8)
            .collect();
        image.iter_mut().for_each(|v| *v = lut[*v as usize]);
    }
}

/// One augmented training sample of `dataset.items[index]` at input size `s`: mosaic with
/// probability `cfg.mosaic` when `mosaic_on` (three partners drawn uniformly), otherwise the
/// letterboxed image; then the random affine and the gain / contrast jitter.
pub fn train_sample(
    dataset: &SegDataset,
    index: usize,
    s: usize,
    cfg: &AugmentConfig,
    mosaic_on: bool,
    rng: &mut Rng,
) -> TrainSample {
    let n = dataset.items.len();
    let use_mosaic = mosaic_on && cfg.mosaic > 0.0 && rng.random::<f64>() < cfg.mosaic;
    let canvas = if use_mosaic {
        let partners: [usize; 3] = std::array::from_fn(|_| rng.random_range(0..n));
        let items = &dataset.items;
        mosaic(
            [
                &items[index],
                &items[partners[0]],
                &items[partners[1]],
                &items[partners[2]],
            ],
            s,
            rng,
        )
    } else {
        letterbox(&dataset.items[index], s)
    };
    let m = random_affine(canvas.width, canvas.height, s, cfg, rng);
    let mut out = if use_mosaic || m != Affine::identity() {
        warp(&canvas, &m, s, s)
    } else {
        canvas
    };
    gain_contrast(&mut out.image, cfg, rng);
    out.to_sample()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util;

    fn square(s: usize, class_code: u8, r0: usize, c0: usize, k: usize) -> InstanceImage {
        let mut map = vec![0u8; s * s];
        for r in r0..r0 + k {
            for c in c0..c0 + k {
                map[r * s + c] = class_code;
            }
        }
        let img: Vec<u8> = map.iter().map(|&v| if v > 0 { 200 } else { 20 }).collect();
        InstanceImage::from_class_map(img, &map, s, s, 7, 1).unwrap()
    }

    #[test]
    fn affine_inverse_round_trips() {
        let m = Affine::centred(32.0, 32.0, 17.0, 1.3, 20.0, 40.0);
        let inv = m.inverse().unwrap();
        let (x, y) = m.apply(5.0, 9.0);
        let (bx, by) = inv.apply(x, y);
        assert!((bx - 5.0).abs() < 1e-9 && (by - 9.0).abs() < 1e-9);
        assert!((m.scale() - 1.3).abs() < 1e-12);
    }

    #[test]
    fn identity_warp_keeps_everything() {
        let img = square(32, 2, 4, 6, 10);
        let out = warp(&img, &Affine::identity(), 32, 32);
        assert_eq!(out, img);
    }

    #[test]
    fn scaling_warp_moves_boxes_and_pixels_together() {
        let img = square(32, 3, 8, 8, 8); // box [8, 8, 16, 16]
                                          // scale 2 about the centre (16, 16) → box [0, 0, 16, 16] in a 32x32 output
        let out = warp(&img, &Affine::centred(16.0, 16.0, 0.0, 2.0, 16.0, 16.0), 32, 32);
        assert_eq!(out.instances.len(), 1);
        let b = out.instances[0].box_xyxy_px;
        assert!(
            b.iter().zip([0.0, 0.0, 16.0, 16.0]).all(|(g, w)| (g - w).abs() <= 1.0),
            "{b:?}"
        );
        for (p, &id) in out.image.iter().zip(&out.ids) {
            if id > 0 {
                assert!(*p > 100, "label pixels carry the object intensity");
            }
        }
    }

    #[test]
    fn instances_pushed_out_are_dropped() {
        let img = square(32, 1, 0, 0, 4);
        let out = warp(&img, &Affine::centred(16.0, 16.0, 0.0, 1.0, 46.0, 16.0), 32, 32); // x + 30: pixels 0..4 → 30..34
        assert!(out.instances.is_empty());
        assert!(out.ids.iter().all(|&i| i == 0));
    }

    #[test]
    fn mosaic_keeps_all_classes_and_labels_follow_pixels() {
        let imgs = [
            square(32, 1, 4, 4, 8),
            square(32, 2, 20, 20, 8),
            square(32, 3, 4, 20, 8),
            square(32, 4, 20, 4, 8),
        ];
        let mut rng = util::rng(3, 0);
        let m = mosaic([&imgs[0], &imgs[1], &imgs[2], &imgs[3]], 32, &mut rng);
        assert_eq!((m.width, m.height), (64, 64));
        assert_eq!(m.classes(), vec![0, 1, 2, 3]);
        for (p, &id) in m.image.iter().zip(&m.ids) {
            if id > 0 {
                assert_eq!(*p, 200);
            }
        }
    }

    #[test]
    fn train_samples_are_reproducible_and_well_formed() {
        let ds = SegDataset {
            source: "toy".into(),
            items: (0..4).map(|i| square(64, 1 + i as u8, 8 + 4 * i, 10, 20)).collect(),
            artifact_tags: vec![vec![]; 4],
        };
        let cfg = AugmentConfig {
            degrees: 10.0,
            contrast: 0.2,
            ..Default::default()
        };
        for mosaic_on in [true, false] {
            let a = train_sample(&ds, 1, 64, &cfg, mosaic_on, &mut util::rng(9, 1));
            let b = train_sample(&ds, 1, 64, &cfg, mosaic_on, &mut util::rng(9, 1));
            assert_eq!(a, b);
            assert_eq!(a.image.len(), 64 * 64);
            assert_eq!(a.overlap.len(), 16 * 16);
            let max_label = a.overlap.iter().copied().max().unwrap_or(0) as usize;
            assert!(max_label <= a.instances.len());
        }
    }

    #[test]
    fn gain_scales_intensities() {
        let mut img = vec![100u8; 16];
        let cfg = AugmentConfig {
            gain: 0.4,
            ..AugmentConfig::none()
        };
        gain_contrast(&mut img, &cfg, &mut util::rng(1, 1));
        assert!(img.iter().all(|&v| (60..=140).contains(&v) && v == img[0]));
    }
}
