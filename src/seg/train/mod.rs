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
//! continues exactly where it left off (on the same device and thread count).//!
//! Parts: [`config`] (the saved configuration), [`schedule`] (optimizer resolution, learning
//! rates, accumulation, mosaic), [`records`] (epoch rows, summary, metrics files), [`run_dir`]
//! (the run folder and its checkpoint), [`trainer`] (the loop).
mod config;
mod records;
mod run_dir;
mod schedule;
mod trainer;

pub use config::{DataConfig, SegTrainConfig, TrainHyper, ValConfig};
pub use records::{TrainSummary, ValRecord};
pub use schedule::ResolvedOptimizer;
pub use trainer::{train, TrainOptions};

#[cfg(test)]
mod tests {
    use super::schedule::{lr_factor, mosaic_on, schedule_at};
    use super::*;
    use crate::seg::config::SegModelConfig;
    use crate::seg::optim::OptimizerChoice;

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
