//! The reference A4C plane, the apical window and the reference probe pose (spec §6).
//!
//! Plane through the LV apex (the LV voxel farthest from the mitral annulus centre), the MV centre
//! and the TV centre. Apical window: on the LV long axis (MV centre → apex, extended),
//! `window_offset_mm` beyond the apex. Probe: origin at the window, `z_P` towards the MV centre,
//! `y_P` along the plane normal with the sign that puts the LV (mitral side) on the image right.

use super::LabelVolume;
use crate::anatomy::code;
use crate::sim::{ProbePose, SectorGeometry, Slicer};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceConfig {
    /// Distance of the apical window beyond the LV apex along the long axis (mm).
    pub window_offset_mm: f64,
    /// Rotate the probe within the A4C plane (about y_P) until the four chambers are centred in
    /// the sector (`phi_all = 0`). **Deviation** from spec §6 (z_P towards the MV centre): that
    /// pose puts the LV on the beam axis and the right heart off-centre (|phi_all| ~ 0.1-0.2 rad),
    /// so the reward, which penalises |phi_all|, would peak away from the reference pose.
    pub center_in_plane: bool,
}

impl Default for ReferenceConfig {
    fn default() -> Self {
        Self {
            window_offset_mm: 25.0,
            center_in_plane: true,
        }
    }
}

/// The reference A4C geometry of one volume (world mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceA4c {
    pub pose: ProbePose,
    pub apex: Point3<f64>,
    pub mv_center: Point3<f64>,
    pub tv_center: Point3<f64>,
    pub window: Point3<f64>,
    /// Unit normal of the reference plane (= `pose.normal()`).
    pub plane_normal: Vector3<f64>,
    /// Unit LV long axis, MV centre → apex.
    pub long_axis: Vector3<f64>,
    /// In-plane rotation applied to centre the chambers (rad, about y_P; 0 when disabled).
    pub centering_rad: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum ReferenceError {
    #[error("volume has no {0} voxels: cannot place the reference A4C plane")]
    Missing(&'static str),
    #[error("apex, MV centre and TV centre are collinear: the A4C plane is undefined")]
    Degenerate,
}

/// Compute the reference A4C plane and probe pose of a volume (valves must have been derived).
pub fn reference_a4c(vol: &LabelVolume, cfg: &ReferenceConfig) -> Result<ReferenceA4c, ReferenceError> {
    let mv = vol
        .centroid_world(code::MV)
        .ok_or(ReferenceError::Missing("MV (mitral valve)"))?;
    let tv = vol
        .centroid_world(code::TV)
        .ok_or(ReferenceError::Missing("TV (tricuspid valve)"))?;
    let apex = vol
        .voxels_world(code::LV)
        .into_iter()
        .max_by(|a, b| (a - mv).norm_squared().total_cmp(&(b - mv).norm_squared()))
        .ok_or(ReferenceError::Missing("LV"))?;
    let long_axis = (apex - mv).try_normalize(1e-9).ok_or(ReferenceError::Degenerate)?;
    let window = apex + long_axis * cfg.window_offset_mm;
    let n = (mv - apex)
        .cross(&(tv - apex))
        .try_normalize(1e-9)
        .ok_or(ReferenceError::Degenerate)?;
    let z = -long_axis;
    // x_P = y_P x z_P; choose the sign of y_P so the mitral side lies towards +x_P (image right).
    let mut y = n;
    if y.cross(&z).dot(&(mv - tv)) < 0.0 {
        y = -y;
    }
    let x = y.cross(&z).normalize();
    let mut pose = ProbePose::from_axes(window, x, z);
    let mut centering_rad = 0.0;
    if cfg.center_in_plane {
        let slicer = Slicer::new(SectorGeometry::with_size(128, 128));
        for _ in 0..6 {
            let Some(phi) = chamber_polar_angle(&slicer, vol, &pose) else {
                break;
            };
            if phi.abs() < 1e-4 {
                break;
            }
            // Rotating by +a about y_P turns the beam towards +x_P (image right).
            pose = pose.rotated(1, phi);
            centering_rad += phi;
        }
    }
    Ok(ReferenceA4c {
        pose,
        apex,
        mv_center: mv,
        tv_center: tv,
        window,
        plane_normal: y,
        long_axis,
        centering_rad,
    })
}

/// Mean polar angle of the LV, RV, LA and RA pixels of a label slice (None when none is seen).
fn chamber_polar_angle(slicer: &Slicer, vol: &LabelVolume, pose: &ProbePose) -> Option<f64> {
    let g = *slicer.geometry();
    let map = slicer.slice(vol, pose);
    let (mut n, mut sum) = (0usize, 0.0);
    for (idx, &c) in map.iter().enumerate() {
        if matches!(c, code::LV | code::RV | code::LA | code::RA) {
            n += 1;
            sum += g.polar_of_pixel(idx / g.width, idx % g.width).1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// Sign of the rotation about `x_P` that tilts the image plane anteriorly (towards the aorta):
/// +1 or -1, from the side of the plane the aorta lies on (+1 when the volume has no aorta).
pub fn anterior_tilt_sign(vol: &LabelVolume, pose: &ProbePose) -> f64 {
    let Some(ao) = vol.centroid_world(code::AO) else {
        return 1.0;
    };
    // Rotating by +a about x_P moves the deep part of the plane (+z_P) towards -y_P.
    let side = (ao - pose.origin()).dot(&pose.normal());
    if side < 0.0 {
        1.0
    } else {
        -1.0
    }
}
