//! The training loop: a [`Trainer`] holds the model, its optimizer, EMA and state; [`train`] runs
//! it epoch by epoch (train, validate, record and save).
use super::config::SegTrainConfig;
use super::records::{epoch_line, write_metrics, EpochRecord, TrainSummary};
use super::run_dir::{read_tensors, CheckpointState, RunDir};
use super::schedule::{mosaic_on, schedule_at, ResolvedOptimizer};
use crate::seg::augment::train_sample;
use crate::seg::data::{collate, epoch_order, model_input, sample_rng, SegDataset, TrainSample};
use crate::seg::ema::ModelEma;
use crate::seg::eval::{evaluate, prepare, ValItem};
use crate::seg::loss::SegLoss;
use crate::seg::metrics::SegMetrics;
use crate::seg::mixed::{TrainPrecision, WorkingCopy};
use crate::seg::model::{count_parameters, YoloSeg};
use crate::seg::optim::{ParamGroup, SegOptimizer};
use crate::seg::weights::load_into;
use crate::util;
use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use std::time::Instant;
use tch::nn::VarStore;
use tch::Device;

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

/// Trains on `train_ds`, validating on `val_ds` each epoch (without one, `best` = `last`).
pub fn train(
    cfg: &SegTrainConfig,
    train_ds: &SegDataset,
    val_ds: Option<&SegDataset>,
    opts: &TrainOptions,
) -> Result<TrainSummary> {
    cfg.validate()?;
    let t0 = Instant::now();
    let mut t = Trainer::new(cfg, train_ds, val_ds, opts)?;
    let mut interrupted = false;
    for epoch in t.state.epochs_done..cfg.train.epochs {
        if opts.stop_after_epochs.is_some_and(|n| epoch >= n) || util::interrupted() {
            interrupted = true;
            break;
        }
        let Some(pass) = t.train_epoch(epoch)? else {
            interrupted = true;
            break;
        };
        let tv = Instant::now();
        let metrics = t.validate()?;
        t.finish_epoch(epoch, pass, metrics, tv.elapsed().as_secs_f64())?;
    }
    if interrupted {
        write_metrics(&t.run, &t.state.history)?;
    }
    Ok(t.summary(t0, interrupted))
}

/// A run in progress.
struct Trainer<'a> {
    cfg: &'a SegTrainConfig,
    train_ds: &'a SegDataset,
    opts: &'a TrainOptions,
    run: RunDir,
    /// The trained weights (the master copy under bf16 training).
    vs: VarStore,
    model: YoloSeg,
    /// bf16 training: a working copy runs forward and backward, the master (`vs`) is what the
    /// optimizer, the EMA and the checkpoints see.
    working: Option<WorkingCopy>,
    parameters: i64,
    ropt: ResolvedOptimizer,
    opt: SegOptimizer,
    ema: ModelEma,
    loss_fn: SegLoss,
    state: CheckpointState,
    val_items: Vec<ValItem>,
    images_this_run: usize,
    train_secs_this_run: f64,
}

/// What one pass over the training images produced.
struct EpochPass {
    mosaic: bool,
    /// Summed `[box, seg, cls, dfl]` losses and the batches they came from.
    loss_sums: [f64; 4],
    batches: usize,
    /// Learning rates `[bias, weight, bn]` at the last batch.
    lr: [f64; 3],
    images: usize,
    secs: f64,
}

impl<'a> Trainer<'a> {
    /// The model (from `cfg.seed`), optimizer and EMA; restored from the run's checkpoint with
    /// `opts.resume`, else a fresh run whose `config.toml` is written.
    fn new(
        cfg: &'a SegTrainConfig,
        train_ds: &'a SegDataset,
        val_ds: Option<&SegDataset>,
        opts: &'a TrainOptions,
    ) -> Result<Self> {
        let run = RunDir(opts.out.clone());
        std::fs::create_dir_all(&run.0).with_context(|| format!("creating {}", run.0.display()))?;
        if !opts.resume && run.checkpoint().is_some() {
            bail!(
                "{} already holds a training run: pass --resume to continue it, or another --out",
                run.0.display()
            );
        }
        let device = opts.device;
        let (mut vs, model) = util::with_torch_seed(cfg.seed, || {
            let vs = VarStore::new(device);
            let model = YoloSeg::new(&vs.root(), &cfg.model);
            (vs, model)
        });
        if let (false, Some(w)) = (opts.resume, &cfg.train.init_weights) {
            load_into(&mut vs, w, "train.init_weights")
                .with_context(|| format!("train.init_weights {}", w.display()))?;
            eprintln!("train-seg: fine-tuning from {}", w.display());
        }
        let parameters = count_parameters(&vs);
        let ropt = ResolvedOptimizer::new(cfg, train_ds.len());
        let opt = SegOptimizer::new(&vs.variables(), ropt.kind, ropt.lr0, ropt.momentum, ropt.weight_decay);
        let [n_bias, n_weight, n_bn] = opt.group_sizes();
        eprintln!(
            "train-seg: {:?} lr {} momentum {} ({} iterations of batch {}, accumulate {}, warmup {} iterations); \
             parameter groups: {n_weight} weights (decay {}), {n_bn} batch-norm weights, {n_bias} biases (no decay)",
            ropt.kind,
            ropt.lr0,
            ropt.momentum,
            ropt.batches_per_epoch * cfg.train.epochs,
            cfg.train.batch,
            ropt.accumulate,
            ropt.warmup_iters,
            ropt.weight_decay
        );
        let ema = ModelEma::new(&vs, &cfg.model, cfg.train.ema_decay, cfg.train.ema_tau)?;
        let mut t = Self {
            cfg,
            train_ds,
            opts,
            run,
            vs,
            model,
            working: None,
            parameters,
            ropt,
            opt,
            ema,
            loss_fn: SegLoss::new(&cfg.loss),
            state: CheckpointState::fresh(),
            val_items: Vec::new(),
            images_this_run: 0,
            train_secs_this_run: 0.0,
        };
        if opts.resume {
            t.restore()?;
        } else {
            util::write_atomic(&t.run.p("config.toml"), cfg.to_toml().as_bytes())?;
        }
        t.working = match cfg.train.precision {
            TrainPrecision::Fp32 => None,
            TrainPrecision::Bf16 => Some(WorkingCopy::new(&t.vs, &cfg.model, device)),
        };
        t.val_items = val_ds.map(|d| prepare(d, cfg.model.imgsz)).unwrap_or_default();
        Ok(t)
    }

    /// Weights, EMA, optimizer state and counters from the run's checkpoint.
    fn restore(&mut self) -> Result<()> {
        let dir = self
            .run
            .checkpoint()
            .with_context(|| format!("{}: no checkpoint to resume", self.run.0.display()))?;
        let text = std::fs::read_to_string(dir.join("state.json"))
            .with_context(|| format!("reading {}", dir.join("state.json").display()))?;
        self.state = serde_json::from_str(&text).context("checkpoint/state.json")?;
        let cfg_name = self.run.p("config.toml").display().to_string();
        load_into(&mut self.vs, &dir.join("model.safetensors"), &cfg_name)?;
        load_into(&mut self.ema.vs, &dir.join("ema.safetensors"), &cfg_name)?;
        self.ema.updates = self.state.ema_updates;
        self.opt
            .load_state(&read_tensors(&dir.join("optim.safetensors"))?)
            .context("checkpoint/optim.safetensors")?;
        if self.state.epochs_done >= self.cfg.train.epochs {
            eprintln!(
                "train-seg: {} already finished {} epochs",
                self.run.0.display(),
                self.state.epochs_done
            );
        }
        Ok(())
    }

    /// One pass over the training images in the epoch's order; `None` if Ctrl-C cut it short.
    ///
    /// Gradients accumulated since the last optimizer step carry over into the next epoch (as in
    /// Ultralytics, which zeroes them only when training starts); checkpoints keep them.
    fn train_epoch(&mut self, epoch: usize) -> Result<Option<EpochPass>> {
        let cfg = self.cfg;
        let nb = self.ropt.batches_per_epoch;
        let mosaic = mosaic_on(&cfg.augment, epoch, cfg.train.epochs);
        let order = epoch_order(self.train_ds.len(), cfg.seed, epoch);
        let pb = self.progress(nb as u64, &format!("{}/{}", epoch + 1, cfg.train.epochs));
        let te = Instant::now();
        let mut pass = EpochPass {
            mosaic,
            loss_sums: [0.0; 4],
            batches: 0,
            lr: [0.0; 3],
            images: order.len(),
            secs: 0.0,
        };
        for i in 0..nb {
            if util::interrupted() {
                self.train_secs_this_run += te.elapsed().as_secs_f64();
                pb.finish_and_clear();
                return Ok(None);
            }
            let b = cfg.train.batch;
            let idx = &order[i * b..((i + 1) * b).min(order.len())];
            self.train_batch(epoch, i, idx, &mut pass)?;
            let m = pass.batches as f64;
            let l = pass.loss_sums;
            pb.set_prefix(format!(
                "box {:.3} seg {:.3} cls {:.3} dfl {:.3}",
                l[0] / m,
                l[1] / m,
                l[2] / m,
                l[3] / m
            ));
            pb.inc(1);
        }
        pass.secs = te.elapsed().as_secs_f64();
        self.train_secs_this_run += pass.secs;
        pb.finish_and_clear();
        Ok(Some(pass))
    }

    /// Forward and backward of batch `i` (the samples `idx`), and an optimizer step when the
    /// accumulation count is reached.
    fn train_batch(&mut self, epoch: usize, i: usize, idx: &[usize], pass: &mut EpochPass) -> Result<()> {
        let cfg = self.cfg;
        let ni = i + self.ropt.batches_per_epoch * epoch;
        let (lr, mom, accumulate) = schedule_at(cfg, &self.ropt, epoch, ni);
        for g in ParamGroup::ALL {
            self.opt.set_lr(g, lr[g as usize]);
        }
        self.opt.set_momentum(mom);
        pass.lr = lr;

        let s = cfg.model.imgsz;
        let samples: Vec<TrainSample> = idx
            .iter()
            .enumerate()
            .map(|(k, &j)| {
                let mut rng = sample_rng(cfg.seed, epoch, i * cfg.train.batch + k);
                train_sample(self.train_ds, j, s, &cfg.augment, pass.mosaic, &mut rng)
            })
            .collect();
        let b = collate(&samples);
        let x = model_input(&b.images, cfg.model.in_channels, self.opts.device);
        let out = match &self.working {
            Some(w) => w.forward(&x),
            None => self.model.forward_t(&x, true),
        };
        let parts = self.loss_fn.loss(&out, &b.targets).context("loss")?;
        parts.total.backward();
        if let Some(w) = &self.working {
            w.grads_to_master();
        }
        let comps = parts.components();
        if comps.iter().any(|v| !v.is_finite()) {
            bail!("epoch {}, batch {i}: loss is not finite ({comps:?})", epoch + 1);
        }
        for (acc, v) in pass.loss_sums.iter_mut().zip(comps) {
            *acc += v;
        }
        pass.batches += 1;
        if ni as i64 - self.state.last_opt_step >= accumulate as i64 {
            self.opt.clip_grad_norm(cfg.train.grad_clip);
            self.opt.step();
            self.opt.zero_grad();
            if let Some(w) = &self.working {
                w.sync_from_master();
            }
            self.ema.update();
            self.state.optimizer_steps += 1;
            self.state.last_opt_step = ni as i64;
        }
        self.images_this_run += samples.len();
        Ok(())
    }

    /// The EMA model on the validation set (`None` without one).
    fn validate(&self) -> Result<Option<SegMetrics>> {
        if self.val_items.is_empty() {
            return Ok(None);
        }
        let cfg = self.cfg;
        let vpb = self.progress(self.val_items.len() as u64, "val");
        let m = evaluate(
            &self.ema.model,
            &cfg.model,
            &self.val_items,
            &cfg.eval_config(),
            &cfg.val.nms(),
            cfg.val.batch,
            self.opts.device,
            |done| vpb.set_position(done as u64),
        )
        .context("validation")?;
        vpb.finish_and_clear();
        Ok(Some(m))
    }

    /// Record epoch `epoch` (0-based), print its line, save `last` (and `best` when its fitness
    /// is the best so far), the checkpoint and the metrics files.
    fn finish_epoch(
        &mut self,
        epoch: usize,
        pass: EpochPass,
        metrics: Option<SegMetrics>,
        val_secs: f64,
    ) -> Result<()> {
        let (cfg, epochs) = (self.cfg, self.cfg.train.epochs);
        let m = pass.batches.max(1) as f64;
        let rec = EpochRecord {
            epoch: epoch + 1,
            lr: pass.lr,
            loss: pass.loss_sums.map(|v| v / m),
            mosaic: pass.mosaic && cfg.augment.mosaic > 0.0,
            optimizer_steps: self.state.optimizer_steps,
            train_images: pass.images,
            train_secs: pass.secs,
            images_per_sec: pass.images as f64 / pass.secs.max(1e-9),
            val: metrics.as_ref().map(|m| m.headline),
            val_secs,
        };
        // without validation the latest epoch is the best
        let fitness = metrics
            .as_ref()
            .map(|m| m.headline.fitness)
            .unwrap_or(-(epochs as f64) + epoch as f64);
        let is_best = self.state.best_fitness.is_none_or(|b| fitness >= b);
        eprintln!("{}", epoch_line(&rec, epochs, is_best));
        self.state.history.push(rec);
        self.state.epochs_done = epoch + 1;
        self.state.ema_updates = self.ema.updates;

        self.run.save_weights(&self.ema.vs, cfg, "last")?;
        if is_best {
            self.state.best_fitness = Some(fitness);
            self.state.best_epoch = Some(epoch + 1);
            self.run.save_weights(&self.ema.vs, cfg, "best")?;
            if let Some(m) = &metrics {
                util::write_atomic(
                    &self.run.p("val_best.json"),
                    serde_json::to_string_pretty(m)?.as_bytes(),
                )?;
            }
        }
        self.run.write_checkpoint(&self.vs, &self.ema, &self.opt, &self.state)?;
        write_metrics(&self.run, &self.state.history)
    }

    fn summary(self, t0: Instant, interrupted: bool) -> TrainSummary {
        let st = &self.state;
        let best = st
            .best_epoch
            .and_then(|e| st.history.iter().find(|r| r.epoch == e))
            .and_then(|r| r.val);
        TrainSummary {
            out: self.run.0.clone(),
            epochs_done: st.epochs_done,
            epochs: self.cfg.train.epochs,
            best_epoch: st.best_epoch,
            best_fitness: st.best_fitness,
            best,
            parameters: self.parameters,
            optimizer: self.ropt,
            train_images: self.train_ds.len(),
            val_images: self.val_items.len(),
            train_images_per_sec: self.images_this_run as f64 / self.train_secs_this_run.max(1e-9),
            wall_secs: t0.elapsed().as_secs_f64(),
            interrupted,
        }
    }

    fn progress(&self, len: u64, what: &str) -> indicatif::ProgressBar {
        if self.opts.progress {
            util::progress(len, what)
        } else {
            indicatif::ProgressBar::hidden()
        }
    }
}
