//! The learning curves of a DQN training: one point per finished training episode and per
//! validation (written to `curve.json`, drawn by [`super::plot`]).
use crate::anatomy::DeviationLevel;
use serde::{Deserialize, Serialize};

/// One finished training episode (a point of the learning curve).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct EpisodePoint {
    /// Completion index.
    pub episode: usize,
    /// Transitions collected when it ended.
    pub step: usize,
    pub env: usize,
    pub volume: usize,
    #[serde(rename = "return")]
    pub episode_return: f64,
    pub success: bool,
    pub steps: usize,
    pub epsilon: f64,
    /// Mean TD loss of the updates since the previous episode ends (`None` before learning).
    pub loss: Option<f64>,
    pub initial_level: DeviationLevel,
    pub plane_error_deg: f64,
}

/// One validation (greedy policy, stop rule, validation seeds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValPoint {
    pub step: usize,
    pub success_rate: f64,
    pub mean_steps: f64,
    pub plane_error_deg: f64,
    pub mean_return: f64,
}

impl ValPoint {
    /// Selection score `success_rate - steps_weight * mean_steps`.
    pub fn score(&self, steps_weight: f64) -> f64 {
        self.success_rate - steps_weight * self.mean_steps
    }
}

/// The learning curves.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct Curve {
    pub episodes: Vec<EpisodePoint>,
    pub evals: Vec<ValPoint>,
}
