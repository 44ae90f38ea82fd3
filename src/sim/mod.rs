//! Simulation: sector geometry, probe pose and actions, the sector slicer, the B-mode renderer,
//! the probe-adjustment MDP ([`mod@env`]).
pub mod env;
mod geometry;
mod pose;
pub mod render;
mod slicer;

pub use env::{EnvConfig, EpisodeMode, InitMode, ProbeEnv, StepResult, VecEnv};
pub use geometry::*;
pub use pose::*;
pub use render::{Artifacts, RenderConfig, Renderer};
pub use slicer::*;
