//! The training optimizer as Ultralytics builds it: SGD (Nesterov) or AdamW over three parameter
//! groups — biases (no decay), weights (decay), batch-norm weights (no decay) — with PyTorch's
//! update rules, gradient-norm clipping, and a state that can be saved and restored exactly.
//!
//! Written here rather than taken from `tch::nn::Optimizer` because the libtorch optimizer's state
//! (moments, step counts) cannot be saved from Rust, and `--resume` must continue exactly.
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use tch::{Kind, Tensor};

/// Which optimizer (Ultralytics `optimizer`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerChoice {
    /// Ultralytics' rule: SGD (lr 0.01, momentum 0.9) above 10,000 iterations, else AdamW with
    /// `lr = round(0.002 * 5 / (4 + nc), 6)`, momentum (beta1) 0.9, and no bias warmup.
    Auto,
    /// SGD with Nesterov momentum.
    Sgd,
    /// AdamW, `betas = (momentum, 0.999)`, eps 1e-8.
    Adamw,
}

/// The optimizer Ultralytics' `auto` rule picks: `(kind, lr, momentum)`.
/// `iterations = ceil(num_images / max(batch, nominal_batch)) * epochs`.
pub(super) fn auto_optimizer(iterations: usize, num_classes: usize) -> (OptimizerChoice, f64, f64) {
    if iterations > 10_000 {
        (OptimizerChoice::Sgd, 0.01, 0.9)
    } else {
        let lr_fit = (0.002 * 5.0 / (4.0 + num_classes as f64) * 1e6).round() / 1e6;
        (OptimizerChoice::Adamw, lr_fit, 0.9)
    }
}

/// Parameter groups in Ultralytics' order (group 0 is the one warmed up from `warmup_bias_lr`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ParamGroup {
    /// Every parameter whose name contains `bias`: no weight decay.
    Bias = 0,
    /// Conv / linear weights: weight decay.
    Weight = 1,
    /// Batch-norm weights: no weight decay.
    NormWeight = 2,
}

impl ParamGroup {
    pub const ALL: [ParamGroup; 3] = [ParamGroup::Bias, ParamGroup::Weight, ParamGroup::NormWeight];

    /// Group of a parameter from its VarStore name (Ultralytics: `"bias" in fullname`, then
    /// `isinstance(module, BatchNorm)`; usview's batch norms are the `bn` children of `Conv`).
    pub fn of(name: &str) -> Self {
        if name.contains("bias") {
            ParamGroup::Bias
        } else if name.ends_with("bn.weight") {
            ParamGroup::NormWeight
        } else {
            ParamGroup::Weight
        }
    }
}

struct Param {
    name: String,
    tensor: Tensor,
    group: ParamGroup,
    step: i64,
    /// SGD momentum buffer or AdamW first moment (undefined until the first step).
    m: Option<Tensor>,
    /// AdamW second moment.
    v: Option<Tensor>,
}

/// SGD-Nesterov / AdamW over named trainable variables, per-group learning rate and weight decay.
pub struct SegOptimizer {
    kind: OptimizerChoice,
    params: Vec<Param>,
    lr: [f64; 3],
    weight_decay: [f64; 3],
    /// SGD momentum or AdamW beta1.
    momentum: f64,
    beta2: f64,
    eps: f64,
}

impl std::fmt::Debug for SegOptimizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SegOptimizer")
            .field("kind", &self.kind)
            .field("params", &self.params.len())
            .field("lr", &self.lr)
            .field("weight_decay", &self.weight_decay)
            .field("momentum", &self.momentum)
            .finish()
    }
}

impl SegOptimizer {
    /// Optimizer over the trainable variables of `vars` (name → tensor; frozen ones are skipped),
    /// `kind` SGD or AdamW (resolve `Auto` with `auto_optimizer` first), decay on the weight group.
    ///
    /// # Panics
    /// If `kind` is `Auto`.
    pub fn new(vars: &HashMap<String, Tensor>, kind: OptimizerChoice, lr: f64, momentum: f64, decay: f64) -> Self {
        assert!(kind != OptimizerChoice::Auto, "resolve OptimizerChoice::Auto first");
        let mut names: Vec<&String> = vars.keys().filter(|n| vars[*n].requires_grad()).collect();
        names.sort();
        let params = names
            .into_iter()
            .map(|n| Param {
                name: n.clone(),
                tensor: vars[n].shallow_clone(),
                group: ParamGroup::of(n),
                step: 0,
                m: None,
                v: None,
            })
            .collect();
        Self {
            kind,
            params,
            lr: [lr; 3],
            weight_decay: [0.0, decay, 0.0],
            momentum,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    pub fn kind(&self) -> OptimizerChoice {
        self.kind
    }

    pub fn lr(&self, group: ParamGroup) -> f64 {
        self.lr[group as usize]
    }

    pub fn set_lr(&mut self, group: ParamGroup, lr: f64) {
        self.lr[group as usize] = lr;
    }

    pub fn momentum(&self) -> f64 {
        self.momentum
    }

    /// SGD momentum or AdamW beta1 (all groups).
    pub fn set_momentum(&mut self, momentum: f64) {
        self.momentum = momentum;
    }

    /// Number of parameters per group.
    pub fn group_sizes(&self) -> [usize; 3] {
        let mut n = [0; 3];
        for p in &self.params {
            n[p.group as usize] += 1;
        }
        n
    }

    /// Sets every gradient to zero.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.tensor.zero_grad();
        }
    }

    /// `torch.nn.utils.clip_grad_norm_(params, max_norm)`: scales all gradients by
    /// `min(1, max_norm / (total_norm + 1e-6))`; returns the total L2 norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self
                .params
                .iter()
                .map(|p| p.tensor.grad())
                .filter(Tensor::defined)
                .collect();
            if grads.is_empty() {
                return 0.0;
            }
            let norms: Vec<Tensor> = grads.iter().map(|g| g.to_kind(Kind::Float).norm()).collect();
            let total = Tensor::stack(&norms, 0).norm().double_value(&[]);
            let coef = (max_norm / (total + 1e-6)).min(1.0);
            if coef < 1.0 {
                for mut g in grads {
                    let _ = g.g_mul_scalar_(coef);
                }
            }
            total
        })
    }

    /// One update of every parameter that has a gradient (PyTorch's SGD / AdamW, single-tensor form).
    pub fn step(&mut self) {
        let (kind, mom, beta2, eps) = (self.kind, self.momentum, self.beta2, self.eps);
        tch::no_grad(|| {
            for p in &mut self.params {
                let grad = p.tensor.grad();
                if !grad.defined() {
                    continue;
                }
                let lr = self.lr[p.group as usize];
                let wd = self.weight_decay[p.group as usize];
                p.step += 1;
                match kind {
                    OptimizerChoice::Sgd => {
                        let d_p = if wd != 0.0 {
                            &grad + &p.tensor * wd
                        } else {
                            grad.shallow_clone()
                        };
                        let buf = match p.m.take() {
                            None => d_p.detach().copy(),
                            Some(mut b) => {
                                let _ = b.g_mul_scalar_(mom).g_add_(&d_p);
                                b
                            }
                        };
                        let update = &d_p + &buf * mom; // Nesterov
                        let _ = p.tensor.g_add_(&(update * -lr));
                        p.m = Some(buf);
                    }
                    OptimizerChoice::Adamw | OptimizerChoice::Auto => {
                        if wd != 0.0 {
                            let _ = p.tensor.g_mul_scalar_(1.0 - lr * wd);
                        }
                        let mut m = p.m.take().unwrap_or_else(|| p.tensor.zeros_like());
                        let mut v = p.v.take().unwrap_or_else(|| p.tensor.zeros_like());
                        let _ = m.lerp_(&grad, 1.0 - mom);
                        let _ = v.g_mul_scalar_(beta2).g_add_(&(&grad * &grad * (1.0 - beta2)));
                        let bc1 = 1.0 - mom.powi(p.step as i32);
                        let bc2 = 1.0 - beta2.powi(p.step as i32);
                        let denom = v.sqrt() / bc2.sqrt() + eps;
                        let _ = p.tensor.g_add_(&(&m / denom * (-lr / bc1)));
                        p.m = Some(m);
                        p.v = Some(v);
                    }
                }
            }
        })
    }

    /// The optimizer state as named tensors (`<param>.m`, `<param>.v`, `<param>.step`, and the
    /// gradients accumulated since the last step as `<param>.grad`) for a checkpoint;
    /// hyper-parameters are not included (they follow from the config and schedule).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for p in &self.params {
            out.push((format!("{}.step", p.name), Tensor::from_slice(&[p.step])));
            let g = p.tensor.grad();
            if g.defined() {
                out.push((format!("{}.grad", p.name), g.detach().copy()));
            }
            if let Some(m) = &p.m {
                out.push((format!("{}.m", p.name), m.shallow_clone()));
            }
            if let Some(v) = &p.v {
                out.push((format!("{}.v", p.name), v.shallow_clone()));
            }
        }
        out
    }

    /// Restores a [`state`](Self::state); a parameter missing from `state` is an error naming it.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<(), OptimStateError> {
        for p in &mut self.params {
            let step = state
                .get(&format!("{}.step", p.name))
                .ok_or_else(|| OptimStateError::Missing(p.name.clone()))?;
            p.step = step.int64_value(&[0]);
            let device = p.tensor.device();
            let load = |key: String| -> Result<Option<Tensor>, OptimStateError> {
                match state.get(&key) {
                    None => Ok(None),
                    Some(t) if t.size() == p.tensor.size() => Ok(Some(t.to_device(device).to_kind(p.tensor.kind()))),
                    Some(t) => Err(OptimStateError::Shape {
                        key,
                        got: t.size(),
                        expected: p.tensor.size(),
                    }),
                }
            };
            p.m = load(format!("{}.m", p.name))?;
            p.v = load(format!("{}.v", p.name))?;
            if let Some(g) = load(format!("{}.grad", p.name))? {
                if !p.tensor.grad().defined() {
                    (&p.tensor * 0.0).sum(Kind::Float).backward(); // creates a zero gradient
                }
                tch::no_grad(|| p.tensor.grad().copy_(&g));
            }
        }
        Ok(())
    }
}

/// An optimiser state that does not fit the parameters it is loaded into.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OptimStateError {
    #[error("no state for {0}")]
    Missing(String),
    #[error("{key} has shape {got:?}, the parameter {expected:?}")]
    Shape {
        key: String,
        got: Vec<i64>,
        expected: Vec<i64>,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    fn param(values: &[f32]) -> (HashMap<String, Tensor>, Tensor) {
        let t = Tensor::from_slice(values).set_requires_grad(true);
        let mut vars = HashMap::new();
        vars.insert("layer.weight".to_string(), t.shallow_clone());
        (vars, t)
    }

    #[test]
    fn groups_follow_ultralytics() {
        assert_eq!(ParamGroup::of("model.0.bn.bias"), ParamGroup::Bias);
        assert_eq!(ParamGroup::of("model.23.cv2.0.2.bias"), ParamGroup::Bias);
        assert_eq!(ParamGroup::of("model.0.bn.weight"), ParamGroup::NormWeight);
        assert_eq!(ParamGroup::of("model.0.conv.weight"), ParamGroup::Weight);
    }

    #[test]
    fn auto_rule() {
        assert_eq!(auto_optimizer(70, 7), (OptimizerChoice::Adamw, 0.000909, 0.9));
        assert_eq!(auto_optimizer(20_000, 7).0, OptimizerChoice::Sgd);
    }

    /// AdamW against PyTorch's rule written out for two steps (lr 0.1, wd 0.01, betas 0.9/0.999).
    #[test]
    fn adamw_matches_pytorch_rule() {
        let (vars, t) = param(&[1.0, -2.0]);
        let mut opt = SegOptimizer::new(&vars, OptimizerChoice::Adamw, 0.1, 0.9, 0.01);
        let mut want = [1.0f64, -2.0];
        let (mut m, mut v) = ([0.0f64; 2], [0.0f64; 2]);
        for step in 1..=2 {
            opt.zero_grad();
            (&t * &t).sum(Kind::Float).backward(); // grad = 2 p
            opt.step();
            for i in 0..2 {
                let g = 2.0 * want[i];
                want[i] *= 1.0 - 0.1 * 0.01;
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.999 * v[i] + 0.001 * g * g;
                let denom = (v[i] / (1.0 - 0.999f64.powi(step))).sqrt() + 1e-8;
                want[i] -= 0.1 / (1.0 - 0.9f64.powi(step)) * m[i] / denom;
            }
        }
        let got: Vec<f32> = t.detach().try_into().unwrap();
        for (g, w) in got.iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-5, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn sgd_nesterov_matches_pytorch_rule() {
        let (vars, t) = param(&[1.0]);
        let mut opt = SegOptimizer::new(&vars, OptimizerChoice::Sgd, 0.1, 0.9, 0.0);
        let (mut p, mut buf) = (1.0f64, 0.0f64);
        for step in 0..3 {
            opt.zero_grad();
            (&t * &t).sum(Kind::Float).backward();
            opt.step();
            let g = 2.0 * p;
            buf = if step == 0 { g } else { 0.9 * buf + g };
            p -= 0.1 * (g + 0.9 * buf);
        }
        assert!((t.double_value(&[0]) - p).abs() < 1e-6);
    }

    #[test]
    fn clipping_and_state_round_trip() {
        let (vars, t) = param(&[30.0, 40.0]);
        let mut opt = SegOptimizer::new(&vars, OptimizerChoice::Adamw, 0.01, 0.9, 0.0);
        (&t * 1.0).sum(Kind::Float).backward();
        let _ = t
            .grad()
            .g_mul_scalar_(0.0)
            .g_add_(&Tensor::from_slice(&[30.0f32, 40.0]));
        let total = opt.clip_grad_norm(10.0);
        assert!((total - 50.0).abs() < 1e-4);
        assert!((t.grad().norm().double_value(&[]) - 10.0).abs() < 1e-3);
        opt.step();
        let state: HashMap<String, Tensor> = opt.state().into_iter().collect();
        let (vars2, _) = param(&[0.0, 0.0]);
        let mut opt2 = SegOptimizer::new(&vars2, OptimizerChoice::Adamw, 0.01, 0.9, 0.0);
        opt2.load_state(&state).unwrap();
        let state2: HashMap<String, Tensor> = opt2.state().into_iter().collect();
        assert!(state2["layer.weight.m"].equal(&state["layer.weight.m"]));
        assert_eq!(state2["layer.weight.step"].int64_value(&[0]), 1);
        assert!(opt2.load_state(&HashMap::new()).is_err());
    }
}
