//! Training of the YOLO11-seg baseline as Ultralytics' trainer does it: `auto` optimizer rule,
//! three parameter groups, warmup (learning rates, SGD momentum, gradient accumulation), linear
//! or cosine schedule, nominal batch 64 by accumulation, gradient-norm clipping, EMA, validation
//! of the EMA every epoch with fitness `0.1 mAP50 + 0.9 mAP50-95` (box + mask), best and last
//! weights, an exact checkpoint every epoch (`--resume`), Ctrl-C between batches.
//!
//! Run folder: `config.toml` (the full [`SegTrainConfig`]), `best.safetensors` / `best.toml`,
//! `last.safetensors` / `last.toml` (EMA weights + config, loadable by `eval-seg`), `checkpoint/`
//! (training weights, EMA, optimizer state, `state.json`), `metrics.json` / `metrics.csv` (one row
//! per epoch), `val_best.json` (the full metrics of the best epoch), `curves.png`.
//!
//! Reproducibility: the sample order of epoch `e` and the augmentation of each sample are drawn
//! from `(seed, e, position)` only, and the model from `tch::manual_seed(seed)`, so a resumed run
//! continues exactly where it left off (on the same device and thread count).
use super::augment::{train_sample, AugmentConfig};
use super::config::{SegConfigError, SegModelConfig};
use super::data::{collate, epoch_order, model_input, sample_rng, SegDataset, TrainSample};
use super::ema::ModelEma;
use super::eval::{evaluate, prepare, EvalRunError, ValItem};
use super::loss::{SegLoss, SegLossConfig, SegLossError};
use super::metrics::{EvalConfig, SegMetrics};
use super::mixed::{TrainPrecision, WorkingCopy};
use super::model::{count_parameters, YoloSeg};
use super::optim::{auto_optimizer, OptimizerChoice, ParamGroup, SegOptimizer};
use super::postprocess::NmsConfig;
use super::weights::{load_into, save_atomic, WeightsError};
use crate::anatomy::Entity;
use crate::util;
use crate::util::plot::{save_panels, Panel, Series, PALETTE};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tch::nn::VarStore;
use tch::{Device, Tensor};

/// Everything a training run needs besides the data: saved as the run's `config.toml` and beside
/// its weights. Unknown keys are rejected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegTrainConfig {
    /// Seed of the model initialisation, sample order and augmentation.
    #[serde(default)]
    pub seed: u64,
    pub model: SegModelConfig,
    #[serde(default)]
    pub train: TrainHyper,
    #[serde(default)]
    pub augment: AugmentConfig,
    #[serde(default)]
    pub loss: SegLossConfig,
    #[serde(default)]
    pub data: DataConfig,
    #[serde(default)]
    pub val: ValConfig,
}

/// Optimisation hyper-parameters (Ultralytics names and defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainHyper {
    pub epochs: usize,
    /// Images per forward pass (`batch`).
    pub batch: usize,
    /// Gradients are accumulated up to this many images per optimizer step (`nbs`: 64).
    pub nominal_batch: usize,
    pub optimizer: OptimizerChoice,
    /// Initial learning rate for explicit `sgd` / `adamw` (`lr0`; `auto` picks its own).
    pub lr0: f64,
    /// Final learning rate as a fraction of the initial one (`lrf`).
    pub lrf: f64,
    /// SGD momentum / AdamW beta1 for explicit optimizers, and the SGD momentum after warmup.
    pub momentum: f64,
    /// Weight decay at the nominal batch, scaled by `batch * accumulate / nominal_batch`.
    pub weight_decay: f64,
    /// Warmup length in epochs (at least 100 iterations; 0 = none).
    pub warmup_epochs: f64,
    pub warmup_momentum: f64,
    /// Bias learning rate at the start of the warmup (`auto` sets it to 0, as Ultralytics does).
    pub warmup_bias_lr: f64,
    /// Cosine instead of linear learning-rate decay (`cos_lr`).
    pub cos_lr: bool,
    /// EMA decay (0.9999) and ramp time constant in optimizer steps (2000; shorter for short runs).
    pub ema_decay: f64,
    pub ema_tau: f64,
    /// Gradient L2-norm clip (10).
    pub grad_clip: f64,
    /// Arithmetic of the forward and backward passes: `fp32`, or `bf16` (channels-last, fp32
    /// batch norm and master weights; docs/seg.md).
    pub precision: TrainPrecision,
}

impl Default for TrainHyper {
    fn default() -> Self {
        Self {
            epochs: 100,
            batch: 16,
            nominal_batch: 64,
            optimizer: OptimizerChoice::Auto,
            lr0: 0.01,
            lrf: 0.01,
            momentum: 0.937,
            weight_decay: 5e-4,
            warmup_epochs: 3.0,
            warmup_momentum: 0.8,
            warmup_bias_lr: 0.1,
            cos_lr: false,
            ema_decay: 0.9999,
            ema_tau: 2000.0,
            grad_clip: 10.0,
            precision: TrainPrecision::Fp32,
        }
    }
}

/// How class maps become instances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Connected regions with fewer pixels (source resolution) are not instances.
    pub min_area_px: usize,
    /// Class names by id (reports only).
    pub class_names: Vec<String>,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            min_area_px: 8,
            class_names: Entity::ALL.iter().map(|e| e.name().to_string()).collect(),
        }
    }
}

/// Validation settings (Ultralytics' validator: conf 0.001, IoU 0.7, 300 detections).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValConfig {
    pub conf: f64,
    pub iou: f64,
    pub max_det: usize,
    /// Images per forward pass.
    pub batch: usize,
    /// Minimum confidence of the masks united for mIoU / mDice.
    pub semantic_conf: f64,
}

impl Default for ValConfig {
    fn default() -> Self {
        Self {
            conf: 0.001,
            iou: 0.7,
            max_det: 300,
            batch: 16,
            semantic_conf: 0.25,
        }
    }
}

impl ValConfig {
    pub fn nms(&self) -> NmsConfig {
        NmsConfig {
            conf_threshold: self.conf,
            iou_threshold: self.iou,
            max_det: self.max_det,
            ..NmsConfig::val()
        }
    }
}

impl SegTrainConfig {
    /// A config with every default for `model`.
    pub fn new(model: SegModelConfig) -> Self {
        Self {
            seed: 0,
            model,
            train: TrainHyper::default(),
            augment: AugmentConfig::default(),
            loss: SegLossConfig::default(),
            data: DataConfig::default(),
            val: ValConfig::default(),
        }
    }

    /// Reads a TOML config (unknown keys rejected) and validates it.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let cfg: Self = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message()))?;
        cfg.validate().with_context(|| format!("{}", path.display()))?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the training config serialises to TOML")
    }

    pub fn validate(&self) -> Result<()> {
        self.model
            .validate()
            .map_err(|e: SegConfigError| anyhow::anyhow!("model: {e}"))?;
        let t = &self.train;
        if t.epochs == 0 || t.batch == 0 || t.nominal_batch == 0 {
            bail!("train.epochs, train.batch and train.nominal_batch must be >= 1");
        }
        for (name, v) in [
            ("lr0", t.lr0),
            ("lrf", t.lrf),
            ("momentum", t.momentum),
            ("weight_decay", t.weight_decay),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bail!("train.{name} = {v} must be a finite number >= 0");
            }
        }
        if !(t.momentum < 1.0 && t.warmup_momentum < 1.0 && t.warmup_epochs >= 0.0 && t.ema_tau > 0.0) {
            bail!("train: momentum < 1, warmup_momentum < 1, warmup_epochs >= 0 and ema_tau > 0 required");
        }
        if !(t.ema_decay >= 0.0 && t.ema_decay < 1.0 && t.grad_clip > 0.0) {
            bail!("train: ema_decay in [0, 1) and grad_clip > 0 required");
        }
        self.augment.validate().map_err(|e| anyhow::anyhow!(e))?;
        let (nc, names) = (self.model.num_classes, self.data.class_names.len());
        if names != nc {
            bail!(
                "data.class_names has {names} names but model.num_classes is {nc}: give one name per class \
                 (a model of fewer classes would silently drop the others)"
            );
        }
        if !(0.0..=1.0).contains(&self.val.conf) || !(0.0..=1.0).contains(&self.val.iou) || self.val.batch == 0 {
            bail!("val: conf and iou in [0, 1], batch >= 1 required");
        }
        Ok(())
    }

    /// Gradient accumulation steps: `max(round(nominal_batch / batch), 1)`.
    pub fn accumulate(&self) -> usize {
        ((self.train.nominal_batch as f64 / self.train.batch as f64).round_ties_even() as usize).max(1)
    }

    fn eval_config(&self) -> EvalConfig {
        EvalConfig {
            class_names: self.data.class_names.clone(),
            semantic_conf: self.val.semantic_conf,
            ..EvalConfig::new(self.model.num_classes)
        }
    }
}

/// The optimizer settings a run resolves to (Ultralytics' `build_optimizer`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ResolvedOptimizer {
    pub kind: OptimizerChoice,
    pub lr0: f64,
    pub momentum: f64,
    pub weight_decay: f64,
    pub warmup_bias_lr: f64,
    pub accumulate: usize,
    /// Warmup iterations (`max(round(warmup_epochs * batches), 100)`, or 0 without warmup).
    pub warmup_iters: usize,
    pub batches_per_epoch: usize,
}

impl ResolvedOptimizer {
    pub fn new(cfg: &SegTrainConfig, num_images: usize) -> Self {
        let t = &cfg.train;
        let accumulate = cfg.accumulate();
        let weight_decay = t.weight_decay * (t.batch * accumulate) as f64 / t.nominal_batch as f64;
        let iterations = num_images.div_ceil(t.batch.max(t.nominal_batch)) * t.epochs;
        let (kind, lr0, momentum, warmup_bias_lr) = match t.optimizer {
            OptimizerChoice::Auto => {
                let (k, lr, m) = auto_optimizer(iterations, cfg.model.num_classes);
                (k, lr, m, 0.0)
            }
            k => (k, t.lr0, t.momentum, t.warmup_bias_lr),
        };
        let nb = num_images.div_ceil(t.batch);
        let warmup_iters = if t.warmup_epochs > 0.0 {
            ((t.warmup_epochs * nb as f64).round_ties_even() as usize).max(100)
        } else {
            0
        };
        Self {
            kind,
            lr0,
            momentum,
            weight_decay,
            warmup_bias_lr,
            accumulate,
            warmup_iters,
            batches_per_epoch: nb,
        }
    }
}

/// Learning-rate factor of epoch `e` of `epochs` (Ultralytics `lf`): linear
/// `(1 - e/E)(1 - lrf) + lrf` or cosine `((1 - cos(pi e / E)) / 2)(lrf - 1) + 1`.
pub fn lr_factor(epoch: usize, epochs: usize, lrf: f64, cosine: bool) -> f64 {
    let x = epoch as f64 / epochs as f64;
    if cosine {
        ((1.0 - (x * std::f64::consts::PI).cos()) / 2.0) * (lrf - 1.0) + 1.0
    } else {
        (1.0 - x).max(0.0) * (1.0 - lrf) + lrf
    }
}

/// `np.interp(x, [0, x1], [y0, y1])`.
fn interp(x: f64, x1: f64, y0: f64, y1: f64) -> f64 {
    if x <= 0.0 {
        y0
    } else if x >= x1 {
        y1
    } else {
        y0 + (y1 - y0) * x / x1
    }
}

/// Learning rates `[bias, weight, bn]`, momentum and accumulation at global iteration `ni` of
/// epoch `epoch` (warmup interpolation up to `warmup_iters`, then the epoch's schedule value).
pub fn schedule_at(cfg: &SegTrainConfig, opt: &ResolvedOptimizer, epoch: usize, ni: usize) -> ([f64; 3], f64, usize) {
    let t = &cfg.train;
    let lr = opt.lr0 * lr_factor(epoch, t.epochs, t.lrf, t.cos_lr);
    let sgd = opt.kind == OptimizerChoice::Sgd;
    let nw = opt.warmup_iters;
    if nw > 0 && ni <= nw {
        let (x, x1) = (ni as f64, nw as f64);
        let acc = interp(x, x1, 1.0, t.nominal_batch as f64 / t.batch as f64)
            .round_ties_even()
            .max(1.0) as usize;
        let lrs = [
            interp(x, x1, opt.warmup_bias_lr, lr),
            interp(x, x1, 0.0, lr),
            interp(x, x1, 0.0, lr),
        ];
        let mom = if sgd {
            interp(x, x1, t.warmup_momentum, t.momentum)
        } else {
            opt.momentum
        };
        (lrs, mom, acc)
    } else {
        let mom = if sgd && nw > 0 { t.momentum } else { opt.momentum };
        ([lr; 3], mom, opt.accumulate)
    }
}

/// Whether mosaic is on in `epoch` (Ultralytics closes it at `epoch == epochs - close_mosaic`).
pub fn mosaic_on(aug: &AugmentConfig, epoch: usize, epochs: usize) -> bool {
    !(aug.close_mosaic > 0 && epochs >= aug.close_mosaic && epoch >= epochs - aug.close_mosaic)
}

/// Validation numbers of one epoch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValRecord {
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
    #[serde(rename = "mIoU")]
    pub miou: Option<f64>,
    #[serde(rename = "mDice")]
    pub mdice: Option<f64>,
    pub fitness: f64,
}

impl From<&SegMetrics> for ValRecord {
    fn from(m: &SegMetrics) -> Self {
        Self {
            mask_map50: m.mask_map50,
            mask_map50_95: m.mask_map50_95,
            box_map50: m.box_map50,
            box_map50_95: m.box_map50_95,
            precision: m.precision,
            recall: m.recall,
            miou: m.miou,
            mdice: m.mdice,
            fitness: m.fitness,
        }
    }
}

/// One row of `metrics.json` / `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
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

/// How a run is driven (not part of the saved config).
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub out: PathBuf,
    pub resume: bool,
    pub device: Device,
    /// Show progress bars.
    pub progress: bool,
    /// Stop (as if interrupted, after the checkpoint) once this many epochs are done in total.
    pub stop_after_epochs: Option<usize>,
}

/// `checkpoint/state.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CheckpointState {
    /// Epochs completed (the next epoch to run, 0-based).
    epochs_done: usize,
    ema_updates: u64,
    optimizer_steps: u64,
    /// Global iteration of the last optimizer step (Ultralytics `last_opt_step`), -1 before any.
    last_opt_step: i64,
    best_fitness: Option<f64>,
    best_epoch: Option<usize>,
    history: Vec<EpochRecord>,
}

/// Run-folder paths.
struct RunDir(PathBuf);

impl RunDir {
    fn p(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
    fn ckpt(&self) -> PathBuf {
        self.0.join("checkpoint")
    }
}

fn save_tensors(named: &[(String, Tensor)], path: &Path) -> Result<()> {
    Tensor::write_safetensors(named, path).with_context(|| format!("writing {}", path.display()))
}

fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    Ok(Tensor::read_safetensors(path)
        .with_context(|| format!("reading {}", path.display()))?
        .into_iter()
        .collect())
}

/// Writes weights + the config beside them (`<stem>.safetensors`, `<stem>.toml`).
fn save_weights(vs: &VarStore, cfg: &SegTrainConfig, dir: &Path, stem: &str) -> Result<()> {
    save_atomic(vs, &dir.join(format!("{stem}.safetensors"))).map_err(|e: WeightsError| anyhow::anyhow!(e))?;
    util::write_atomic(&dir.join(format!("{stem}.toml")), cfg.to_toml().as_bytes())
}

/// Trains on `train_ds`, validating on `val_ds` each epoch (without one, `best` = `last`).
pub fn train(
    cfg: &SegTrainConfig,
    train_ds: &SegDataset,
    val_ds: Option<&SegDataset>,
    opts: &TrainOptions,
) -> Result<TrainSummary> {
    cfg.validate()?;
    let t0 = Instant::now();
    let run = RunDir(opts.out.clone());
    let device = opts.device;
    let epochs = cfg.train.epochs;
    let s = cfg.model.imgsz;
    std::fs::create_dir_all(&run.0).with_context(|| format!("creating {}", run.0.display()))?;
    if !opts.resume && run.ckpt().join("state.json").exists() {
        bail!(
            "{} already holds a training run: pass --resume to continue it, or another --out",
            run.0.display()
        );
    }

    let (mut vs, model) = crate::util::with_torch_seed(cfg.seed, || {
        let vs = VarStore::new(device);
        let model = YoloSeg::new(&vs.root(), &cfg.model);
        (vs, model)
    });
    let parameters = count_parameters(&vs);
    let ropt = ResolvedOptimizer::new(cfg, train_ds.len());
    let mut opt = SegOptimizer::new(&vs.variables(), ropt.kind, ropt.lr0, ropt.momentum, ropt.weight_decay);
    let [n_bias, n_weight, n_bn] = opt.group_sizes();
    eprintln!(
        "train-seg: {:?} lr {} momentum {} ({} iterations of batch {}, accumulate {}, warmup {} iterations); \
         parameter groups: {n_weight} weights (decay {}), {n_bn} batch-norm weights, {n_bias} biases (no decay)",
        ropt.kind,
        ropt.lr0,
        ropt.momentum,
        ropt.batches_per_epoch * epochs,
        cfg.train.batch,
        ropt.accumulate,
        ropt.warmup_iters,
        ropt.weight_decay
    );
    let mut ema = ModelEma::new(&vs, &cfg.model, cfg.train.ema_decay, cfg.train.ema_tau)?;
    let loss_fn = SegLoss::new(&cfg.loss);

    let mut state = CheckpointState {
        epochs_done: 0,
        ema_updates: 0,
        optimizer_steps: 0,
        last_opt_step: -1,
        best_fitness: None,
        best_epoch: None,
        history: Vec::new(),
    };
    if opts.resume {
        let text = std::fs::read_to_string(run.ckpt().join("state.json"))
            .with_context(|| format!("{}: no checkpoint to resume", run.0.display()))?;
        state = serde_json::from_str(&text).context("checkpoint/state.json")?;
        let cfg_name = run.p("config.toml").display().to_string();
        load_into(&mut vs, &run.ckpt().join("model.safetensors"), &cfg_name)?;
        load_into(&mut ema.vs, &run.ckpt().join("ema.safetensors"), &cfg_name)?;
        ema.updates = state.ema_updates;
        opt.load_state(&read_tensors(&run.ckpt().join("optim.safetensors"))?)
            .map_err(|e| anyhow::anyhow!("checkpoint/optim.safetensors: {e}"))?;
        if state.epochs_done >= epochs {
            eprintln!(
                "train-seg: {} already finished {} epochs",
                run.0.display(),
                state.epochs_done
            );
        }
    } else {
        util::write_atomic(&run.p("config.toml"), cfg.to_toml().as_bytes())?;
    }

    // bf16 training: a working copy runs forward and backward, the master (vs) is what the
    // optimizer, the EMA and the checkpoints see
    let working = match cfg.train.precision {
        TrainPrecision::Fp32 => None,
        TrainPrecision::Bf16 => Some(WorkingCopy::new(&vs, &cfg.model, device)),
    };
    let val_items: Vec<ValItem> = val_ds.map(|d| prepare(d, s)).unwrap_or_default();
    let nb = ropt.batches_per_epoch;
    let batch = cfg.train.batch;
    let mut interrupted = false;
    let mut images_this_run = 0usize;
    let mut train_secs_this_run = 0.0f64;
    let mut epoch = state.epochs_done;

    while epoch < epochs {
        if opts.stop_after_epochs.is_some_and(|n| epoch >= n) || util::interrupted() {
            interrupted = true;
            break;
        }
        let mosaic = mosaic_on(&cfg.augment, epoch, epochs);
        let order = epoch_order(train_ds.len(), cfg.seed, epoch);
        let pb = if opts.progress {
            util::progress(nb as u64, &format!("{}/{}", epoch + 1, epochs))
        } else {
            hidden()
        };
        let te = Instant::now();
        let mut sums = [0.0f64; 4];
        let mut seen_batches = 0usize;
        let mut lrs = [0.0; 3];
        // Gradients accumulated since the last optimizer step carry over into the next epoch (as in
        // Ultralytics, which zeroes them only when training starts); checkpoints keep them.
        for i in 0..nb {
            if util::interrupted() {
                interrupted = true;
                break;
            }
            let ni = i + nb * epoch;
            let (lr, mom, accumulate) = schedule_at(cfg, &ropt, epoch, ni);
            for g in ParamGroup::ALL {
                opt.set_lr(g, lr[g as usize]);
            }
            opt.set_momentum(mom);
            lrs = lr;

            let idx = &order[i * batch..((i + 1) * batch).min(order.len())];
            let samples: Vec<TrainSample> = idx
                .iter()
                .enumerate()
                .map(|(k, &j)| {
                    let mut rng = sample_rng(cfg.seed, epoch, i * batch + k);
                    train_sample(train_ds, j, s, &cfg.augment, mosaic, &mut rng)
                })
                .collect();
            let b = collate(&samples);
            let x = model_input(&b.images, cfg.model.in_channels, device);
            let out = match &working {
                Some(w) => w.forward(&x),
                None => model.forward_t(&x, true),
            };
            let parts = loss_fn
                .loss(&out, &b.targets)
                .map_err(|e: SegLossError| anyhow::anyhow!("loss: {e}"))?;
            parts.total.backward();
            if let Some(w) = &working {
                w.grads_to_master();
            }
            let comps = parts.components();
            if comps.iter().any(|v| !v.is_finite()) {
                bail!("epoch {}, batch {i}: loss is not finite ({comps:?})", epoch + 1);
            }
            for (acc, v) in sums.iter_mut().zip(comps) {
                *acc += v;
            }
            seen_batches += 1;
            if ni as i64 - state.last_opt_step >= accumulate as i64 {
                opt.clip_grad_norm(cfg.train.grad_clip);
                opt.step();
                opt.zero_grad();
                if let Some(w) = &working {
                    w.sync_from_master();
                }
                ema.update();
                state.optimizer_steps += 1;
                state.last_opt_step = ni as i64;
            }
            images_this_run += samples.len();
            let m = seen_batches as f64;
            pb.set_prefix(format!(
                "box {:.3} seg {:.3} cls {:.3} dfl {:.3}",
                sums[0] / m,
                sums[1] / m,
                sums[2] / m,
                sums[3] / m
            ));
            pb.inc(1);
        }
        let train_secs = te.elapsed().as_secs_f64();
        train_secs_this_run += train_secs;
        pb.finish_and_clear();
        if interrupted {
            break;
        }

        // validation of the EMA model
        let tv = Instant::now();
        let metrics = if val_items.is_empty() {
            None
        } else {
            let vpb = if opts.progress {
                util::progress(val_items.len() as u64, "val")
            } else {
                hidden()
            };
            let m = evaluate(
                &ema.model,
                &cfg.model,
                &val_items,
                &cfg.eval_config(),
                &cfg.val.nms(),
                cfg.val.batch,
                device,
                |done| vpb.set_position(done as u64),
            )
            .map_err(|e: EvalRunError| anyhow::anyhow!("validation: {e}"))?;
            vpb.finish_and_clear();
            Some(m)
        };
        let val_secs = tv.elapsed().as_secs_f64();
        let m = seen_batches.max(1) as f64;
        let rec = EpochRecord {
            epoch: epoch + 1,
            lr: lrs,
            loss: sums.map(|v| v / m),
            mosaic: mosaic && cfg.augment.mosaic > 0.0,
            optimizer_steps: state.optimizer_steps,
            train_images: order.len(),
            train_secs,
            images_per_sec: order.len() as f64 / train_secs.max(1e-9),
            val: metrics.as_ref().map(ValRecord::from),
            val_secs,
        };
        let fitness = metrics
            .as_ref()
            .map(|m| m.fitness)
            .unwrap_or(-(epochs as f64) + epoch as f64);
        let is_best = state.best_fitness.is_none_or(|b| fitness >= b);
        eprintln!("{}", epoch_line(&rec, epochs, is_best));
        state.history.push(rec);
        state.epochs_done = epoch + 1;
        state.ema_updates = ema.updates;

        save_weights(&ema.vs, cfg, &run.0, "last")?;
        if is_best {
            state.best_fitness = Some(fitness);
            state.best_epoch = Some(epoch + 1);
            save_weights(&ema.vs, cfg, &run.0, "best")?;
            if let Some(m) = &metrics {
                util::write_atomic(&run.p("val_best.json"), serde_json::to_string_pretty(m)?.as_bytes())?;
            }
        }
        write_checkpoint(&run, &vs, &ema, &opt, &state)?;
        write_metrics(&run, &state.history)?;
        epoch += 1;
    }
    if interrupted {
        write_metrics(&run, &state.history)?;
    }
    let best = state
        .best_epoch
        .and_then(|e| state.history.iter().find(|r| r.epoch == e))
        .and_then(|r| r.val);
    Ok(TrainSummary {
        out: run.0.clone(),
        epochs_done: state.epochs_done,
        epochs,
        best_epoch: state.best_epoch,
        best_fitness: state.best_fitness,
        best,
        parameters,
        optimizer: ropt,
        train_images: train_ds.len(),
        val_images: val_items.len(),
        train_images_per_sec: images_this_run as f64 / train_secs_this_run.max(1e-9),
        wall_secs: t0.elapsed().as_secs_f64(),
        interrupted,
    })
}

fn hidden() -> indicatif::ProgressBar {
    indicatif::ProgressBar::hidden()
}

fn epoch_line(r: &EpochRecord, epochs: usize, best: bool) -> String {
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

/// Writes `checkpoint/` through a temporary folder, so a crash leaves the previous one whole.
fn write_checkpoint(
    run: &RunDir,
    vs: &VarStore,
    ema: &ModelEma,
    opt: &SegOptimizer,
    state: &CheckpointState,
) -> Result<()> {
    let tmp = run.p("checkpoint.tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    vs.save(tmp.join("model.safetensors"))
        .context("writing checkpoint/model.safetensors")?;
    ema.vs
        .save(tmp.join("ema.safetensors"))
        .context("writing checkpoint/ema.safetensors")?;
    save_tensors(&opt.state(), &tmp.join("optim.safetensors"))?;
    std::fs::write(tmp.join("state.json"), serde_json::to_string_pretty(state)?).context("writing state.json")?;
    let old = run.p("checkpoint.old");
    let _ = std::fs::remove_dir_all(&old);
    if run.ckpt().exists() {
        std::fs::rename(run.ckpt(), &old).context("moving the previous checkpoint aside")?;
    }
    std::fs::rename(&tmp, run.ckpt()).context("installing the checkpoint")?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// `metrics.json`, `metrics.csv` and `curves.png` from the epoch history.
fn write_metrics(run: &RunDir, history: &[EpochRecord]) -> Result<()> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_follows_ultralytics() {
        let mut cfg = SegTrainConfig::new(SegModelConfig::n(7));
        cfg.train.epochs = 20;
        cfg.train.batch = 8;
        let r = ResolvedOptimizer::new(&cfg, 415);
        assert_eq!(r.kind, OptimizerChoice::Adamw);
        assert_eq!(r.lr0, 0.000909);
        assert_eq!(r.accumulate, 8);
        assert_eq!(r.batches_per_epoch, 52);
        assert_eq!(r.warmup_iters, 156);
        assert!((r.weight_decay - 5e-4).abs() < 1e-12);
        assert_eq!(r.warmup_bias_lr, 0.0);
        let (lr, _, acc) = schedule_at(&cfg, &r, 0, 0);
        assert_eq!((lr, acc), ([0.0; 3], 1));
        let (lr, _, acc) = schedule_at(&cfg, &r, 1, 78);
        assert!((lr[1] - 0.5 * 0.000909 * lr_factor(1, 20, 0.01, false)).abs() < 1e-12);
        assert_eq!(acc, 4, "np.interp(78, [0, 156], [1, 8]) = 4.5 rounds to even");
        let (lr, _, acc) = schedule_at(&cfg, &r, 5, 300);
        assert_eq!(acc, 8);
        assert!((lr[0] - 0.000909 * lr_factor(5, 20, 0.01, false)).abs() < 1e-15);
        assert!((lr_factor(20, 20, 0.01, false) - 0.01).abs() < 1e-12);
        assert!((lr_factor(20, 20, 0.01, true) - 0.01).abs() < 1e-12);
        assert!(mosaic_on(&cfg.augment, 9, 20) && !mosaic_on(&cfg.augment, 10, 20));
        assert!(
            mosaic_on(&cfg.augment, 4, 5),
            "fewer epochs than close_mosaic: never closed"
        );
    }

    #[test]
    fn config_round_trip_rejects_unknown_keys() {
        let cfg = SegTrainConfig::new(SegModelConfig::n(7));
        let text = cfg.to_toml();
        assert_eq!(toml::from_str::<SegTrainConfig>(&text).unwrap(), cfg);
        assert!(toml::from_str::<SegTrainConfig>(&format!("{text}\n[extra]\nx = 1\n")).is_err());
        assert!(toml::from_str::<SegTrainConfig>(
            "[model]\nscale = \"n\"\nnum_classes = 7\nimgsz = 256\n[augment]\nfliplr = 0.5\n"
        )
        .is_err());
    }
}
