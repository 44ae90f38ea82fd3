//! The Q-network: a small MLP from the observation to one Q-value per action, and [`QAgent`], the
//! network with its variables, greedy action selection and safetensors I/O checked against the
//! configuration (a mismatch names the tensor).

use super::config::QNetConfig;
use crate::sim::NUM_ACTIONS;
use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{nn, nn::Module, Device, Kind, Tensor};

/// MLP: `Linear -> ReLU` per hidden width, then a linear head with [`NUM_ACTIONS`] outputs.
/// Variables are `l0.weight`, `l0.bias`, ..., `head.weight`, `head.bias`; the dueling variant adds
/// `value.weight`, `value.bias` and combines `Q = V + A - mean_a(A)` with `A` from `head`.
#[derive(Debug)]
pub struct QNet {
    hidden: Vec<nn::Linear>,
    head: nn::Linear,
    value: Option<nn::Linear>,
}

impl QNet {
    pub fn new(p: &nn::Path, obs_dim: i64, cfg: &QNetConfig) -> Self {
        let mut hidden = Vec::with_capacity(cfg.hidden.len());
        let mut d = obs_dim;
        for (i, &h) in cfg.hidden.iter().enumerate() {
            hidden.push(nn::linear(p / format!("l{i}"), d, h, Default::default()));
            d = h;
        }
        let head = nn::linear(p / "head", d, NUM_ACTIONS as i64, Default::default());
        let value = cfg.dueling.then(|| nn::linear(p / "value", d, 1, Default::default()));
        Self { hidden, head, value }
    }
}

impl Module for QNet {
    /// # Shapes
    /// `obs: [batch, obs_dim]` (f32) -> `q: [batch, NUM_ACTIONS]`.
    fn forward(&self, obs: &Tensor) -> Tensor {
        let mut x = obs.shallow_clone();
        for l in &self.hidden {
            x = l.forward(&x).relu(); // [batch, h]
        }
        let a = self.head.forward(&x); // [batch, NUM_ACTIONS]
        match &self.value {
            Some(v) => v.forward(&x) + &a - a.mean_dim(-1, true, tch::Kind::Float), // [batch, NUM_ACTIONS]
            None => a,
        }
    }
}

/// A Q-network with its own variable store.
pub struct QAgent {
    pub vs: nn::VarStore,
    pub net: QNet,
    pub obs_dim: usize,
    pub config: QNetConfig,
}

impl QAgent {
    /// Fresh network (initialised from libtorch's global RNG: call `tch::manual_seed` first).
    pub fn new(obs_dim: usize, config: &QNetConfig) -> Self {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = QNet::new(&vs.root(), obs_dim as i64, config);
        Self {
            vs,
            net,
            obs_dim,
            config: config.clone(),
        }
    }

    /// Q-values of a batch of observations (row-major `[n, obs_dim]`), row-major `[n, 7]`.
    pub fn q_values(&self, obs: &[f32]) -> Result<Vec<f32>> {
        if obs.is_empty() || !obs.len().is_multiple_of(self.obs_dim) {
            bail!(
                "observation buffer of {} values is not a multiple of obs_dim {}",
                obs.len(),
                self.obs_dim
            );
        }
        let n = (obs.len() / self.obs_dim) as i64;
        let q = tch::no_grad(|| {
            self.net
                .forward(&Tensor::from_slice(obs).view([n, self.obs_dim as i64]))
        });
        Vec::<f32>::try_from(&q.flatten(0, -1)).context("reading Q-values")
    }

    /// Copy every variable from `other` (same configuration).
    pub fn copy_from(&mut self, other: &QAgent) -> Result<()> {
        self.vs.copy(&other.vs).context("copying Q-network variables")
    }

    /// Named variables, sorted by name.
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Write the variables as safetensors (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        save_tensors(&self.named_tensors(), path)
    }

    /// Load variables from safetensors written by [`QAgent::save`] for the same configuration;
    /// a missing, extra or mis-shaped tensor is an error naming it.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        // the header first: a damaged file gets a message naming the file and the cause
        crate::seg::read_header(path)?;
        let loaded = Tensor::read_safetensors(path).with_context(|| format!("reading {}", path.display()))?;
        let mine = self.vs.variables();
        for (name, _) in &loaded {
            if !mine.contains_key(name) {
                bail!(
                    "{}: unexpected tensor {name:?} (not in the configured Q-network)",
                    path.display()
                );
            }
        }
        for (name, var) in &mine {
            let Some((_, t)) = loaded.iter().find(|(n, _)| n == name) else {
                bail!("{}: tensor {name:?} missing", path.display());
            };
            if t.size() != var.size() {
                bail!(
                    "{}: tensor {name:?} has shape {:?}, the config needs {:?}",
                    path.display(),
                    t.size(),
                    var.size()
                );
            }
            let bad = t
                .to_kind(Kind::Float)
                .isfinite()
                .logical_not()
                .sum(Kind::Int64)
                .int64_value(&[]);
            if bad > 0 {
                bail!(
                    "{}: tensor {name:?} holds {bad} non-finite values (NaN or infinity): the weights are damaged",
                    path.display()
                );
            }
            let mut var = var.shallow_clone();
            tch::no_grad(|| var.f_copy_(&t.to_kind(Kind::Float))).with_context(|| format!("loading {name}"))?;
        }
        Ok(())
    }
}

/// Write named tensors as safetensors, atomically (temporary file, then rename).
pub(super) fn save_tensors(tensors: &[(String, Tensor)], path: &Path) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    Tensor::write_safetensors(tensors, &tmp).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Index of the largest value (first one on ties).
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] {
            best = i;
        }
    }
    best
}
