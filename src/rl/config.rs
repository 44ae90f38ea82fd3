//! The RL configuration (`configs/rl.toml`): the MDP, the Q-network, the Double-DQN
//! hyper-parameters and the training schedule. Unknown keys are rejected; omitted keys take the
//! defaults below. The resolved config travels with every run folder and checkpoint.

use crate::mdp::EnvConfig;
use crate::util::parse_seeds;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The Q-network: an MLP over the observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QNetConfig {
    /// Widths of the hidden layers (ReLU after each).
    pub hidden: Vec<i64>,
    /// Previous (state, action) pairs appended to the current state in the observation
    /// (0 = the paper's 7-value state only). See `ObsBuilder` (`src/rl/obs.rs`).
    pub history: usize,
    /// Dueling head (Wang et al. 2016): `Q = V + A - mean(A)` from a shared trunk.
    pub dueling: bool,
}

impl Default for QNetConfig {
    fn default() -> Self {
        Self {
            hidden: vec![128, 128],
            history: 0,
            dueling: false,
        }
    }
}

/// Double-DQN hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DqnConfig {
    /// Discount factor.
    pub gamma: f64,
    /// n-step returns: transitions carry `sum_k gamma^k r_k` over up to `n_step` steps and
    /// bootstrap with `gamma^m` (m <= n, shorter at episode ends). 1 = one-step Double DQN.
    pub n_step: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// When set, the learning rate decays linearly from `lr` to `lr_end` over `train.total_steps`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lr_end: Option<f64>,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Minibatch size.
    pub batch_size: usize,
    /// Replay capacity (transitions).
    pub replay_capacity: usize,
    /// Transitions collected before the first update.
    pub learning_starts: usize,
    /// Gradient updates per vector step of all environments (`num_envs` transitions).
    pub updates_per_step: usize,
    /// Hard target-network update every this many gradient updates (when `target_tau` is 0).
    pub target_update_every: usize,
    /// Soft (Polyak) target update `target <- tau online + (1 - tau) target` after every update;
    /// 0 = hard updates every `target_update_every`.
    pub target_tau: f64,
    /// Huber loss threshold (1 = smooth L1).
    pub huber_delta: f64,
    /// Gradient clipping: largest global L2 norm.
    pub grad_clip_norm: f64,
    /// Exploration: epsilon decays linearly from `eps_start` to `eps_end` over `eps_decay_steps`
    /// transitions, then stays.
    pub eps_start: f64,
    pub eps_end: f64,
    pub eps_decay_steps: usize,
}

impl Default for DqnConfig {
    fn default() -> Self {
        Self {
            gamma: 0.95,
            n_step: 1,
            lr: 5e-4,
            lr_end: None,
            adam_eps: 1e-8,
            batch_size: 128,
            replay_capacity: 200_000,
            learning_starts: 5_000,
            updates_per_step: 2,
            target_update_every: 1_000,
            target_tau: 0.0,
            huber_delta: 1.0,
            grad_clip_norm: 10.0,
            eps_start: 1.0,
            eps_end: 0.05,
            eps_decay_steps: 100_000,
        }
    }
}

/// Training schedule and bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Total environment transitions.
    pub total_steps: usize,
    /// Environments stepped together.
    pub num_envs: usize,
    /// Of those, how many start their episodes `phantom-like` (shifted window); the rest `apex`.
    pub phantom_like_envs: usize,
    /// Validate (greedy policy, stop rule) every this many transitions.
    pub eval_every: usize,
    /// Validation episodes (over the validation seeds, `apex` init).
    pub eval_episodes: usize,
    /// Write a checkpoint every this many transitions.
    pub checkpoint_every: usize,
    /// Log one `/rl/step` message every this many transitions.
    pub log_step_every: usize,
    /// Best-weights selection: the validation with the highest
    /// `success_rate - select_steps_weight * mean_steps` (0.001: one step is worth 0.1 % success).
    pub select_steps_weight: f64,
    /// Training starts only: the largest initial rotation (deg) instead of `env.init_max_deg`
    /// (validation and the agent's own starts keep `env`'s).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start_max_deg: Option<f64>,
    /// Training starts only: the fewest `c_in` entities an initial view shows, instead of
    /// `env.init_min_visible` (1 lets starts show a single chamber, as severe test starts do).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start_min_visible: Option<usize>,
    /// Training states only: a simulated segmenter blind spot (`{ min_px, max_px }`,
    /// [`crate::mdp::BlindSpot`]); validation sees the true views.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blind_spot: Option<crate::mdp::BlindSpot>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            total_steps: 400_000,
            num_envs: 16,
            phantom_like_envs: 0,
            eval_every: 25_000,
            eval_episodes: 100,
            checkpoint_every: 50_000,
            log_step_every: 50,
            select_steps_weight: 0.001,
            start_max_deg: None,
            start_min_visible: None,
            blind_spot: None,
        }
    }
}

/// The whole RL configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RlConfig {
    /// Seed of everything random (network init, exploration, replay sampling, episodes).
    pub seed: u64,
    /// Training phantoms (`A..B` or `A,B,C`).
    pub train_seeds: String,
    /// Validation phantoms (best-model selection; never the test seeds).
    pub val_seeds: String,
    pub env: EnvConfig,
    pub network: QNetConfig,
    pub dqn: DqnConfig,
    pub train: TrainConfig,
}

impl Default for RlConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            train_seeds: "1..12".into(),
            val_seeds: "101..105".into(),
            env: EnvConfig::default(),
            network: QNetConfig::default(),
            dqn: DqnConfig::default(),
            train: TrainConfig::default(),
        }
    }
}

impl RlConfig {
    /// The MDP of the training environments: `env`, with `train.start_*` overriding its starts.
    pub fn train_env(&self) -> EnvConfig {
        let mut env = self.env;
        if let Some(d) = self.train.start_max_deg {
            env.init_max_deg = d;
        }
        if let Some(n) = self.train.start_min_visible {
            env.init_min_visible = n;
        }
        env
    }

    /// Parse and validate TOML text; `path` names the source in errors.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self> {
        let cfg: RlConfig = crate::util::parse_toml(text, path)?;
        cfg.validate().with_context(|| format!("{}", path.display()))?;
        Ok(cfg)
    }

    /// Read and validate a config file.
    pub fn load(path: &Path) -> Result<Self> {
        Self::from_toml_str(&crate::util::read_text(path)?, path)
    }

    /// TOML text of the resolved config.
    pub fn to_toml_string(&self) -> Result<String> {
        toml::to_string(self).context("serialising the RL config")
    }

    pub fn train_seed_list(&self) -> Result<Vec<u64>> {
        parse_seeds(&self.train_seeds).context("train_seeds")
    }
    pub fn val_seed_list(&self) -> Result<Vec<u64>> {
        parse_seeds(&self.val_seeds).context("val_seeds")
    }

    /// Every value in range.
    pub fn validate(&self) -> Result<()> {
        self.env.validate()?;
        self.train_seed_list()?;
        self.val_seed_list()?;
        let n = &self.network;
        if n.hidden.is_empty() || n.hidden.iter().any(|&h| !(1..=4096).contains(&h)) {
            bail!("network.hidden: need 1+ layers of width 1..4096, got {:?}", n.hidden);
        }
        if n.history > 16 {
            bail!("network.history must be <= 16, got {}", n.history);
        }
        let d = &self.dqn;
        if !(d.gamma > 0.0 && d.gamma < 1.0) {
            bail!("dqn.gamma must be in (0, 1), got {}", d.gamma);
        }
        if !(1..=20).contains(&d.n_step) {
            bail!("dqn.n_step must be in 1..=20, got {}", d.n_step);
        }
        for (k, v) in [
            ("lr", d.lr),
            ("adam_eps", d.adam_eps),
            ("huber_delta", d.huber_delta),
            ("grad_clip_norm", d.grad_clip_norm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("dqn.{k} must be finite and > 0, got {v}");
            }
        }
        if let Some(e) = d.lr_end {
            if !(e.is_finite() && e >= 0.0) {
                bail!("dqn.lr_end must be finite and >= 0, got {e}");
            }
        }
        if d.batch_size == 0 || d.replay_capacity < d.batch_size {
            bail!(
                "dqn: need batch_size >= 1 and replay_capacity >= batch_size, got {} and {}",
                d.batch_size,
                d.replay_capacity
            );
        }
        if d.target_update_every == 0 {
            bail!("dqn.target_update_every must be >= 1");
        }
        if !(0.0..=1.0).contains(&d.target_tau) {
            bail!("dqn.target_tau must be in [0, 1], got {}", d.target_tau);
        }
        if !((0.0..=1.0).contains(&d.eps_start) && (0.0..=1.0).contains(&d.eps_end)) {
            bail!(
                "dqn.eps_start and eps_end must be in [0, 1], got {} and {}",
                d.eps_start,
                d.eps_end
            );
        }
        let t = &self.train;
        if t.num_envs == 0 || t.num_envs > 1024 {
            bail!("train.num_envs must be in 1..=1024, got {}", t.num_envs);
        }
        if let Some(b) = &t.blind_spot {
            b.validate().context("train.blind_spot")?;
        }
        self.train_env()
            .validate()
            .context("train.start_max_deg / start_min_visible")?;
        if t.phantom_like_envs > t.num_envs {
            bail!(
                "train.phantom_like_envs ({}) exceeds num_envs ({})",
                t.phantom_like_envs,
                t.num_envs
            );
        }
        if !(t.select_steps_weight.is_finite() && t.select_steps_weight >= 0.0) {
            bail!(
                "train.select_steps_weight must be finite and >= 0, got {}",
                t.select_steps_weight
            );
        }
        if t.eval_every == 0 || t.checkpoint_every == 0 || t.log_step_every == 0 {
            bail!("train.eval_every, checkpoint_every and log_step_every must be >= 1");
        }
        Ok(())
    }
}
