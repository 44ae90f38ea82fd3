//! `usview train-seg`: train the YOLO11-seg baseline (or, by config, SRG-YOLO) on a dataset MCAP
//! or a YOLO `data.yaml`, validating every epoch; writes a run folder.
use crate::seg::{self, DataOptions, SegDataset, SegTrainConfig, TrainOptions};
use crate::util;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Train a segmentation model (Ultralytics' recipe: auto optimizer, warmup, EMA, mosaic closed
/// for the last epochs; no left-right flip, see docs/seg.md).
///
/// The run folder gets config.toml, best.safetensors/.toml and last.safetensors/.toml (EMA
/// weights, loadable by `eval-seg --weights`), checkpoint/ (every epoch), metrics.json,
/// metrics.csv, val_best.json and curves.png. Ctrl-C stops between batches; `--resume` continues
/// from the last finished epoch exactly.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Training config (TOML; unknown keys rejected). Default configs/seg-n.toml; with --resume the
    /// run folder's config.toml.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Training data: a usview dataset MCAP, or a YOLO data.yaml (its `train` split).
    #[arg(long)]
    pub data: PathBuf,
    /// Validation data (MCAP or data.yaml, its `val` split); default: the `val` split of a
    /// data.yaml given as --data, else none (best = last).
    #[arg(long)]
    pub val: Option<PathBuf>,
    /// Run folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue the run in --out from its checkpoint (its saved config).
    #[arg(long)]
    pub resume: bool,
    /// Override `train.epochs`.
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Override `train.batch`.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Override the config's seed (model initialisation, sample order, augmentation).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override `train.precision`: fp32, or bf16 (bf16 channels-last forward and backward with fp32
    /// batch norm and fp32 master weights; faster on CPUs with AMX or AVX-512 BF16, slower where
    /// bf16 is emulated: docs/seg.md and docs/benchmarks.md give the measured ratio per CPU).
    #[arg(long, value_enum)]
    pub precision: Option<crate::seg::TrainPrecision>,
    /// Fine-tune: start from these weights (same model config as --config, e.g.
    /// weights/srg-yolo11n-seg.safetensors) with a fresh optimizer, schedule and EMA. Sets
    /// `train.init_weights`.
    #[arg(long)]
    pub init_weights: Option<PathBuf>,
    #[command(flatten)]
    pub device: super::args::DeviceArg,
    #[command(flatten)]
    pub threads: super::args::TorchThreads,
    /// Write the training summary here as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn is_yaml(p: &Path) -> bool {
    p.extension().is_some_and(|e| e == "yaml" || e == "yml")
}

fn load(path: &Path, split: &str, opts: &DataOptions) -> Result<SegDataset> {
    let split = is_yaml(path).then_some(split);
    SegDataset::load(path, split, opts).map_err(anyhow::Error::from)
}

/// What the run was trained on: source, frame count and digest of each split.
fn data_identity(train: &SegDataset, val: Option<&SegDataset>) -> Result<serde_json::Value> {
    let id = |d: &SegDataset| SplitIdentity {
        digest: format!("{:016x}", d.digest()),
        frames: d.len(),
        source: d.source.clone(),
    };
    Ok(serde_json::to_value(DataIdentity {
        train: id(train),
        val: val.map(id),
    })?)
}

/// `data.json` of a run folder: what the run was trained on.
#[derive(serde::Serialize)]
struct DataIdentity {
    /// The training split.
    train: SplitIdentity,
    /// The validation split; `null` without `--val`.
    val: Option<SplitIdentity>,
}

/// One split of [`DataIdentity`].
#[derive(serde::Serialize)]
struct SplitIdentity {
    /// [`SegDataset::digest`] of the frames, in hex.
    digest: String,
    /// Frames in the split.
    frames: usize,
    /// Where the frames came from.
    source: String,
}

/// `data.json` of the run folder: written when a run starts, compared on `--resume` (a resumed
/// run on other data would not be the run it continues).
fn record_or_check_data(a: &Args, train: &SegDataset, val: Option<&SegDataset>) -> Result<()> {
    let path = a.out.join("data.json");
    let now = data_identity(train, val)?;
    if a.resume {
        let Ok(text) = std::fs::read_to_string(&path) else {
            return Ok(()); // a run of an earlier version: nothing recorded to compare
        };
        let saved: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
        for split in ["train", "val"] {
            if saved[split] != now[split] {
                let show = |v: &serde_json::Value| match v {
                    serde_json::Value::Null => "none".to_string(),
                    v => format!(
                        "{} frames of {} (digest {})",
                        v["frames"],
                        v["source"],
                        v["digest"].as_str().unwrap_or("?")
                    ),
                };
                bail!(
                    "--resume: the {split} data differ from the run's: it was trained on {}, now {} ({})",
                    show(&saved[split]),
                    show(&now[split]),
                    path.display()
                );
            }
        }
        return Ok(());
    }
    if a.out.join("checkpoint/state.json").exists() {
        return Ok(()); // train() refuses the folder; leave its record alone
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    util::write_atomic(&path, serde_json::to_string_pretty(&now)?.as_bytes())
}

pub fn run(a: Args) -> Result<()> {
    crate::util::check_outputs(
        &[("--json", a.json.as_deref())],
        &[Some(a.data.clone()), a.val.clone(), a.config.clone()]
            .into_iter()
            .flatten()
            .collect::<Vec<_>>(),
    )?;
    // steps of about a second: keep their pages (src/util/alloc.rs)
    crate::util::alloc::keep_freed_pages_for_batches();
    let device = a.device.resolve()?;
    a.threads.apply()?;
    let mut cfg = if a.resume {
        let saved = a.out.join("config.toml");
        let cfg = SegTrainConfig::load(&saved).with_context(|| format!("--resume: {}", a.out.display()))?;
        if let Some(c) = &a.config {
            if SegTrainConfig::load(c)? != cfg {
                bail!(
                    "--resume: {} differs from the run's config.toml; drop --config or start a new run",
                    c.display()
                );
            }
        }
        cfg
    } else {
        SegTrainConfig::load(a.config.as_deref().unwrap_or(Path::new("configs/seg-n.toml")))?
    };
    let before = cfg.clone();
    if let Some(e) = a.epochs {
        cfg.train.epochs = e;
    }
    if let Some(b) = a.batch {
        cfg.train.batch = b;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(p) = a.precision {
        cfg.train.precision = p;
    }
    if let Some(w) = &a.init_weights {
        cfg.train.init_weights = Some(w.clone());
    }
    if a.resume && cfg != before {
        bail!(
            "--resume continues the saved config: --epochs / --batch / --seed / --precision / --init-weights must match it or be left out"
        );
    }
    cfg.validate()?;

    let opts = DataOptions {
        num_classes: cfg.model.num_classes,
        imgsz: cfg.model.imgsz,
        min_area_px: cfg.data.min_area_px,
    };
    let train_ds = load(&a.data, "train", &opts)?;
    let val_ds = match (&a.val, is_yaml(&a.data)) {
        (Some(v), _) => Some(load(v, "val", &opts)?),
        (None, true) => match load(&a.data, "val", &opts) {
            Ok(d) => Some(d),
            Err(e) => {
                eprintln!("train-seg: no validation ({e:#})");
                None
            }
        },
        (None, false) => None,
    };
    let counts = train_ds.class_counts(cfg.model.num_classes);
    eprintln!(
        "train-seg: {} training images ({} instances per class {:?}), {} validation images; {:?} {} classes at {} px, {} epochs, batch {}, {}, {} threads, {:?}",
        train_ds.len(),
        counts.iter().sum::<usize>(),
        counts,
        val_ds.as_ref().map_or(0, |d| d.len()),
        cfg.model.scale,
        cfg.model.num_classes,
        cfg.model.imgsz,
        cfg.train.epochs,
        cfg.train.batch,
        cfg.train.precision.name(),
        tch::get_num_threads(),
        device
    );
    record_or_check_data(&a, &train_ds, val_ds.as_ref())?;
    util::install_ctrlc();
    let topts = TrainOptions {
        out: a.out.clone(),
        resume: a.resume,
        device,
        progress: true,
        stop_after_epochs: None,
    };
    let s = seg::train(&cfg, &train_ds, val_ds.as_ref(), &topts)?;
    let best = match (&s.best, s.best_epoch) {
        (Some(b), Some(e)) => format!(
            "best epoch {e}: mask mAP50 {:.3} mAP50-95 {:.3}, box mAP50 {:.3} mAP50-95 {:.3}",
            b.mask_map50, b.mask_map50_95, b.box_map50, b.box_map50_95
        ),
        _ => "no validation".into(),
    };
    println!(
        "train-seg: {}/{} epochs, {} parameters, {:?} lr {} in {:.0} s ({:.1} train img/s); {best} -> {}",
        s.epochs_done,
        s.epochs,
        s.parameters,
        s.optimizer.kind,
        s.optimizer.lr0,
        s.wall_secs,
        s.train_images_per_sec,
        a.out.display()
    );
    if let Some(p) = &a.json {
        util::write_atomic(p, serde_json::to_string_pretty(&s)?.as_bytes())?;
    }
    if s.interrupted {
        bail!(
            "interrupted after {} epochs: checkpoint written; continue with --resume",
            s.epochs_done
        );
    }
    Ok(())
}
