//! Optimizer resolution and the per-iteration schedule (learning rates, momentum, accumulation,
//! mosaic) as Ultralytics' trainer computes them.
use super::config::SegTrainConfig;
use crate::seg::augment::AugmentConfig;
use crate::seg::optim::{auto_optimizer, OptimizerChoice};
use serde::{Deserialize, Serialize};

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
pub(crate) fn lr_factor(epoch: usize, epochs: usize, lrf: f64, cosine: bool) -> f64 {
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
pub(crate) fn schedule_at(
    cfg: &SegTrainConfig,
    opt: &ResolvedOptimizer,
    epoch: usize,
    ni: usize,
) -> ([f64; 3], f64, usize) {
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
pub(crate) fn mosaic_on(aug: &AugmentConfig, epoch: usize, epochs: usize) -> bool {
    !(aug.close_mosaic > 0 && epochs >= aug.close_mosaic && epoch >= epochs - aug.close_mosaic)
}
