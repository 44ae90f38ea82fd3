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

pub use self::nifti::{load_label_nifti, load_label_nifti_with, save_label_nifti, LoadOptions, NiftiLoadError};
pub use label_volume::*;
