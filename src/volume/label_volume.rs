//! A 3D label volume in compact `u8` codes with its voxel <-> world affine (millimetres).

use nalgebra::{Matrix4, Point3, Vector3};

/// A label volume. Voxel `(i, j, k)` is stored at `i + nx * (j + ny * k)`; voxel centres sit at
/// integer voxel coordinates (NIfTI convention).
#[derive(Clone, Debug, PartialEq)]
pub struct LabelVolume {
    /// `[nx, ny, nz]`.
    pub dims: [usize; 3],
    /// Compact label codes (`anatomy::code`), x fastest.
    pub data: Vec<u8>,
    /// Maps voxel coordinates (homogeneous) to world millimetres.
    pub world_from_voxel: Matrix4<f64>,
    /// Inverse of `world_from_voxel`.
    pub voxel_from_world: Matrix4<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    #[error("volume data has {got} voxels, dims {dims:?} need {need}")]
    SizeMismatch { dims: [usize; 3], got: usize, need: usize },
    #[error("voxel-to-world affine is singular (zero spacing?)")]
    SingularAffine,
    #[error("volume has a zero dimension: {0:?}")]
    EmptyDims([usize; 3]),
}

impl LabelVolume {
    pub fn new(dims: [usize; 3], data: Vec<u8>, world_from_voxel: Matrix4<f64>) -> Result<Self, VolumeError> {
        if dims.contains(&0) {
            return Err(VolumeError::EmptyDims(dims));
        }
        let need = dims[0] * dims[1] * dims[2];
        if data.len() != need {
            return Err(VolumeError::SizeMismatch {
                dims,
                got: data.len(),
                need,
            });
        }
        let voxel_from_world = world_from_voxel.try_inverse().ok_or(VolumeError::SingularAffine)?;
        let lin = world_from_voxel.fixed_view::<3, 3>(0, 0);
        if lin.determinant().abs() < 1e-12 {
            return Err(VolumeError::SingularAffine);
        }
        Ok(Self {
            dims,
            data,
            world_from_voxel,
            voxel_from_world,
        })
    }

    /// Spacing along each voxel axis in mm (column norms of the linear part).
    pub fn spacing_mm(&self) -> [f64; 3] {
        let m = &self.world_from_voxel;
        [0, 1, 2].map(|c| Vector3::new(m[(0, c)], m[(1, c)], m[(2, c)]).norm())
    }

    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    #[inline]
    pub fn get(&self, i: usize, j: usize, k: usize) -> u8 {
        self.data[self.index(i, j, k)]
    }

    pub fn voxel_to_world(&self, v: &Point3<f64>) -> Point3<f64> {
        self.world_from_voxel.transform_point(v)
    }

    pub fn world_to_voxel(&self, p: &Point3<f64>) -> Point3<f64> {
        self.voxel_from_world.transform_point(p)
    }

    /// Nearest-neighbour label at a world point (0 outside the volume).
    pub fn sample_world(&self, p: &Point3<f64>) -> u8 {
        let v = self.world_to_voxel(p);
        let (i, j, k) = ((v.x + 0.5).floor(), (v.y + 0.5).floor(), (v.z + 0.5).floor());
        if i < 0.0 || j < 0.0 || k < 0.0 {
            return 0;
        }
        let (i, j, k) = (i as usize, j as usize, k as usize);
        if i >= self.dims[0] || j >= self.dims[1] || k >= self.dims[2] {
            return 0;
        }
        self.get(i, j, k)
    }

    /// Number of voxels carrying `code`.
    pub fn count(&self, code: u8) -> usize {
        self.data.iter().filter(|&&c| c == code).count()
    }

    /// World-space centroid of the voxels carrying `code` (None when absent).
    pub fn centroid_world(&self, code: u8) -> Option<Point3<f64>> {
        let mut sum = Vector3::zeros();
        let mut n = 0usize;
        for k in 0..self.dims[2] {
            for j in 0..self.dims[1] {
                let row = self.index(0, j, k);
                for (i, &c) in self.data[row..row + self.dims[0]].iter().enumerate() {
                    if c == code {
                        sum += Vector3::new(i as f64, j as f64, k as f64);
                        n += 1;
                    }
                }
            }
        }
        (n > 0).then(|| self.voxel_to_world(&Point3::from(sum / n as f64)))
    }

    /// World positions of all voxels carrying `code` (used for the apex search and the scene).
    pub fn voxels_world(&self, code: u8) -> Vec<Point3<f64>> {
        let mut out = Vec::new();
        for k in 0..self.dims[2] {
            for j in 0..self.dims[1] {
                let row = self.index(0, j, k);
                for (i, &c) in self.data[row..row + self.dims[0]].iter().enumerate() {
                    if c == code {
                        out.push(self.voxel_to_world(&Point3::new(i as f64, j as f64, k as f64)));
                    }
                }
            }
        }
        out
    }

    /// Codes present in the volume with their voxel counts, ascending by code.
    pub fn histogram(&self) -> Vec<(u8, usize)> {
        let mut h = [0usize; 256];
        for &c in &self.data {
            h[c as usize] += 1;
        }
        h.iter()
            .enumerate()
            .filter(|(_, &n)| n > 0)
            .map(|(c, &n)| (c as u8, n))
            .collect()
    }
}

/// An axis-aligned affine with isotropic `spacing_mm` whose voxel (0,0,0) is at `origin_mm`.
pub fn axis_aligned_affine(spacing_mm: [f64; 3], origin_mm: [f64; 3]) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    for a in 0..3 {
        m[(a, a)] = spacing_mm[a];
        m[(a, 3)] = origin_mm[a];
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn rejects_bad_volumes() {
        let a = axis_aligned_affine([1.0; 3], [0.0; 3]);
        assert!(LabelVolume::new([2, 2, 2], vec![0; 7], a).is_err());
        assert!(LabelVolume::new([2, 0, 2], vec![], a).is_err());
        let z = axis_aligned_affine([1.0, 0.0, 1.0], [0.0; 3]);
        assert!(LabelVolume::new([2, 2, 2], vec![0; 8], z).is_err());
    }
    #[test]
    fn sample_and_centroid() {
        let a = axis_aligned_affine([2.0; 3], [-2.0, 0.0, 0.0]);
        let mut d = vec![0u8; 27];
        d[1 + 3 * (1 + 3)] = 5; // voxel (1, 1, 1)
        let v = LabelVolume::new([3, 3, 3], d, a).unwrap();
        let c = v.centroid_world(5).unwrap();
        assert!((c - Point3::new(0.0, 2.0, 2.0)).norm() < 1e-12);
        assert_eq!(v.sample_world(&Point3::new(0.4, 2.9, 1.1)), 5);
        assert_eq!(v.sample_world(&Point3::new(100.0, 0.0, 0.0)), 0);
        assert_eq!(v.spacing_mm(), [2.0; 3]);
    }
}
