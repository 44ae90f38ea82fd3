//! Simulation: sector geometry, probe pose and actions, the sector slicer and the B-mode renderer.
//! The probe-adjustment MDP built on them is [`crate::mdp`].
mod geometry;
mod pose;
pub mod render;
mod slicer;

// The public surface: what other layers, tests and examples use, and the types their signatures
// name; everything else in the module is `pub(crate)` or narrower.
pub use geometry::{GeometryError, SectorGeometry};
pub use pose::{Action, ProbePose, HOLD, NUM_ACTIONS};
pub use render::{Artifacts, RenderConfig, Renderer};
pub use slicer::Slicer;
