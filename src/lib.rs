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

/// The process allocator: mimalloc, also for libtorch's C++ (the `override` feature exports
/// `malloc`/`free`/`posix_memalign` from the binary, so every shared library resolves to it).
/// A forward pass allocates and frees a few hundred tensors and oneDNN scratchpads; glibc's
/// heap spent about a sixth of a 224-px bf16 frame on that (docs/benchmarks.md, session 29).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
