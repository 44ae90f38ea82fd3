//! Procedural adult heart phantoms with MM-WHS label codes.
//!
//! A heart is built in its own frame H (mm): origin at the mitral annulus centre, `+z_H` along the LV
//! long axis from base to apex, `+x_H` from the RV side to the LV lateral wall (within the A4C plane),
//! `+y_H = z_H x x_H` pointing anterior (towards the aorta). Chambers are smooth implicit solids
//! (ellipsoids with seeded low-frequency shape irregularity); sizes are drawn within the normal
//! adult ranges of the ASE/EACVI 2015 chamber-quantification recommendations (docs/anatomy.md,
//! "Phantom sizes"):
//! - LV cavity: truncated prolate ellipsoid, cavity length 72-90 mm (long axis incl. wall and
//!   base 80-100 mm), short-axis diameter 40-54 mm, inside a myocardial shell 8-11 mm thick (apex
//!   thinner); the septum is the part of the shell facing the RV.
//! - RV: an ellipsoid wrapping the septum anteriorly and to the right, minus the LV epicardium,
//!   shorter than the LV, basal width 30-42 mm (measured in the A4C slice it reads 25-40 mm), with a 3-5 mm free wall.
//! - LA behind the mitral annulus (posterior, towards the base), RA behind the tricuspid annulus,
//!   which sits a few mm apical of the mitral annulus (as in real hearts).
//! - Aorta leaves the LV outflow anterior to the mitral valve towards the base, right and anterior;
//!   the pulmonary artery leaves the RV outflow and crosses it.
//! - Surroundings (codes >= 20, not MM-WHS): pericardium, chest wall under the skin at the apical
//!   window, lungs lateral to both ventricles, soft tissue elsewhere inside the body.
//!
//! H is placed in the LPS world with the long axis pointing left-anterior-inferior (azimuth and
//! elevation drawn per seed), so different seeds are different anatomies, not rigid copies.
//! Same seed and config → byte-identical volume.

use super::{valves, LabelVolume};
use crate::anatomy::code;
use crate::util::{rng, Rng};
use nalgebra::{Matrix3, Matrix4, Rotation3, Unit, Vector3};
use rand::RngExt;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Generator settings (not the anatomy: that comes from the seed).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhantomConfig {
    /// Isotropic voxel size (mm).
    pub spacing_mm: f64,
    /// Margin around the heart and apical window (mm).
    pub margin_mm: f64,
    /// Distance of the skin (apical window) beyond the LV apex (mm); matches `ReferenceConfig`.
    pub window_offset_mm: f64,
    /// Valve band half width (spec §1).
    pub valve_half_width_mm: f64,
    /// Amplitude scale of the smooth shape irregularity (1 = default).
    pub irregularity: f64,
}

impl Default for PhantomConfig {
    fn default() -> Self {
        Self {
            spacing_mm: 1.0,
            margin_mm: 10.0,
            window_offset_mm: 25.0,
            valve_half_width_mm: 2.5,
            irregularity: 1.0,
        }
    }
}

/// A phantom setting out of its range: the field, what it must be, and its value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} must be {requirement}, got {value}")]
pub struct PhantomConfigError {
    pub field: &'static str,
    pub requirement: &'static str,
    pub value: f64,
}

impl PhantomConfig {
    pub fn validate(&self) -> Result<(), PhantomConfigError> {
        let checks = [
            (
                "spacing_mm",
                self.spacing_mm,
                "in [0.2, 5]",
                (0.2..=5.0).contains(&self.spacing_mm),
            ),
            (
                "margin_mm",
                self.margin_mm,
                ">= 0",
                self.margin_mm >= 0.0 && self.margin_mm.is_finite(),
            ),
            (
                "window_offset_mm",
                self.window_offset_mm,
                "in (5, 80)",
                self.window_offset_mm > 5.0 && self.window_offset_mm < 80.0,
            ),
            (
                "valve_half_width_mm",
                self.valve_half_width_mm,
                "in (0, 10)",
                self.valve_half_width_mm > 0.0 && self.valve_half_width_mm < 10.0,
            ),
            (
                "irregularity",
                self.irregularity,
                "in [0, 3]",
                (0.0..=3.0).contains(&self.irregularity),
            ),
        ];
        match checks.into_iter().find(|c| !c.3) {
            Some((field, value, requirement, _)) => Err(PhantomConfigError {
                field,
                requirement,
                value,
            }),
            None => Ok(()),
        }
    }
}

/// The anatomical parameters drawn for one seed (mm, radians). Kept for provenance and tests.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PhantomParams {
    pub seed: u64,
    pub lv_length_mm: f64,
    pub lv_diameter_mm: f64,
    pub wall_mm: f64,
    pub rv_width_mm: f64,
    pub la_axes_mm: [f64; 3],
    pub ra_axes_mm: [f64; 3],
    pub tv_offset_mm: f64,
    pub aorta_radius_mm: f64,
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
    pub roll_deg: f64,
}

/// Smooth radial perturbation of an implicit solid: `1 + sum a_k sin(w_k . u + phi_k)` over
/// directions `u` from the solid's centre.
#[derive(Debug, Clone)]
struct Wobble {
    terms: Vec<(Vector3<f64>, f64, f64)>,
}

impl Wobble {
    fn new(r: &mut crate::util::Rng, amplitude: f64) -> Self {
        let terms = (0..3)
            .map(|_| {
                let dir = random_unit(r);
                let freq = r.random_range(1.5..3.2);
                let amp = amplitude * r.random_range(0.3..1.0);
                let phase = r.random_range(0.0..std::f64::consts::TAU);
                (dir * freq, amp, phase)
            })
            .collect();
        Self { terms }
    }
    #[inline]
    fn at(&self, u: &Vector3<f64>) -> f64 {
        1.0 + self.terms.iter().map(|(w, a, p)| a * (w.dot(u) + p).sin()).sum::<f64>()
    }
}

/// An ellipsoid with a wobble; `level(p) < 1` inside.
#[derive(Debug, Clone)]
struct Blob {
    center: Vector3<f64>,
    inv_axes: Vector3<f64>,
    wobble: Wobble,
    /// Squared radius of a sphere that contains the blob (fast rejection).
    bound_sq: f64,
}

impl Blob {
    fn new(center: Vector3<f64>, axes: Vector3<f64>, wobble: Wobble) -> Self {
        let max_wobble = 1.0 + wobble.terms.iter().map(|t| t.1.abs()).sum::<f64>();
        let r = axes.max() * max_wobble + 1e-6;
        Self {
            center,
            inv_axes: axes.map(|a| 1.0 / a),
            wobble,
            bound_sq: r * r,
        }
    }
    /// Normalised radius divided by the wobble: < 1 inside.
    #[inline]
    fn level(&self, p: &Vector3<f64>) -> f64 {
        if (p - self.center).norm_squared() > self.bound_sq {
            return f64::INFINITY;
        }
        let q = (p - self.center).component_mul(&self.inv_axes);
        let n = q.norm();
        if n < 1e-12 {
            return 0.0;
        }
        n / self.wobble.at(&(q / n))
    }
    /// The same blob grown by `d` mm along every axis.
    fn grown(&self, d: f64) -> Blob {
        Blob::new(self.center, self.inv_axes.map(|i| 1.0 / i + d), self.wobble.clone())
    }
    #[inline]
    fn inside(&self, p: &Vector3<f64>) -> bool {
        self.level(p) < 1.0
    }
}

/// A straight tube of radius `radius` around the segment `a..b`.
#[derive(Debug, Clone)]
struct Tube {
    a: Vector3<f64>,
    b: Vector3<f64>,
    radius: f64,
}

impl Tube {
    #[inline]
    fn distance(&self, p: &Vector3<f64>) -> f64 {
        let ab = self.b - self.a;
        let t = ((p - self.a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
        (p - (self.a + ab * t)).norm()
    }
    #[inline]
    fn inside(&self, p: &Vector3<f64>) -> bool {
        self.distance(p) < self.radius
    }
}

/// The heart model in frame H.
#[derive(Clone)]
struct Heart {
    lv_cavity: Blob,
    lv_outer: Blob,
    rv: Blob,
    rv_outer: Blob,
    la: Blob,
    la_outer: Blob,
    ra: Blob,
    ra_outer: Blob,
    aorta: Tube,
    pa: Tube,
    tv_z: f64,
    myo_base_z: f64,
    /// The mitral annulus plane along `z_H` (0 at ED; it descends towards the apex in systole).
    base_z: f64,
    lungs: [Blob; 2],
    /// LV and RV epicardium grown by the pericardium thickness.
    pericardium: [Blob; 2],
    /// Skin plane: points with `z_H > skin_z` are outside the body (beyond the apical window).
    skin_z: f64,
    chest_wall_mm: f64,
}

impl Heart {
    /// Label code at heart-frame point `p` (mm).
    fn label(&self, p: &Vector3<f64>) -> u8 {
        if p.z > self.skin_z {
            return code::BACKGROUND;
        }
        self.cardiac(p).unwrap_or_else(|| self.surroundings(p))
    }

    /// What does not beat: lungs, chest wall, soft tissue (inside the body, outside the heart).
    fn surroundings(&self, p: &Vector3<f64>) -> u8 {
        if self.lungs.iter().any(|l| l.inside(p)) {
            return code::LUNG;
        }
        if p.z > self.skin_z - self.chest_wall_mm {
            return code::CHEST_WALL;
        }
        code::SOFT_TISSUE
    }

    /// The heart's own labels at `p` (chambers, vessels, walls, pericardium), inside the body.
    fn cardiac(&self, p: &Vector3<f64>) -> Option<u8> {
        let z = p.z;
        // Aorta and PA first: they sit on top of the outflow tracts.
        let base = self.base_z;
        if self.aorta.inside(p) && z < 6.0 + base {
            return Some(code::AO);
        }
        let in_lv_cavity = self.lv_cavity.inside(p);
        if in_lv_cavity && z >= base {
            return Some(code::LV);
        }
        let in_lv_outer = self.lv_outer.inside(p);
        if in_lv_outer && !in_lv_cavity && z >= self.myo_base_z {
            return Some(code::MYO);
        }
        if self.pa.inside(p) && z < self.tv_z + 12.0 && !in_lv_outer {
            return Some(code::PA);
        }
        if z >= self.tv_z && self.rv.inside(p) && !in_lv_outer {
            return Some(code::RV);
        }
        if z < base && self.la.inside(p) {
            return Some(code::LA);
        }
        if z < self.tv_z && self.ra.inside(p) && !self.la.inside(p) {
            return Some(code::RA);
        }
        // Walls: aortic / pulmonary wall, RV free wall, atrial walls.
        let vessel_wall =
            self.aorta.distance(p) < self.aorta.radius + 2.0 || self.pa.distance(p) < self.pa.radius + 1.5;
        if vessel_wall
            || (z >= self.tv_z - 3.0 && self.rv_outer.inside(p) && !in_lv_outer)
            || (z < 1.0 + base && self.la_outer.inside(p))
            || (z < self.tv_z + 1.0 && self.ra_outer.inside(p))
        {
            return Some(code::CARDIAC_WALL);
        }
        if self.pericardium.iter().any(|b| b.inside(p)) {
            return Some(code::PERICARDIUM);
        }
        None
    }
}

fn random_unit(r: &mut crate::util::Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            r.random_range(-1.0..1.0),
            r.random_range(-1.0..1.0),
            r.random_range(-1.0..1.0),
        );
        let n = v.norm();
        if n > 1e-3 && n <= 1.0 {
            return v / n;
        }
    }
}

/// Draw the anatomy of `seed` and build the heart model plus its placement in the world.
fn build(seed: u64, cfg: &PhantomConfig) -> (Heart, PhantomParams, Rotation3<f64>) {
    let mut r = rng(seed, 0x9ea7);
    let irr = 0.045 * cfg.irregularity;
    // LV
    let lv_len = r.random_range(72.0..90.0);
    let lv_d = r.random_range(40.0..54.0);
    let wall = r.random_range(8.0..11.0);
    let rr = lv_d / 2.0;
    let c = 0.58 * lv_len;
    let zc = lv_len - c;
    let lv_cavity = Blob::new(
        Vector3::new(0.0, 0.0, zc),
        Vector3::new(rr, rr * r.random_range(0.92..1.05), c),
        Wobble::new(&mut r, irr * 0.6),
    );
    let lv_outer = Blob::new(
        lv_cavity.center,
        Vector3::new(rr + wall, 1.0 / lv_cavity.inv_axes.y + wall, c + 0.8 * wall),
        lv_cavity.wobble.clone(),
    );
    let outer = rr + wall;
    // RV: ellipsoid wrapping the septum anteriorly and to the right, minus the LV epicardium.
    let tv_z = r.random_range(4.0..10.0);
    let rv_w = r.random_range(30.0..42.0);
    let rv_apex_z = r.random_range(0.62..0.78) * lv_len;
    let rv_zc = tv_z + 0.3 * (rv_apex_z - tv_z);
    let rv_c = rv_apex_z - rv_zc;
    let rv_ax = rv_w / 2.0 + 0.5 * outer;
    let rv_xc = -0.5 * outer - rv_w / 2.0;
    let rv_yc = r.random_range(3.0..8.0);
    let rv_ay = r.random_range(30.0..38.0);
    let rv = Blob::new(
        Vector3::new(rv_xc, rv_yc, rv_zc),
        Vector3::new(rv_ax, rv_ay, rv_c),
        Wobble::new(&mut r, irr),
    );
    let rv_outer = rv.grown(r.random_range(3.0..5.0));
    let Atria {
        la,
        la_outer,
        la_axes,
        ra,
        ra_outer,
        ra_axes,
    } = atria(&mut r, irr, outer, tv_z);
    // Aorta: from the LV outflow anterior to the MV towards base, right and anterior.
    let ao_r = r.random_range(12.0..15.5);
    let ao_start = Vector3::new(-0.25 * rr, ao_r + r.random_range(6.0..9.0), 2.0);
    let ao_dir = Vector3::new(-0.35, r.random_range(0.3..0.5), -0.87).normalize();
    let aorta = Tube {
        a: ao_start,
        b: ao_start + ao_dir * 60.0,
        radius: ao_r,
    };
    // Pulmonary artery: from the RV outflow (anterior, basal), crossing in front of the aorta.
    let pa_start = Vector3::new(rv_xc * 0.4, rv_yc + 0.75 * rv_ay, tv_z + 4.0);
    let pa_dir = Vector3::new(0.5, 0.15, -0.85).normalize();
    let pa = Tube {
        a: pa_start,
        b: pa_start + pa_dir * 45.0,
        radius: r.random_range(10.0..12.5),
    };
    let lungs = lungs(&mut r, outer, rv_xc - rv_ax, lv_len);
    let apex_z = lv_len + 0.8 * wall;
    let skin_z = lv_len + cfg.window_offset_mm;
    let pericardium = [lv_outer.grown(2.0), rv_outer.grown(2.0)];
    let heart = Heart {
        lv_cavity,
        lv_outer,
        rv,
        rv_outer,
        la,
        la_outer,
        ra,
        ra_outer,
        aorta,
        pa,
        tv_z,
        myo_base_z: -0.5 * wall,
        base_z: 0.0,
        lungs,
        pericardium,
        skin_z,
        chest_wall_mm: r.random_range(10.0..(skin_z - apex_z - 4.0).max(11.0)),
    };
    let (az, el, roll, world_from_heart) = placement(&mut r);
    let params = PhantomParams {
        seed,
        lv_length_mm: lv_len,
        lv_diameter_mm: lv_d,
        wall_mm: wall,
        rv_width_mm: rv_w,
        la_axes_mm: la_axes.into(),
        ra_axes_mm: ra_axes.into(),
        tv_offset_mm: tv_z,
        aorta_radius_mm: ao_r,
        azimuth_deg: az.to_degrees(),
        elevation_deg: el.to_degrees(),
        roll_deg: roll.to_degrees(),
    };
    (heart, params, world_from_heart)
}

/// The atria of [`build`] (its draws, in its order): each blob and its wall, and the axes drawn.
struct Atria {
    la: Blob,
    la_outer: Blob,
    la_axes: Vector3<f64>,
    ra: Blob,
    ra_outer: Blob,
    ra_axes: Vector3<f64>,
}

/// The LA behind the mitral annulus and the RA behind the tricuspid annulus (at `tv_z`), right of
/// the LV epicardium at `outer`; `irr` is the wobble amplitude.
fn atria(r: &mut Rng, irr: f64, outer: f64, tv_z: f64) -> Atria {
    // LA behind the mitral annulus: posterior, towards the base.
    let la_axes = Vector3::new(
        r.random_range(18.0..23.0),
        r.random_range(15.0..20.0),
        r.random_range(22.0..28.0),
    );
    let la = Blob::new(
        Vector3::new(r.random_range(-2.0..4.0), r.random_range(-7.0..-3.0), -0.78 * la_axes.z),
        la_axes,
        Wobble::new(r, irr),
    );
    let la_outer = la.grown(2.5);
    // RA behind the tricuspid annulus.
    let ra_axes = Vector3::new(
        r.random_range(17.0..22.0),
        r.random_range(15.0..20.0),
        r.random_range(19.0..25.0),
    );
    let ra = Blob::new(
        Vector3::new(
            -outer - r.random_range(11.0..16.0),
            r.random_range(-3.0..3.0),
            tv_z - 0.74 * ra_axes.z,
        ),
        ra_axes,
        Wobble::new(r, irr),
    );
    let ra_outer = ra.grown(2.5);
    Atria {
        la,
        la_outer,
        la_axes,
        ra,
        ra_outer,
        ra_axes,
    }
}

/// The lungs lateral to both ventricles: beyond the LV epicardium (at `outer` on +x_H) and the
/// RV's right edge (`right_edge` on x_H).
fn lungs(r: &mut Rng, outer: f64, right_edge: f64, lv_len: f64) -> [Blob; 2] {
    let gap_l = r.random_range(14.0..22.0);
    let gap_r = r.random_range(14.0..22.0);
    let lung_axes = Vector3::new(35.0, 70.0, 90.0);
    [
        Blob::new(
            Vector3::new(outer + gap_l + lung_axes.x, -10.0, 0.2 * lv_len),
            lung_axes,
            Wobble::new(r, 0.05),
        ),
        Blob::new(
            Vector3::new(right_edge - gap_r - lung_axes.x, -10.0, 0.0),
            lung_axes,
            Wobble::new(r, 0.05),
        ),
    ]
}

/// The heart's placement: long axis left-anterior-inferior in LPS (+x left, +y posterior, +z
/// superior); azimuth, elevation and roll (radians) and `world_from_heart`.
fn placement(r: &mut Rng) -> (f64, f64, f64, Rotation3<f64>) {
    let az = r.random_range(35f64..55.0).to_radians();
    let el = r.random_range(22f64..38.0).to_radians();
    let roll = r.random_range(-15f64..15.0).to_radians();
    let z_h = Vector3::new(el.cos() * az.cos(), -el.cos() * az.sin(), -el.sin());
    let anterior = Vector3::new(0.0, -1.0, 0.0);
    let y0 = (anterior - z_h * anterior.dot(&z_h)).normalize();
    let y_h = Rotation3::from_axis_angle(&Unit::new_normalize(z_h), roll) * y0;
    let x_h = y_h.cross(&z_h);
    let world_from_heart = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x_h, y_h, z_h]));
    (az, el, roll, world_from_heart)
}

impl Blob {
    fn axes(&self) -> Vector3<f64> {
        self.inv_axes.map(|i| 1.0 / i)
    }
    /// The blob with new axes and centre, its shape irregularity kept.
    fn reshaped(&self, center: Vector3<f64>, axes: Vector3<f64>) -> Blob {
        Blob::new(center, axes, self.wobble.clone())
    }
}

/// Volume of an ellipsoid shell between the axes `inner` and `inner + (t, t, 0.8 t)` (up to the
/// constant `4 pi / 3`): the myocardium of the LV, whose mass the cycle conserves.
fn shell_volume(inner: &Vector3<f64>, t: f64) -> f64 {
    (inner.x + t) * (inner.y + t) * (inner.z + 0.8 * t) - inner.x * inner.y * inner.z
}

impl Heart {
    /// The heart at resting-cycle phase `psi` (docs/anatomy.md, "The beating heart"): the apex is
    /// fixed (it sits under the window), the ventricles shorten along their long axes and narrow
    /// (volumes from the seed's ejection fractions), the mitral and tricuspid annuli descend with
    /// them and carry the atria, which fill in systole and empty in diastole; the LV wall thickens
    /// as its cavity shrinks with the myocardial volume conserved. At ED (`psi = 0`) this is the
    /// still heart exactly.
    fn at_phase(&self, f: &super::cycle::CycleParams, psi: f64) -> Heart {
        use super::cycle::{atrial_filling, atrium_scale, ventricle_scale, ventricular_contraction};
        let (c, a) = (ventricular_contraction(psi), atrial_filling(psi));
        let mut h = self.clone();
        if c > 0.0 {
            // LV: the apex tip stays, the cavity is scaled about it
            let lv = ventricle_scale(c, f.lv_ejection_fraction, f.lv_long_shortening);
            let ax = self.lv_cavity.axes();
            let apex = self.lv_cavity.center.z + ax.z;
            let cav_axes = Vector3::new(ax.x * lv.radial, ax.y * lv.radial, ax.z * lv.long);
            let cav_center = Vector3::new(self.lv_cavity.center.x, self.lv_cavity.center.y, apex - cav_axes.z);
            h.lv_cavity = self.lv_cavity.reshaped(cav_center, cav_axes);
            // the myocardium keeps its volume: the wall thickens by bisection on the shell
            let wall0 = self.lv_outer.axes().x - ax.x;
            let mass = shell_volume(&ax, wall0);
            let (mut lo, mut hi) = (wall0, 4.0 * wall0);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if shell_volume(&cav_axes, mid) < mass {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            let t = 0.5 * (lo + hi);
            let out_axes = Vector3::new(cav_axes.x + t, cav_axes.y + t, cav_axes.z + 0.8 * t);
            h.lv_outer = self.lv_outer.reshaped(cav_center, out_axes);
            // the base plane keeps its relative place on the shortened cavity
            let base_z = apex - (apex - self.base_z) * lv.long;
            h.base_z = base_z;
            h.myo_base_z = self.myo_base_z + base_z;
            let shift = Vector3::new(0.0, 0.0, base_z - self.base_z);
            h.aorta.a += shift;
            h.aorta.b += shift;
            // RV: its apex stays, the tricuspid annulus descends, the free wall moves in
            let rv = ventricle_scale(c, f.rv_ejection_fraction, f.rv_long_shortening);
            let rax = self.rv.axes();
            let rv_apex = self.rv.center.z + rax.z;
            let septal_x = self.rv.center.x + rax.x;
            let new_rax = Vector3::new(rax.x * rv.radial, rax.y * rv.radial, rax.z * rv.long);
            let rv_center = Vector3::new(septal_x - new_rax.x, self.rv.center.y, rv_apex - new_rax.z);
            h.rv = self.rv.reshaped(rv_center, new_rax);
            let rv_wall = self.rv_outer.axes().x - rax.x;
            h.rv_outer = h.rv.grown(rv_wall);
            h.tv_z = rv_apex - (rv_apex - self.tv_z) * rv.long;
            let tv_shift = Vector3::new(0.0, 0.0, h.tv_z - self.tv_z);
            h.pa.a += tv_shift;
            h.pa.b += tv_shift;
            h.pericardium = [h.lv_outer.grown(2.0), h.rv_outer.grown(2.0)];
        }
        // atria: attached to their annuli, scaled about them by their filling
        let k_la = atrium_scale(a, f.la_emptying_fraction);
        let k_ra = atrium_scale(a, f.ra_emptying_fraction);
        if c > 0.0 || a > 0.0 {
            let la = &self.la;
            let la_center = Vector3::new(la.center.x, la.center.y, h.base_z + (la.center.z - self.base_z) * k_la);
            h.la = la.reshaped(la_center, la.axes() * k_la);
            h.la_outer = h.la.grown(2.5);
            let ra = &self.ra;
            let ra_center = Vector3::new(ra.center.x, ra.center.y, h.tv_z + (ra.center.z - self.tv_z) * k_ra);
            h.ra = ra.reshaped(ra_center, ra.axes() * k_ra);
            h.ra_outer = h.ra.grown(2.5);
        }
        h
    }
}

/// Generate the phantom of `seed`: label volume (LPS world, heart-frame origin = mitral annulus
/// centre at world origin) with valves derived, plus the drawn parameters.
pub fn generate_with_params(seed: u64, cfg: &PhantomConfig) -> (LabelVolume, PhantomParams) {
    generate_at_phase_with_params(seed, cfg, 0.0)
}

/// The phantom of `seed` at resting-cycle phase `psi` in `[0, 1)` (0 = end-diastole, the still
/// phantom byte for byte; [`super::cycle::ES_PHASE`] = end-systole), in the same voxel grid for
/// every phase (the still heart's box holds the whole cycle), valves open or closed as the phase
/// has them.
pub fn generate_at_phase(seed: u64, cfg: &PhantomConfig, psi: f64) -> LabelVolume {
    generate_at_phase_with_params(seed, cfg, psi).0
}

/// Volumes (ml) of the LV, RV, LA and RA cavities of `seed` at phase `psi`, counted on the label
/// volume before the valves are painted over them (the valves are bands, not volume).
pub fn chamber_volumes_ml(seed: u64, cfg: &PhantomConfig, psi: f64) -> [f64; 4] {
    let (vol, _) = generate_inner(seed, cfg, psi, false);
    let ml = cfg.spacing_mm.powi(3) / 1000.0;
    [code::LV, code::RV, code::LA, code::RA].map(|c| vol.data.iter().filter(|&&v| v == c).count() as f64 * ml)
}

/// Voxels of the myocardium (`code::MYO`) of `seed` at phase `psi` (its volume is conserved).
#[cfg(test)]
pub(crate) fn myocardium_voxels(seed: u64, cfg: &PhantomConfig, psi: f64) -> usize {
    let (vol, _) = generate_inner(seed, cfg, psi, false);
    vol.data.iter().filter(|&&v| v == code::MYO).count()
}

fn generate_at_phase_with_params(seed: u64, cfg: &PhantomConfig, psi: f64) -> (LabelVolume, PhantomParams) {
    generate_inner(seed, cfg, psi, true)
}

fn generate_inner(seed: u64, cfg: &PhantomConfig, psi: f64, paint_valves: bool) -> (LabelVolume, PhantomParams) {
    let (still, params, world_from_heart) = build(seed, cfg);
    let psi = psi.rem_euclid(1.0);
    let heart = if psi == 0.0 {
        still.clone()
    } else {
        still.at_phase(&super::cycle::CycleParams::of_seed(seed), psi)
    };
    let grid = Grid::of(&still, &world_from_heart, cfg);
    let data = grid.fill(|p| heart.label(p));
    let mut vol = grid.volume(data);
    if paint_valves {
        paint_valves_at(&mut vol, cfg, psi);
    }
    (vol, params)
}

fn paint_valves_at(vol: &mut LabelVolume, cfg: &PhantomConfig, psi: f64) {
    if super::cycle::av_valves_open(psi) {
        valves::derive_open_valves(vol, cfg.valve_half_width_mm, OPEN_LEAFLET_MM);
    } else {
        valves::derive_valves(vol, cfg.valve_half_width_mm);
    }
}

/// The voxel grid of a phantom: the box of the still heart, its atria and the apical window
/// (it holds every phase of the cycle: the beating heart stays inside the still one's box).
struct Grid {
    lo: Vector3<f64>,
    dims: [usize; 3],
    spacing: f64,
    heart_from_world: Rotation3<f64>,
}

impl Grid {
    fn of(still: &Heart, world_from_heart: &Rotation3<f64>, cfg: &PhantomConfig) -> Grid {
        // Heart-frame box that holds the heart, the atria and the apical window.
        let lo_h = Vector3::new(still.ra.center.x - 1.0 / still.ra.inv_axes.x - 8.0, -45.0, -62.0);
        let hi_h = Vector3::new(
            still.lv_outer.center.x + 1.0 / still.lv_outer.inv_axes.x + 12.0,
            55.0,
            still.skin_z + 4.0,
        );
        let mut lo = Vector3::repeat(f64::MAX);
        let mut hi = Vector3::repeat(f64::MIN);
        for cx in [lo_h.x, hi_h.x] {
            for cy in [lo_h.y, hi_h.y] {
                for cz in [lo_h.z, hi_h.z] {
                    let w = world_from_heart * Vector3::new(cx, cy, cz);
                    lo = lo.inf(&w);
                    hi = hi.sup(&w);
                }
            }
        }
        let s = cfg.spacing_mm;
        let lo = (lo - Vector3::repeat(cfg.margin_mm)).map(|v| (v / s).floor() * s);
        let hi = hi + Vector3::repeat(cfg.margin_mm);
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / s).ceil() as usize + 1);
        Grid {
            lo,
            dims,
            spacing: s,
            heart_from_world: world_from_heart.inverse(),
        }
    }

    /// `label(heart-frame point)` at every voxel centre, in parallel over slabs.
    fn fill(&self, label: impl Fn(&Vector3<f64>) -> u8 + Sync) -> Vec<u8> {
        self.fill_indexed(|_, p| label(p))
    }

    /// As [`Grid::fill`], with the voxel's flat index too.
    fn fill_indexed(&self, label: impl Fn(usize, &Vector3<f64>) -> u8 + Sync) -> Vec<u8> {
        let (dims, lo, s) = (self.dims, self.lo, self.spacing);
        let mut data = vec![0u8; dims[0] * dims[1] * dims[2]];
        let slab = dims[0] * dims[1];
        data.par_chunks_mut(slab).enumerate().for_each(|(k, plane)| {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let w = Vector3::new(lo.x + i as f64 * s, lo.y + j as f64 * s, lo.z + k as f64 * s);
                    plane[i + dims[0] * j] = label(k * slab + i + dims[0] * j, &(self.heart_from_world * w));
                }
            }
        });
        data
    }

    fn volume(&self, data: Vec<u8>) -> LabelVolume {
        let mut aff = Matrix4::identity();
        for a in 0..3 {
            aff[(a, a)] = self.spacing;
            aff[(a, 3)] = self.lo[a];
        }
        LabelVolume::new(self.dims, data, aff).expect("phantom dims and affine are valid by construction")
    }
}

/// The phantom of `seed` at the phases `k / n`, `k = 0..n` (what [`generate_at_phase`] gives for
/// each, byte for byte), faster: what does not beat (lungs, chest wall, soft tissue) is
/// evaluated once for the whole cycle.
pub(crate) fn generate_cine(seed: u64, cfg: &PhantomConfig, n: usize) -> Vec<LabelVolume> {
    let (still, _, world_from_heart) = build(seed, cfg);
    let grid = Grid::of(&still, &world_from_heart, cfg);
    let body = grid.fill(|p| {
        if p.z > still.skin_z {
            code::BACKGROUND
        } else {
            still.surroundings(p)
        }
    });
    let params = super::cycle::CycleParams::of_seed(seed);
    (0..n.max(1))
        .map(|k| {
            let psi = k as f64 / n.max(1) as f64;
            let heart = if psi == 0.0 {
                still.clone()
            } else {
                still.at_phase(&params, psi)
            };
            let data = grid.fill_indexed(|i, p| {
                if p.z > heart.skin_z {
                    code::BACKGROUND
                } else {
                    heart.cardiac(p).unwrap_or(body[i])
                }
            });
            let mut vol = grid.volume(data);
            paint_valves_at(&mut vol, cfg, psi);
            vol
        })
        .collect()
}

/// Length of an open AV valve leaflet drawn into its ventricle (mm): the mitral posterior
/// leaflet's 10-15 mm; the anterior one is longer, the tricuspid ones similar.
pub(crate) const OPEN_LEAFLET_MM: f64 = 12.0;

/// Generate the phantom of `seed` (see [`generate_with_params`]).
pub fn generate(seed: u64, cfg: &PhantomConfig) -> LabelVolume {
    generate_with_params(seed, cfg).0
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn same_seed_same_volume_and_seeds_differ() {
        let cfg = PhantomConfig {
            spacing_mm: 3.0,
            ..Default::default()
        };
        let a = generate(3, &cfg);
        let b = generate(3, &cfg);
        let c = generate(4, &cfg);
        assert_eq!(a, b);
        assert_ne!(a.data, c.data);
    }
    #[test]
    fn phase_zero_is_the_still_phantom_and_the_grid_is_shared() {
        let cfg = PhantomConfig {
            spacing_mm: 3.0,
            ..Default::default()
        };
        let still = generate(5, &cfg);
        assert_eq!(
            generate_at_phase(5, &cfg, 0.0),
            still,
            "ED is the still heart, byte for byte"
        );
        for psi in [0.2, super::super::cycle::ES_PHASE, 0.5, 0.9] {
            let v = generate_at_phase(5, &cfg, psi);
            assert_eq!(v.dims, still.dims, "one grid for the whole cycle");
            assert_eq!(v.world_from_voxel, still.world_from_voxel);
            assert_ne!(v.data, still.data, "the heart moves at {psi}");
        }
        // open AV valves in diastole, a closed band in systole: different valve voxels
        let count = |v: &LabelVolume, c: u8| v.data.iter().filter(|&&x| x == c).count();
        let fine = PhantomConfig {
            spacing_mm: 1.5,
            ..Default::default()
        };
        let (sys, dia) = (generate_at_phase(5, &fine, 0.2), generate_at_phase(5, &fine, 0.7));
        assert!(count(&sys, code::MV) > 0 && count(&dia, code::MV) > 0);
        assert_ne!(count(&sys, code::MV), count(&dia, code::MV));
    }

    #[test]
    fn the_cine_is_every_phase_byte_for_byte() {
        let cfg = PhantomConfig {
            spacing_mm: 3.0,
            ..Default::default()
        };
        let cine = generate_cine(9, &cfg, 5);
        assert_eq!(cine.len(), 5);
        for (k, v) in cine.iter().enumerate() {
            assert_eq!(*v, generate_at_phase(9, &cfg, k as f64 / 5.0), "phase {k} / 5");
        }
    }

    /// The targets of the beating heart: every seed's LV ejection fraction in 0.45-0.75 and its LA
    /// at least 15 % larger at end-systole than at end-diastole, measured on the voxels; the
    /// myocardium keeps its volume within 10 %.
    #[test]
    fn every_seed_beats_within_normal_adult_ranges() {
        use super::super::cycle::ES_PHASE;
        let cfg = PhantomConfig {
            spacing_mm: 2.0,
            ..Default::default()
        };
        for seed in (1..=12).chain(101..=120) {
            let ed = chamber_volumes_ml(seed, &cfg, 0.0);
            let es = chamber_volumes_ml(seed, &cfg, ES_PHASE);
            let ef = 1.0 - es[0] / ed[0];
            assert!(
                (0.45..=0.75).contains(&ef),
                "seed {seed}: LV EF {ef:.3} ({ed:?} -> {es:?})"
            );
            let rv_ef = 1.0 - es[1] / ed[1];
            assert!((0.35..=0.75).contains(&rv_ef), "seed {seed}: RV EF {rv_ef:.3}");
            assert!(es[2] >= 1.15 * ed[2], "seed {seed}: LA {:.1} -> {:.1} ml", ed[2], es[2]);
            assert!(es[3] > ed[3], "seed {seed}: RA {:.1} -> {:.1} ml", ed[3], es[3]);
            if seed % 4 == 1 {
                let (m0, m1) = (
                    myocardium_voxels(seed, &cfg, 0.0),
                    myocardium_voxels(seed, &cfg, ES_PHASE),
                );
                let change = m1 as f64 / m0 as f64 - 1.0;
                assert!(change.abs() < 0.10, "seed {seed}: myocardium {m0} -> {m1} voxels");
            }
        }
    }
    #[test]
    fn config_validation() {
        assert!(PhantomConfig::default().validate().is_ok());
        assert!(PhantomConfig {
            spacing_mm: 0.0,
            ..Default::default()
        }
        .validate()
        .is_err());
        assert!(PhantomConfig {
            irregularity: f64::NAN,
            ..Default::default()
        }
        .validate()
        .is_err());
    }
}
