//! Uniform experience replay: a ring buffer of transitions `(obs, action, reward, next_obs,
//! terminated, discount)` stored as flat arrays, sampled into reusable minibatch buffers.
//! Truncated transitions are stored as non-terminal, so their value is bootstrapped; `discount`
//! is `gamma^m` of an m-step transition.

use crate::util::Rng;
use anyhow::{bail, Context, Result};
use rand::RngExt;
use std::path::Path;
use tch::{Kind, Tensor};

/// The replay memory.
#[derive(Debug, Clone)]
pub(super) struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<i64>,
    reward: Vec<f32>,
    terminated: Vec<f32>,
    discount: Vec<f32>,
    /// Next slot to write.
    pos: usize,
    len: usize,
}

/// One sampled minibatch, row-major.
#[derive(Debug, Clone, Default)]
pub(super) struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub action: Vec<i64>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1 for terminal transitions (no bootstrap), else 0.
    pub terminated: Vec<f32>,
    /// Bootstrap discount `gamma^m`.
    pub discount: Vec<f32>,
}

impl ReplayBuffer {
    pub(super) fn new(capacity: usize, obs_dim: usize) -> Self {
        Self {
            capacity,
            obs_dim,
            obs: vec![0.0; capacity * obs_dim],
            next_obs: vec![0.0; capacity * obs_dim],
            action: vec![0; capacity],
            reward: vec![0.0; capacity],
            terminated: vec![0.0; capacity],
            discount: vec![0.0; capacity],
            pos: 0,
            len: 0,
        }
    }

    pub(super) fn len(&self) -> usize {
        self.len
    }

    /// Store one transition, overwriting the oldest when full.
    pub(super) fn push(
        &mut self,
        obs: &[f32],
        action: usize,
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
        discount: f32,
    ) {
        let d = self.obs_dim;
        let i = self.pos;
        self.obs[i * d..(i + 1) * d].copy_from_slice(obs);
        self.next_obs[i * d..(i + 1) * d].copy_from_slice(next_obs);
        self.action[i] = action as i64;
        self.reward[i] = reward;
        self.terminated[i] = if terminated { 1.0 } else { 0.0 };
        self.discount[i] = discount;
        self.pos = (self.pos + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Sample `size` transitions uniformly with replacement into `batch`.
    pub(super) fn sample_into(&self, size: usize, rng: &mut Rng, batch: &mut Batch) {
        let d = self.obs_dim;
        batch.size = size;
        batch.obs.resize(size * d, 0.0);
        batch.next_obs.resize(size * d, 0.0);
        batch.action.resize(size, 0);
        batch.reward.resize(size, 0.0);
        batch.terminated.resize(size, 0.0);
        batch.discount.resize(size, 0.0);
        for k in 0..size {
            let i = rng.random_range(0..self.len.max(1));
            batch.obs[k * d..(k + 1) * d].copy_from_slice(&self.obs[i * d..(i + 1) * d]);
            batch.next_obs[k * d..(k + 1) * d].copy_from_slice(&self.next_obs[i * d..(i + 1) * d]);
            batch.action[k] = self.action[i];
            batch.reward[k] = self.reward[i];
            batch.terminated[k] = self.terminated[i];
            batch.discount[k] = self.discount[i];
        }
    }

    /// Write the stored transitions (safetensors) for a checkpoint.
    pub(super) fn save(&self, path: &Path) -> Result<()> {
        let (n, d) = (self.len as i64, self.obs_dim as i64);
        // Ring order is kept as is; `pos` travels in the checkpoint state.
        let t = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).view(shape);
        let tensors = vec![
            ("obs".to_string(), t(&self.obs[..self.len * self.obs_dim], &[n, d])),
            (
                "next_obs".to_string(),
                t(&self.next_obs[..self.len * self.obs_dim], &[n, d]),
            ),
            ("action".to_string(), Tensor::from_slice(&self.action[..self.len])),
            ("reward".to_string(), t(&self.reward[..self.len], &[n])),
            ("terminated".to_string(), t(&self.terminated[..self.len], &[n])),
            ("discount".to_string(), t(&self.discount[..self.len], &[n])),
            ("pos".to_string(), Tensor::from_slice(&[self.pos as i64])),
        ];
        super::qnet::save_tensors(&tensors, path)
    }

    /// Read a buffer written by [`ReplayBuffer::save`] into this (empty) one.
    pub(super) fn load(&mut self, path: &Path) -> Result<()> {
        let loaded = Tensor::read_safetensors(path).with_context(|| format!("reading {}", path.display()))?;
        let get = |name: &str| {
            loaded
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, t)| t.shallow_clone())
                .with_context(|| format!("{}: tensor {name:?} missing", path.display()))
        };
        let obs = get("obs")?;
        let n = obs.size().first().copied().unwrap_or(0) as usize;
        if n > self.capacity || (n > 0 && obs.size() != [n as i64, self.obs_dim as i64]) {
            bail!(
                "{}: replay holds {:?} observations, this run needs at most [{}, {}]",
                path.display(),
                obs.size(),
                self.capacity,
                self.obs_dim
            );
        }
        let f32s = |t: Tensor| Vec::<f32>::try_from(&t.to_kind(Kind::Float).flatten(0, -1)).context("replay tensor");
        let (o, no) = (f32s(obs)?, f32s(get("next_obs")?)?);
        let a = Vec::<i64>::try_from(&get("action")?.to_kind(Kind::Int64)).context("replay actions")?;
        let (r, term, disc) = (
            f32s(get("reward")?)?,
            f32s(get("terminated")?)?,
            f32s(get("discount")?)?,
        );
        let pos = Vec::<i64>::try_from(&get("pos")?.to_kind(Kind::Int64)).context("replay pos")?;
        if no.len() != o.len() || a.len() != n || r.len() != n || term.len() != n || disc.len() != n {
            bail!("{}: replay tensors disagree in length", path.display());
        }
        self.obs[..o.len()].copy_from_slice(&o);
        self.next_obs[..no.len()].copy_from_slice(&no);
        self.action[..n].copy_from_slice(&a);
        self.reward[..n].copy_from_slice(&r);
        self.terminated[..n].copy_from_slice(&term);
        self.discount[..n].copy_from_slice(&disc);
        self.len = n;
        self.pos = pos
            .first()
            .map(|&p| p.max(0) as usize % self.capacity)
            .unwrap_or(n % self.capacity);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn ring_overwrites_oldest_and_samples_stored() {
        let mut rb = ReplayBuffer::new(3, 2);
        for k in 0..5 {
            let x = k as f32;
            rb.push(&[x, x], k, x, &[x + 1.0, x + 1.0], k == 4, 0.5);
        }
        assert_eq!(rb.len(), 3);
        let mut b = Batch::default();
        let mut rng = crate::util::rng(1, 0);
        rb.sample_into(64, &mut rng, &mut b);
        for k in 0..64 {
            let r = b.reward[k];
            assert!((2.0..=4.0).contains(&r), "only the last 3 transitions remain");
            assert_eq!(b.obs[2 * k], r);
            assert_eq!(b.next_obs[2 * k], r + 1.0);
            assert_eq!(b.action[k], r as i64);
            assert_eq!(b.terminated[k], if r == 4.0 { 1.0 } else { 0.0 });
            assert_eq!(b.discount[k], 0.5);
        }
    }
}
