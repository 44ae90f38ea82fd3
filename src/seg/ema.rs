//! Exponential moving average of the model's weights (Ultralytics `ModelEMA`): after every
//! optimizer step `v = d v + (1 - d) w` over all float state, batch-norm statistics included, with
//! `d = decay (1 - exp(-updates / tau))` so that early updates follow the model closely.
use super::config::SegModelConfig;
use super::model::YoloSeg;
use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// The EMA decay after `updates` optimizer steps.
pub(super) fn ema_decay(decay: f64, tau: f64, updates: u64) -> f64 {
    decay * (1.0 - (-(updates as f64) / tau).exp())
}

/// An EMA copy of a model: its own VarStore and [`YoloSeg`], used for validation and saved as the
/// run's weights.
pub(super) struct ModelEma {
    pub vs: VarStore,
    pub model: YoloSeg,
    /// Optimizer steps averaged so far.
    pub updates: u64,
    pub decay: f64,
    pub tau: f64,
    /// `(ema variable, source variable)` pairs of the float state.
    pairs: Vec<(Tensor, Tensor)>,
}

impl std::fmt::Debug for ModelEma {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelEma")
            .field("updates", &self.updates)
            .field("decay", &self.decay)
            .field("tau", &self.tau)
            .finish()
    }
}

impl ModelEma {
    /// A copy of the model in `src` (same config, same device), starting from its current values.
    pub(super) fn new(src: &VarStore, cfg: &SegModelConfig, decay: f64, tau: f64) -> Result<Self, tch::TchError> {
        let mut vs = VarStore::new(src.device());
        let model = YoloSeg::new(&vs.root(), cfg);
        vs.copy(src)?;
        vs.freeze();
        let src_vars = src.variables();
        let mut pairs = Vec::new();
        for (name, t) in vs.variables() {
            if let Some(s) = src_vars.get(&name) {
                if matches!(t.kind(), Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16) {
                    pairs.push((t, s.shallow_clone()));
                }
            }
        }
        Ok(Self {
            vs,
            model,
            updates: 0,
            decay,
            tau,
            pairs,
        })
    }

    /// One EMA step towards the source model's current values.
    pub(super) fn update(&mut self) {
        self.updates += 1;
        let d = ema_decay(self.decay, self.tau, self.updates);
        tch::no_grad(|| {
            for (e, s) in &mut self.pairs {
                let _ = e.g_mul_scalar_(d).g_add_(&(s.detach() * (1.0 - d)));
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decay_ramps_up() {
        assert_eq!(ema_decay(0.9999, 2000.0, 0), 0.0);
        assert!((ema_decay(0.9999, 2000.0, 2000) - 0.9999 * (1.0 - (-1.0f64).exp())).abs() < 1e-12);
        assert!(ema_decay(0.9999, 2000.0, 1_000_000) > 0.9998);
    }

    #[test]
    fn ema_follows_the_source() {
        let cfg = SegModelConfig::n(2).with_imgsz(64);
        let src = VarStore::new(tch::Device::Cpu);
        let _m = YoloSeg::new(&src.root(), &cfg);
        let mut ema = ModelEma::new(&src, &cfg, 0.9999, 1.0).unwrap();
        let name = "model.0.conv.weight";
        let w = src.variables()[name].shallow_clone();
        let before = ema.vs.variables()[name].copy();
        tch::no_grad(|| {
            let _ = w.shallow_clone().g_add_scalar_(1.0);
        });
        ema.update();
        let d = ema_decay(0.9999, 1.0, 1);
        let got = ema.vs.variables()[name].copy();
        let want = &before * d + (&before + 1.0) * (1.0 - d);
        assert!((got - want).abs().max().double_value(&[]) < 1e-6);
    }
}
