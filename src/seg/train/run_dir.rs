//! The run folder: paths, weights beside their config, and the exact checkpoint of a run.
use super::config::SegTrainConfig;
use super::records::EpochRecord;
use crate::seg::ema::ModelEma;
use crate::seg::optim::SegOptimizer;
use crate::seg::weights::save_atomic;
use crate::util;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::Tensor;

/// The file a checkpoint writes last: its presence marks the folder complete.
pub(super) const STATE_FILE: &str = "state.json";

/// `checkpoint/state.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub(super) struct CheckpointState {
    /// Epochs completed (the next epoch to run, 0-based).
    pub epochs_done: usize,
    pub ema_updates: u64,
    pub optimizer_steps: u64,
    /// Global iteration of the last optimizer step (Ultralytics `last_opt_step`), -1 before any.
    pub last_opt_step: i64,
    pub best_fitness: Option<f64>,
    pub best_epoch: Option<usize>,
    pub history: Vec<EpochRecord>,
}

impl CheckpointState {
    /// The state of a run before its first epoch.
    pub(super) fn fresh() -> Self {
        Self {
            last_opt_step: -1,
            ..Self::default()
        }
    }
}

/// A run folder and the paths in it.
pub(super) struct RunDir(pub PathBuf);

impl RunDir {
    pub(super) fn p(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }

    /// The complete checkpoint of the run, if it has one (`util::checkpoint::find`).
    pub(super) fn checkpoint(&self) -> Option<PathBuf> {
        util::checkpoint::find(&self.0, STATE_FILE)
    }

    /// Writes weights + the config beside them (`<stem>.safetensors`, `<stem>.toml`).
    pub(super) fn save_weights(&self, vs: &VarStore, cfg: &SegTrainConfig, stem: &str) -> Result<()> {
        save_atomic(vs, &self.p(&format!("{stem}.safetensors")))?;
        util::write_atomic(&self.p(&format!("{stem}.toml")), cfg.to_toml().as_bytes())
    }

    /// Writes a new `checkpoint/` (training weights, EMA, optimizer state, `state.json` last)
    /// through `util::checkpoint::write`, so a crash leaves the previous one whole.
    pub(super) fn write_checkpoint(
        &self,
        vs: &VarStore,
        ema: &ModelEma,
        opt: &SegOptimizer,
        state: &CheckpointState,
    ) -> Result<()> {
        util::checkpoint::write(&self.0, |dir| {
            vs.save(dir.join("model.safetensors"))
                .context("writing checkpoint/model.safetensors")?;
            ema.vs
                .save(dir.join("ema.safetensors"))
                .context("writing checkpoint/ema.safetensors")?;
            save_tensors(&opt.state(), &dir.join("optim.safetensors"))?;
            std::fs::write(dir.join(STATE_FILE), serde_json::to_string_pretty(state)?)
                .context("writing checkpoint/state.json")
        })
    }
}

fn save_tensors(named: &[(String, Tensor)], path: &Path) -> Result<()> {
    Tensor::write_safetensors(named, path).with_context(|| format!("writing {}", path.display()))
}

pub(super) fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    Ok(Tensor::read_safetensors(path)
        .with_context(|| format!("reading {}", path.display()))?
        .into_iter()
        .collect())
}
