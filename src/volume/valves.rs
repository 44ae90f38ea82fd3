//! Valve derivation (spec §1): MM-WHS has no valve labels, so MV and TV are derived in 3D as the
//! annulus bands where an atrium touches its ventricle: MV = voxels of LA or LV whose distance to the
//! other chamber is at most `half_width_mm`; TV likewise for RA / RV. Valves take precedence over the
//! chamber they overlap. Distances are exact Euclidean distances between voxel centres in mm
//! (separable squared distance transform, anisotropic spacing), computed on the cropped bounding box
//! of the two chambers so real high-resolution CT volumes stay cheap.

use super::LabelVolume;
use crate::anatomy::code;

/// Derive MV (from LA/LV) and TV (from RA/RV) in place. Returns (MV voxels, TV voxels).
pub(crate) fn derive_valves(vol: &mut LabelVolume, half_width_mm: f64) -> (usize, usize) {
    let mv = derive_band(vol, code::LA, code::LV, code::MV, half_width_mm);
    let tv = derive_band(vol, code::RA, code::RV, code::TV, half_width_mm);
    (mv, tv)
}

/// The AV valves open (ventricular filling): instead of the band across the orifice, each valve is
/// its annulus ring and two leaflets hanging into the ventricle along its walls: voxels of the
/// atrium within `half_width_mm` of the ventricle, and voxels of the ventricle within `leaflet_mm`
/// of the atrium, both only within `half_width_mm` of the chambers' outside (the walls). Returns
/// (MV voxels, TV voxels).
pub(crate) fn derive_open_valves(vol: &mut LabelVolume, half_width_mm: f64, leaflet_mm: f64) -> (usize, usize) {
    let mv = derive_leaflets(vol, code::LA, code::LV, code::MV, half_width_mm, leaflet_mm);
    let tv = derive_leaflets(vol, code::RA, code::RV, code::TV, half_width_mm, leaflet_mm);
    (mv, tv)
}

/// Masks of the two chambers in the cropped box around them (grown by `grow_mm`).
struct Crop {
    origin: [usize; 3],
    dims: [usize; 3],
    mask_a: Vec<bool>,
    mask_b: Vec<bool>,
}

impl Crop {
    fn of(vol: &LabelVolume, a: u8, b: u8, grow_mm: f64) -> Option<Crop> {
        let spacing = vol.spacing_mm();
        let [x0, y0, z0, x1, y1, z1] = bounding_box(vol, &[a, b], spacing, grow_mm)?;
        let dims = [x1 - x0, y1 - y0, z1 - z0];
        let n = dims[0] * dims[1] * dims[2];
        let (mut mask_a, mut mask_b) = (vec![false; n], vec![false; n]);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let c = vol.get(x0 + i, y0 + j, z0 + k);
                    let at = i + dims[0] * (j + dims[1] * k);
                    mask_a[at] = c == a;
                    mask_b[at] = c == b;
                }
            }
        }
        if !mask_a.iter().any(|&m| m) || !mask_b.iter().any(|&m| m) {
            return None;
        }
        Some(Crop {
            origin: [x0, y0, z0],
            dims,
            mask_a,
            mask_b,
        })
    }

    /// Paint `valve` where `keep(crop index)` holds; returns the count.
    fn paint(&self, vol: &mut LabelVolume, valve: u8, keep: impl Fn(usize) -> bool) -> usize {
        let [x0, y0, z0] = self.origin;
        let d = self.dims;
        let mut painted = 0;
        for k in 0..d[2] {
            for j in 0..d[1] {
                for i in 0..d[0] {
                    if keep(i + d[0] * (j + d[1] * k)) {
                        let idx = vol.index(x0 + i, y0 + j, z0 + k);
                        vol.data[idx] = valve;
                        painted += 1;
                    }
                }
            }
        }
        painted
    }
}

fn derive_leaflets(vol: &mut LabelVolume, a: u8, b: u8, valve: u8, h: f64, leaflet: f64) -> usize {
    let spacing = vol.spacing_mm();
    let Some(crop) = Crop::of(vol, a, b, h.max(leaflet)) else {
        return 0;
    };
    let da = squared_edt(&crop.mask_a, crop.dims, spacing);
    let db = squared_edt(&crop.mask_b, crop.dims, spacing);
    let outside: Vec<bool> = crop.mask_a.iter().zip(&crop.mask_b).map(|(x, y)| !x && !y).collect();
    let d_out = squared_edt(&outside, crop.dims, spacing);
    let (h2, l2) = ((h * h) as f32, (leaflet * leaflet) as f32);
    // the leaflets lie on the wall: within the half width of it, or the first voxel inside it
    let wall = h.max(spacing.iter().copied().fold(0.0, f64::max));
    let w2 = (wall * wall) as f32;
    crop.paint(vol, valve, |c| {
        d_out[c] <= w2 && ((crop.mask_a[c] && db[c] <= h2) || (crop.mask_b[c] && da[c] <= l2))
    })
}

/// Paint `valve` over voxels of `a` within `h` mm of `b` and voxels of `b` within `h` mm of `a`.
fn derive_band(vol: &mut LabelVolume, a: u8, b: u8, valve: u8, h: f64) -> usize {
    let spacing = vol.spacing_mm();
    let Some(bbox) = bounding_box(vol, &[a, b], spacing, h) else {
        return 0;
    };
    let [x0, y0, z0, x1, y1, z1] = bbox;
    let dims = [x1 - x0, y1 - y0, z1 - z0];
    let n = dims[0] * dims[1] * dims[2];
    let crop_idx = |i: usize, j: usize, k: usize| i + dims[0] * (j + dims[1] * k);
    let mut mask_a = vec![false; n];
    let mut mask_b = vec![false; n];
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let c = vol.get(x0 + i, y0 + j, z0 + k);
                mask_a[crop_idx(i, j, k)] = c == a;
                mask_b[crop_idx(i, j, k)] = c == b;
            }
        }
    }
    if !mask_a.iter().any(|&m| m) || !mask_b.iter().any(|&m| m) {
        return 0;
    }
    let da = squared_edt(&mask_a, dims, spacing);
    let db = squared_edt(&mask_b, dims, spacing);
    let h2 = (h * h) as f32;
    let mut painted = 0;
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let c = crop_idx(i, j, k);
                if (mask_a[c] && db[c] <= h2) || (mask_b[c] && da[c] <= h2) {
                    let idx = vol.index(x0 + i, y0 + j, z0 + k);
                    vol.data[idx] = valve;
                    painted += 1;
                }
            }
        }
    }
    painted
}

/// Voxel bounding box `[x0, y0, z0, x1, y1, z1)` of the voxels carrying any of `codes`, grown by
/// `grow_mm` (None when none is present).
fn bounding_box(vol: &LabelVolume, codes: &[u8], spacing: [f64; 3], grow_mm: f64) -> Option<[usize; 6]> {
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    let mut any = false;
    for k in 0..vol.dims[2] {
        for j in 0..vol.dims[1] {
            let row = vol.index(0, j, k);
            for (i, c) in vol.data[row..row + vol.dims[0]].iter().enumerate() {
                if codes.contains(c) {
                    any = true;
                    for (a, v) in [i, j, k].into_iter().enumerate() {
                        lo[a] = lo[a].min(v);
                        hi[a] = hi[a].max(v);
                    }
                }
            }
        }
    }
    if !any {
        return None;
    }
    let g = [0, 1, 2].map(|a| (grow_mm / spacing[a]).ceil() as usize + 1);
    Some([
        lo[0].saturating_sub(g[0]),
        lo[1].saturating_sub(g[1]),
        lo[2].saturating_sub(g[2]),
        (hi[0] + 1 + g[0]).min(vol.dims[0]),
        (hi[1] + 1 + g[1]).min(vol.dims[1]),
        (hi[2] + 1 + g[2]).min(vol.dims[2]),
    ])
}

/// Squared Euclidean distance (mm²) from each voxel centre to the nearest `true` voxel centre
/// (Felzenszwalb & Huttenlocher separable transform). Voxels with no `true` voxel get `f32::MAX`.
pub(crate) fn squared_edt(mask: &[bool], dims: [usize; 3], spacing_mm: [f64; 3]) -> Vec<f32> {
    let inf = 1e20f64;
    let mut d: Vec<f64> = mask.iter().map(|&m| if m { 0.0 } else { inf }).collect();
    let strides = [1, dims[0], dims[0] * dims[1]];
    let max_len = dims.iter().copied().max().unwrap_or(0);
    let (mut f, mut out) = (vec![0.0; max_len], vec![0.0; max_len]);
    let (mut v, mut z) = (vec![0usize; max_len], vec![0.0; max_len + 1]);
    for axis in 0..3 {
        let len = dims[axis];
        let w2 = spacing_mm[axis] * spacing_mm[axis];
        let (oa, ob) = match axis {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        for q in 0..dims[ob] {
            for p in 0..dims[oa] {
                let base = p * strides[oa] + q * strides[ob];
                for t in 0..len {
                    f[t] = d[base + t * strides[axis]];
                }
                edt_1d(&f[..len], w2, &mut out[..len], &mut v, &mut z);
                for t in 0..len {
                    d[base + t * strides[axis]] = out[t];
                }
            }
        }
    }
    d.into_iter()
        .map(|x| if x >= inf * 0.5 { f32::MAX } else { x as f32 })
        .collect()
}

/// 1D lower envelope of parabolas `w2 (t - s)^2 + f(s)` over the sites with finite `f`
/// (Felzenszwalb & Huttenlocher 2012, Algorithm 1). `v` and `z` are scratch buffers.
fn edt_1d(f: &[f64], w2: f64, out: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let big = 1e20;
    let mut k: isize = -1;
    for q in 0..f.len() {
        if f[q] >= big {
            continue;
        }
        let mut s = f64::NEG_INFINITY;
        while k >= 0 {
            let p = v[k as usize];
            s = ((f[q] + w2 * (q * q) as f64) - (f[p] + w2 * (p * p) as f64)) / (2.0 * w2 * (q - p) as f64);
            if s <= z[k as usize] {
                k -= 1;
            } else {
                break;
            }
        }
        k += 1;
        v[k as usize] = q;
        z[k as usize] = if k == 0 { f64::NEG_INFINITY } else { s };
        z[k as usize + 1] = f64::INFINITY;
    }
    if k < 0 {
        out.fill(big);
        return;
    }
    let mut k = 0usize;
    for (q, o) in out.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let dq = q as f64 - v[k] as f64;
        *o = w2 * dq * dq + f[v[k]];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::axis_aligned_affine;

    #[test]
    fn edt_matches_brute_force() {
        let dims = [9, 7, 5];
        let sp = [0.7, 1.3, 2.0];
        let mut mask = vec![false; 9 * 7 * 5];
        for &(i, j, k) in &[(1usize, 2usize, 0usize), (7, 6, 4), (4, 3, 2)] {
            mask[i + 9 * (j + 7 * k)] = true;
        }
        let d = squared_edt(&mask, dims, sp);
        for k in 0..5 {
            for j in 0..7 {
                for i in 0..9 {
                    let mut best = f64::MAX;
                    for kk in 0..5 {
                        for jj in 0..7 {
                            for ii in 0..9 {
                                if mask[ii + 9 * (jj + 7 * kk)] {
                                    let dx = (i as f64 - ii as f64) * sp[0];
                                    let dy = (j as f64 - jj as f64) * sp[1];
                                    let dz = (k as f64 - kk as f64) * sp[2];
                                    best = best.min(dx * dx + dy * dy + dz * dz);
                                }
                            }
                        }
                    }
                    let got = d[i + 9 * (j + 7 * k)] as f64;
                    assert!(
                        (got - best).abs() < 1e-4 * best.max(1.0),
                        "({i},{j},{k}) {got} vs {best}"
                    );
                }
            }
        }
    }

    #[test]
    fn valve_band_is_where_chambers_touch() {
        // LA in z < 10, LV in z >= 10 (1 mm voxels): MV = z in 8..=11 for h = 2.5 mm.
        let dims = [6, 6, 20];
        let mut data = vec![0u8; 6 * 6 * 20];
        for k in 0..20 {
            for j in 0..6 {
                for i in 0..6 {
                    data[i + 6 * (j + 6 * k)] = if k < 10 { code::LA } else { code::LV };
                }
            }
        }
        let mut v = LabelVolume::new(dims, data, axis_aligned_affine([1.0; 3], [0.0; 3])).unwrap();
        let (mv, tv) = derive_valves(&mut v, 2.5);
        assert_eq!(tv, 0);
        assert_eq!(mv, 6 * 6 * 4, "z = 8..=11 is within 2.5 mm of the other chamber");
        assert_eq!(v.get(0, 0, 8), code::MV);
        assert_eq!(v.get(0, 0, 11), code::MV);
        assert_eq!(v.get(0, 0, 7), code::LA);
        assert_eq!(v.get(0, 0, 12), code::LV);
    }
}
