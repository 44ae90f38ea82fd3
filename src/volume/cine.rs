//! A beating phantom's cine: its label volume at phases of the cardiac cycle
//! ([`super::cycle`]), generated once and looked up by phase.
use super::phantom::{generate_cine, PhantomConfig};
use super::LabelVolume;

/// Phases of the cine a beating simulation precomputes per phantom (one every 1/12 of a beat, 69 ms
/// at 72 bpm; about 1 s of generation per phase and phantom at 1 mm on one core).
pub const CINE_PHASES: usize = 12;

/// A beating phantom: its label volume at `N` phases of the resting cycle (`k / N`), all in one
/// grid; [`Cine::at`] gives the nearest phase.
#[derive(Debug, Clone, PartialEq)]
pub struct Cine {
    pub phases: Vec<LabelVolume>,
}

impl Cine {
    /// The `n` phases of phantom `seed` (generated in parallel; phase 0 is the still phantom).
    pub fn of_phantom(seed: u64, cfg: &PhantomConfig, n: usize) -> Cine {
        Cine {
            phases: generate_cine(seed, cfg, n),
        }
    }

    /// The volume of the phase nearest to `psi` (resting cycle).
    pub fn at(&self, psi: f64) -> &LabelVolume {
        let n = self.phases.len();
        let k = (psi.rem_euclid(1.0) * n as f64).round() as usize % n;
        &self.phases[k]
    }
}
