//! The Q-network's observation: the 7-value state (spec §5), optionally followed by a short
//! history of the previous states and the actions taken from them.
//!
//! Layout for `history = H`: `[s_t, s_{t-1}, onehot(a_{t-1}), ..., s_{t-H}, onehot(a_{t-H})]`,
//! `7 + H * (7 + 7)` values, where the history counts *moves* only: a hold leaves the view — and
//! so the observation — unchanged. Then holding in an observation leads to the same observation,
//! as with the bare 7-value state, and the stop rule (K consecutive holds) fires at the first
//! hold the policy chooses. At the start of an episode the history holds copies of `s_0` with an
//! all-zero action (no move yet).

use crate::mdp::{State, STATE_DIM};
use crate::sim::{Action, NUM_ACTIONS};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Action code of the history entries before the episode's first action (all-zero one-hot).
pub(super) const NO_ACTION: u8 = u8::MAX;

/// Length of the observation for a history of `history` steps.
pub fn obs_dim(history: usize) -> usize {
    STATE_DIM + history * (STATE_DIM + NUM_ACTIONS)
}

/// Builds the observation of one episode as it unfolds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct ObsBuilder {
    history: usize,
    current: State,
    /// Most recent first: `(s_{t-k}, a_{t-k})`, [`NO_ACTION`] before the first action.
    past: VecDeque<(State, u8)>,
}

impl ObsBuilder {
    pub(super) fn new(history: usize) -> Self {
        Self {
            history,
            current: [0.0; STATE_DIM],
            past: VecDeque::with_capacity(history + 1),
        }
    }

    pub(super) fn dim(&self) -> usize {
        obs_dim(self.history)
    }

    /// Start an episode in state `s0`.
    pub(super) fn reset(&mut self, s0: State) {
        self.current = s0;
        self.past.clear();
        for _ in 0..self.history {
            self.past.push_back((s0, NO_ACTION));
        }
    }

    /// `action` was taken in the current state and led to `next` (a hold changes nothing).
    pub(super) fn push(&mut self, action: Action, next: State) {
        if action.is_hold() {
            return;
        }
        if self.history > 0 {
            self.past.push_front((self.current, action.0));
            self.past.truncate(self.history);
        }
        self.current = next;
    }

    /// Write the observation into `out` (length [`ObsBuilder::dim`]).
    pub(super) fn write(&self, out: &mut [f32]) {
        debug_assert_eq!(out.len(), self.dim());
        out[..STATE_DIM].copy_from_slice(&self.current);
        let mut o = STATE_DIM;
        for (s, a) in &self.past {
            out[o..o + STATE_DIM].copy_from_slice(s);
            o += STATE_DIM;
            let onehot = &mut out[o..o + NUM_ACTIONS];
            onehot.fill(0.0);
            if (*a as usize) < NUM_ACTIONS {
                onehot[*a as usize] = 1.0;
            }
            o += NUM_ACTIONS;
        }
    }

    /// The observation as a new vector.
    #[cfg(test)]
    pub(super) fn to_vec(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.dim()];
        self.write(&mut v);
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn history_layout() {
        let s = |x: f32| [x; STATE_DIM];
        let mut b = ObsBuilder::new(2);
        b.reset(s(0.0));
        assert_eq!(b.to_vec(), vec![0.0; obs_dim(2)]);
        b.push(Action(3), s(1.0));
        b.push(Action(5), s(2.0));
        let o = b.to_vec();
        b.push(Action(6), s(2.0));
        assert_eq!(b.to_vec(), o, "a hold leaves the observation unchanged");
        assert_eq!(&o[..7], &s(2.0));
        assert_eq!(&o[7..14], &s(1.0));
        assert_eq!(o[14 + 5], 1.0);
        assert_eq!(o[14..21].iter().sum::<f32>(), 1.0);
        assert_eq!(&o[21..28], &s(0.0));
        assert_eq!(o[28 + 3], 1.0);
        let mut b0 = ObsBuilder::new(0);
        b0.reset(s(1.0));
        b0.push(Action(1), s(5.0));
        assert_eq!(b0.to_vec(), s(5.0).to_vec());
    }
}
