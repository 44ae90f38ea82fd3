//! Double DQN for probe adjustment (paper Sec. II-C): Q-network, replay buffer, exploration, the
//! Double-DQN update, the trainer and the evaluator, over the label-slice MDP of [`crate::sim::env`].
mod priors;

pub use priors::{priors_from_phantoms, priors_from_volumes, StandardViews};
