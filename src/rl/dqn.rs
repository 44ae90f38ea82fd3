//! The Double-DQN update (van Hasselt et al. 2016) as small pure functions — the target, the Huber
//! TD loss, global-norm gradient clipping, Adam — and [`DqnLearner`], which owns the online and
//! target networks and applies one update to a minibatch.

use super::config::DqnConfig;
use super::qnet::{save_tensors, QAgent};
use super::replay::Batch;
use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{nn::Module, Kind, Reduction, Tensor};

/// Double-DQN target `y = r + gamma (1 - terminated) Q_target(s', argmax_a Q_online(s', a))`.
///
/// `gamma` is per transition: `gamma^m` for an m-step transition whose `r` is the discounted
/// sum of its m rewards (`gamma` itself for one-step transitions).
///
/// # Shapes
/// `q_next_online, q_next_target: [batch, actions]`, `reward, terminated, gamma: [batch]` (f32,
/// `terminated` 1 or 0) -> `[batch]`. Truncated transitions have `terminated = 0`: they bootstrap.
pub fn double_dqn_target(
    q_next_online: &Tensor,
    q_next_target: &Tensor,
    reward: &Tensor,
    terminated: &Tensor,
    gamma: &Tensor,
) -> Tensor {
    let a_star = q_next_online.argmax(-1, true); // [batch, 1]
    let q_eval = q_next_target.gather(1, &a_star, false).squeeze_dim(1); // [batch]
    let not_done = terminated.ones_like() - terminated;
    reward + not_done * q_eval * gamma
}

/// The m-step return `sum_{k<m} gamma^k r_k` of `rewards` and its bootstrap discount `gamma^m`.
pub(super) fn n_step_return(rewards: &[f64], gamma: f64) -> (f64, f64) {
    let mut ret = 0.0;
    let mut g = 1.0;
    for r in rewards {
        ret += g * r;
        g *= gamma;
    }
    (ret, g)
}

/// Huber TD loss, mean over the batch: `0.5 x^2` for `|x| <= delta`, else `delta (|x| - 0.5 delta)`.
pub(super) fn td_loss(q_taken: &Tensor, target: &Tensor, delta: f64) -> Tensor {
    q_taken.huber_loss(target, Reduction::Mean, delta)
}

/// Scale the gradients of `params` so that their global L2 norm is at most `max_norm`; returns
/// the norm before clipping.
pub(super) fn clip_grad_norm(params: &[Tensor], max_norm: f64) -> f64 {
    tch::no_grad(|| {
        let norms: Vec<Tensor> = params
            .iter()
            .map(|p| p.grad())
            .filter(|g| g.defined())
            .map(|g| g.norm())
            .collect();
        if norms.is_empty() {
            return 0.0;
        }
        let total = Tensor::stack(&norms, 0).norm().double_value(&[]);
        let coef = max_norm / (total + 1e-6);
        if coef < 1.0 {
            for p in params {
                let mut g = p.grad();
                if g.defined() {
                    let _ = g.g_mul_scalar_(coef);
                }
            }
        }
        total
    })
}

/// Adam (Kingma & Ba) with its moments held here, so a checkpoint can save and restore them and
/// a resumed run continues exactly.
#[derive(Debug)]
pub(super) struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: i64,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    pub(super) fn new(params: &[Tensor], lr: f64, eps: f64) -> Self {
        let zeros = |p: &Tensor| p.zeros_like();
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
            step: 0,
            m: params.iter().map(zeros).collect(),
            v: params.iter().map(zeros).collect(),
        }
    }

    /// One update of `params` (same order as at construction) from their gradients.
    pub(super) fn update(&mut self, params: &[Tensor]) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for ((p, m), v) in params.iter().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(self.beta1);
                let _ = m.g_add_(&(&g * (1.0 - self.beta1)));
                let _ = v.g_mul_scalar_(self.beta2);
                let _ = v.g_add_(&(&g * &g * (1.0 - self.beta2)));
                let denom = (v.sqrt() / bc2.sqrt()) + self.eps;
                let mut p = p.shallow_clone();
                let _ = p.g_sub_(&(m.shallow_clone() / denom * (self.lr / bc1)));
            }
        });
    }

    /// Moments as named tensors (`m.<i>`, `v.<i>`) for a checkpoint.
    pub(super) fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.push((format!("m.{i}"), m.shallow_clone()));
            out.push((format!("v.{i}"), v.shallow_clone()));
        }
        out.push(("step".into(), Tensor::from_slice(&[self.step])));
        out
    }

    /// Restore moments saved by [`Adam::named_tensors`].
    pub(super) fn load(&mut self, path: &Path) -> Result<()> {
        let loaded = Tensor::read_safetensors(path).with_context(|| format!("reading {}", path.display()))?;
        let get = |name: &str| {
            loaded
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, t)| t.shallow_clone())
                .with_context(|| format!("{}: tensor {name:?} missing", path.display()))
        };
        for i in 0..self.m.len() {
            for (key, dst) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let t = get(&format!("{key}.{i}"))?;
                if t.size() != dst.size() {
                    bail!(
                        "{}: {key}.{i} has shape {:?}, expected {:?}",
                        path.display(),
                        t.size(),
                        dst.size()
                    );
                }
                tch::no_grad(|| dst.f_copy_(&t)).with_context(|| format!("loading {key}.{i}"))?;
            }
        }
        self.step = get("step")?.int64_value(&[0]);
        Ok(())
    }
}

/// `target <- tau online + (1 - tau) target`, variable by variable.
pub(super) fn polyak_update(target: &QAgent, online: &QAgent, tau: f64) {
    let src = online.vs.variables();
    tch::no_grad(|| {
        for (name, t) in target.vs.variables() {
            if let Some(s) = src.get(&name) {
                let mut t = t;
                let _ = t.g_mul_scalar_(1.0 - tau);
                let _ = t.g_add_(&(s * tau));
            }
        }
    });
}

/// Online and target Q-networks, the optimiser and the update counter.
pub(super) struct DqnLearner {
    pub online: QAgent,
    pub target: QAgent,
    pub adam: Adam,
    pub cfg: DqnConfig,
    pub updates: usize,
    params: Vec<Tensor>,
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct UpdateStats {
    pub loss: f64,
    pub grad_norm: f64,
    pub mean_q: f64,
}

impl DqnLearner {
    pub(super) fn new(online: QAgent, mut target: QAgent, cfg: &DqnConfig) -> Result<Self> {
        target.copy_from(&online)?;
        // Adam and the checkpoint keep the variables in name order.
        let params: Vec<Tensor> = online.named_tensors().into_iter().map(|(_, t)| t).collect();
        let adam = Adam::new(&params, cfg.lr, cfg.adam_eps);
        Ok(Self {
            online,
            target,
            adam,
            cfg: cfg.clone(),
            updates: 0,
            params,
        })
    }

    /// One gradient step on `batch`; hard-copies the online network into the target every
    /// `target_update_every` updates.
    pub(super) fn update(&mut self, batch: &Batch) -> Result<UpdateStats> {
        let (b, d) = (batch.size as i64, self.online.obs_dim as i64);
        let obs = Tensor::from_slice(&batch.obs).view([b, d]);
        let next_obs = Tensor::from_slice(&batch.next_obs).view([b, d]);
        let action = Tensor::from_slice(&batch.action).view([b, 1]);
        let reward = Tensor::from_slice(&batch.reward);
        let terminated = Tensor::from_slice(&batch.terminated);
        let discount = Tensor::from_slice(&batch.discount);
        let target = tch::no_grad(|| {
            let q_next_online = self.online.net.forward(&next_obs);
            let q_next_target = self.target.net.forward(&next_obs);
            double_dqn_target(&q_next_online, &q_next_target, &reward, &terminated, &discount)
        });
        let q = self.online.net.forward(&obs); // [b, 7]
        let q_taken = q.gather(1, &action, false).squeeze_dim(1); // [b]
        let loss = td_loss(&q_taken, &target, self.cfg.huber_delta);
        for p in &mut self.params {
            p.zero_grad();
        }
        loss.backward();
        let grad_norm = clip_grad_norm(&self.params, self.cfg.grad_clip_norm);
        self.adam.update(&self.params);
        self.updates += 1;
        if self.cfg.target_tau > 0.0 {
            polyak_update(&self.target, &self.online, self.cfg.target_tau);
        } else if self.updates.is_multiple_of(self.cfg.target_update_every) {
            self.target.copy_from(&self.online)?;
        }
        let loss = loss.double_value(&[]);
        let mean_q = q_taken.mean(Kind::Float).double_value(&[]);
        if !loss.is_finite() {
            bail!("TD loss is {loss} after {} updates: training diverged", self.updates);
        }
        Ok(UpdateStats {
            loss,
            grad_norm,
            mean_q,
        })
    }

    /// Save the online and target networks and the optimiser state under `dir`.
    pub(super) fn save(&self, dir: &Path) -> Result<()> {
        self.online.save(&dir.join("online.safetensors"))?;
        self.target.save(&dir.join("target.safetensors"))?;
        save_tensors(&self.adam.named_tensors(), &dir.join("adam.safetensors"))
    }

    /// Restore what [`DqnLearner::save`] wrote.
    pub(super) fn load(&mut self, dir: &Path, updates: usize) -> Result<()> {
        self.online.load(&dir.join("online.safetensors"))?;
        self.target.load(&dir.join("target.safetensors"))?;
        self.adam.load(&dir.join("adam.safetensors"))?;
        self.updates = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn double_dqn_target_uses_online_argmax_and_target_value() {
        // online prefers action 2 in row 0 and action 0 in row 1; the target's own max differs.
        let q_online = Tensor::from_slice(&[0.1f32, 0.5, 0.9, 3.0, 1.0, 2.0]).view([2, 3]);
        let q_target = Tensor::from_slice(&[10.0f32, 20.0, 1.0, 4.0, 100.0, 5.0]).view([2, 3]);
        let reward = Tensor::from_slice(&[1.0f32, -0.5]);
        let g = Tensor::from_slice(&[0.9f32, 0.9]);
        let y = double_dqn_target(&q_online, &q_target, &reward, &Tensor::from_slice(&[0.0f32, 0.0]), &g);
        let y: Vec<f32> = Vec::try_from(&y).unwrap();
        assert!((y[0] - (1.0 + 0.9 * 1.0)).abs() < 1e-6, "{y:?}");
        assert!((y[1] - (-0.5 + 0.9 * 4.0)).abs() < 1e-6, "{y:?}");
        // terminal transitions do not bootstrap
        let y = double_dqn_target(&q_online, &q_target, &reward, &Tensor::from_slice(&[1.0f32, 0.0]), &g);
        let y: Vec<f32> = Vec::try_from(&y).unwrap();
        assert!((y[0] - 1.0).abs() < 1e-6 && (y[1] - 3.1).abs() < 1e-6, "{y:?}");
    }

    #[test]
    fn n_step_return_discounts() {
        let (r, g) = n_step_return(&[1.0, 2.0, 4.0], 0.5);
        assert_eq!((r, g), (1.0 + 1.0 + 1.0, 0.125));
        assert_eq!(n_step_return(&[], 0.9), (0.0, 1.0));
    }

    #[test]
    fn huber_loss_is_quadratic_then_linear() {
        let q = Tensor::from_slice(&[0.0f32, 0.0]);
        let y = Tensor::from_slice(&[0.5f32, 3.0]);
        let l = td_loss(&q, &y, 1.0).double_value(&[]);
        // (0.5 * 0.25 + 1 * (3 - 0.5)) / 2
        assert!((l - (0.125 + 2.5) / 2.0).abs() < 1e-6, "{l}");
    }

    #[test]
    fn adam_matches_closed_form_first_step_and_clipping_bounds_norm() {
        // first Adam step moves each coordinate by lr * sign(g) (bias-corrected m / sqrt(v))
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let loss = (&p * Tensor::from_slice(&[3.0f32, -0.5])).sum(Kind::Float);
        loss.backward();
        let mut adam = Adam::new(std::slice::from_ref(&p), 0.1, 1e-8);
        adam.update(std::slice::from_ref(&p));
        let v: Vec<f32> = Vec::try_from(&p.detach()).unwrap();
        assert!((v[0] - 0.9).abs() < 1e-5 && (v[1] - (-1.9)).abs() < 1e-5, "{v:?}");
        // clipping: gradient (3, -0.5) has norm ~3.04; clip to 1
        let n = clip_grad_norm(std::slice::from_ref(&p), 1.0);
        assert!((n - (9.25f64).sqrt()).abs() < 1e-4);
        let g: Vec<f32> = Vec::try_from(&p.grad()).unwrap();
        let gn = (g[0] * g[0] + g[1] * g[1]).sqrt();
        assert!((gn - 1.0).abs() < 1e-4, "{g:?}");
    }
}
