//! Feeds predictions and ground truth dumped from Ultralytics' validator
//! (`scripts/seg_parity.py val --dump F.npz`) to usview's [`Evaluator`], so both evaluators score
//! the very same predictions: `cargo run --release --example seg_eval_npz -- F.npz [num_classes]`.
use tch::{Kind, Tensor};
use usview::seg::{EvalConfig, Evaluator, GroundTruth, Predictions};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .ok_or_else(|| anyhow::anyhow!("usage: seg_eval_npz F.npz [num_classes]"))?;
    let nc: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(7);
    let arrays: std::collections::HashMap<String, Tensor> = Tensor::read_npz(path)?.into_iter().collect();
    let images = arrays.keys().filter(|k| k.starts_with("p_conf_")).count();
    let mut ev = Evaluator::new(EvalConfig::new(nc));
    let get = |k: &str, i: usize| -> anyhow::Result<&Tensor> {
        arrays
            .get(&format!("{k}_{i:05}"))
            .ok_or_else(|| anyhow::anyhow!("{path}: no {k}_{i:05}"))
    };
    for i in 0..images {
        let boxes = get("p_boxes", i)?.view([-1, 4]);
        let n = boxes.size()[0];
        let dets = Tensor::cat(
            &[boxes, get("p_conf", i)?.view([n, 1]), get("p_cls", i)?.view([n, 1])],
            1,
        );
        let g_cls: Vec<i64> = Vec::<f32>::try_from(get("g_cls", i)?.view([-1]))?
            .iter()
            .map(|&c| c as i64)
            .collect();
        let g_boxes = get("g_boxes", i)?.view([-1, 4]);
        ev.add_instances(
            &Predictions {
                detections: &dets,
                masks: &get("p_masks", i)?.to_kind(Kind::Bool),
            },
            &GroundTruth {
                boxes_xyxy: &g_boxes,
                classes: &g_cls,
                masks: &get("g_masks", i)?.to_kind(Kind::Bool),
            },
        )?;
    }
    let m = ev.finish();
    println!(
        "{}",
        serde_json::json!({
            "images": images,
            "mask.mAP50": m.headline.mask_map50, "mask.mAP50_95": m.headline.mask_map50_95,
            "box.mAP50": m.headline.box_map50, "box.mAP50_95": m.headline.box_map50_95,
            "precision": m.headline.precision, "recall": m.headline.recall,
            "box.precision": m.box_precision, "box.recall": m.box_recall,
        })
    );
    Ok(())
}
