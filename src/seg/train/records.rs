//! What a run records: one row per epoch, the validation numbers in it, the final summary, and
//! the files made from them (`metrics.json`, `metrics.csv`, `curves.png`).
use super::run_dir::RunDir;
use super::schedule::ResolvedOptimizer;
use crate::seg::metrics::HeadlineMetrics;
use crate::util;
use crate::util::plot::{save_panels, Panel, Series, PALETTE};
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Validation numbers of one epoch: the evaluation's headline numbers.
pub type ValRecord = HeadlineMetrics;

/// One row of `metrics.json` / `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct EpochRecord {
    /// 1-based epoch.
    pub epoch: usize,
    /// Learning rates `[bias, weight, bn]` at the end of the epoch.
    pub lr: [f64; 3],
    /// Mean training losses `[box, seg, cls, dfl]` (gains applied, per image as Ultralytics logs).
    pub loss: [f64; 4],
    pub mosaic: bool,
    pub optimizer_steps: u64,
    pub train_images: usize,
    pub train_secs: f64,
    pub images_per_sec: f64,
    pub val: Option<ValRecord>,
    pub val_secs: f64,
}

/// What a run reports at the end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    pub out: PathBuf,
    pub epochs_done: usize,
    pub epochs: usize,
    pub best_epoch: Option<usize>,
    pub best_fitness: Option<f64>,
    pub best: Option<ValRecord>,
    pub parameters: i64,
    pub optimizer: ResolvedOptimizer,
    pub train_images: usize,
    pub val_images: usize,
    /// Training throughput over the epochs of this invocation (forward + backward + step,
    /// augmentation included, validation excluded).
    pub train_images_per_sec: f64,
    pub wall_secs: f64,
    pub interrupted: bool,
}

pub(super) fn epoch_line(r: &EpochRecord, epochs: usize, best: bool) -> String {
    let val = match &r.val {
        Some(v) => format!(
            "mask mAP50 {:.3} mAP50-95 {:.3} | box mAP50 {:.3} mAP50-95 {:.3} | mIoU {} | fitness {:.4}{}",
            v.mask_map50,
            v.mask_map50_95,
            v.box_map50,
            v.box_map50_95,
            v.miou.map(|x| format!("{x:.3}")).unwrap_or_else(|| "-".into()),
            v.fitness,
            if best { " *" } else { "" }
        ),
        None => "no validation".into(),
    };
    format!(
        "epoch {}/{epochs}: loss box {:.3} seg {:.3} cls {:.3} dfl {:.3} | {:.1} img/s{} | {val}",
        r.epoch,
        r.loss[0],
        r.loss[1],
        r.loss[2],
        r.loss[3],
        r.images_per_sec,
        if r.mosaic { "" } else { " (no mosaic)" }
    )
}

/// `metrics.json`, `metrics.csv` and `curves.png` from the epoch history.
pub(super) fn write_metrics(run: &RunDir, history: &[EpochRecord]) -> Result<()> {
    util::write_atomic(
        &run.p("metrics.json"),
        serde_json::to_string_pretty(history)?.as_bytes(),
    )?;
    let mut csv = String::from(
        "epoch,lr_bias,lr_weight,lr_bn,box_loss,seg_loss,cls_loss,dfl_loss,mosaic,mask_mAP50,mask_mAP50_95,\
         box_mAP50,box_mAP50_95,precision,recall,mIoU,mDice,fitness,images_per_sec,train_secs,val_secs\n",
    );
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
    for r in history {
        let v = r.val.as_ref();
        csv.push_str(&format!(
            "{},{:.8},{:.8},{:.8},{:.6},{:.6},{:.6},{:.6},{},{},{},{},{},{},{},{},{},{},{:.3},{:.3},{:.3}\n",
            r.epoch,
            r.lr[0],
            r.lr[1],
            r.lr[2],
            r.loss[0],
            r.loss[1],
            r.loss[2],
            r.loss[3],
            r.mosaic as u8,
            opt(v.map(|v| v.mask_map50)),
            opt(v.map(|v| v.mask_map50_95)),
            opt(v.map(|v| v.box_map50)),
            opt(v.map(|v| v.box_map50_95)),
            opt(v.map(|v| v.precision)),
            opt(v.map(|v| v.recall)),
            opt(v.and_then(|v| v.miou)),
            opt(v.and_then(|v| v.mdice)),
            opt(v.map(|v| v.fitness)),
            r.images_per_sec,
            r.train_secs,
            r.val_secs
        ));
    }
    util::write_atomic(&run.p("metrics.csv"), csv.as_bytes())?;
    save_panels(&run.p("curves.png"), &curve_panels(history), 3, 420, 300)
}

fn curve_panels(history: &[EpochRecord]) -> Vec<Panel> {
    let x = |r: &EpochRecord| r.epoch as f64;
    let series = |name: &str, color: usize, f: &dyn Fn(&EpochRecord) -> Option<f64>| Series {
        name: name.to_string(),
        points: history.iter().filter_map(|r| f(r).map(|y| (x(r), y))).collect(),
        color: PALETTE[color % PALETTE.len()],
    };
    let panel = |title: &str, y: &str, series: Vec<Series>| Panel {
        title: title.to_string(),
        x_label: "epoch".into(),
        y_label: y.to_string(),
        series,
        x_marker: None,
    };
    let losses = ["box", "seg", "cls", "dfl"];
    vec![
        panel(
            "training losses",
            "loss",
            losses
                .iter()
                .enumerate()
                .map(|(i, n)| series(n, i, &|r: &EpochRecord| Some(r.loss[i])))
                .collect(),
        ),
        panel(
            "mAP50 (val)",
            "mAP50",
            vec![
                series("mask", 0, &|r: &EpochRecord| r.val.map(|v| v.mask_map50)),
                series("box", 1, &|r: &EpochRecord| r.val.map(|v| v.box_map50)),
            ],
        ),
        panel(
            "mAP50-95 (val)",
            "mAP50-95",
            vec![
                series("mask", 0, &|r: &EpochRecord| r.val.map(|v| v.mask_map50_95)),
                series("box", 1, &|r: &EpochRecord| r.val.map(|v| v.box_map50_95)),
            ],
        ),
        panel(
            "semantic (val)",
            "score",
            vec![
                series("mIoU", 2, &|r: &EpochRecord| r.val.and_then(|v| v.miou)),
                series("mDice", 3, &|r: &EpochRecord| r.val.and_then(|v| v.mdice)),
            ],
        ),
        panel(
            "precision / recall (val, mask)",
            "value",
            vec![
                series("precision", 4, &|r: &EpochRecord| r.val.map(|v| v.precision)),
                series("recall", 5, &|r: &EpochRecord| r.val.map(|v| v.recall)),
            ],
        ),
        panel(
            "learning rate",
            "lr",
            vec![series("weights", 6, &|r: &EpochRecord| Some(r.lr[1]))],
        ),
    ]
}
