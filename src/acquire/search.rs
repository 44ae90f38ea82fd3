//! Recovery when the heart leaves the image (`acquire --recover backtrack`): a loop-level search
//! on top of the agent, outside the paper's method.
//!
//! The failure it answers (docs/acquire.md, "Session 21"): from a severe start the segmenter misses
//! a sliver of a chamber, the agent's state says the wrong thing, its moves take the heart out of
//! the image and it then holds on an empty view until the stop rule. With `backtrack`, a hold on a
//! view where no chamber of `c_in` is perceived is not taken: the loop retraces its moves (each
//! undone by its inverse action) to the pose of the path where the most chambers were perceived,
//! forbids there the move that led away, and lets the agent choose again. At most
//! [`MAX_RECOVERIES`] per episode; every step counts towards the horizon `T`. The loop and
//! `replay --check` both decide through [`Search::choose`] and [`Search::commanded`], so a replay
//! reproduces every backtracking step from the logged frames.

use super::closed_loop::StopCheck;
use crate::anatomy::{RewardConfig, ViewFeatures};
use crate::sim::{Action, NUM_ACTIONS};

/// What the loop does when the agent would hold on a view without the heart (`--recover`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Recover {
    /// The paper's loop: the agent's decision stands.
    #[default]
    None,
    /// Retrace the path to its pose with the most perceived chambers and try another move there.
    Backtrack,
}

impl Recover {
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Backtrack => "backtrack",
        }
    }
}

/// Most recoveries in one episode.
pub const MAX_RECOVERIES: usize = 3;

/// One decision of the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Choice {
    pub action: Action,
    /// The agent's greedy hold was refused by [`StopCheck`].
    pub hold_vetoed: bool,
    /// The action undoes an earlier move (a recovery is under way).
    pub backtrack: bool,
}

/// The path of an episode and the recovery under way.
#[derive(Debug, Clone, Default)]
pub struct Search {
    mode: Recover,
    /// Chambers of `c_in` perceived at each pose of the path (index = moves taken to reach it).
    visible: Vec<usize>,
    /// Per pose of the path, the moves that once led from it to a lost view.
    tabu: Vec<[bool; NUM_ACTIONS]>,
    /// The moves of the path (`visible.len() == moves.len() + 1` once a pose is seen).
    moves: Vec<Action>,
    /// Inverse moves still to take, the next one last.
    undo: Vec<Action>,
    recoveries: usize,
}

impl Search {
    pub fn new(mode: Recover) -> Self {
        Self {
            mode,
            ..Self::default()
        }
    }

    /// Forget the path: a new episode starts.
    pub fn begin(&mut self) {
        *self = Self::new(self.mode);
    }

    /// Recoveries started in this episode.
    pub fn recoveries(&self) -> usize {
        self.recoveries
    }

    /// The action for a frame with these Q-values and `perceived` features: the greedy one among
    /// those neither `masked` (refused by the robot) nor forbidden here, through `stop_check`;
    /// while a recovery is under way, the next inverse move instead.
    pub fn choose(
        &mut self,
        stop_check: StopCheck,
        q: &[f32],
        masked: &[bool; NUM_ACTIONS],
        reward: &RewardConfig,
        perceived: &ViewFeatures,
    ) -> Choice {
        if self.mode == Recover::None {
            let (action, hold_vetoed) = stop_check.choose(q, masked, reward, perceived);
            return Choice {
                action,
                hold_vetoed,
                backtrack: false,
            };
        }
        if self.visible.len() == self.moves.len() {
            self.visible.push(perceived.n_visible_in());
            self.tabu.push([false; NUM_ACTIONS]);
        }
        if let Some(&action) = self.undo.last() {
            return Choice {
                action,
                hold_vetoed: false,
                backtrack: true,
            };
        }
        let here = self.visible.len() - 1;
        let mut allowed = *masked;
        for (m, t) in allowed.iter_mut().zip(&self.tabu[here]) {
            *m |= *t;
        }
        let (action, hold_vetoed) = stop_check.choose(q, &allowed, reward, perceived);
        if action.is_hold() && self.visible[here] == 0 && self.recoveries < MAX_RECOVERIES {
            // the first pose of the path with the most chambers in view
            let best = (0..here)
                .filter(|&i| self.visible[i] > 0)
                .max_by_key(|&i| (self.visible[i], usize::MAX - i));
            if let Some(target) = best {
                self.tabu[target][self.moves[target].0 as usize] = true;
                self.undo = self.moves[target..].iter().map(|a| a.inverse()).collect();
                self.recoveries += 1;
                if let Some(&action) = self.undo.last() {
                    return Choice {
                        action,
                        hold_vetoed,
                        backtrack: true,
                    };
                }
            }
        }
        Choice {
            action,
            hold_vetoed,
            backtrack: false,
        }
    }

    /// What became of the chosen action: the robot `refused` it or it moved (holds change nothing).
    pub fn commanded(&mut self, choice: Choice, refused: bool) {
        if self.mode == Recover::None || choice.action.is_hold() {
            return;
        }
        if choice.backtrack {
            if refused {
                // the way back is blocked: give up this recovery where the probe is
                self.undo.clear();
            } else {
                self.undo.pop();
                self.moves.pop();
                self.visible.pop();
                self.tabu.pop();
            }
        } else if !refused {
            self.moves.push(choice.action);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anatomy::{FeatureConfig, FeatureExtractor};
    use crate::sim::{SectorGeometry, HOLD};

    /// Features of a 64 x 64 view with `n` square chambers (RV, LV, ...) in it.
    fn view(n: usize) -> ViewFeatures {
        let g = SectorGeometry::with_size(64, 64);
        let ex = FeatureExtractor::new(&g, &FeatureConfig::default()).unwrap();
        let mut map = vec![0u8; 64 * 64];
        for c in 0..n {
            for i in 30..40 {
                for j in 0..8 {
                    map[i * 64 + 8 + c * 12 + j] = 1 + c as u8;
                }
            }
        }
        ex.from_class_map(&map).unwrap()
    }

    /// Q-values whose greedy action is `a`, then `b`.
    fn q(a: u8, b: u8) -> Vec<f32> {
        let mut q = vec![0.0; NUM_ACTIONS];
        q[a as usize] = 2.0;
        q[b as usize] = 1.0;
        q
    }

    #[test]
    fn backtracks_to_the_best_pose_and_forbids_the_move_that_lost_the_heart() {
        let r = RewardConfig::default();
        let none = [false; NUM_ACTIONS];
        let mut s = Search::new(Recover::Backtrack);
        let step = |s: &mut Search, n: usize, q: &[f32]| {
            let c = s.choose(StopCheck::None, q, &none, &r, &view(n));
            s.commanded(c, false);
            c
        };
        // two chambers, then one, then none: the agent moved a0, a0 and wants to hold
        assert_eq!(step(&mut s, 2, &q(0, 1)).action, Action(0));
        assert_eq!(step(&mut s, 1, &q(0, 1)).action, Action(0));
        let c = step(&mut s, 0, &q(HOLD.0, 2));
        assert!(c.backtrack && c.action == Action(1), "{c:?}");
        let c = step(&mut s, 1, &q(HOLD.0, 2));
        assert!(c.backtrack && c.action == Action(1), "{c:?}");
        assert_eq!(s.recoveries(), 1);
        // back at the start: a0 is forbidden there, the agent's second choice goes
        let c = step(&mut s, 2, &q(0, 3));
        assert_eq!(
            c,
            Choice {
                action: Action(3),
                hold_vetoed: false,
                backtrack: false
            }
        );
        // a hold on a view with chambers stands
        assert_eq!(step(&mut s, 2, &q(HOLD.0, 0)).action, HOLD);
        // without the option the same frames give the agent's own choices
        let mut p = Search::new(Recover::None);
        for n in [2, 1, 0] {
            p.choose(StopCheck::None, &q(0, 1), &none, &r, &view(n));
        }
        assert_eq!(
            p.choose(StopCheck::None, &q(HOLD.0, 1), &none, &r, &view(0)).action,
            HOLD
        );
    }

    #[test]
    fn an_empty_start_or_a_blocked_way_back_ends_the_recovery() {
        let r = RewardConfig::default();
        let none = [false; NUM_ACTIONS];
        // nothing seen anywhere on the path: nothing to return to, the hold stands
        let mut s = Search::new(Recover::Backtrack);
        let c = s.choose(StopCheck::None, &q(HOLD.0, 0), &none, &r, &view(0));
        assert_eq!(c.action, HOLD);
        assert!(!c.backtrack);
        // the robot refuses the way back: the recovery is dropped, the agent decides again
        let mut s = Search::new(Recover::Backtrack);
        let c = s.choose(StopCheck::None, &q(4, 0), &none, &r, &view(1));
        s.commanded(c, false);
        let c = s.choose(StopCheck::None, &q(HOLD.0, 0), &none, &r, &view(0));
        assert!(c.backtrack && c.action == Action(5));
        s.commanded(c, true);
        let c = s.choose(StopCheck::None, &q(2, 0), &none, &r, &view(0));
        assert_eq!(c.action, Action(2));
        assert!(!c.backtrack);
    }
}
