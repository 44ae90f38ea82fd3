//! A loaded label volume (MM-WHS NIfTI) through the cardiac cycle: a chamber-wise deformation
//! that animates any label volume with the phase curves of [`super::cycle`] (docs/anatomy.md,
//! "The beating heart", "Real volumes").
//!
//! A real volume is one phase, taken as end-diastole (ED: ventricles largest, atria smallest).
//! Every other phase is computed from it in world millimetres, so anisotropic spacing and
//! oblique affines are handled:
//!
//! * **Chamber frames** (once per volume): for LV, RV, LA and RA, the centroid and the principal
//!   axis (the eigenvector of the largest eigenvalue of the covariance of the voxel centres). MV
//!   voxels count as LV and TV voxels as RV: the derived valves are bands on the chamber
//!   interfaces.
//! * **Ventricles** are scaled by `cycle::ventricle_scale``(``cycle::ventricular_contraction``(psi),
//!   EF, LS)`: `long` along the principal axis and `radial` across it, about the apex, the end of
//!   the principal axis farthest from the centroid of the ventricle's atrium (LV -> LA, RV -> RA),
//!   at the extreme projection of the ventricle's voxels on the axis. The apex stays, the base
//!   descends towards it and the cavity narrows.
//! * **Atria** are scaled isotropically by `cycle::atrium_scale``(``cycle::atrial_filling``(psi),
//!   emptying)` about their centroid.
//! * **Backward mapping**, nearest neighbour: an output voxel `p` belongs to chamber `k` when the
//!   source point `anchor + S^-1 (p - anchor)` falls on a voxel of `k` in the input. Ventricles are
//!   processed before atria (LV, RV, LA, RA). A chamber paints only over voxels that are
//!   background or tissue (codes >= [`code::FIRST_TISSUE`]) at that point, its own voxels, or LV
//!   cavity the LV has left (myocardium now); it never overwrites another chamber, the
//!   myocardium, the aorta or the pulmonary artery. Voxels a chamber leaves become myocardium for
//!   the LV (its wall thickens inward) and background for the others.
//! * **Valves**: MV and TV are removed (merged into their ventricles) and, when the input had any,
//!   re-derived on the result with `valves::derive_valves` at the NIfTI loader's default half
//!   width ([`LoadOptions::default`]).
//!
//! Phase 0 (and any phase where neither the ventricles nor the atria move) returns the input byte
//! for byte. The work of each chamber is restricted to the voxel box that can change (its own box
//! and its image under the scale); slices are processed in parallel and every voxel depends only
//! on the input and its own value, so the result is deterministic.

use super::cine::Cine;
use super::cycle::{self, CycleParams};
use super::nifti::LoadOptions;
use super::{valves, LabelVolume};
use crate::anatomy::code;
use nalgebra::{Matrix3, Matrix4, Point3, SymmetricEigen, Vector3, Vector4};
use rayon::prelude::*;

/// Why a volume cannot be animated.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeformError {
    #[error("the volume has no {0} voxels: a beating heart needs all four chambers (LV, RV, LA, RA)")]
    MissingChamber(&'static str),
}

/// The chambers in processing order: ventricles before atria.
const CHAMBERS: [u8; 4] = [code::LV, code::RV, code::LA, code::RA];

fn chamber_name(c: u8) -> &'static str {
    match c {
        code::LV => "LV",
        code::RV => "RV",
        code::LA => "LA",
        _ => "RA",
    }
}

/// The chamber a voxel counts for: valves merge into their ventricles.
#[inline]
fn merged(c: u8) -> u8 {
    match c {
        code::MV => code::LV,
        code::TV => code::RV,
        c => c,
    }
}

/// Centroid, principal axis and voxel box of one chamber (world mm; box in voxel indices).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Frame {
    centroid: Point3<f64>,
    axis: Vector3<f64>,
    /// Inclusive voxel box `[lo, hi]`.
    lo: [usize; 3],
    hi: [usize; 3],
}

/// The frames of the four chambers of a volume and the ventricles' apices.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ChamberFrames {
    frames: [Frame; 4],
    /// Apex of the LV and of the RV (world mm), the ventricles' scaling anchors.
    apex: [Point3<f64>; 2],
    /// Whether the input carried MV or TV voxels (then the valves are re-derived).
    had_valves: bool,
}

/// Running moments of one chamber's voxel indices.
#[derive(Clone, Copy)]
struct Moments {
    n: f64,
    sum: Vector3<f64>,
    outer: Matrix3<f64>,
    lo: [usize; 3],
    hi: [usize; 3],
}

impl Moments {
    fn new() -> Self {
        Self {
            n: 0.0,
            sum: Vector3::zeros(),
            outer: Matrix3::zeros(),
            lo: [usize::MAX; 3],
            hi: [0; 3],
        }
    }
    fn merge(mut self, o: &Moments) -> Self {
        self.n += o.n;
        self.sum += o.sum;
        self.outer += o.outer;
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(o.lo[a]);
            self.hi[a] = self.hi[a].max(o.hi[a]);
        }
        self
    }
}

/// Slot of a chamber code in [`CHAMBERS`].
#[inline]
fn slot(c: u8) -> Option<usize> {
    match c {
        code::LV => Some(0),
        code::RV => Some(1),
        code::LA => Some(2),
        code::RA => Some(3),
        _ => None,
    }
}

impl ChamberFrames {
    /// The frames of `vol`: an error when a chamber is missing.
    pub(crate) fn of(vol: &LabelVolume) -> Result<Self, DeformError> {
        let [nx, ny, _] = vol.dims;
        let slice = nx * ny;
        // per z-slice moments in voxel indices, merged in slice order (deterministic)
        let per_slice: Vec<[Moments; 4]> = vol
            .data
            .par_chunks(slice)
            .enumerate()
            .map(|(k, s)| {
                let mut m = [Moments::new(); 4];
                for j in 0..ny {
                    for i in 0..nx {
                        if let Some(c) = slot(merged(s[i + nx * j])) {
                            let v = Vector3::new(i as f64, j as f64, k as f64);
                            let mc = &mut m[c];
                            mc.n += 1.0;
                            mc.sum += v;
                            mc.outer += v * v.transpose();
                            for (a, x) in [i, j, k].into_iter().enumerate() {
                                mc.lo[a] = mc.lo[a].min(x);
                                mc.hi[a] = mc.hi[a].max(x);
                            }
                        }
                    }
                }
                m
            })
            .collect();
        let mut total = [Moments::new(); 4];
        for m in &per_slice {
            for c in 0..4 {
                total[c] = total[c].merge(&m[c]);
            }
        }
        let lin: Matrix3<f64> = vol.world_from_voxel.fixed_view::<3, 3>(0, 0).into_owned();
        let mut frames = [Frame {
            centroid: Point3::origin(),
            axis: Vector3::z(),
            lo: [0; 3],
            hi: [0; 3],
        }; 4];
        for (c, m) in total.iter().enumerate() {
            if m.n == 0.0 {
                return Err(DeformError::MissingChamber(chamber_name(CHAMBERS[c])));
            }
            let mean = m.sum / m.n;
            let cov_voxel = m.outer / m.n - mean * mean.transpose();
            let cov = lin * cov_voxel * lin.transpose();
            let eig = SymmetricEigen::new(cov);
            let largest = eig.eigenvalues.imax();
            let axis = eig.eigenvectors.column(largest).normalize();
            frames[c] = Frame {
                centroid: vol.voxel_to_world(&Point3::from(mean)),
                axis,
                lo: m.lo,
                hi: m.hi,
            };
        }
        // each ventricle's apex: the extreme projection on its axis away from its atrium
        let mut apex = [Point3::origin(); 2];
        for (v, atrium) in [(0usize, 2usize), (1, 3)] {
            let f = frames[v];
            let toward_atrium = (frames[atrium].centroid - f.centroid).dot(&f.axis);
            let code_v = CHAMBERS[v];
            let (t_min, t_max) = vol
                .data
                .par_chunks(slice)
                .enumerate()
                .filter(|(k, _)| (f.lo[2]..=f.hi[2]).contains(k))
                .map(|(k, s)| {
                    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                    for j in f.lo[1]..=f.hi[1] {
                        for i in f.lo[0]..=f.hi[0] {
                            if merged(s[i + nx * j]) == code_v {
                                let w = vol.voxel_to_world(&Point3::new(i as f64, j as f64, k as f64));
                                let t = (w - f.centroid).dot(&f.axis);
                                lo = lo.min(t);
                                hi = hi.max(t);
                            }
                        }
                    }
                    (lo, hi)
                })
                .reduce(
                    || (f64::INFINITY, f64::NEG_INFINITY),
                    |a, b| (a.0.min(b.0), a.1.max(b.1)),
                );
            let t = if toward_atrium > 0.0 { t_min } else { t_max };
            apex[v] = f.centroid + f.axis * t;
        }
        let had_valves = vol.data.iter().any(|&c| c == code::MV || c == code::TV);
        Ok(Self {
            frames,
            apex,
            had_valves,
        })
    }

    /// Centroid of a chamber (world mm).
    #[cfg(test)]
    pub(crate) fn centroid(&self, chamber: u8) -> Option<Point3<f64>> {
        slot(chamber).map(|c| self.frames[c].centroid)
    }

    /// Unit principal axis of a chamber (world; its sign is arbitrary).
    #[cfg(test)]
    pub(crate) fn axis(&self, chamber: u8) -> Option<Vector3<f64>> {
        slot(chamber).map(|c| self.frames[c].axis)
    }

    /// Scaling anchor of a chamber: the apex of a ventricle, the centroid of an atrium.
    #[cfg(test)]
    pub(crate) fn anchor(&self, chamber: u8) -> Option<Point3<f64>> {
        match chamber {
            code::LV => Some(self.apex[0]),
            code::RV => Some(self.apex[1]),
            _ => self.centroid(chamber),
        }
    }
}

/// The world-space scale `S` of chamber `slot` at contraction `c` and filling `a`, and its
/// inverse.
fn scale(frames: &ChamberFrames, params: &CycleParams, slot: usize, c: f64, a: f64) -> (Matrix3<f64>, Matrix3<f64>) {
    let ventricle = |ef: f64, ls: f64| {
        let s = cycle::ventricle_scale(c, ef, ls);
        let e = frames.frames[slot].axis;
        let along = e * e.transpose();
        let across = Matrix3::identity() - along;
        (along * s.long + across * s.radial, along / s.long + across / s.radial)
    };
    let atrium = |emptying: f64| {
        let s = cycle::atrium_scale(a, emptying);
        (Matrix3::identity() * s, Matrix3::identity() / s)
    };
    match slot {
        0 => ventricle(params.lv_ejection_fraction, params.lv_long_shortening),
        1 => ventricle(params.rv_ejection_fraction, params.rv_long_shortening),
        2 => atrium(params.la_emptying_fraction),
        _ => atrium(params.ra_emptying_fraction),
    }
}

/// `anchor + m (p - anchor)` as a homogeneous world map.
fn about(anchor: &Point3<f64>, m: &Matrix3<f64>) -> Matrix4<f64> {
    let mut h = Matrix4::identity();
    h.fixed_view_mut::<3, 3>(0, 0).copy_from(m);
    let t = anchor.coords - m * anchor.coords;
    h.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    h
}

/// Whether chamber `k` may paint over a voxel now coded `cur` whose input code (valves merged)
/// was `src`.
#[inline]
fn paintable(cur: u8, src: u8, k: u8) -> bool {
    cur == k || cur == code::BACKGROUND || cur >= code::FIRST_TISSUE || (cur == code::MYO && src == code::LV)
}

/// What a voxel chamber `k` leaves becomes.
#[inline]
fn vacated(k: u8) -> u8 {
    if k == code::LV {
        code::MYO
    } else {
        code::BACKGROUND
    }
}

/// `vol` at resting-cycle phase `psi` with the functions `params` (module documentation).
#[cfg(test)]
pub(crate) fn volume_at_phase(vol: &LabelVolume, params: &CycleParams, psi: f64) -> Result<LabelVolume, DeformError> {
    let frames = ChamberFrames::of(vol)?;
    Ok(deform_with(vol, &frames, params, psi))
}

/// As [`volume_at_phase`] with the frames of `vol` computed once.
pub(crate) fn deform_with(vol: &LabelVolume, frames: &ChamberFrames, params: &CycleParams, psi: f64) -> LabelVolume {
    let c = cycle::ventricular_contraction(psi);
    let a = cycle::atrial_filling(psi);
    if c == 0.0 && a == 0.0 {
        return vol.clone();
    }
    let [nx, ny, nz] = vol.dims;
    let slice = nx * ny;
    let mut out = vol.clone();
    out.data.par_iter_mut().for_each(|x| *x = merged(*x));
    for (s, &k) in CHAMBERS.iter().enumerate() {
        let f = &frames.frames[s];
        let (fwd, inv) = scale(frames, params, s, c, a);
        let anchor = if s < 2 { frames.apex[s] } else { f.centroid };
        let forward = about(&anchor, &fwd);
        // output voxel -> source voxel coordinates
        let back = vol.voxel_from_world * about(&anchor, &inv) * vol.world_from_voxel;
        let (lo, hi) = changed_box(vol, f, &forward);
        let src = &vol.data;
        let lookup = |v: Vector4<f64>| -> u8 {
            let (x, y, z) = ((v.x + 0.5).floor(), (v.y + 0.5).floor(), (v.z + 0.5).floor());
            if x < 0.0 || y < 0.0 || z < 0.0 || x >= nx as f64 || y >= ny as f64 || z >= nz as f64 {
                return code::BACKGROUND;
            }
            merged(src[x as usize + nx * (y as usize + ny * z as usize)])
        };
        let step = back.column(0).into_owned();
        out.data
            .par_chunks_mut(slice)
            .enumerate()
            .filter(|(z, _)| (lo[2]..=hi[2]).contains(z))
            .for_each(|(z, out_slice)| {
                for y in lo[1]..=hi[1] {
                    let mut v = back * Vector4::new(lo[0] as f64, y as f64, z as f64, 1.0);
                    for x in lo[0]..=hi[0] {
                        let at = x + nx * y;
                        let cur = out_slice[at];
                        if lookup(v) == k {
                            if paintable(cur, merged(src[at + slice * z]), k) {
                                out_slice[at] = k;
                            }
                        } else if cur == k {
                            out_slice[at] = vacated(k);
                        }
                        v += step;
                    }
                }
            });
    }
    if frames.had_valves {
        valves::derive_valves(&mut out, LoadOptions::default().valve_half_width_mm);
    }
    out
}

/// Inclusive voxel box that chamber `f` can change under the world map `forward` (its own box for
/// the voxels it leaves, and the image of its voxels' cells for the voxels it takes).
fn changed_box(vol: &LabelVolume, f: &Frame, forward: &Matrix4<f64>) -> ([usize; 3], [usize; 3]) {
    let m = vol.voxel_from_world * forward * vol.world_from_voxel;
    let (mut lo, mut hi) = (
        [f.lo[0] as f64, f.lo[1] as f64, f.lo[2] as f64],
        [f.hi[0] as f64, f.hi[1] as f64, f.hi[2] as f64],
    );
    let (blo, bhi) = (lo, hi);
    for corner in 0..8 {
        let pick = |a: usize| {
            if corner & (1 << a) == 0 {
                blo[a] - 0.5
            } else {
                bhi[a] + 0.5
            }
        };
        let v = m * Vector4::new(pick(0), pick(1), pick(2), 1.0);
        for a in 0..3 {
            lo[a] = lo[a].min(v[a]);
            hi[a] = hi[a].max(v[a]);
        }
    }
    let lo = [0, 1, 2].map(|a| (lo[a].floor() - 1.0).max(0.0) as usize);
    let hi = [0, 1, 2].map(|a| (hi[a].ceil() + 1.0).clamp(0.0, (vol.dims[a] - 1) as f64) as usize);
    (lo, hi)
}

/// The cine of `vol` with `params`: `n` phases `k / n` of the resting cycle (phase 0 is `vol`).
pub fn cine_of_volume(vol: &LabelVolume, params: &CycleParams, n: usize) -> Result<Cine, DeformError> {
    let frames = ChamberFrames::of(vol)?;
    let phases = (0..n.max(1))
        .into_par_iter()
        .map(|k| deform_with(vol, &frames, params, k as f64 / n.max(1) as f64))
        .collect();
    Ok(Cine { phases })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::cycle::ES_PHASE;
    use crate::volume::phantom::{generate, PhantomConfig};

    fn phantom() -> LabelVolume {
        generate(
            3,
            &PhantomConfig {
                spacing_mm: 2.0,
                ..Default::default()
            },
        )
    }

    fn count(v: &LabelVolume, codes: &[u8]) -> usize {
        v.data.iter().filter(|c| codes.contains(c)).count()
    }

    #[test]
    fn phase_zero_is_the_input_and_the_heart_beats() {
        let ed = phantom();
        let p = CycleParams::typical();
        let frames = ChamberFrames::of(&ed).unwrap();
        assert_eq!(deform_with(&ed, &frames, &p, 0.0), ed, "ED is the input, byte for byte");
        let es = deform_with(&ed, &frames, &p, ES_PHASE);
        assert_eq!((es.dims, es.world_from_voxel), (ed.dims, ed.world_from_voxel));
        let lv = |v: &LabelVolume| count(v, &[code::LV, code::MV]) as f64;
        let ef = 1.0 - lv(&es) / lv(&ed);
        assert!(
            (ef - p.lv_ejection_fraction).abs() < 0.05,
            "LV EF {ef:.3} (LV+MV {} -> {} voxels)",
            lv(&ed),
            lv(&es)
        );
        // the apex stays, the base descends towards it: the cavity it leaves is myocardium
        let la_centre = ed.centroid_world(code::LA).unwrap();
        let lv_voxels: Vec<usize> = (0..ed.data.len()).filter(|&i| ed.data[i] == code::LV).collect();
        let world = |i: usize| {
            let [nx, ny, _] = ed.dims;
            ed.voxel_to_world(&Point3::new(
                (i % nx) as f64,
                ((i / nx) % ny) as f64,
                (i / (nx * ny)) as f64,
            ))
        };
        let dist = |i: usize| (world(i) - la_centre).norm();
        let tip = *lv_voxels.iter().max_by(|a, b| dist(**a).total_cmp(&dist(**b))).unwrap();
        let base = *lv_voxels.iter().min_by(|a, b| dist(**a).total_cmp(&dist(**b))).unwrap();
        assert_eq!(es.data[tip], code::LV, "the apex moved");
        // (the LA follows into part of it)
        assert!(
            [code::MYO, code::LA].contains(&es.data[base]),
            "the base did not descend: {}",
            es.data[base]
        );
        let la = count(&es, &[code::LA]) as f64 / count(&ed, &[code::LA]) as f64;
        assert!(la >= 1.15, "LA grows only {la:.3}x by ES");
        let rv = |v: &LabelVolume| count(v, &[code::RV, code::TV]) as f64;
        assert!(rv(&es) < 0.9 * rv(&ed), "RV {} -> {}", rv(&ed), rv(&es));
        // the vessels never change, at any phase
        let vessel: Vec<usize> = (0..ed.data.len())
            .filter(|&i| ed.data[i] == code::AO || ed.data[i] == code::PA)
            .collect();
        assert!(!vessel.is_empty());
        for k in 0..6 {
            let v = deform_with(&ed, &frames, &p, k as f64 / 6.0 + 0.05);
            assert!(vessel.iter().all(|&i| v.data[i] == ed.data[i]), "phase {k}");
            assert_eq!(count(&v, &[code::AO]), count(&ed, &[code::AO]));
            assert_eq!(count(&v, &[code::PA]), count(&ed, &[code::PA]));
        }
        // deterministic, and the cine is its phases
        assert_eq!(volume_at_phase(&ed, &p, ES_PHASE).unwrap(), es);
        let cine = cine_of_volume(&ed, &p, 4).unwrap();
        assert_eq!(cine.phases.len(), 4);
        assert_eq!(cine.phases[0], ed);
        assert_eq!(cine.phases[1], volume_at_phase(&ed, &p, 0.25).unwrap());
    }

    /// Every other z-slice of `v`: the same world, voxels 2x as long along z.
    fn every_other_slice(v: &LabelVolume) -> LabelVolume {
        let [nx, ny, nz] = v.dims;
        let mut data = Vec::with_capacity(nx * ny * (nz / 2));
        for k in 0..nz / 2 {
            let s = nx * ny * 2 * k;
            data.extend_from_slice(&v.data[s..s + nx * ny]);
        }
        let mut aff = v.world_from_voxel;
        for r in 0..3 {
            aff[(r, 2)] *= 2.0;
        }
        LabelVolume::new([nx, ny, nz / 2], data, aff).unwrap()
    }

    #[test]
    fn anisotropic_spacing_is_deformed_in_millimetres() {
        // the phantom at 2 x 2 x 4 mm: the same chamber frames (an axis taken in voxel space
        // would be 10 deg off for the LV, 4 deg for the RV) and the same deformed heart
        let fine = phantom();
        let coarse = every_other_slice(&fine);
        assert_eq!(coarse.spacing_mm()[2], 4.0);
        let (ff, fc) = (ChamberFrames::of(&fine).unwrap(), ChamberFrames::of(&coarse).unwrap());
        for c in [code::LV, code::RV] {
            let angle = ff.axis(c).unwrap().dot(&fc.axis(c).unwrap()).abs().min(1.0).acos();
            assert!(
                angle.to_degrees() < 2.0,
                "chamber {c}: axis {:.2} deg off",
                angle.to_degrees()
            );
            assert!((ff.anchor(c).unwrap() - fc.anchor(c).unwrap()).norm() < 1.5);
        }
        let p = CycleParams::typical();
        let es_fine = every_other_slice(&deform_with(&fine, &ff, &p, ES_PHASE));
        let es = deform_with(&coarse, &fc, &p, ES_PHASE);
        let lv = |c: u8| c == code::LV || c == code::MV;
        let both = es
            .data
            .iter()
            .zip(&es_fine.data)
            .filter(|(a, b)| lv(**a) && lv(**b))
            .count();
        let (n, n_fine) = (
            es.data.iter().filter(|a| lv(**a)).count(),
            es_fine.data.iter().filter(|a| lv(**a)).count(),
        );
        let dice = 2.0 * both as f64 / (n + n_fine) as f64;
        assert!(dice > 0.93, "LV at ES: Dice {dice:.3} between the grids");
        let ef = 1.0 - n as f64 / count(&coarse, &[code::LV, code::MV]) as f64;
        assert!(
            (ef - p.lv_ejection_fraction).abs() < 0.05,
            "LV EF {ef:.3} at 2 x 2 x 4 mm"
        );
    }

    #[test]
    fn a_volume_without_a_chamber_is_an_error() {
        let mut v = phantom();
        for c in v.data.iter_mut() {
            if *c == code::RA {
                *c = code::BACKGROUND;
            }
        }
        let e = volume_at_phase(&v, &CycleParams::typical(), 0.2).unwrap_err();
        assert_eq!(e, DeformError::MissingChamber("RA"));
        assert!(e.to_string().contains("no RA voxels"), "{e}");
        for c in v.data.iter_mut() {
            if *c == code::LV || *c == code::MV {
                *c = code::BACKGROUND;
            }
        }
        let e = cine_of_volume(&v, &CycleParams::typical(), 3).unwrap_err();
        assert_eq!(e, DeformError::MissingChamber("LV"));
    }
}
