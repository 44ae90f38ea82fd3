//! Simulation: sector geometry, probe pose and actions, the sector slicer and the B-mode renderer.
//! The probe-adjustment MDP built on them is [`crate::mdp`].
mod geometry;
mod pose;
pub mod render;
mod slicer;

pub use geometry::*;
pub use pose::*;
pub use render::{Artifacts, RenderConfig, Renderer};
pub use slicer::*;
