//! Segmentation datasets: instances from class maps (8-connected components per class), images
//! resized to the network input, training targets at mask resolution (the loss's overlap label
//! map) and batches in a seeded order.
//!
//! An image and its instances travel together as an [`InstanceImage`]: the mono8 pixels and an
//! instance-id map (0 background, `k + 1` for instance `k`), so that every geometric augmentation
//! moves pixels and labels with one mapping and instances keep their identity when cut.
use super::postprocess::Letterbox;
use super::targets::{GtInstance, SegTargets};
use crate::logs::{polygon, DatasetSource, LogError};
use crate::util;
use rand::seq::SliceRandom;
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// Pixel value of letterbox / mosaic / affine padding (Ultralytics' grey 114).
pub(super) const PAD_VALUE: u8 = 114;
/// Prototype (mask) resolution is the input size divided by this (Ultralytics `mask_ratio`).
pub(super) const MASK_RATIO: usize = 4;

/// Errors reading a segmentation dataset (all caused by the input files).
#[derive(Debug, thiserror::Error)]
pub enum SegDataError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error("{path}: frame {frame} has no class map (/us/labels): a segmentation dataset needs labels")]
    NoLabels { path: String, frame: u32 },
    #[error("{path}: frame {frame}: class map has {got} bytes, the image {width}x{height}")]
    LabelSize {
        path: String,
        frame: u32,
        got: usize,
        width: usize,
        height: usize,
    },
    #[error("{path}: frame {frame}: {count} instances, more than the {max} an instance map holds")]
    TooManyInstances {
        path: String,
        frame: u32,
        count: usize,
        max: usize,
    },
    #[error("{path}: no frames")]
    Empty { path: String },
}

/// One object instance of an [`InstanceImage`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Instance {
    /// Class id `0..nc` (RV 0, LV 1, RA 2, LA 3, MV 4, TV 5, AO 6 for usview).
    pub class_id: usize,
    /// Pixels of the instance.
    pub area_px: usize,
    /// Pixel extent `[x1, y1, x2, y2]` (pixel-corner coordinates: `x2 = last column + 1`).
    pub box_xyxy_px: [f32; 4],
}

/// A mono8 image with its instances as an id map.
#[derive(Debug, Clone, PartialEq)]
pub struct InstanceImage {
    pub width: usize,
    pub height: usize,
    /// Row-major mono8 pixels.
    pub image: Vec<u8>,
    /// Row-major instance ids: 0 background, `k + 1` where instance `k` is.
    pub ids: Vec<u16>,
    pub instances: Vec<Instance>,
}

impl InstanceImage {
    /// Instances of a class map (0 background, `1 + class id`; codes above `num_classes` are
    /// ignored): the 8-connected components of each class, components below `min_area_px`
    /// dropped (their pixels become background of the id map).
    ///
    /// # Panics
    /// If `image` or `class_map` is not `width * height` long (callers check user data first).
    pub fn from_class_map(
        image: Vec<u8>,
        class_map: &[u8],
        width: usize,
        height: usize,
        num_classes: usize,
        min_area_px: usize,
    ) -> Result<Self, usize> {
        assert_eq!(image.len(), width * height, "image size");
        let masked: Vec<u8> = class_map
            .iter()
            .map(|&c| if (c as usize) <= num_classes { c } else { 0 })
            .collect();
        let (comp_ids, comps) = polygon::components(&masked, width, height);
        let kept: Vec<&polygon::Component> = comps.iter().filter(|c| c.area >= min_area_px.max(1)).collect();
        if kept.len() >= u16::MAX as usize {
            return Err(kept.len());
        }
        // component id (1-based) → instance id (1-based, 0 dropped)
        let mut remap = vec![0u16; comps.len() + 1];
        for (k, c) in kept.iter().enumerate() {
            remap[c.id as usize] = k as u16 + 1;
        }
        let ids: Vec<u16> = comp_ids.iter().map(|&c| remap[c as usize]).collect();
        let classes: Vec<usize> = kept.iter().map(|c| c.code as usize - 1).collect();
        Ok(Self::from_ids(image, ids, width, height, &classes))
    }

    /// An image from an id map and the class of each id (`classes[k]` for id `k + 1`); boxes and
    /// areas are measured from the map, and instances without pixels are kept with an empty box.
    pub fn from_ids(image: Vec<u8>, ids: Vec<u16>, width: usize, height: usize, classes: &[usize]) -> Self {
        let instances = measure(&ids, width, classes);
        Self {
            width,
            height,
            image,
            ids,
            instances,
        }
    }

    /// A blank (background, grey) image.
    pub fn blank(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            image: vec![PAD_VALUE; width * height],
            ids: vec![0; width * height],
            instances: Vec::new(),
        }
    }

    /// Classes of the instances, by instance index.
    pub fn classes(&self) -> Vec<usize> {
        self.instances.iter().map(|i| i.class_id).collect()
    }

    /// The image resized to `new_w x new_h`: pixels bilinearly (OpenCV's half-pixel centres),
    /// ids by nearest neighbour; boxes and areas re-measured.
    pub fn resized(&self, new_w: usize, new_h: usize) -> Self {
        if (new_w, new_h) == (self.width, self.height) {
            return self.clone();
        }
        let sx = self.width as f64 / new_w as f64;
        let sy = self.height as f64 / new_h as f64;
        let mut image = vec![0u8; new_w * new_h];
        let mut ids = vec![0u16; new_w * new_h];
        for r in 0..new_h {
            let fy = (r as f64 + 0.5) * sy - 0.5;
            let ny = (((r as f64) * sy) as usize).min(self.height - 1);
            for c in 0..new_w {
                let fx = (c as f64 + 0.5) * sx - 0.5;
                image[r * new_w + c] = bilinear_clamped(&self.image, self.width, self.height, fx, fy);
                let nx = (((c as f64) * sx) as usize).min(self.width - 1);
                ids[r * new_w + c] = self.ids[ny * self.width + nx];
            }
        }
        Self::from_ids(image, ids, new_w, new_h, &self.classes())
    }

    /// The image resized so that its longer side is `imgsz` (Ultralytics `load_image`), aspect kept.
    pub fn fit_long_side(&self, imgsz: usize) -> Self {
        let r = imgsz as f64 / self.width.max(self.height) as f64;
        if (r - 1.0).abs() < 1e-12 {
            return self.clone();
        }
        let w = ((self.width as f64 * r).round() as usize).clamp(1, imgsz);
        let h = ((self.height as f64 * r).round() as usize).clamp(1, imgsz);
        self.resized(w, h)
    }

    /// Letterboxed into `imgsz x imgsz` (Ultralytics' validation transform for an image whose long
    /// side is already `imgsz`: scale to fit, never up, then pad grey split evenly). Returns the
    /// padded image and the geometry (source = `self`).
    pub fn letterboxed(&self, imgsz: usize) -> (Self, Letterbox) {
        let lb = Letterbox::new(
            (self.height as i64, self.width as i64),
            (imgsz as i64, imgsz as i64),
            false,
        )
        .expect("positive sizes");
        let src = self.resized(lb.resized_hw.1 as usize, lb.resized_hw.0 as usize);
        let mut out = Self::blank(imgsz, imgsz);
        let (top, left) = (lb.pad_top as usize, lb.pad_left as usize);
        for r in 0..src.height {
            let d = (r + top) * imgsz + left;
            out.image[d..d + src.width].copy_from_slice(&src.image[r * src.width..(r + 1) * src.width]);
            out.ids[d..d + src.width].copy_from_slice(&src.ids[r * src.width..(r + 1) * src.width]);
        }
        (Self::from_ids(out.image, out.ids, imgsz, imgsz, &src.classes()), lb)
    }

    /// Training targets of this (network-input sized) image: see [`TrainSample::from_image`].
    pub fn to_sample(&self) -> TrainSample {
        TrainSample::from_image(self)
    }
}

/// Areas and pixel-extent boxes of ids `1..=classes.len()`.
fn measure(ids: &[u16], width: usize, classes: &[usize]) -> Vec<Instance> {
    let n = classes.len();
    let mut area = vec![0usize; n];
    let mut bx = vec![[usize::MAX, usize::MAX, 0usize, 0usize]; n];
    for (p, &id) in ids.iter().enumerate() {
        if id == 0 || id as usize > n {
            continue;
        }
        let k = id as usize - 1;
        let (r, c) = (p / width, p % width);
        area[k] += 1;
        let b = &mut bx[k];
        b[0] = b[0].min(c);
        b[1] = b[1].min(r);
        b[2] = b[2].max(c + 1);
        b[3] = b[3].max(r + 1);
    }
    (0..n)
        .map(|k| {
            let b = bx[k];
            let box_xyxy_px = if area[k] == 0 {
                [0.0; 4]
            } else {
                [b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32]
            };
            Instance {
                class_id: classes[k],
                area_px: area[k],
                box_xyxy_px,
            }
        })
        .collect()
}

/// Bilinear sample of a mono8 image at `(x, y)` (pixel centres at integer coordinates), edges
/// clamped, rounded to the nearest integer.
fn bilinear_clamped(img: &[u8], w: usize, h: usize, x: f64, y: f64) -> u8 {
    let x = x.clamp(0.0, (w - 1) as f64);
    let y = y.clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let p = |r: usize, c: usize| img[r * w + c] as f64;
    let v = (p(y0, x0) * (1.0 - fx) + p(y0, x1) * fx) * (1.0 - fy) + (p(y1, x0) * (1.0 - fx) + p(y1, x1) * fx) * fy;
    v.round().clamp(0.0, 255.0) as u8
}

/// One network-input image with the targets the loss reads.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSample {
    /// Side of the square input.
    pub imgsz: usize,
    /// `imgsz x imgsz` mono8 pixels.
    pub image: Vec<u8>,
    /// Instances in overlap-map order (instance `k` is painted `k + 1`), boxes in input pixels.
    pub instances: Vec<GtInstance>,
    /// `(imgsz / 4)²` overlap label map: 0 background, `k + 1` where instance `k` is.
    pub overlap: Vec<u16>,
}

impl TrainSample {
    /// Targets of a square network-input image: instance masks downsampled to `imgsz / 4` the way
    /// OpenCV's bilinear resize does it for Ultralytics (a low-resolution pixel is set when at
    /// least half of the central input pixels of its cell are: 2 of the central 2x2 for ratio 4),
    /// then sorted by that area, largest first, and painted `k + 1` (smaller ones on top).
    ///
    /// # Panics
    /// If `img` is not square or its side is not a multiple of `MASK_RATIO`.
    pub fn from_image(img: &InstanceImage) -> Self {
        assert!(
            img.width == img.height && img.width.is_multiple_of(MASK_RATIO),
            "square input, multiple of 4"
        );
        let s = img.width;
        let m = s / MASK_RATIO;
        let n = img.instances.len();
        let centre: &[usize] = if MASK_RATIO.is_multiple_of(2) {
            &[MASK_RATIO / 2 - 1, MASK_RATIO / 2]
        } else {
            &[(MASK_RATIO - 1) / 2]
        };
        let need = (centre.len() * centre.len()).div_ceil(2);
        // per low-res pixel, the (at most a few) instances that cover it
        let mut cover: Vec<[u16; 4]> = vec![[0; 4]; m * m];
        let mut low_area = vec![0usize; n];
        for r in 0..m {
            for c in 0..m {
                let mut ids = [0u16; 4];
                let mut counts = [0usize; 4];
                let mut used = 0;
                for &dr in centre {
                    for &dc in centre {
                        let id = img.ids[(r * MASK_RATIO + dr) * s + c * MASK_RATIO + dc];
                        if id == 0 {
                            continue;
                        }
                        match ids[..used].iter().position(|&x| x == id) {
                            Some(j) => counts[j] += 1,
                            None => {
                                ids[used] = id;
                                counts[used] = 1;
                                used += 1;
                            }
                        }
                    }
                }
                let mut slot = 0;
                for j in 0..used {
                    if counts[j] >= need {
                        cover[r * m + c][slot] = ids[j];
                        low_area[ids[j] as usize - 1] += 1;
                        slot += 1;
                    }
                }
            }
        }
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&k| std::cmp::Reverse(low_area[k]));
        let mut rank = vec![0u16; n + 1]; // id → painted label (k + 1)
        for (k, &i) in order.iter().enumerate() {
            rank[i + 1] = k as u16 + 1;
        }
        let overlap = cover
            .iter()
            .map(|ids| ids.iter().map(|&id| rank[id as usize]).max().unwrap_or(0))
            .collect();
        let instances = order
            .iter()
            .map(|&i| GtInstance {
                class_id: img.instances[i].class_id,
                box_xyxy_px: img.instances[i].box_xyxy_px,
            })
            .collect();
        Self {
            imgsz: s,
            image: img.image.clone(),
            instances,
            overlap,
        }
    }
}

/// A batch: network input and loss targets.
#[derive(Debug)]
pub struct SegBatch {
    /// `(B, 1, S, S)` Uint8 grey images (see [`model_input`]).
    pub images: Tensor,
    pub targets: SegTargets,
}

impl SegBatch {
    pub fn len(&self) -> usize {
        self.targets.instances.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Stack samples of one input size into a batch (on the CPU).
///
/// # Panics
/// If the samples have different sizes or the list is empty.
pub fn collate(samples: &[TrainSample]) -> SegBatch {
    assert!(!samples.is_empty(), "empty batch");
    let s = samples[0].imgsz;
    assert!(samples.iter().all(|x| x.imgsz == s), "one input size per batch");
    let b = samples.len() as i64;
    let pixels: Vec<u8> = samples.iter().flat_map(|x| x.image.iter().copied()).collect();
    let m = (s / MASK_RATIO) as i64;
    let overlap: Vec<i64> = samples
        .iter()
        .flat_map(|x| x.overlap.iter().map(|&v| v as i64))
        .collect();
    SegBatch {
        images: Tensor::from_slice(&pixels).view([b, 1, s as i64, s as i64]),
        targets: SegTargets {
            instances: samples.iter().map(|x| x.instances.clone()).collect(),
            overlap_masks: Tensor::from_slice(&overlap).view([b, m, m]),
        },
    }
}

/// Grey Uint8 images `(B, 1, H, W)` → the model's Float input `(B, in_channels, H, W)` in `[0, 1]`
/// on `device` (the grey channel replicated when the model takes 3 channels, as Ultralytics reads
/// a grey PNG as three equal channels).
pub fn model_input(images: &Tensor, in_channels: usize, device: Device) -> Tensor {
    let x = images.to_device(device).to_kind(Kind::Float) / 255.0;
    if in_channels == 1 {
        x
    } else {
        x.repeat([1, in_channels as i64, 1, 1])
    }
}

/// Dataset loading options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DataOptions {
    pub num_classes: usize,
    /// Network input side: every image is resized so that its long side is this.
    pub imgsz: usize,
    /// Instances (connected regions) with fewer source pixels are dropped.
    pub min_area_px: usize,
}

/// A segmentation dataset held in memory: every frame resized to the input size (long side).
#[derive(Debug, Clone)]
pub struct SegDataset {
    /// What it was read from (for messages).
    pub source: String,
    pub items: Vec<InstanceImage>,
    /// Per item, the renderer's artifacts applied to the frame ([`crate::sim::render::ARTIFACT_TAGS`];
    /// empty for data without an artifacts record, e.g. YOLO folders).
    pub artifact_tags: Vec<Vec<&'static str>>,
}

impl SegDataset {
    /// A digest of the images and instance maps, in order (64-bit FNV-1a): equal for the same data
    /// read again, different when a frame, a label or the order changes. `train-seg --resume`
    /// refuses data whose digest differs from the run's.
    pub fn digest(&self) -> u64 {
        const PRIME: u64 = 0x0000_0100_0000_01b3;
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h = (h ^ u64::from(b)).wrapping_mul(PRIME);
            }
        };
        for it in &self.items {
            eat(&(it.width as u64).to_le_bytes());
            eat(&(it.height as u64).to_le_bytes());
            eat(&it.image);
            for id in &it.ids {
                eat(&id.to_le_bytes());
            }
            for inst in &it.instances {
                eat(&(inst.class_id as u64).to_le_bytes());
            }
        }
        h
    }

    /// Reads every frame of a usview MCAP or of one split of a YOLO `data.yaml` (`split` ignored
    /// for MCAP files).
    pub fn load(path: &Path, split: Option<&str>, opts: &DataOptions) -> Result<Self, SegDataError> {
        let ps = path.display().to_string();
        let src = DatasetSource::open_split(path, split)?;
        let mut items = Vec::new();
        let mut artifact_tags = Vec::new();
        for frame in src {
            let f = frame?;
            artifact_tags.push(f.artifact_tags());
            let labels = f.labels.as_ref().ok_or(SegDataError::NoLabels {
                path: ps.clone(),
                frame: f.index,
            })?;
            if labels.len() != f.width * f.height || f.image.len() != f.width * f.height {
                return Err(SegDataError::LabelSize {
                    path: ps.clone(),
                    frame: f.index,
                    got: labels.len(),
                    width: f.width,
                    height: f.height,
                });
            }
            let item = InstanceImage::from_class_map(
                f.image.clone(),
                labels,
                f.width,
                f.height,
                opts.num_classes,
                opts.min_area_px,
            )
            .map_err(|count| SegDataError::TooManyInstances {
                path: ps.clone(),
                frame: f.index,
                count,
                max: u16::MAX as usize - 1,
            })?;
            items.push(item.fit_long_side(opts.imgsz));
        }
        if items.is_empty() {
            return Err(SegDataError::Empty { path: ps });
        }
        Ok(Self {
            source: ps,
            items,
            artifact_tags,
        })
    }

    /// Only the items whose frame had artifact `tag`.
    pub fn with_artifact(self, tag: &str) -> Self {
        let (items, artifact_tags) = self
            .items
            .into_iter()
            .zip(self.artifact_tags)
            .filter(|(_, t)| t.contains(&tag))
            .unzip();
        Self {
            source: self.source,
            items,
            artifact_tags,
        }
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Instances per class over the dataset.
    pub fn class_counts(&self, num_classes: usize) -> Vec<usize> {
        let mut counts = vec![0; num_classes];
        for inst in self.items.iter().flat_map(|i| &i.instances) {
            if inst.class_id < num_classes {
                counts[inst.class_id] += 1;
            }
        }
        counts
    }
}

/// The sample order of one training epoch: a permutation of `0..n` drawn from `(seed, epoch)`
/// only, so that a resumed run sees the same order.
pub(super) fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = util::rng(seed, ORDER_STREAM + epoch as u64);
    order.shuffle(&mut rng);
    order
}

/// RNG of the augmentation of one sample: a function of `(seed, epoch, position in the epoch)`.
pub fn sample_rng(seed: u64, epoch: usize, position: usize) -> util::Rng {
    util::rng(seed ^ AUGMENT_SEED_MIX, ((epoch as u64) << 32) | position as u64)
}

const ORDER_STREAM: u64 = 1 << 40;
const AUGMENT_SEED_MIX: u64 = 0x5EED_A06E_0000_0001;

#[cfg(test)]
mod tests {
    use super::*;

    /// 8x8 class map: an LV block (code 2) and two separate RV blocks (code 1).
    fn toy() -> InstanceImage {
        let (w, h) = (8, 8);
        let mut map = vec![0u8; w * h];
        for r in 1..4 {
            for c in 1..4 {
                map[r * w + c] = 2;
            }
        }
        map[6 * w + 6] = 1; // single pixel: dropped at min area 2
        for c in 5..8 {
            map[w + c] = 1;
            map[2 * w + c] = 1;
        }
        InstanceImage::from_class_map(vec![50; w * h], &map, w, h, 7, 2).unwrap()
    }

    #[test]
    fn instances_are_components_per_class() {
        let img = toy();
        assert_eq!(img.instances.len(), 2);
        let lv = img.instances.iter().find(|i| i.class_id == 1).unwrap();
        assert_eq!((lv.area_px, lv.box_xyxy_px), (9, [1.0, 1.0, 4.0, 4.0]));
        let rv = img.instances.iter().find(|i| i.class_id == 0).unwrap();
        assert_eq!((rv.area_px, rv.box_xyxy_px), (6, [5.0, 1.0, 8.0, 3.0]));
        assert_eq!(img.ids[6 * 8 + 6], 0, "tiny component dropped");
    }

    #[test]
    fn overlap_map_largest_first() {
        // 16x16: a big LV (8x8 at 0,0) and a small RV (4x4 at 8,8)
        let (s, m) = (16usize, 4usize);
        let mut map = vec![0u8; s * s];
        for r in 0..8 {
            for c in 0..8 {
                map[r * s + c] = 2;
            }
        }
        for r in 8..12 {
            for c in 8..12 {
                map[r * s + c] = 1;
            }
        }
        let img = InstanceImage::from_class_map(vec![0; s * s], &map, s, s, 7, 1).unwrap();
        let t = img.to_sample();
        assert_eq!(t.instances[0].class_id, 1, "largest (LV) first");
        assert_eq!(t.instances[1].class_id, 0);
        assert_eq!(t.overlap.len(), m * m);
        assert_eq!(t.overlap[0], 1);
        assert_eq!(t.overlap[5], 1);
        assert_eq!(t.overlap[2 * m + 2], 2);
        assert_eq!(t.overlap[3 * m + 3], 0);
        let b = collate(&[t.clone(), t]);
        assert_eq!(b.images.size(), vec![2, 1, 16, 16]);
        assert_eq!(b.targets.overlap_masks.size(), vec![2, 4, 4]);
        assert_eq!(model_input(&b.images, 3, Device::Cpu).size(), vec![2, 3, 16, 16]);
    }

    #[test]
    fn letterbox_pads_and_keeps_boxes() {
        let img = toy().resized(8, 4); // 8 wide, 4 high
        let (lb, geo) = img.letterboxed(8);
        assert_eq!((geo.pad_top, geo.pad_left), (2, 0));
        assert_eq!(lb.image[0], PAD_VALUE);
        assert_eq!(lb.instances.len(), img.instances.len());
        for (a, b) in img.instances.iter().zip(&lb.instances) {
            assert_eq!(a.box_xyxy_px[1] + 2.0, b.box_xyxy_px[1]);
        }
    }

    #[test]
    fn epoch_order_is_seeded() {
        assert_eq!(epoch_order(20, 1, 3), epoch_order(20, 1, 3));
        assert_ne!(epoch_order(20, 1, 3), epoch_order(20, 1, 4));
        let mut o = epoch_order(20, 5, 0);
        o.sort();
        assert_eq!(o, (0..20).collect::<Vec<_>>());
    }
}
