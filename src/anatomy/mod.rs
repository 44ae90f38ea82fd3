//! Anatomy: entities and label codes, features of a view, Gaussian priors, and the reward.
mod entities;
mod features;
mod priors;
mod reward;

pub use entities::*;
pub use features::*;
pub use priors::*;
pub use reward::*;
