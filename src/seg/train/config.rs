//! The saved configuration of a segmentation training run (`config.toml` of a run folder).
use crate::anatomy::Entity;
use crate::seg::augment::AugmentConfig;
use crate::seg::config::SegModelConfig;
use crate::seg::loss::SegLossConfig;
use crate::seg::metrics::EvalConfig;
use crate::seg::mixed::TrainPrecision;
use crate::seg::optim::OptimizerChoice;
use crate::seg::postprocess::NmsConfig;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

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
    /// Fine-tuning: start from these weights (a `.safetensors` of the same model config, e.g. a
    /// shipped model) instead of the seeded initialisation; optimizer, schedule and EMA start
    /// fresh, as Ultralytics' `model=best.pt`. None: train from scratch.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_weights: Option<std::path::PathBuf>,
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
            init_weights: None,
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
        let cfg: Self = crate::util::load_toml(path)?;
        cfg.validate().with_context(|| format!("{}", path.display()))?;
        Ok(cfg)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the training config serialises to TOML")
    }

    pub fn validate(&self) -> Result<()> {
        self.model.validate().context("model")?;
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
        self.augment.validate()?;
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

    /// The evaluation settings of validation.
    pub(super) fn eval_config(&self) -> EvalConfig {
        EvalConfig {
            class_names: self.data.class_names.clone(),
            semantic_conf: self.val.semantic_conf,
            ..EvalConfig::new(self.model.num_classes)
        }
    }
}
