//! `usview eval-seg`: mask and box mAP50 / mAP50-95 (Ultralytics' matching and 101-point AP),
//! precision, recall, and the paper's mIoU / mDice, overall and per class, of trained weights on a
//! dataset.
use crate::seg::{evaluate, prepare, DataOptions, LoadedModel, SegDataset, SegTrainConfig, ValConfig};
use crate::seg::{EvalConfig, SegMetrics};
use crate::util;
use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

/// Evaluate segmentation weights on a dataset the way Ultralytics validates (NMS conf 0.001,
/// IoU 0.7, multi-label; masks at input/4; boxes in source pixels); mIoU / mDice from the
/// per-class unions of the masks with confidence >= 0.25 at input resolution.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights file (config beside it: same stem, .toml or .json) or a run folder (its best).
    #[arg(long)]
    pub weights: PathBuf,
    /// Dataset: a usview MCAP, or a YOLO data.yaml (see --split).
    #[arg(long)]
    pub data: PathBuf,
    /// Split of a data.yaml (default: test if present, else val).
    #[arg(long, value_parser = ["train", "val", "test"])]
    pub split: Option<String>,
    /// Write the metrics here as JSON (keys mask.mAP50, mask.mAP50_95, box.mAP50, box.mAP50_95,
    /// precision, recall, mIoU, mDice, per_class).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// NMS confidence threshold.
    #[arg(long, default_value_t = 0.001)]
    pub conf: f64,
    /// NMS IoU threshold.
    #[arg(long, default_value_t = 0.7)]
    pub iou: f64,
    /// Images per forward pass.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    #[command(flatten)]
    pub device: super::args::DeviceArg,
    /// Arithmetic: exact = the model as trained (default; the parity numbers); fp32 = batch norm
    /// folded; bf16 = folded, bf16, channels-last (what `acquire` runs where bf16 is native);
    /// auto = bf16 where native, else fp32.
    #[arg(long, value_enum, default_value = "exact")]
    pub precision: crate::seg::Precision,
    /// Only the frames rendered with this artifact (a usview MCAP's artifacts record): lung_shadow,
    /// low_contrast, dropout, clutter or gain; the special-case set's failure-mode subsets.
    #[arg(long)]
    pub artifact: Option<String>,
    #[command(flatten)]
    pub threads: super::args::TorchThreads,
}

/// Class names and instance filter from the training config beside the weights, when it is one.
fn data_settings(config: &Path) -> (Vec<String>, usize) {
    let d = crate::seg::DataConfig::default();
    match std::fs::read_to_string(config)
        .ok()
        .and_then(|t| toml::from_str::<SegTrainConfig>(&t).ok())
    {
        Some(c) => (c.data.class_names, c.data.min_area_px),
        None => (d.class_names, d.min_area_px),
    }
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "-".into())
}

/// The metrics as a table (overall, then one row per class).
pub fn report(m: &SegMetrics) -> String {
    let mut s = format!(
        "{:<8} {:>6} {:>6} {:>8} {:>9} {:>8} {:>9} {:>6} {:>6} {:>6} {:>6}\n",
        "class", "images", "inst", "mask50", "mask50-95", "box50", "box50-95", "P", "R", "IoU", "Dice"
    );
    s.push_str(&format!(
        "{:<8} {:>6} {:>6} {:>8.3} {:>9.3} {:>8.3} {:>9.3} {:>6.3} {:>6.3} {:>6} {:>6}\n",
        "all",
        m.images,
        m.instances,
        m.headline.mask_map50,
        m.headline.mask_map50_95,
        m.headline.box_map50,
        m.headline.box_map50_95,
        m.headline.precision,
        m.headline.recall,
        opt(m.headline.miou),
        opt(m.headline.mdice)
    ));
    for c in &m.per_class {
        let name = c.name.clone().unwrap_or_else(|| c.class_id.to_string());
        s.push_str(&format!(
            "{:<8} {:>6} {:>6} {:>8} {:>9} {:>8} {:>9} {:>6} {:>6} {:>6} {:>6}\n",
            name,
            c.images,
            c.instances,
            opt(c.mask_ap50),
            opt(c.mask_ap50_95),
            opt(c.box_ap50),
            opt(c.box_ap50_95),
            opt(c.mask_precision),
            opt(c.mask_recall),
            opt(c.iou),
            opt(c.dice)
        ));
    }
    let f = &m.failures;
    if f.images > 0 {
        s.push_str(&format!(
            "failure modes (confident detections, mask IoU >= {}): missed structure {}, wrong class {}, duplicate instance {} over {} GT structures; {} of {} images with a failure\n",
            crate::seg::FAILURE_IOU,
            f.missed_structure,
            f.wrong_class,
            f.duplicate_instance,
            f.gt_instances,
            f.images_with_failure,
            f.images
        ));
    }
    s
}

pub fn run(a: Args) -> Result<()> {
    crate::util::check_outputs(
        &[("--json", a.json.as_deref())],
        &[crate::util::with_sidecars(&a.weights), vec![a.data.clone()]].concat(),
    )?;
    // steps of about a second: keep their pages (src/util/alloc.rs)
    crate::util::alloc::keep_freed_pages_for_batches();
    let device = a.device.resolve()?;
    a.threads.apply()?;
    if a.batch == 0 {
        bail!("--batch must be >= 1");
    }
    let layout = a.precision.resolve(&a.weights, device)?;
    let mut loaded = LoadedModel::load(&a.weights, device)?;
    if let Some(layout) = layout {
        loaded.model.prepare_inference(&loaded.vs, layout);
    }
    let cfg = loaded.config.clone();
    let (class_names, min_area_px) = data_settings(&loaded.paths.config);
    let opts = DataOptions {
        num_classes: cfg.num_classes,
        imgsz: cfg.imgsz,
        min_area_px,
    };
    let is_yaml = a.data.extension().is_some_and(|e| e == "yaml" || e == "yml");
    let ds = if is_yaml {
        let splits: Vec<&str> = match &a.split {
            Some(s) => vec![s.as_str()],
            None => vec!["test", "val"],
        };
        let mut last_err = None;
        let mut found = None;
        for s in splits {
            match SegDataset::load(&a.data, Some(s), &opts) {
                Ok(d) => {
                    found = Some(d);
                    break;
                }
                Err(e) => last_err = Some(e),
            }
        }
        match (found, last_err) {
            (Some(d), _) => d,
            (None, Some(e)) => return Err(e.into()),
            (None, None) => bail!("{}: no split to evaluate", a.data.display()),
        }
    } else {
        SegDataset::load(&a.data, None, &opts)?
    };
    let val = ValConfig {
        conf: a.conf,
        iou: a.iou,
        batch: a.batch,
        ..ValConfig::default()
    };
    if !(0.0..=1.0).contains(&a.conf) || !(0.0..=1.0).contains(&a.iou) {
        bail!("--conf and --iou must be in [0, 1]");
    }
    let ds = match &a.artifact {
        Some(tag) => {
            use crate::sim::render::ARTIFACT_TAGS;
            if !ARTIFACT_TAGS.contains(&tag.as_str()) {
                bail!("--artifact {tag}: expected one of {}", ARTIFACT_TAGS.join(", "));
            }
            let ds = ds.with_artifact(tag);
            if ds.is_empty() {
                bail!("--artifact {tag}: no frame of {} has it", a.data.display());
            }
            ds
        }
        None => ds,
    };
    let items = prepare(&ds, cfg.imgsz);
    let eval_cfg = EvalConfig {
        class_names,
        semantic_conf: val.semantic_conf,
        ..EvalConfig::new(cfg.num_classes)
    };
    let pb = util::progress(items.len() as u64, "eval-seg");
    let t0 = std::time::Instant::now();
    let m = evaluate(
        &loaded.model,
        &cfg,
        &items,
        &eval_cfg,
        &val.nms(),
        a.batch,
        device,
        |n| pb.set_position(n as u64),
    )?;
    pb.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    print!("{}", report(&m));
    println!(
        "eval-seg: {} on {} ({} images, {:.1} s, {:.1} img/s): mask mAP50 {:.3} mAP50-95 {:.3}, box mAP50 {:.3} mAP50-95 {:.3}, mIoU {}, mDice {}",
        loaded.paths.weights.display(),
        a.data.display(),
        m.images,
        secs,
        m.images as f64 / secs.max(1e-9),
        m.headline.mask_map50,
        m.headline.mask_map50_95,
        m.headline.box_map50,
        m.headline.box_map50_95,
        opt(m.headline.miou),
        opt(m.headline.mdice)
    );
    if let Some(p) = &a.json {
        let mut v = serde_json::to_value(&m)?;
        if let Some(obj) = v.as_object_mut() {
            obj.insert("weights".into(), loaded.paths.weights.display().to_string().into());
            obj.insert("data".into(), a.data.display().to_string().into());
            obj.insert(
                "inference".into(),
                crate::seg::describe_layout(loaded.model.inference_layout()).into(),
            );
        }
        util::write_atomic(p, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    Ok(())
}
