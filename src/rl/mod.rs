//! Double DQN for probe adjustment (paper Sec. II-C) over the label-slice MDP of
//! [`crate::mdp`]: the Q-network ([`QNet`], [`QAgent`]), the observation ([`ObsBuilder`]),
//! replay ([`ReplayBuffer`]), exploration ([`EpsilonSchedule`]), the Double-DQN maths
//! ([`double_dqn_target`], [`td_loss`], [`clip_grad_norm`], [`Adam`]) and learner
//! ([`DqnLearner`]), the trainer ([`train`]), the evaluator with its baselines ([`EvalSet`],
//! [`DqnPolicy`], [`RandomPolicy`], [`GreedyPolicy`]), the shipped agent files and priors fitted
//! from phantoms.
mod agent;
mod checkpoint;
mod config;
mod curve;
mod dqn;
mod eval;
mod explore;
mod obs;
mod plot;
mod priors;
mod qnet;
mod replay;
mod trainer;

pub use agent::{config_path_of, load_agent, resolve_weights, save_agent, AgentConfig, TrainedInfo, AGENT_FORMAT};
pub use config::{DqnConfig, QNetConfig, RlConfig, TrainConfig};
pub use curve::{Curve, EpisodePoint, ValPoint};
pub use dqn::{
    clip_grad_norm, double_dqn_target, n_step_return, polyak_update, td_loss, Adam, DqnLearner, UpdateStats,
};
pub use eval::{
    run_episode, stratified_levels, DqnPolicy, EpisodeOutcome, EvalSet, EvalSummary, GreedyPolicy, LevelSummary,
    Policy, RandomPolicy, StartFilter, StartMix, Stats, MAX_LEVEL_TRIES, PAPER_TRIAL_LEVELS,
};
pub use explore::EpsilonSchedule;
pub use obs::{obs_dim, ObsBuilder};
pub use plot::learning_curves;
pub use priors::{priors_from_phantoms, priors_from_volumes, StandardViews};
pub use qnet::{argmax, save_tensors, QAgent, QNet};
pub use replay::{Batch, ReplayBuffer};
pub use trainer::{train, TrainOptions, TrainSummary, VAL_SALT};
