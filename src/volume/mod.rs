//! Label volumes: the volume type, NIfTI loading (MM-WHS), procedural phantoms, valve derivation and
//! the reference A4C pose.
pub mod cine;
pub mod cycle;
pub mod deform;
mod label_volume;
pub mod nifti;
pub mod phantom;
pub mod reference;
pub mod valves;

// The public surface: what other layers, tests and examples use, and the types their signatures
// name; everything else in the module is `pub(crate)` or narrower.
pub use self::nifti::{load_label_nifti, save_label_nifti};
pub use label_volume::{axis_aligned_affine, LabelVolume, VolumeError};
