//! Dataset evaluation: the model over letterboxed frames as Ultralytics' validator runs it (NMS at
//! conf 0.001, multi-label; masks scored at prototype resolution; boxes in source pixels, clipped),
//! fed to the [`Evaluator`]; the semantic mIoU / mDice use full-resolution masks (input frame).
use super::config::SegModelConfig;
use super::data::{collate, model_input, InstanceImage, SegDataset, TrainSample};
use super::metrics::{mask_iou, EvalConfig, EvalError, Evaluator, GroundTruth, Predictions, SegMetrics};
use super::model::YoloSeg;
use super::postprocess::{class_unions, decode_masks, postprocess, Letterbox, MaskMode, NmsConfig, PostprocessError};
use super::targets::masks_from_overlap;
use tch::{Device, Kind, Tensor};

/// Errors of an evaluation run.
#[derive(Debug, thiserror::Error)]
pub enum EvalRunError {
    #[error(transparent)]
    Postprocess(#[from] PostprocessError),
    #[error(transparent)]
    Eval(#[from] EvalError),
}

/// One validation frame: letterboxed image with its targets and geometry.
#[derive(Debug, Clone)]
pub struct ValItem {
    /// Input-sized image, instances in overlap order, overlap map at mask resolution.
    pub sample: TrainSample,
    /// Source (dataset item) → input geometry.
    pub letterbox: Letterbox,
    /// The letterboxed image with its id map (semantic GT at input resolution).
    pub image: InstanceImage,
}

/// Letterboxes every item of `dataset` into `imgsz x imgsz` (no augmentation).
pub fn prepare(dataset: &SegDataset, imgsz: usize) -> Vec<ValItem> {
    dataset
        .items
        .iter()
        .map(|item| {
            let (image, letterbox) = item.letterboxed(imgsz);
            ValItem {
                sample: image.to_sample(),
                letterbox,
                image,
            }
        })
        .collect()
}

/// Per-class unions `(nc, H, W)` Bool of an id map.
fn gt_unions(img: &InstanceImage, nc: usize) -> Tensor {
    let hw = img.width * img.height;
    let mut u = vec![0u8; nc * hw];
    for (p, &id) in img.ids.iter().enumerate() {
        if id > 0 {
            let c = img.instances[id as usize - 1].class_id;
            if c < nc {
                u[c * hw + p] = 1;
            }
        }
    }
    Tensor::from_slice(&u)
        .view([nc as i64, img.height as i64, img.width as i64])
        .to_kind(Kind::Bool)
}

/// Evaluates `model` (eval mode, no gradients) on `items` in batches of `batch`; `on_batch` is
/// called with the number of images done (progress).
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    model: &YoloSeg,
    cfg: &SegModelConfig,
    items: &[ValItem],
    eval_cfg: &EvalConfig,
    nms: &NmsConfig,
    batch: usize,
    device: Device,
    mut on_batch: impl FnMut(usize),
) -> Result<SegMetrics, EvalRunError> {
    let mut ev = Evaluator::new(eval_cfg.clone());
    let nc = cfg.num_classes;
    let s = cfg.imgsz as i64;
    let mut done = 0;
    for chunk in items.chunks(batch.max(1)) {
        let samples: Vec<TrainSample> = chunk.iter().map(|v| v.sample.clone()).collect();
        let b = collate(&samples);
        let x = model_input(&b.images, cfg.in_channels, device);
        let out = model.infer(&x);
        let dets = tch::no_grad(|| postprocess(&out, nms, MaskMode::Proto))?;
        for (i, (item, det)) in chunk.iter().zip(dets).enumerate() {
            let d = det.detections.to_device(Device::Cpu);
            let lb = &item.letterbox;
            // boxes in source pixels (clipped), as Ultralytics' `scale_boxes`
            let d_src = if d.size()[0] > 0 {
                Tensor::cat(&[lb.boxes_to_source(&d), d.narrow(1, 4, 2)], 1)
            } else {
                d.narrow(1, 0, 6)
            };
            let inst = &item.sample.instances;
            let m = inst.len() as i64;
            let gt_boxes_in: Vec<f32> = inst.iter().flat_map(|g| g.box_xyxy_px).collect();
            let gt_boxes = lb.boxes_to_source(&Tensor::from_slice(&gt_boxes_in).view([m, 4]));
            let gt_cls: Vec<i64> = inst.iter().map(|g| g.class_id as i64).collect();
            let overlap = b.targets.overlap_masks.get(i as i64);
            let gt_masks = masks_from_overlap(&overlap, m);
            let pred_masks = det.masks.to_device(Device::Cpu);
            ev.add_instances(
                &Predictions {
                    detections: &d_src,
                    masks: &pred_masks,
                },
                &GroundTruth {
                    boxes_xyxy: &gt_boxes,
                    classes: &gt_cls,
                    masks: &gt_masks,
                },
            )?;
            // semantic: full-resolution masks of the confident detections
            let keep = d.select(1, 4).ge(eval_cfg.semantic_conf).nonzero().squeeze_dim(1);
            let confident = det.detections.index_select(0, &keep.to_device(det.detections.device()));
            let full = tch::no_grad(|| {
                decode_masks(&out.proto.get(i as i64), &confident, (s, s), MaskMode::CropThenUpsample)
            })?;
            let confident_cpu = confident.to_device(Device::Cpu);
            let full_cpu = full.to_device(Device::Cpu);
            // failure modes at full resolution: GT masks (at the overlap-mask resolution) resized
            let n_conf = confident_cpu.size()[0];
            let iou: Vec<f32> = if m > 0 && n_conf > 0 {
                let g = gt_masks
                    .ne(0)
                    .to_kind(Kind::Float)
                    .unsqueeze(0)
                    .upsample_bilinear2d([s, s], false, None, None)
                    .squeeze_dim(0)
                    .gt(0.5);
                Vec::try_from(mask_iou(&g, &full_cpu).contiguous().view([-1])).expect("fp32 IoU")
            } else {
                Vec::new()
            };
            let pred_cls: Vec<i64> = (0..n_conf)
                .map(|k| confident_cpu.double_value(&[k, 5]).round() as i64)
                .collect();
            ev.add_failures(&gt_cls, &pred_cls, &iou);
            let pred_u = class_unions(&confident_cpu, &full_cpu, nc)?;
            ev.add_semantic(&pred_u, &gt_unions(&item.image, nc))?;
        }
        done += chunk.len();
        on_batch(done);
    }
    Ok(ev.finish())
}
