//! Anatomy: entities and label codes, features of a view, Gaussian priors, and the reward.
mod entities;
mod features;
mod priors;
mod reward;

// The public surface: what other layers, tests and examples use, and the types their signatures
// name; everything else in the module is `pub(crate)` or narrower.
pub use entities::{a4c, class_rgb, code, to_class_map, Entity, NUM_CLASSES};
pub use features::{
    EntityFeatures, FeatureConfig, FeatureError, FeatureExtractor, MaskRef, PairFeatures, ViewFeatures,
};
pub use priors::{FeatureFit, FitOptions, FitReport, Gaussian, PairTable, Priors, PriorsError, Provenance, RatioTable};
pub use reward::{
    reward, state, state_with_s_position, DeviationLevel, ExWeights, RewardConfig, RewardConfigError, RewardTerms,
    STATE_DIM,
};
