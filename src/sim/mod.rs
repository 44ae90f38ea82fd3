//! Simulation: sector geometry, probe pose and actions, the sector slicer, the B-mode renderer.
mod geometry;
mod pose;
pub mod render;
mod slicer;

pub use geometry::*;
pub use pose::*;
pub use render::{Artifacts, RenderConfig, Renderer};
pub use slicer::*;
