//! usview: autonomous robotic acquisition of the apical four-chamber echocardiography view,
//! driven by anatomical priors (SRG-YOLO segmentation, Gaussian priors, Double DQN).
//!
//! `spec §N` in the documentation refers to section N of `docs/spec.md` (the method's
//! conventions, equations and deviations); `docs/design.md` has the architecture.
//!
//! Modules follow the pipeline: [`volume`] (label volumes, phantoms, reference pose) →
//! [`sim`] (probe, slicer, renderer) → [`anatomy`] (features, priors, reward) → [`logs`] (MCAP).
// The public surface has an edge (docs/design.md, "Architecture"): a `pub` item nobody outside
// the crate can reach, or a reachable type nobody can name, is a warning (an error under `make lint`).
#![warn(unreachable_pub, unnameable_types)]
pub mod acquire;
pub mod anatomy;
pub mod cli;
pub mod commands;
pub mod logs;
pub mod mdp;
pub mod rl;
pub mod seg;
pub mod sim;
pub mod util;
pub mod volume;
