//! Anatomical features of one view (spec §3, paper Sec. II-B): per-entity area, visibility,
//! mean polar angle and radius, LV-relative area ratio, the pairwise offsets of `P_tar` and the
//! global polar angle `phi_all`, from a class map or from per-class instance masks.
//!
//! [`FeatureExtractor`] precomputes the polar coordinates of every pixel of one [`SectorGeometry`]
//! once, so that one call is a single allocation-free pass over the pixels.
//!
//! **Mean polar angle.** `theta_c` is the arithmetic mean of the per-pixel `theta` in `(-pi, pi]`,
//! not a circular mean: inside the imaging sector `|theta| <= theta_h` (40 deg by default, always
//! below 90 deg), so the angles never straddle the `+-pi` cut and the arithmetic mean is exact.
//! Only the pairwise differences are wrapped ([`wrap_to_pi`]), which matters for synthetic inputs.
//!
//! **Pixels counted.** By default only pixels inside the sector are counted
//! ([`FeatureConfig::sector_only`]); spec §2 makes everything outside background, so for label
//! slices this changes nothing, and it discards segmentation spill outside the imaged region.

use super::entities::{a4c, Entity, NUM_CLASSES};
use crate::sim::SectorGeometry;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Errors from feature extraction (all caused by the caller's data or settings).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FeatureError {
    #[error("invalid sector geometry")]
    Geometry(#[from] crate::sim::GeometryError),
    #[error("invalid feature config: {0}")]
    Config(String),
    #[error("class map has {got} pixels, expected {height}x{width} = {expected}")]
    MapSize {
        got: usize,
        expected: usize,
        height: usize,
        width: usize,
    },
    #[error("instance {index}: mask has {got} {unit}, expected {expected} for a {height}x{width} image")]
    MaskSize {
        index: usize,
        got: usize,
        expected: usize,
        unit: &'static str,
        height: usize,
        width: usize,
    },
    #[error("instance {index}: class id {class_id} is not a segmentation class (0..{NUM_CLASSES})")]
    ClassId { index: usize, class_id: usize },
}

/// Settings of the feature extraction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureConfig {
    /// Minimum area for an entity to count as visible, in pixels of a 256x256 image; scaled by
    /// [`SectorGeometry::area_scale`] for other image sizes (spec §3, default 40).
    pub min_visible_px: f64,
    /// Count only pixels inside the imaging sector (default true).
    pub sector_only: bool,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            min_visible_px: 40.0,
            sector_only: true,
        }
    }
}

impl FeatureConfig {
    pub fn validate(&self) -> Result<(), FeatureError> {
        if !(self.min_visible_px.is_finite() && self.min_visible_px >= 0.0) {
            return Err(FeatureError::Config(format!(
                "min_visible_px must be finite and >= 0, got {}",
                self.min_visible_px
            )));
        }
        Ok(())
    }
}

/// Features of one entity in one view.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EntityFeatures {
    pub entity: Entity,
    /// Pixel count `S_c`.
    pub area_px: u64,
    /// `S_c > 0` and `S_c >=` the scaled visibility threshold ([`ViewFeatures::visible_threshold_px`]).
    pub visible: bool,
    /// Mean polar angle of the entity's pixels (rad, 0 on the beam axis, positive to the image
    /// right); 0 when the entity has no pixel.
    pub theta_rad: f64,
    /// Mean normalised radius (fraction of the depth D, in [0, 1]); 0 when no pixel.
    pub r_norm: f64,
    /// `S_c / S_LV` when LV is visible, else 0 (1 for LV itself when visible).
    pub alpha: f64,
}

impl EntityFeatures {
    fn empty(entity: Entity) -> Self {
        Self {
            entity,
            area_px: 0,
            visible: false,
            theta_rad: 0.0,
            r_norm: 0.0,
            alpha: 0.0,
        }
    }
}

/// Offsets of one target pair `(first, second)` of `P_tar`; `None` unless both are visible.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairFeatures {
    pub first: Entity,
    pub second: Entity,
    /// `wrap_to_pi(theta_first - theta_second)` (rad).
    pub dtheta_rad: Option<f64>,
    /// `r_first - r_second` (fraction of the depth).
    pub dr_norm: Option<f64>,
}

/// All anatomical features of one view (the `/anatomy/features` payload, with the reward terms).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewFeatures {
    /// One entry per segmentation class, indexed by class id ([`Entity::ALL`] order).
    pub entities: [EntityFeatures; NUM_CLASSES],
    /// One entry per target pair, in [`a4c::P_TAR`] order.
    pub pairs: [PairFeatures; a4c::P_TAR.len()],
    /// Mean polar angle of the union of the visible `c_in` pixels (rad); 0 when none is visible.
    pub phi_all_rad: f64,
    /// Visibility threshold actually used (pixels of this image, after area scaling).
    pub visible_threshold_px: f64,
    /// The LV was not seen and is assumed ([`ViewFeatures::assume_lv_sliver`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub lv_assumed: bool,
}

impl Default for ViewFeatures {
    /// An empty view: nothing visible, every feature 0 or undefined.
    fn default() -> Self {
        Self {
            entities: Entity::ALL.map(EntityFeatures::empty),
            pairs: a4c::P_TAR.map(|(first, second)| PairFeatures {
                first,
                second,
                dtheta_rad: None,
                dr_norm: None,
            }),
            phi_all_rad: 0.0,
            visible_threshold_px: 0.0,
            lv_assumed: false,
        }
    }
}

impl ViewFeatures {
    /// Features of a class map (row-major `H x W`, 0 background, `1 + class id`, other codes
    /// ignored). Builds the lookup tables each call; in loops, keep a [`FeatureExtractor`].
    pub fn from_class_map(map: &[u8], geom: &SectorGeometry, config: &FeatureConfig) -> Result<Self, FeatureError> {
        FeatureExtractor::new(geom, config)?.from_class_map(map)
    }

    /// Features of instance masks `(class id, mask)`, united per class. Builds the lookup tables
    /// each call; in loops, keep a [`FeatureExtractor`].
    pub fn from_instances(
        instances: &[(usize, MaskRef<'_>)],
        geom: &SectorGeometry,
        config: &FeatureConfig,
    ) -> Result<Self, FeatureError> {
        FeatureExtractor::new(geom, config)?.from_instances(instances)
    }

    /// Features of one entity.
    pub fn entity(&self, e: Entity) -> &EntityFeatures {
        &self.entities[e.class_id()]
    }
    pub fn is_visible(&self, e: Entity) -> bool {
        self.entity(e).visible
    }
    pub fn alpha(&self, e: Entity) -> f64 {
        self.entity(e).alpha
    }
    /// Number of visible entities of `c_in`.
    pub fn n_visible_in(&self) -> usize {
        a4c::C_IN.iter().filter(|&&e| self.is_visible(e)).count()
    }

    /// The segmenter's blind spot for small chambers, as an anatomical prior: when the RV is
    /// visible and the LV is not, assume an LV sliver of `area_px` pixels (of this image) beside
    /// it and return `true`; otherwise change nothing and return `false`.
    ///
    /// Segmenters miss chambers under about 190 px of a 256 x 256 frame (docs/acquire.md,
    /// "Session 20"), and a view that shows the RV but no LV is in this anatomy almost always one
    /// with an LV sliver at the edge of the plane. With the LV missing every `alpha` of the state
    /// is 0 and the state says "one chamber, nothing else"; with the sliver assumed, the areas
    /// of the visible entities become relative to it, as ideal perception would give them. Only
    /// the areas are assumed: the sliver's position is unknown, so the pairs with the LV stay
    /// undefined and `phi_all` is that of the chambers seen.
    pub fn assume_lv_sliver(&mut self, area_px: f64) -> bool {
        let lv = Entity::LV.class_id();
        if self.entities[lv].visible || !self.is_visible(Entity::RV) || area_px.is_nan() || area_px < 1.0 {
            return false;
        }
        let lv_area = (self.entities[lv].area_px as f64).max(area_px.ceil());
        self.entities[lv].area_px = lv_area as u64;
        self.entities[lv].visible = true;
        for ef in self.entities.iter_mut() {
            ef.alpha = ef.area_px as f64 / lv_area;
        }
        self.lv_assumed = true;
        true
    }
}

/// Wrap an angle to `(-pi, pi]` (rad). NaN stays NaN.
pub(super) fn wrap_to_pi(angle_rad: f64) -> f64 {
    let a = (angle_rad + PI).rem_euclid(TAU) - PI;
    if a <= -PI {
        a + TAU
    } else {
        a
    }
}

/// One instance mask, row-major `H x W`.
#[derive(Debug, Clone, Copy)]
pub enum MaskRef<'a> {
    /// One byte per pixel, nonzero = inside.
    Bytes(&'a [u8]),
    /// Packed bits, pixel `p` is bit `p % 64` of word `p / 64` (`ceil(H W / 64)` words).
    Bits(&'a [u64]),
}

impl<'a> From<&'a [u8]> for MaskRef<'a> {
    fn from(m: &'a [u8]) -> Self {
        MaskRef::Bytes(m)
    }
}

impl<'a> From<&'a [u64]> for MaskRef<'a> {
    fn from(m: &'a [u64]) -> Self {
        MaskRef::Bits(m)
    }
}

/// End (exclusive) of the run of bytes equal to `keys[start]`, comparing 8 bytes at a time.
#[inline]
fn run_end(keys: &[u8], start: usize) -> usize {
    let key = keys[start];
    let mut i = start + 1;
    // short runs (label noise) end here, before the word loop
    if i < keys.len() && keys[i] != key {
        return i;
    }
    let pattern = u64::from_ne_bytes([key; 8]);
    let mut word = [0u8; 8];
    while i + 8 <= keys.len() {
        word.copy_from_slice(&keys[i..i + 8]);
        // little-endian: byte k of the chunk is bits 8k..8k+8, so the lowest set bit of the XOR
        // is in the first differing byte
        let diff = u64::from_le_bytes(word) ^ pattern;
        if diff != 0 {
            return i + (diff.trailing_zeros() / 8) as usize;
        }
        i += 8;
    }
    while i < keys.len() && keys[i] == key {
        i += 1;
    }
    i
}

/// Pixels of one image row that are counted, and where their polar values sit in the tables.
#[derive(Debug, Clone, Copy)]
struct RowSpan {
    /// Index of the first counted pixel in the image (row-major).
    pixel_start: usize,
    /// Number of counted pixels.
    len: usize,
    /// Index of the first pixel in the compact per-pixel buffers.
    table_start: usize,
    /// Index of this row's leading 0 in the prefix-sum tables (`len + 1` entries per row).
    cum_start: usize,
}

/// Pixel count and polar sums of the pixels sharing one key (a label code or a class bitset).
#[derive(Debug, Clone, Copy, Default)]
struct Bin {
    n: u64,
    sum_theta_rad: f64,
    sum_r_norm: f64,
}

impl Bin {
    #[inline]
    fn add(&mut self, other: &Bin) {
        self.n += other.n;
        self.sum_theta_rad += other.sum_theta_rad;
        self.sum_r_norm += other.sum_r_norm;
    }
}

/// Reusable feature extractor for one sector geometry: per-pixel polar lookup tables, the scaled
/// visibility threshold and a scratch buffer for instance masks.
#[derive(Debug, Clone)]
pub struct FeatureExtractor {
    geom: SectorGeometry,
    config: FeatureConfig,
    visible_threshold_px: f64,
    spans: Vec<RowSpan>,
    /// Per row, prefix sums of the polar angle (rad) of its counted pixels, starting at 0, so the
    /// sum over pixels `a..b` of a row is `cum[b] - cum[a]`.
    cum_theta_rad: Vec<f64>,
    /// Per row, prefix sums of the normalised radius, laid out like `cum_theta_rad`.
    cum_r_norm: Vec<f64>,
    /// Number of counted pixels.
    n_counted: usize,
    /// Per counted pixel, the bitset of classes whose instances cover it (bit = class id).
    scratch_bits: Vec<u8>,
}

impl FeatureExtractor {
    /// Tables for `geom`; fails on an invalid geometry or config.
    pub fn new(geom: &SectorGeometry, config: &FeatureConfig) -> Result<Self, FeatureError> {
        geom.validate()?;
        config.validate()?;
        let (h, w) = (geom.height, geom.width);
        let row_spans: Vec<(usize, usize)> = if config.sector_only {
            geom.row_spans()
        } else {
            vec![(0, w); h]
        };
        let mut spans = Vec::with_capacity(h);
        let (mut cum_theta_rad, mut cum_r_norm) = (Vec::new(), Vec::new());
        let mut n_counted = 0;
        for (i, &(j0, j1)) in row_spans.iter().enumerate().filter(|(_, (j0, j1))| j1 > j0) {
            spans.push(RowSpan {
                pixel_start: i * w + j0,
                len: j1 - j0,
                table_start: n_counted,
                cum_start: cum_theta_rad.len(),
            });
            n_counted += j1 - j0;
            let (mut st, mut sr) = (0.0, 0.0);
            cum_theta_rad.push(st);
            cum_r_norm.push(sr);
            for j in j0..j1 {
                let (r, th) = geom.polar_of_pixel(i, j);
                st += th;
                sr += r;
                cum_theta_rad.push(st);
                cum_r_norm.push(sr);
            }
        }
        Ok(Self {
            geom: *geom,
            config: *config,
            visible_threshold_px: config.min_visible_px * geom.area_scale(),
            spans,
            cum_theta_rad,
            cum_r_norm,
            n_counted,
            scratch_bits: vec![0; n_counted],
        })
    }

    pub fn geometry(&self) -> &SectorGeometry {
        &self.geom
    }
    pub fn config(&self) -> &FeatureConfig {
        &self.config
    }
    /// Visibility threshold in pixels of this image size.
    pub fn visible_threshold_px(&self) -> f64 {
        self.visible_threshold_px
    }
    /// Number of pixels counted per image (the sector's pixels when `sector_only`).
    pub fn counted_pixels(&self) -> usize {
        self.n_counted
    }

    /// Features of a class map: row-major `H x W`, 0 background, `1 + class id` for the
    /// segmented entities; any other code (myocardium, tissue) counts as background.
    pub fn from_class_map(&self, map: &[u8]) -> Result<ViewFeatures, FeatureError> {
        let expected = self.geom.height * self.geom.width;
        if map.len() != expected {
            return Err(FeatureError::MapSize {
                got: map.len(),
                expected,
                height: self.geom.height,
                width: self.geom.width,
            });
        }
        let by_code = self.accumulate(|span| &map[span.pixel_start..span.pixel_start + span.len]);
        // A class map is a special case of class bitsets: code 1 + c is the set {c}.
        let mut by_bits = [Bin::default(); 1 << NUM_CLASSES];
        for c in 0..NUM_CLASSES {
            by_bits[1 << c] = by_code[c + 1];
        }
        Ok(self.finish(&by_bits))
    }

    /// Features of instance masks `(class id, mask)`: the masks of one class are united, and a
    /// pixel covered by several classes counts for each of them (and once in `phi_all`).
    pub fn from_instances(&mut self, instances: &[(usize, MaskRef<'_>)]) -> Result<ViewFeatures, FeatureError> {
        let (h, w) = (self.geom.height, self.geom.width);
        let n_pixels = h * w;
        for (index, &(class_id, mask)) in instances.iter().enumerate() {
            if class_id >= NUM_CLASSES {
                return Err(FeatureError::ClassId { index, class_id });
            }
            let (got, expected, unit) = match mask {
                MaskRef::Bytes(m) => (m.len(), n_pixels, "bytes"),
                MaskRef::Bits(m) => (m.len(), n_pixels.div_ceil(64), "64-bit words"),
            };
            if got != expected {
                return Err(FeatureError::MaskSize {
                    index,
                    got,
                    expected,
                    unit,
                    height: h,
                    width: w,
                });
            }
        }
        self.scratch_bits.fill(0);
        for &(class_id, mask) in instances {
            for span in &self.spans {
                let dst = &mut self.scratch_bits[span.table_start..span.table_start + span.len];
                match mask {
                    MaskRef::Bytes(m) => {
                        let src = &m[span.pixel_start..span.pixel_start + span.len];
                        for (d, &s) in dst.iter_mut().zip(src) {
                            *d |= u8::from(s != 0) << class_id;
                        }
                    }
                    MaskRef::Bits(m) => {
                        for (k, d) in dst.iter_mut().enumerate() {
                            let p = span.pixel_start + k;
                            *d |= (((m[p >> 6] >> (p & 63)) & 1) as u8) << class_id;
                        }
                    }
                }
            }
        }
        let bits = &self.scratch_bits;
        let by_bits = self.accumulate(|span| &bits[span.table_start..span.table_start + span.len]);
        let mut folded = [Bin::default(); 1 << NUM_CLASSES];
        folded.copy_from_slice(&by_bits[..1 << NUM_CLASSES]);
        Ok(self.finish(&folded))
    }

    /// One pass over the counted pixels: per key (byte value), pixel count and polar sums. Each
    /// run of equal keys along a row costs one difference of the row's prefix sums, so the
    /// per-pixel work is a byte comparison (the sums differ from direct summation by rounding
    /// only, about 1e-14 rad per run).
    fn accumulate<'m>(&self, row_of: impl Fn(&RowSpan) -> &'m [u8]) -> [Bin; 256] {
        let mut bins = [Bin::default(); 256];
        for span in &self.spans {
            let keys = row_of(span);
            let ct = &self.cum_theta_rad[span.cum_start..span.cum_start + span.len + 1];
            let cr = &self.cum_r_norm[span.cum_start..span.cum_start + span.len + 1];
            let mut start = 0;
            while start < keys.len() {
                let key = keys[start];
                let end = run_end(keys, start);
                let bin = &mut bins[key as usize];
                bin.n += (end - start) as u64;
                bin.sum_theta_rad += ct[end] - ct[start];
                bin.sum_r_norm += cr[end] - cr[start];
                start = end;
            }
        }
        bins
    }

    /// Features from bins keyed by class bitset (bit c = class id c).
    fn finish(&self, by_bits: &[Bin; 1 << NUM_CLASSES]) -> ViewFeatures {
        let mut out = ViewFeatures {
            visible_threshold_px: self.visible_threshold_px,
            ..ViewFeatures::default()
        };
        let mut per_class = [Bin::default(); NUM_CLASSES];
        for (bits, bin) in by_bits.iter().enumerate().skip(1) {
            for (c, acc) in per_class.iter_mut().enumerate() {
                if bits & (1 << c) != 0 {
                    acc.add(bin);
                }
            }
        }
        for (ef, bin) in out.entities.iter_mut().zip(&per_class) {
            ef.area_px = bin.n;
            ef.visible = bin.n > 0 && bin.n as f64 >= self.visible_threshold_px;
            if bin.n > 0 {
                ef.theta_rad = bin.sum_theta_rad / bin.n as f64;
                ef.r_norm = bin.sum_r_norm / bin.n as f64;
            }
        }
        let lv = out.entities[Entity::LV.class_id()];
        if lv.visible {
            for ef in out.entities.iter_mut() {
                ef.alpha = ef.area_px as f64 / lv.area_px as f64;
            }
        }
        for pf in out.pairs.iter_mut() {
            let (a, b) = (out.entities[pf.first.class_id()], out.entities[pf.second.class_id()]);
            if a.visible && b.visible {
                pf.dtheta_rad = Some(wrap_to_pi(a.theta_rad - b.theta_rad));
                pf.dr_norm = Some(a.r_norm - b.r_norm);
            }
        }
        let visible_in: usize = a4c::C_IN
            .iter()
            .filter(|e| out.entities[e.class_id()].visible)
            .fold(0, |m, e| m | (1 << e.class_id()));
        let mut union = Bin::default();
        for (bits, bin) in by_bits.iter().enumerate() {
            if bits & visible_in != 0 {
                union.add(bin);
            }
        }
        if union.n > 0 {
            out.phi_all_rad = union.sum_theta_rad / union.n as f64;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: usize = 128;

    fn geom() -> SectorGeometry {
        SectorGeometry::with_size(H, H)
    }

    /// Paint a disc of `code` centred at polar (r, theta); returns its pixels.
    fn paint_disc(
        map: &mut [u8],
        g: &SectorGeometry,
        r: f64,
        theta: f64,
        radius_px: f64,
        code: u8,
    ) -> Vec<(usize, usize)> {
        let (x, z) = (r * g.depth_mm * theta.sin(), r * g.depth_mm * theta.cos());
        let (ci, cj) = g.probe_to_pixel(x, z);
        let mut px = Vec::new();
        for i in 0..g.height {
            for j in 0..g.width {
                let (di, dj) = (i as f64 - ci, j as f64 - cj);
                if di * di + dj * dj <= radius_px * radius_px && g.inside_pixel(i, j) {
                    map[i * g.width + j] = code;
                    px.push((i, j));
                }
            }
        }
        px
    }

    /// Independent reference: mean (r, theta) by direct summation with the geometry's own formula.
    fn mean_polar(g: &SectorGeometry, px: &[(usize, usize)]) -> (f64, f64) {
        let (mut sr, mut st) = (0.0, 0.0);
        for &(i, j) in px {
            let (r, t) = g.polar_of_pixel(i, j);
            sr += r;
            st += t;
        }
        (sr / px.len() as f64, st / px.len() as f64)
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * (1.0 + b.abs())
    }

    #[test]
    fn run_end_matches_naive_scan() {
        let keys: Vec<u8> = (0..200u32).map(|k| ((k * k / 37) % 3) as u8).chain([5; 19]).collect();
        for start in 0..keys.len() {
            let naive = (start + 1..keys.len())
                .find(|&i| keys[i] != keys[start])
                .unwrap_or(keys.len());
            assert_eq!(run_end(&keys, start), naive, "start {start}");
        }
    }

    #[test]
    fn wrap_to_pi_synthetic() {
        assert!(close(wrap_to_pi(0.0), 0.0));
        assert!(close(wrap_to_pi(PI), PI));
        assert!(close(wrap_to_pi(-PI), PI));
        assert!(close(wrap_to_pi(3.0 * PI / 2.0), -PI / 2.0));
        assert!(close(wrap_to_pi(-3.0 * PI / 2.0), PI / 2.0));
        // theta_i = 170 deg, theta_j = -170 deg: the raw difference 340 deg wraps to -20 deg.
        let d = wrap_to_pi(170f64.to_radians() - (-170f64).to_radians());
        assert!(close(d, -(20f64.to_radians())), "{d}");
        let d = wrap_to_pi((-170f64).to_radians() - 170f64.to_radians());
        assert!(close(d, 20f64.to_radians()), "{d}");
        for k in -5..=5 {
            let a = 0.3 + k as f64 * TAU;
            assert!((wrap_to_pi(a) - 0.3).abs() < 1e-12);
        }
        assert!(wrap_to_pi(f64::NAN).is_nan());
    }

    #[test]
    fn discs_at_known_polar_positions() {
        let g = geom();
        let mut map = vec![0u8; H * H];
        let lv = paint_disc(&mut map, &g, 0.35, 0.25, 9.0, Entity::LV.code());
        let rv = paint_disc(&mut map, &g, 0.35, -0.25, 7.0, Entity::RV.code());
        let la = paint_disc(&mut map, &g, 0.75, 0.2, 8.0, Entity::LA.code());
        let ra = paint_disc(&mut map, &g, 0.75, -0.2, 6.0, Entity::RA.code());
        // myocardium and tissue codes are background for the features
        map[H * 10 + H / 2] = crate::anatomy::code::MYO;
        let f = ViewFeatures::from_class_map(&map, &g, &FeatureConfig::default()).unwrap();
        assert!(close(f.visible_threshold_px, 10.0));
        for (e, px) in [
            (Entity::LV, &lv),
            (Entity::RV, &rv),
            (Entity::LA, &la),
            (Entity::RA, &ra),
        ] {
            let ef = f.entity(e);
            let (r, t) = mean_polar(&g, px);
            assert_eq!(ef.area_px, px.len() as u64, "{e}");
            assert!(ef.visible);
            assert!(
                close(ef.r_norm, r) && close(ef.theta_rad, t),
                "{e}: {ef:?} vs ({r}, {t})"
            );
            assert!(close(ef.alpha, px.len() as f64 / lv.len() as f64));
            // the disc centres are near the requested polar position
            assert!((ef.theta_rad.abs() - if e == Entity::LV || e == Entity::RV { 0.25 } else { 0.2 }).abs() < 0.02);
        }
        assert_eq!(f.entity(Entity::LV).alpha, 1.0);
        assert_eq!(f.entity(Entity::AO).area_px, 0);
        assert!(!f.is_visible(Entity::AO));
        for (k, &(a, b)) in a4c::P_TAR.iter().enumerate() {
            let (fa, fb) = (f.entity(a), f.entity(b));
            assert_eq!((f.pairs[k].first, f.pairs[k].second), (a, b));
            assert!(close(f.pairs[k].dtheta_rad.unwrap(), fa.theta_rad - fb.theta_rad));
            assert!(close(f.pairs[k].dr_norm.unwrap(), fa.r_norm - fb.r_norm));
        }
        let all: Vec<_> = [lv, rv, la, ra].concat();
        let (_, phi) = mean_polar(&g, &all);
        assert!(close(f.phi_all_rad, phi), "{} vs {phi}", f.phi_all_rad);
    }

    #[test]
    fn mirror_symmetric_pair_has_closed_form_offsets() {
        // LV and RV mirrored about the beam axis (columns j <-> W-1-j): theta_LV = -theta_RV,
        // r_LV = r_RV, so dtheta = 2 theta_LV, dr = 0 and the union is centred (phi_all = 0).
        let g = geom();
        let mut map = vec![0u8; H * H];
        for i in 30..50 {
            for j in 70..80 {
                map[i * H + j] = Entity::LV.code();
                map[i * H + (H - 1 - j)] = Entity::RV.code();
            }
        }
        let f = ViewFeatures::from_class_map(&map, &g, &FeatureConfig::default()).unwrap();
        let (lv, rv) = (f.entity(Entity::LV), f.entity(Entity::RV));
        assert_eq!(lv.area_px, 200);
        assert_eq!(rv.area_px, 200);
        assert!(lv.theta_rad > 0.0, "LV on the image right has positive theta");
        assert!((lv.theta_rad + rv.theta_rad).abs() < 1e-14);
        let p = &f.pairs[0];
        assert!((p.dtheta_rad.unwrap() - 2.0 * lv.theta_rad).abs() < 1e-14);
        assert!(p.dr_norm.unwrap().abs() < 1e-14);
        assert!(f.phi_all_rad.abs() < 1e-14);
        // LA, RA absent: the other pairs are undefined
        assert!(f.pairs[1..]
            .iter()
            .all(|p| p.dtheta_rad.is_none() && p.dr_norm.is_none()));
    }

    /// RV and AO discs and 6 LV pixels, below the visibility threshold (10 px at 128x128).
    fn rv_ao_and_an_lv_crumb(g: &SectorGeometry) -> Vec<u8> {
        let mut map = vec![0u8; H * H];
        paint_disc(&mut map, g, 0.4, -0.2, 8.0, Entity::RV.code());
        paint_disc(&mut map, g, 0.7, 0.1, 8.0, Entity::AO.code());
        for j in 60..66 {
            map[40 * H + j] = Entity::LV.code();
        }
        map
    }

    #[test]
    fn lv_missing_zeroes_alphas() {
        let g = geom();
        let map = rv_ao_and_an_lv_crumb(&g);
        let f = ViewFeatures::from_class_map(&map, &g, &FeatureConfig::default()).unwrap();
        assert_eq!(f.entity(Entity::LV).area_px, 6);
        assert!(!f.is_visible(Entity::LV));
        assert!(f.entities.iter().all(|e| e.alpha == 0.0));
        assert!(f.is_visible(Entity::RV));
        assert_eq!(f.n_visible_in(), 1);
        assert!(f.pairs[0].dtheta_rad.is_none());
        // phi_all covers only the visible c_in (RV): the AO and the invisible LV pixels are out
        assert!(close(f.phi_all_rad, f.entity(Entity::RV).theta_rad));
    }

    #[test]
    fn an_assumed_lv_sliver_makes_the_areas_relative_to_it_and_nothing_else() {
        let g = geom();
        let map = rv_ao_and_an_lv_crumb(&g);
        let seen = ViewFeatures::from_class_map(&map, &g, &FeatureConfig::default()).unwrap();
        let mut f = seen;
        assert!(f.assume_lv_sliver(25.0));
        assert!(f.lv_assumed && f.is_visible(Entity::LV));
        assert_eq!(f.entity(Entity::LV).area_px, 25);
        assert_eq!(f.alpha(Entity::LV), 1.0);
        let (rv, ao) = (f.entity(Entity::RV).area_px as f64, f.entity(Entity::AO).area_px as f64);
        assert!(close(f.alpha(Entity::RV), rv / 25.0) && close(f.alpha(Entity::AO), ao / 25.0));
        // the position is unknown: pairs with the LV stay undefined, phi_all is the RV's
        assert!(f.pairs.iter().all(|p| p.dtheta_rad.is_none() && p.dr_norm.is_none()));
        assert_eq!(f.phi_all_rad, seen.phi_all_rad);
        assert_eq!(f.entity(Entity::LV).theta_rad, seen.entity(Entity::LV).theta_rad);
        // a second call, a view with the LV seen, a view without the RV: unchanged
        let once = f;
        assert!(!f.assume_lv_sliver(25.0));
        assert_eq!(f, once);
        let mut lv_seen = ViewFeatures::from_class_map(
            &{
                let mut m = map.clone();
                paint_disc(&mut m, &g, 0.3, 0.1, 6.0, Entity::LV.code());
                m
            },
            &g,
            &FeatureConfig::default(),
        )
        .unwrap();
        let before = lv_seen;
        assert!(!lv_seen.assume_lv_sliver(25.0));
        assert_eq!(lv_seen, before);
        let mut no_rv = ViewFeatures::from_class_map(
            &map.iter()
                .map(|&c| if c == Entity::RV.code() { 0 } else { c })
                .collect::<Vec<_>>(),
            &g,
            &FeatureConfig::default(),
        )
        .unwrap();
        assert!(!no_rv.assume_lv_sliver(25.0) && !no_rv.is_visible(Entity::LV));
        // the sliver is never smaller than the LV pixels seen, and 0 px assumes nothing
        let mut big = seen;
        assert!(big.assume_lv_sliver(1.0));
        assert_eq!(big.entity(Entity::LV).area_px, 6);
        let mut zero = seen;
        assert!(!zero.assume_lv_sliver(0.0) && !zero.lv_assumed);
        // serde keeps the flag, and views without it read as before
        let json = serde_json::to_string(&once).unwrap();
        assert_eq!(serde_json::from_str::<ViewFeatures>(&json).unwrap(), once);
        assert!(!serde_json::to_string(&seen).unwrap().contains("lv_assumed"));
    }

    #[test]
    fn visibility_threshold_is_inclusive_and_scaled() {
        let g = SectorGeometry::default(); // 256x256: threshold 40 px
        let mut map = vec![0u8; 256 * 256];
        for j in 108..148 {
            map[100 * 256 + j] = Entity::LV.code();
        }
        let f = ViewFeatures::from_class_map(&map, &g, &FeatureConfig::default()).unwrap();
        assert_eq!(f.entity(Entity::LV).area_px, 40);
        assert!(f.is_visible(Entity::LV));
        map[100 * 256 + 108] = 0;
        let f = ViewFeatures::from_class_map(&map, &g, &FeatureConfig::default()).unwrap();
        assert!(!f.is_visible(Entity::LV));
    }

    #[test]
    fn empty_map_is_empty_view() {
        let g = geom();
        let f = ViewFeatures::from_class_map(&vec![0u8; H * H], &g, &FeatureConfig::default()).unwrap();
        assert_eq!(f.n_visible_in(), 0);
        assert_eq!(f.phi_all_rad, 0.0);
        assert!(f
            .entities
            .iter()
            .all(|e| e.area_px == 0 && e.theta_rad == 0.0 && e.alpha == 0.0));
    }

    #[test]
    fn outside_sector_pixels_are_ignored_by_default() {
        let g = geom();
        let mut map = vec![0u8; H * H];
        // bottom-left corner block is outside the sector
        for i in H - 12..H {
            for j in 0..12 {
                map[i * H + j] = Entity::LV.code();
            }
        }
        let f = ViewFeatures::from_class_map(&map, &g, &FeatureConfig::default()).unwrap();
        assert_eq!(f.entity(Entity::LV).area_px, 0);
        let cfg = FeatureConfig {
            sector_only: false,
            ..Default::default()
        };
        let f = ViewFeatures::from_class_map(&map, &g, &cfg).unwrap();
        assert_eq!(f.entity(Entity::LV).area_px, 144);
    }

    #[test]
    fn instances_match_class_map_and_unite_per_class() {
        let g = geom();
        let mut map = vec![0u8; H * H];
        paint_disc(&mut map, &g, 0.35, 0.25, 9.0, Entity::LV.code());
        paint_disc(&mut map, &g, 0.35, -0.25, 7.0, Entity::RV.code());
        paint_disc(&mut map, &g, 0.75, 0.2, 8.0, Entity::LA.code());
        let ex = FeatureExtractor::new(&g, &FeatureConfig::default()).unwrap();
        let from_map = ex.from_class_map(&map).unwrap();
        // Split the LV into two overlapping instances (byte and bit masks), one mask per other class.
        let lv: Vec<u8> = map.iter().map(|&c| (c == Entity::LV.code()) as u8).collect();
        let lv_top: Vec<u8> = lv.iter().enumerate().map(|(p, &v)| v * (p / H < 48) as u8).collect();
        let lv_bottom: Vec<u8> = lv.iter().enumerate().map(|(p, &v)| v * (p / H >= 40) as u8).collect();
        let mut lv_bottom_bits = vec![0u64; (H * H).div_ceil(64)];
        for (p, &v) in lv_bottom.iter().enumerate() {
            lv_bottom_bits[p / 64] |= (v as u64) << (p % 64);
        }
        let rv: Vec<u8> = map.iter().map(|&c| (c == Entity::RV.code()) as u8 * 255).collect();
        let la: Vec<u8> = map.iter().map(|&c| (c == Entity::LA.code()) as u8).collect();
        let mut ex = ex;
        let inst = [
            (Entity::LV.class_id(), MaskRef::Bytes(&lv_top)),
            (Entity::RV.class_id(), MaskRef::Bytes(&rv)),
            (Entity::LV.class_id(), MaskRef::Bits(&lv_bottom_bits)),
            (Entity::LA.class_id(), MaskRef::Bytes(&la)),
        ];
        let from_inst = ex.from_instances(&inst).unwrap();
        assert_eq!(
            from_inst.entity(Entity::LV).area_px,
            from_map.entity(Entity::LV).area_px
        );
        for (a, b) in from_inst.entities.iter().zip(&from_map.entities) {
            assert_eq!(a.area_px, b.area_px);
            assert!(close(a.theta_rad, b.theta_rad) && close(a.r_norm, b.r_norm) && close(a.alpha, b.alpha));
        }
        assert!(close(from_inst.phi_all_rad, from_map.phi_all_rad));
        // A pixel claimed by two classes counts for both, and once in phi_all.
        let both: Vec<u8> = lv.clone();
        let f = ex
            .from_instances(&[
                (Entity::LV.class_id(), MaskRef::Bytes(&lv)),
                (Entity::RV.class_id(), MaskRef::Bytes(&both)),
            ])
            .unwrap();
        assert_eq!(f.entity(Entity::RV).area_px, f.entity(Entity::LV).area_px);
        assert!(close(f.phi_all_rad, f.entity(Entity::LV).theta_rad));
        assert!(f.pairs[0].dtheta_rad.unwrap().abs() < 1e-15);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let g = geom();
        let mut ex = FeatureExtractor::new(&g, &FeatureConfig::default()).unwrap();
        assert!(matches!(
            ex.from_class_map(&[0u8; 10]),
            Err(FeatureError::MapSize { got: 10, .. })
        ));
        let m = vec![0u8; H * H];
        assert!(matches!(
            ex.from_instances(&[(7, MaskRef::Bytes(&m))]),
            Err(FeatureError::ClassId { class_id: 7, .. })
        ));
        let short = vec![0u64; 3];
        assert!(matches!(
            ex.from_instances(&[(1, MaskRef::Bits(&short))]),
            Err(FeatureError::MaskSize { got: 3, .. })
        ));
        let bad = FeatureConfig {
            min_visible_px: f64::NAN,
            ..Default::default()
        };
        assert!(FeatureExtractor::new(&g, &bad).is_err());
        assert!(FeatureExtractor::new(&SectorGeometry::with_size(2, 2), &FeatureConfig::default()).is_err());
    }

    #[test]
    fn features_serde_round_trip() {
        let g = geom();
        let mut map = vec![0u8; H * H];
        paint_disc(&mut map, &g, 0.35, 0.25, 9.0, Entity::LV.code());
        paint_disc(&mut map, &g, 0.35, -0.25, 7.0, Entity::RV.code());
        let f = ViewFeatures::from_class_map(&map, &g, &FeatureConfig::default()).unwrap();
        let json = serde_json::to_string(&f).unwrap();
        assert!(json.contains("\"entity\":\"LV\"") && json.contains("\"dtheta_rad\":null"));
        let back: ViewFeatures = serde_json::from_str(&json).unwrap();
        assert_eq!(back, f);
    }
}
