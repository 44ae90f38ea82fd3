//! Sector slicer (spec §2): the nearest-neighbour label slice of a volume under a probe pose.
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
        Self {
            spans: geom.row_spans(),
            geom,
        }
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
        let data = &vol.data[..];
        let (sx, sxy) = (vol.dims[0], vol.dims[0] * vol.dims[1]);
        // The run maths is in i32: fixed-point coordinates and flat indices must fit.
        assert!(
            vol.dims.iter().all(|&d| (d as i64) << FRAC_BITS < i32::MAX as i64 / 2)
                && vol.data.len() < i32::MAX as usize,
            "volume {:?} too large for the fixed-point slicer",
            vol.dims
        );
        for (i, &(j0, j1)) in self.spans.iter().enumerate() {
            let row = &mut out[i * g.width..(i + 1) * g.width];
            row[..j0].fill(0);
            row[j1.max(j0)..].fill(0);
            if j1 <= j0 {
                continue;
            }
            // +0.5 turns the floor of the shift into round-to-nearest.
            let start = o + ez * g.z_of_row(i as f64) + ex * g.x_of_col(j0 as f64) + Vector3::repeat(0.5);
            let v0 = [0, 1, 2].map(|a| (start[a] * ONE).floor() as i64);
            // Columns t (relative to j0) whose voxel lies inside the volume: solve
            // 0 <= v0 + t * step < n << FRAC_BITS exactly per axis, so the loop needs no test.
            let n_cols = (j1 - j0) as i64;
            let (mut lo, mut hi) = (0i64, n_cols);
            for a in 0..3 {
                let (l, h) = inside_range(v0[a], step_fx[a], (vol.dims[a] as i64) << FRAC_BITS);
                lo = lo.max(l);
                hi = hi.min(h);
            }
            let span = &mut row[j0..j1];
            if hi <= lo {
                span.fill(0);
                continue;
            }
            let (lo, hi) = (lo as usize, hi as usize);
            span[..lo].fill(0);
            span[hi..].fill(0);
            let v = [0, 1, 2].map(|a| (v0[a] + lo as i64 * step_fx[a]) as i32);
            let st = step_fx.map(|x| x as i32);
            gather_row(&mut span[lo..hi], data, v, st, sx as i32, sxy as i32);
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

/// Gather one row run whose voxels are all inside the volume: voxel `k` of the run is at fixed-point
/// `v + k * step`. Two passes per chunk of 64 pixels (SIMD index maths, then scalar loads); the
/// index pass is compiled for AVX2 when the CPU has it (runtime detection, portable binary).
#[inline]
fn gather_row(out: &mut [u8], data: &[u8], v: [i32; 3], step: [i32; 3], sx: i32, sxy: i32) {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::util::simd::level() >= crate::util::simd::Simd::Avx2 {
            // SAFETY: `level` reports only instruction sets this CPU has (AVX2 here).
            unsafe { gather_row_avx2(out, data, v, step, sx, sxy) };
            return;
        }
    }
    gather_row_generic(out, data, v, step, sx, sxy)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn gather_row_avx2(out: &mut [u8], data: &[u8], v: [i32; 3], step: [i32; 3], sx: i32, sxy: i32) {
    gather_row_generic(out, data, v, step, sx, sxy)
}

#[inline(always)]
fn gather_row_generic(out: &mut [u8], data: &[u8], v: [i32; 3], step: [i32; 3], sx: i32, sxy: i32) {
    const CHUNK: usize = 64;
    let mut idx = [0u32; CHUNK];
    for (c, chunk) in out.chunks_mut(CHUNK).enumerate() {
        let base = (c * CHUNK) as i32;
        for (k, slot) in idx.iter_mut().enumerate().take(chunk.len()) {
            let t = base + k as i32;
            let x = (v[0] + t * step[0]) >> FRAC_BITS;
            let y = (v[1] + t * step[1]) >> FRAC_BITS;
            let z = (v[2] + t * step[2]) >> FRAC_BITS;
            *slot = (x + sx * y + sxy * z) as u32;
        }
        for (px, &i) in chunk.iter_mut().zip(&idx) {
            *px = data[i as usize];
        }
    }
}

/// Integer range `[lo, hi)` of `t >= 0` with `0 <= v0 + t * s < limit` (unbounded above as i64::MAX).
fn inside_range(v0: i64, s: i64, limit: i64) -> (i64, i64) {
    if s == 0 {
        return if (0..limit).contains(&v0) {
            (0, i64::MAX)
        } else {
            (0, 0)
        };
    }
    // t_first = smallest t with v >= 0 (s > 0) or v < limit (s < 0); t_end = first t beyond.
    if s > 0 {
        let lo = div_ceil(-v0, s).max(0);
        let hi = div_ceil(limit - v0, s);
        (lo, hi)
    } else {
        let sp = -s; // v0 - t sp >= 0  and  v0 - t sp < limit
        let lo = (div_floor(v0 - limit, sp) + 1).max(0);
        let hi = div_floor(v0, sp) + 1;
        (lo, hi)
    }
}

fn div_floor(a: i64, b: i64) -> i64 {
    let q = a / b;
    if (a % b != 0) && ((a < 0) != (b < 0)) {
        q - 1
    } else {
        q
    }
}

fn div_ceil(a: i64, b: i64) -> i64 {
    -div_floor(-a, b)
}

/// The straightforward per-pixel reference (float maths per pixel); the fast path is tested
/// against it.
#[cfg(test)]
pub(super) fn slice_reference(vol: &LabelVolume, pose: &ProbePose, geom: &SectorGeometry) -> Vec<u8> {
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
    fn inside_range_is_exact() {
        for v0 in -40i64..40 {
            for s in -7i64..=7 {
                let (lo, hi) = inside_range(v0, s, 23);
                for t in 0..60i64 {
                    let v = v0 + t * s;
                    let expect = (0..23).contains(&v);
                    assert_eq!(t >= lo && t < hi, expect, "v0 {v0} s {s} t {t}");
                }
            }
        }
    }

    #[test]
    fn fast_slice_matches_reference() {
        let vol = noise_volume();
        let g = SectorGeometry {
            height: 96,
            width: 80,
            depth_mm: 120.0,
            half_angle_deg: 40.0,
        };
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
