//! Sector slicer (SPEC Sec. 2): the nearest-neighbour label slice of a volume under a probe pose.
//!
//! The voxel coordinate of a pixel is affine in (row, col), so a row is sliced by stepping a
//! fixed-point voxel coordinate along the row: three integer adds, three shifts and one bounds test
//! per pixel, over the precomputed sector span of the row only.

use super::{ProbePose, SectorGeometry};
use crate::volume::LabelVolume;
use nalgebra::{Point3, Vector3};

const FRAC_BITS: u32 = 16;
const ONE: f64 = (1u64 << FRAC_BITS) as f64;

/// A slicer bound to one image geometry: holds the row spans so slicing allocates nothing.
#[derive(Debug, Clone)]
pub struct Slicer {
    geom: SectorGeometry,
    spans: Vec<(usize, usize)>,
}

impl Slicer {
    pub fn new(geom: SectorGeometry) -> Self {
        Self { spans: geom.row_spans(), geom }
    }
    pub fn geometry(&self) -> &SectorGeometry {
        &self.geom
    }
    pub fn spans(&self) -> &[(usize, usize)] {
        &self.spans
    }

    /// Label slice, row-major `H x W`, written into `out` (0 outside the sector and the volume).
    pub fn slice_into(&self, vol: &LabelVolume, pose: &ProbePose, out: &mut [u8]) {
        let g = &self.geom;
        assert_eq!(out.len(), g.height * g.width, "output buffer size");
        // voxel = voxel_from_world * world_from_probe * (x, 0, z)
        let m = vol.voxel_from_world * pose.world_from_probe.to_homogeneous();
        let o = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        let ex = Vector3::new(m[(0, 0)], m[(1, 0)], m[(2, 0)]);
        let ez = Vector3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]);
        let step = ex * g.sx_mm();
        let step_fx = [0, 1, 2].map(|a| (step[a] * ONE).round() as i64);
        let [nx, ny, nz] = vol.dims.map(|d| d as u64);
        let data = &vol.data[..];
        let (sx, sxy) = (vol.dims[0], vol.dims[0] * vol.dims[1]);
        for (i, &(j0, j1)) in self.spans.iter().enumerate() {
            let row = &mut out[i * g.width..(i + 1) * g.width];
            row[..j0].fill(0);
            row[j1.max(j0)..].fill(0);
            if j1 <= j0 {
                continue;
            }
            // +0.5 turns the floor of the shift into round-to-nearest.
            let start = o + ez * g.z_of_row(i as f64) + ex * g.x_of_col(j0 as f64) + Vector3::repeat(0.5);
            let mut v = [0, 1, 2].map(|a| (start[a] * ONE).floor() as i64);
            for px in &mut row[j0..j1] {
                let (a, b, c) = ((v[0] >> FRAC_BITS) as u64, (v[1] >> FRAC_BITS) as u64, (v[2] >> FRAC_BITS) as u64);
                *px = if a < nx && b < ny && c < nz {
                    // SAFETY-free indexing: bounds established just above.
                    data[a as usize + sx * b as usize + sxy * c as usize]
                } else {
                    0
                };
                v[0] += step_fx[0];
                v[1] += step_fx[1];
                v[2] += step_fx[2];
            }
        }
    }

    /// Allocating convenience wrapper around [`Slicer::slice_into`].
    pub fn slice(&self, vol: &LabelVolume, pose: &ProbePose) -> Vec<u8> {
        let mut out = vec![0u8; self.geom.height * self.geom.width];
        self.slice_into(vol, pose, &mut out);
        out
    }

    /// World point of a pixel centre under `pose`.
    pub fn pixel_world(&self, pose: &ProbePose, row: usize, col: usize) -> Point3<f64> {
        let (x, z) = self.geom.pixel_to_probe(row, col);
        pose.world_from_probe * Point3::new(x, 0.0, z)
    }
}

/// The straightforward per-pixel reference (float maths per pixel); the fast path is tested
/// against it.
pub fn slice_reference(vol: &LabelVolume, pose: &ProbePose, geom: &SectorGeometry) -> Vec<u8> {
    let mut out = vec![0u8; geom.height * geom.width];
    for i in 0..geom.height {
        for j in 0..geom.width {
            let (x, z) = geom.pixel_to_probe(i, j);
            if geom.inside_probe(x, z) {
                out[i * geom.width + j] = vol.sample_world(&(pose.world_from_probe * Point3::new(x, 0.0, z)));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::axis_aligned_affine;
    use nalgebra::{Matrix4, Rotation3};

    fn noise_volume() -> LabelVolume {
        let dims = [40, 50, 60];
        let mut s = 12345u64;
        let data = (0..dims[0] * dims[1] * dims[2])
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 59) as u8
            })
            .collect();
        let rot = Rotation3::from_euler_angles(0.3, -0.2, 0.5).to_homogeneous();
        let aff: Matrix4<f64> = rot * axis_aligned_affine([1.7, 1.3, 2.1], [-30.0, -40.0, -10.0]);
        LabelVolume::new(dims, data, aff).unwrap()
    }

    #[test]
    fn fast_slice_matches_reference() {
        let vol = noise_volume();
        let g = SectorGeometry { height: 96, width: 80, depth_mm: 120.0, half_angle_deg: 40.0 };
        let s = Slicer::new(g);
        let pose = ProbePose::from_axes(
            Point3::new(-5.0, 3.0, -12.0),
            Vector3::new(0.8, 0.6, 0.0),
            Vector3::new(-0.36, 0.48, 0.8),
        );
        let fast = s.slice(&vol, &pose);
        let slow = slice_reference(&vol, &pose, &g);
        let differ = fast.iter().zip(&slow).filter(|(a, b)| a != b).count();
        // Fixed-point rounding may flip a pixel lying within ~1e-4 voxel of a voxel boundary.
        assert!(differ * 1000 <= fast.len(), "{differ} of {} pixels differ", fast.len());
        assert!(fast.iter().any(|&c| c != 0));
    }
}
