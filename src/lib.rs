//! usview: autonomous robotic acquisition of the apical four-chamber echocardiography view,
//! driven by anatomical priors (SRG-YOLO segmentation, Gaussian priors, Double DQN).
//!
//! `spec §N` in the documentation refers to section N of `docs/spec.md` (the method's
//! conventions, equations and deviations); `docs/design.md` has the architecture.
//!
//! Modules follow the pipeline: [`volume`] (label volumes, phantoms, reference pose) →
//! [`sim`] (probe, slicer, renderer) → [`anatomy`] (features, priors, reward) → [`logs`] (MCAP).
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
