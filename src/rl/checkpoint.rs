//! The checkpoint of a DQN training run: every piece of state that is not in a tensor file
//! (`state.toml`), beside the networks, Adam moments and replay that `DqnLearner::save` and
//! `ReplayBuffer::save` write. Folder rotation: `util::checkpoint`.
use super::config::RlConfig;
use super::curve::{Curve, ValPoint};
use super::obs::ObsBuilder;
use crate::anatomy::DeviationLevel;
use crate::sim::ProbePose;
use crate::util::{self, Rng};
use anyhow::{bail, Context, Result};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The non-tensor state of a checkpoint, written last. TOML, not JSON: its floats read back
/// bit-exact, which an exact resume needs.
pub(super) const STATE_FILE: &str = "state.toml";
/// Format tag of checkpoint states.
const CHECKPOINT_FORMAT: &str = "usview-rl-checkpoint/1";

/// A transition waiting for its n-step return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct Pending {
    pub obs: Vec<f32>,
    pub action: u8,
    pub reward: f64,
}

/// One environment's episode in progress, as saved in a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct EnvSnapshot {
    pub volume: usize,
    /// `[x, y, z, qi, qj, qk, qw]` exactly as held (no renormalisation on restore).
    pub pose: [f64; 7],
    pub t: usize,
    pub holds: usize,
    pub initial_level: DeviationLevel,
    pub rng_word_pos: String,
    pub obs: ObsBuilder,
    pub episode_return: f64,
    pub env_episode: usize,
    pub pending: Vec<Pending>,
    /// The beating heart's clock (absent for a still heart).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_s: Option<f64>,
    /// The simulated segmenter blind spot's thresholds of the episode (absent without one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub blind_px: Option<[f64; crate::anatomy::NUM_CLASSES]>,
}

/// Everything of a run that is not in a tensor file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct CheckpointState {
    pub format: String,
    pub config: RlConfig,
    pub step: usize,
    pub updates: usize,
    pub episodes: usize,
    pub rng_word_pos: String,
    pub envs: Vec<EnvSnapshot>,
    pub loss_sum: f64,
    pub loss_n: usize,
    pub best: Option<ValPoint>,
    pub curve: Curve,
}

impl CheckpointState {
    /// A state of `config` (the format tag filled in).
    pub(super) fn new(config: RlConfig) -> Self {
        Self {
            format: CHECKPOINT_FORMAT.into(),
            config,
            step: 0,
            updates: 0,
            episodes: 0,
            rng_word_pos: String::new(),
            envs: Vec::new(),
            loss_sum: 0.0,
            loss_n: 0,
            best: None,
            curve: Curve::default(),
        }
    }

    /// The checkpoint of the run in `out` (its folder and state), refused when its format or
    /// its config is not `cfg`'s.
    pub(super) fn read(out: &Path, cfg: &RlConfig) -> Result<(PathBuf, Self)> {
        let dir = util::checkpoint::find(out, STATE_FILE)
            .with_context(|| format!("--resume: no checkpoint in {}", out.display()))?;
        let path = dir.join(STATE_FILE);
        let st: Self = crate::util::load_toml(&path)?;
        if st.format != CHECKPOINT_FORMAT {
            bail!("checkpoint format {:?} is not {CHECKPOINT_FORMAT}", st.format);
        }
        if &st.config != cfg {
            bail!(
                "--resume: the config differs from the checkpoint's (see {}/config.toml)",
                out.display()
            );
        }
        Ok((dir, st))
    }

    /// Serialised into `dir` (the last file of a checkpoint).
    pub(super) fn write(&self, dir: &Path) -> Result<()> {
        let text = toml::to_string(self).context("serialising the checkpoint state")?;
        util::write_atomic(&dir.join(STATE_FILE), text.as_bytes())
    }
}

pub(super) fn pose_raw(p: &ProbePose) -> [f64; 7] {
    let t = p.world_from_probe.translation.vector;
    let q = p.world_from_probe.rotation.quaternion();
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
}

pub(super) fn pose_from_raw(a: [f64; 7]) -> ProbePose {
    let q = UnitQuaternion::new_unchecked(Quaternion::new(a[6], a[3], a[4], a[5]));
    ProbePose::new(Isometry3::from_parts(Translation3::new(a[0], a[1], a[2]), q))
}

pub(super) fn word_pos(rng: &Rng) -> String {
    rng.get_word_pos().to_string()
}

pub(super) fn set_word_pos(rng: &mut Rng, s: &str) -> Result<()> {
    rng.set_word_pos(
        s.parse::<u128>()
            .with_context(|| format!("bad RNG position {s:?} in checkpoint"))?,
    );
    Ok(())
}
