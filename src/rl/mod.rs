//! Double DQN for probe adjustment (paper Sec. II-C) over the label-slice MDP of
//! [`crate::mdp`]: the Q-network ([`QNet`], [`QAgent`]), the observation (`ObsBuilder`),
//! replay (`ReplayBuffer`), exploration (`EpsilonSchedule`), the Double-DQN maths
//! ([`double_dqn_target`], `td_loss`, `clip_grad_norm`, `Adam`) and learner
//! (`DqnLearner`), the trainer ([`train`]), the evaluator with its baselines ([`EvalSet`],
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

// The public surface: what other layers, tests and examples use, and the types their signatures
// name; everything else in the module is `pub(crate)` or narrower.

// The agent: its files, configuration, Q-network and observation.
pub use agent::{load_agent, save_agent, AgentConfig, TrainedInfo};
pub use config::{DqnConfig, QNetConfig, RlConfig, TrainConfig};
pub use obs::obs_dim;
pub use qnet::{argmax, QAgent, QNet};

// Training: the Double-DQN target, the trainer and its validation points, priors from phantoms.
pub use curve::ValPoint;
pub use dqn::double_dqn_target;
pub use priors::{priors_from_phantoms, priors_from_volumes, StandardViews};
pub use trainer::{train, TrainOptions, TrainSummary};

// Evaluation: the evaluator, its policies and baselines, the summaries.
pub use eval::{
    stratified_levels, DqnPolicy, EpisodeOutcome, EvalSet, EvalSummary, GreedyPolicy, LevelSummary, Policy,
    RandomPolicy, StartFilter, StartMix, Stats, PAPER_TRIAL_LEVELS,
};
