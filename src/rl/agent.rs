//! The shipped agent: `NAME.safetensors` (the online Q-network) with `NAME.toml` beside it holding
//! everything needed to act — network shape, observation history, the MDP settings and the
//! anatomical priors the state is computed with — plus how it was trained. Loading checks the
//! tensors against the config.

use super::config::QNetConfig;
use super::obs::obs_dim;
use super::qnet::QAgent;
use crate::anatomy::Priors;
use crate::mdp::EnvConfig;
use crate::sim::NUM_ACTIONS;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Format tag of agent configs.
pub(super) const AGENT_FORMAT: &str = "usview-dqn/1";

/// How the weights were obtained (informative; not checked on load).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainedInfo {
    pub seed: u64,
    /// Transitions seen when these weights were saved.
    pub steps: usize,
    pub train_seeds: String,
    pub val_seeds: String,
    pub val_success_rate: Option<f64>,
    pub val_mean_steps: Option<f64>,
    pub tool_version: String,
}

/// The config saved beside the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    pub format: String,
    pub num_actions: usize,
    pub obs_dim: usize,
    pub network: QNetConfig,
    /// The MDP the agent was trained in (reward, step size, horizon, stop rule, image size).
    pub env: EnvConfig,
    /// Priors of the state's `s_position` (and of the reward).
    pub priors: Priors,
    #[serde(default)]
    pub trained: TrainedInfo,
}

impl AgentConfig {
    pub fn new(network: &QNetConfig, env: &EnvConfig, priors: &Priors, trained: TrainedInfo) -> Self {
        Self {
            format: AGENT_FORMAT.into(),
            num_actions: NUM_ACTIONS,
            obs_dim: obs_dim(network.history),
            network: network.clone(),
            env: *env,
            priors: priors.clone(),
            trained,
        }
    }

    fn check(&self, path: &Path) -> Result<()> {
        if !self.format.starts_with("usview-dqn/1") {
            bail!("{}: format {:?} is not {AGENT_FORMAT}", path.display(), self.format);
        }
        if self.num_actions != NUM_ACTIONS {
            bail!(
                "{}: num_actions = {}, this build has {NUM_ACTIONS}",
                path.display(),
                self.num_actions
            );
        }
        if self.obs_dim != obs_dim(self.network.history) {
            bail!(
                "{}: obs_dim = {} does not match network.history = {} ({} expected)",
                path.display(),
                self.obs_dim,
                self.network.history,
                obs_dim(self.network.history)
            );
        }
        self.env.validate().with_context(|| path.display().to_string())?;
        self.priors.validate().with_context(|| path.display().to_string())?;
        Ok(())
    }
}

/// `weights.safetensors` -> `weights.toml`.
pub(super) fn config_path_of(weights: &Path) -> PathBuf {
    weights.with_extension("toml")
}

/// Save weights and config atomically.
pub fn save_agent(agent: &QAgent, cfg: &AgentConfig, weights: &Path) -> Result<()> {
    agent.save(weights)?;
    let text = toml::to_string(cfg).context("serialising the agent config")?;
    crate::util::write_atomic(&config_path_of(weights), text.as_bytes())
}

/// Resolve `--weights`: a weights file (config beside it: same stem, `.toml` or `.json`) or a run
/// folder (its `best.safetensors`).
pub(super) fn resolve_weights(path: &Path) -> Result<(PathBuf, PathBuf)> {
    let weights = if path.is_dir() {
        path.join("best.safetensors")
    } else {
        path.to_path_buf()
    };
    if !weights.is_file() {
        bail!("no weights at {}", weights.display());
    }
    let toml = weights.with_extension("toml");
    let json = weights.with_extension("json");
    let cfg = if toml.is_file() {
        toml
    } else if json.is_file() {
        json
    } else {
        bail!(
            "{}: no config beside it ({} or {})",
            weights.display(),
            toml.display(),
            json.display()
        );
    };
    Ok((weights, cfg))
}

/// Load an agent (weights + config) from a weights file or a run folder.
pub fn load_agent(path: &Path) -> Result<(QAgent, AgentConfig)> {
    let (weights, cfg_path) = resolve_weights(path)?;
    let text = crate::util::read_text(&cfg_path)?;
    let cfg: AgentConfig = if cfg_path.extension().is_some_and(|e| e == "json") {
        serde_json::from_str(&text).with_context(|| format!("parsing {}", cfg_path.display()))?
    } else {
        crate::util::parse_toml(&text, &cfg_path)?
    };
    cfg.check(&cfg_path)?;
    let mut agent = QAgent::new(cfg.obs_dim, &cfg.network);
    agent.load(&weights)?;
    Ok((agent, cfg))
}
