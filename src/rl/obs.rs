//! The Q-network's observation: the 7-value state (spec §5), optionally followed by a short
//! history of the previous states and the actions taken from them.
//!
//! Layout for `history = H`: `[s_t, s_{t-1}, onehot(a_{t-1}), ..., s_{t-H}, onehot(a_{t-H})]`,
//! `7 + H * (7 + 7)` values, where the history counts *moves* only: a hold leaves the view — and
//! so the observation — unchanged. Then holding in an observation leads to the same observation,
//! as with the bare 7-value state, and the stop rule (K consecutive holds) fires at the first
//! hold the policy chooses. At the start of an episode the history holds copies of `s_0` with an
//! all-zero action (no move yet).

use super::config::QNetConfig;
use crate::anatomy::StateKind;
use crate::mdp::State;
use crate::sim::{Action, NUM_ACTIONS};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Action code of the history entries before the episode's first action (all-zero one-hot).
pub const NO_ACTION: u8 = u8::MAX;

/// Length of the observation for a history of `history` steps of the `state` kind.
pub fn obs_dim(history: usize, state: StateKind) -> usize {
    state.dim() + history * (state.dim() + NUM_ACTIONS)
}

/// Builds the observation of one episode as it unfolds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsBuilder {
    history: usize,
    /// The state's entries the network reads (the first `state.dim()` of the environment state).
    #[serde(default, skip_serializing_if = "StateKind::is_paper")]
    state: StateKind,
    current: Vec<f32>,
    /// Most recent first: `(s_{t-k}, a_{t-k})`, [`NO_ACTION`] before the first action.
    past: VecDeque<(Vec<f32>, u8)>,
}

impl ObsBuilder {
    pub fn new(network: &QNetConfig) -> Self {
        Self {
            history: network.history,
            state: network.state,
            current: vec![0.0; network.state.dim()],
            past: VecDeque::with_capacity(network.history + 1),
        }
    }

    pub fn dim(&self) -> usize {
        obs_dim(self.history, self.state)
    }

    fn read(&self, s: &State) -> Vec<f32> {
        s[..self.state.dim()].to_vec()
    }

    /// Start an episode in state `s0`.
    pub fn reset(&mut self, s0: State) {
        self.current = self.read(&s0);
        self.past.clear();
        for _ in 0..self.history {
            self.past.push_back((self.current.clone(), NO_ACTION));
        }
    }

    /// `action` was taken in the current state and led to `next` (a hold changes nothing).
    pub fn push(&mut self, action: Action, next: State) {
        if action.is_hold() {
            return;
        }
        let next = self.read(&next);
        if self.history > 0 {
            self.past.push_front((std::mem::replace(&mut self.current, next), action.0));
            self.past.truncate(self.history);
        } else {
            self.current = next;
        }
    }

    /// Write the observation into `out` (length [`ObsBuilder::dim`]).
    pub fn write(&self, out: &mut [f32]) {
        debug_assert_eq!(out.len(), self.dim());
        let d = self.current.len();
        out[..d].copy_from_slice(&self.current);
        let mut o = d;
        for (s, a) in &self.past {
            out[o..o + d].copy_from_slice(s);
            o += d;
            let onehot = &mut out[o..o + NUM_ACTIONS];
            onehot.fill(0.0);
            if (*a as usize) < NUM_ACTIONS {
                onehot[*a as usize] = 1.0;
            }
            o += NUM_ACTIONS;
        }
    }

    /// The observation as a new vector.
    pub fn to_vec(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.dim()];
        self.write(&mut v);
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mdp::STATE_DIM;

    fn net(history: usize, state: StateKind) -> QNetConfig {
        QNetConfig {
            history,
            state,
            ..QNetConfig::default()
        }
    }

    /// A full state whose paper part is `x` and whose position part is `10 + x`.
    fn s(x: f32) -> State {
        let mut v = [x + 10.0; STATE_DIM];
        v[..7].fill(x);
        v
    }

    #[test]
    fn history_layout() {
        let mut b = ObsBuilder::new(&net(2, StateKind::Paper));
        b.reset(s(0.0));
        assert_eq!(b.to_vec(), vec![0.0; obs_dim(2, StateKind::Paper)]);
        b.push(Action(3), s(1.0));
        b.push(Action(5), s(2.0));
        let o = b.to_vec();
        b.push(Action(6), s(2.0));
        assert_eq!(b.to_vec(), o, "a hold leaves the observation unchanged");
        assert_eq!(o.len(), 7 + 2 * 14);
        assert_eq!(&o[..7], &[2.0; 7]);
        assert_eq!(&o[7..14], &[1.0; 7]);
        assert_eq!(o[14 + 5], 1.0);
        assert_eq!(o[14..21].iter().sum::<f32>(), 1.0);
        assert_eq!(&o[21..28], &[0.0; 7]);
        assert_eq!(o[28 + 3], 1.0);
        let mut b0 = ObsBuilder::new(&net(0, StateKind::Paper));
        b0.reset(s(1.0));
        b0.push(Action(1), s(5.0));
        assert_eq!(b0.to_vec(), vec![5.0; 7]);
    }

    #[test]
    fn position_state_carries_the_whole_state() {
        let d = StateKind::Positions.dim();
        assert_eq!(d, STATE_DIM);
        let mut b = ObsBuilder::new(&net(1, StateKind::Positions));
        b.reset(s(0.0));
        b.push(Action(2), s(1.0));
        let o = b.to_vec();
        assert_eq!(o.len(), obs_dim(1, StateKind::Positions));
        assert_eq!(o.len(), d + d + NUM_ACTIONS);
        assert_eq!(&o[..d], &s(1.0));
        assert_eq!(&o[d..2 * d], &s(0.0));
        assert_eq!(o[2 * d + 2], 1.0);
    }

    #[test]
    fn paper_builder_serializes_as_before() {
        let mut b = ObsBuilder::new(&net(1, StateKind::Paper));
        b.reset(s(0.5));
        let json = serde_json::to_string(&b).unwrap();
        assert!(!json.contains("state"), "{json}");
        assert_eq!(serde_json::from_str::<ObsBuilder>(&json).unwrap(), b);
    }
}
