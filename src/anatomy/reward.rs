//! RL state and reward of a view (spec §5, paper Sec. II-C), the success test and the
//! deviation level of a view (spec §6). One implementation for the simulator, the training
//! and the closed loop.
//!
//! `g(x; mu, sigma) = exp(-(x - mu)^2 / (2 sigma^2))` is the Gaussian density divided by its peak,
//! so `r_in` and `s_position` lie in [0, 1]. **Deviations** from the paper (spec §5): `s_position`
//! uses `g` rather than the raw density, and `|phi_all|` is subtracted:
//! `r = w1 r_in + w2 r_ex - w3 |phi_all| + w4 s_position`.
//!
//! The config is the body of a `[reward]` table (`configs/reward.toml`; the RL config embeds the same
//! table), unknown keys rejected.

use super::entities::{a4c, Entity};
use super::features::ViewFeatures;
use super::priors::{PairTable, Priors, RatioTable};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Errors from the reward config.
#[derive(Debug, thiserror::Error)]
pub enum RewardConfigError {
    #[error("reward config: {field}: {message}")]
    Invalid { field: String, message: String },
    /// Reading the file or parsing its TOML (`path:line:column: message`).
    #[error(transparent)]
    File(#[from] crate::util::TomlFileError),
}

/// Weight of the view-excluded entities `c_ex` (A4C: the aorta).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
pub struct ExWeights {
    pub AO: f64,
}

impl ExWeights {
    /// The weights in `a4c::C_EX` order.
    pub fn as_array(&self) -> [f64; 1] {
        [self.AO]
    }
}

/// Reward weights and view criteria. Defaults: paper Table "Parameters of the MDP Simulation"
/// (`w_AO` is not in the table; 1, the only weight of `c_ex`, so `r_ex = -alpha_AO`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Weight of `r_in` (area-ratio consistency of `c_in`).
    pub w1: f64,
    /// Weight of `r_ex` (area of `c_ex`, non-positive).
    pub w2: f64,
    /// Weight of the `|phi_all|` penalty (per radian).
    pub w3: f64,
    /// Weight of `s_position`.
    pub w4: f64,
    /// `w_ij` per target pair.
    pub w_pair: PairTable<f64>,
    /// `w_c` for the area ratios of `c_in` (RV, LA, RA).
    pub w_in: RatioTable<f64>,
    /// `w_c` for `c_ex`.
    pub w_ex: ExWeights,
    /// Success: all of `c_in` visible and `|phi_all| <=` this (rad, spec §6: 0.2).
    pub success_phi_max_rad: f64,
    /// Deviation levels split at this `|phi_all|` (rad, spec §6: 0.5).
    pub deviation_phi_rad: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            w1: 0.7,
            w2: 0.14,
            w3: 3.0,
            w4: 0.1,
            w_pair: PairTable::from_array([1.0; 4]),
            w_in: RatioTable {
                RV: 0.2,
                LA: 0.5,
                RA: 0.5,
            },
            w_ex: ExWeights { AO: 1.0 },
            success_phi_max_rad: 0.2,
            deviation_phi_rad: 0.5,
        }
    }
}

/// A file holding one `[reward]` table.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RewardFile {
    reward: RewardConfig,
}

impl RewardConfig {
    /// Every weight finite and >= 0; the weight sums of `P_tar`, `c_in`, `c_ex` and of `w1..w4`
    /// positive; thresholds finite and > 0.
    pub fn validate(&self) -> Result<(), RewardConfigError> {
        let invalid = |field: &str, message: String| {
            Err(RewardConfigError::Invalid {
                field: field.into(),
                message,
            })
        };
        let mut named: Vec<(String, f64)> = vec![
            ("w1".into(), self.w1),
            ("w2".into(), self.w2),
            ("w3".into(), self.w3),
            ("w4".into(), self.w4),
        ];
        for (k, &pair) in a4c::P_TAR.iter().enumerate() {
            named.push((format!("w_pair.{}", a4c::pair_key(pair)), *self.w_pair.as_array()[k]));
        }
        for (k, e) in super::priors::RATIO_ENTITIES.iter().enumerate() {
            named.push((format!("w_in.{e}"), *self.w_in.as_array()[k]));
        }
        named.push(("w_ex.AO".into(), self.w_ex.AO));
        for (field, w) in &named {
            if !(w.is_finite() && *w >= 0.0) {
                return invalid(field, format!("must be finite and >= 0, got {w}"));
            }
        }
        if self.w1 + self.w2 + self.w3 + self.w4 <= 0.0 {
            return invalid("w1..w4", "all zero: the reward would be constant".into());
        }
        if self.w_pair.as_array().into_iter().sum::<f64>() <= 0.0 {
            return invalid("w_pair", "weights sum to 0".into());
        }
        if self.w_in.as_array().into_iter().sum::<f64>() <= 0.0 {
            return invalid("w_in", "weights sum to 0".into());
        }
        if self.w_ex.as_array().into_iter().sum::<f64>() <= 0.0 {
            return invalid("w_ex", "weights sum to 0".into());
        }
        for (field, v) in [
            ("success_phi_max_rad", self.success_phi_max_rad),
            ("deviation_phi_rad", self.deviation_phi_rad),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return invalid(field, format!("must be finite and > 0, got {v}"));
            }
        }
        Ok(())
    }

    /// Parse and validate a file holding a `[reward]` table; `path` names the source in errors.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, RewardConfigError> {
        let file: RewardFile = crate::util::parse_toml(text, path)?;
        file.reward.validate()?;
        Ok(file.reward)
    }

    /// Read `configs/reward.toml`-style files (one `[reward]` table).
    pub fn load(path: &Path) -> Result<Self, RewardConfigError> {
        Self::from_toml_str(&crate::util::read_text(path)?, path)
    }

    /// `is_success` with this config's threshold.
    pub fn is_success(&self, f: &ViewFeatures) -> bool {
        is_success(f, self.success_phi_max_rad)
    }

    /// `deviation_level` with this config's threshold.
    pub fn deviation_level(&self, f: &ViewFeatures) -> DeviationLevel {
        deviation_level(f, self.deviation_phi_rad)
    }
}

/// The reward of one view and its terms (unweighted, as in spec §5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardTerms {
    /// Area-ratio consistency of `c_in`, in [0, 1]; 0 when LV is not visible.
    pub r_in: f64,
    /// `-` weighted mean area ratio of `c_ex`, <= 0.
    pub r_ex: f64,
    /// `|phi_all|` (rad), the term subtracted with weight `w3`.
    pub phi_term: f64,
    /// Position consistency with the priors, in [0, 1].
    pub s_position: f64,
    /// `w1 r_in + w2 r_ex - w3 phi_term + w4 s_position`.
    pub total: f64,
}

/// Length of the RL state.
pub const STATE_DIM: usize = 7;

/// `s_position = sum_ij w_ij [g(dtheta_ij) + g(dr_ij)] / (2 sum_ij w_ij)`, in [0, 1]; an undefined
/// pair (an entity not visible) contributes 0.
pub(super) fn s_position(f: &ViewFeatures, priors: &Priors, config: &RewardConfig) -> f64 {
    let w = config.w_pair.as_array();
    let (pt, pr) = (priors.dtheta.as_array(), priors.dr.as_array());
    let mut sum = 0.0;
    for (k, pair) in f.pairs.iter().enumerate() {
        if let (Some(dtheta), Some(dr)) = (pair.dtheta_rad, pair.dr_norm) {
            sum += w[k] * (pt[k].g(dtheta) + pr[k].g(dr));
        }
    }
    sum / (2.0 * w.into_iter().sum::<f64>())
}

/// `r_in = sum_c w_c g(alpha_c) / sum_c w_c` over RV, LA, RA, in [0, 1]; 0 when LV is not visible.
pub(super) fn r_in(f: &ViewFeatures, priors: &Priors, config: &RewardConfig) -> f64 {
    if !f.is_visible(Entity::LV) {
        return 0.0;
    }
    let w = config.w_in.as_array();
    let p = priors.alpha.as_array();
    let sum: f64 = super::priors::RATIO_ENTITIES
        .iter()
        .enumerate()
        .map(|(k, &e)| w[k] * p[k].g(f.alpha(e)))
        .sum();
    sum / w.into_iter().sum::<f64>()
}

/// `r_ex = sum_{c in c_ex} w_c (-alpha_c) / sum w_c`, <= 0 (0 when LV is not visible, as every
/// alpha is then 0).
pub(super) fn r_ex(f: &ViewFeatures, config: &RewardConfig) -> f64 {
    let w = config.w_ex.as_array();
    let weighted: f64 = a4c::C_EX.iter().zip(w).map(|(&e, w_c)| w_c * f.alpha(e)).sum();
    // `0.0 - x` rather than `-x`: no negative zero in the logs when nothing is excluded
    0.0 - weighted / w.into_iter().sum::<f64>()
}

/// Reward of a view: `w1 r_in + w2 r_ex - w3 |phi_all| + w4 s_position` (spec §5).
pub fn reward(f: &ViewFeatures, priors: &Priors, config: &RewardConfig) -> RewardTerms {
    let r_in = r_in(f, priors, config);
    let r_ex = r_ex(f, config);
    let phi_term = f.phi_all_rad.abs();
    let s_position = s_position(f, priors, config);
    let total = config.w1 * r_in + config.w2 * r_ex - config.w3 * phi_term + config.w4 * s_position;
    RewardTerms {
        r_in,
        r_ex,
        phi_term,
        s_position,
        total,
    }
}

/// RL state `[alpha_LV, alpha_RV, alpha_LA, alpha_RA, alpha_AO, phi_all, s_position]` (spec §5).
pub fn state(f: &ViewFeatures, priors: &Priors, config: &RewardConfig) -> [f32; STATE_DIM] {
    state_with_s_position(f, s_position(f, priors, config))
}

/// [`state`] when `s_position` is already known (e.g. from [`RewardTerms`]).
pub fn state_with_s_position(f: &ViewFeatures, s_position: f64) -> [f32; STATE_DIM] {
    [
        f.alpha(Entity::LV) as f32,
        f.alpha(Entity::RV) as f32,
        f.alpha(Entity::LA) as f32,
        f.alpha(Entity::RA) as f32,
        f.alpha(Entity::AO) as f32,
        f.phi_all_rad as f32,
        s_position as f32,
    ]
}

/// Success (spec §6, ASE): every entity of `c_in` visible and `|phi_all| <= phi_max_rad`. An
/// assumed LV ([`ViewFeatures::assume_lv_sliver`]) is not a seen one: such a view is no success.
pub(super) fn is_success(f: &ViewFeatures, phi_max_rad: f64) -> bool {
    !f.lv_assumed && f.n_visible_in() == a4c::C_IN.len() && f.phi_all_rad.abs() <= phi_max_rad
}

/// Deviation level of an initial view (spec §6, paper Sec. III-B).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviationLevel {
    /// All of `c_in` visible and `|phi_all| <= phi_rad`.
    Mild,
    /// Everything that is neither mild nor severe (including 0 or 3 of `c_in` visible).
    Moderate,
    /// Only 1 or 2 of `c_in` visible and `|phi_all| > phi_rad`.
    Severe,
}

impl DeviationLevel {
    pub fn name(self) -> &'static str {
        match self {
            DeviationLevel::Mild => "mild",
            DeviationLevel::Moderate => "moderate",
            DeviationLevel::Severe => "severe",
        }
    }
}

impl std::fmt::Display for DeviationLevel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Deviation level of a view, split at `|phi_all| = phi_rad` (spec §6: 0.5 rad).
pub(super) fn deviation_level(f: &ViewFeatures, phi_rad: f64) -> DeviationLevel {
    let n = f.n_visible_in();
    let phi = f.phi_all_rad.abs();
    if n == a4c::C_IN.len() && phi <= phi_rad {
        DeviationLevel::Mild
    } else if (1..=2).contains(&n) && phi > phi_rad {
        DeviationLevel::Severe
    } else {
        DeviationLevel::Moderate
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anatomy::priors::g;
    use crate::anatomy::{FeatureConfig, Gaussian, PairTable, RatioTable, ViewFeatures};
    use crate::sim::SectorGeometry;

    fn gauss(mu: f64, sigma: f64) -> Gaussian {
        Gaussian { mu, sigma, n: 10 }
    }

    /// Priors with distinct means, and a view whose features sit exactly at them.
    fn priors_and_view_at_means() -> (Priors, ViewFeatures) {
        let dtheta = [0.3, -0.05, 0.1, -0.12];
        let dr = [0.02, -0.01, -0.35, -0.3];
        let alpha = [0.8, 0.55, 0.6];
        let priors = Priors {
            provenance: Default::default(),
            dtheta: PairTable::from_array(dtheta.map(|m| gauss(m, 0.05))),
            dr: PairTable::from_array(dr.map(|m| gauss(m, 0.03))),
            alpha: RatioTable::from_array(alpha.map(|m| gauss(m, 0.1))),
        };
        let mut f = ViewFeatures::default();
        for e in a4c::C_IN {
            let ef = &mut f.entities[e.class_id()];
            ef.visible = true;
            ef.area_px = 1000;
            ef.alpha = match e {
                Entity::LV => 1.0,
                Entity::RV => alpha[0],
                Entity::LA => alpha[1],
                _ => alpha[2],
            };
        }
        for (k, p) in f.pairs.iter_mut().enumerate() {
            p.dtheta_rad = Some(dtheta[k]);
            p.dr_norm = Some(dr[k]);
        }
        (priors, f)
    }

    #[test]
    fn g_is_peak_normalised() {
        assert_eq!(g(0.3, 0.3, 0.01), 1.0);
        assert!((g(1.0, 0.0, 1.0) - (-0.5f64).exp()).abs() < 1e-15);
        assert!((g(-2.0, 0.0, 1.0) - (-2.0f64).exp()).abs() < 1e-15);
        assert!(g(10.0, 0.0, 1e-3) >= 0.0 && g(10.0, 0.0, 1e-3) < 1e-300);
    }

    #[test]
    fn reward_at_prior_means_is_closed_form_maximum() {
        let (priors, f) = priors_and_view_at_means();
        let c = RewardConfig::default();
        let t = reward(&f, &priors, &c);
        assert_eq!(t.r_in, 1.0);
        assert_eq!(t.s_position, 1.0);
        assert_eq!(t.r_ex, 0.0);
        assert_eq!(t.phi_term, 0.0);
        // maximum: w1 * 1 + w2 * 0 - w3 * 0 + w4 * 1
        assert!((t.total - (c.w1 + c.w4)).abs() < 1e-15, "{t:?}");
        assert!((t.total - 0.8).abs() < 1e-15);
        // any perturbation lowers it
        let mut g2 = f;
        g2.pairs[0].dtheta_rad = Some(0.31);
        assert!(reward(&g2, &priors, &c).total < t.total);
        let mut g3 = f;
        g3.phi_all_rad = -0.1;
        let t3 = reward(&g3, &priors, &c);
        assert!((t3.total - (0.8 - 3.0 * 0.1)).abs() < 1e-15);
        let st = state(&f, &priors, &c);
        assert_eq!(st, [1.0, 0.8, 0.55, 0.6, 0.0, 0.0, 1.0]);
        assert_eq!(state_with_s_position(&f, t.s_position), st);
    }

    #[test]
    fn r_in_and_r_ex_closed_form() {
        let (priors, mut f) = priors_and_view_at_means();
        let c = RewardConfig::default();
        // RV one sigma off: r_in = (0.2 e^-1/2 + 0.5 + 0.5) / 1.2
        f.entities[Entity::RV.class_id()].alpha = 0.9;
        let want = (0.2 * (-0.5f64).exp() + 1.0) / 1.2;
        assert!((r_in(&f, &priors, &c) - want).abs() < 1e-12);
        f.entities[Entity::AO.class_id()].alpha = 0.25;
        assert!((r_ex(&f, &c) + 0.25).abs() < 1e-15);
        let t = reward(&f, &priors, &c);
        assert!((t.total - (0.7 * want - 0.14 * 0.25 + 0.1)).abs() < 1e-12);
    }

    #[test]
    fn missing_pair_contributes_zero_and_s_position_in_unit_interval() {
        let (priors, mut f) = priors_and_view_at_means();
        let c = RewardConfig::default();
        f.pairs[1].dtheta_rad = None;
        f.pairs[1].dr_norm = None;
        assert!((s_position(&f, &priors, &c) - 0.75).abs() < 1e-15);
        // unequal weights: drop pair 3 with weight 2 of a total 5
        let c2 = RewardConfig {
            w_pair: PairTable::from_array([1.0, 1.0, 1.0, 2.0]),
            ..c
        };
        let mut f2 = f;
        f2.pairs[1] = priors_and_view_at_means().1.pairs[1];
        f2.pairs[3].dtheta_rad = None;
        f2.pairs[3].dr_norm = None;
        assert!((s_position(&f2, &priors, &c2) - 3.0 / 5.0).abs() < 1e-15);
        // far from the priors: close to 0, never outside [0, 1]
        for (k, p) in f.pairs.iter_mut().enumerate() {
            p.dtheta_rad = Some(2.0 + 0.3 * k as f64);
            p.dr_norm = Some(-0.9 + 0.1 * k as f64);
        }
        let s = s_position(&f, &priors, &c);
        assert!((0.0..=1.0).contains(&s));
        assert!(s < 1e-6);
    }

    #[test]
    fn lv_missing_gives_zero_alphas_and_r_in() {
        // A real class map: RV and LA discs, no LV.
        let geom = SectorGeometry::with_size(128, 128);
        let mut map = vec![0u8; 128 * 128];
        for i in 40..60 {
            for j in 40..60 {
                map[i * 128 + j] = Entity::RV.code();
                map[(i + 40) * 128 + j + 30] = Entity::LA.code();
            }
        }
        let f = ViewFeatures::from_class_map(&map, &geom, &FeatureConfig::default()).unwrap();
        let (priors, _) = priors_and_view_at_means();
        let c = RewardConfig::default();
        assert!(f.entities.iter().all(|e| e.alpha == 0.0));
        assert_eq!(r_in(&f, &priors, &c), 0.0);
        assert_eq!(r_ex(&f, &c).to_bits(), 0.0f64.to_bits(), "+0, not -0");
        let st = state(&f, &priors, &c);
        assert_eq!(&st[..5], &[0.0; 5]);
        assert_eq!(st[6], 0.0, "no pair defined without LV/RA");
        assert!(!c.is_success(&f));
    }

    #[test]
    fn single_visible_chamber() {
        let geom = SectorGeometry::with_size(128, 128);
        let mut map = vec![0u8; 128 * 128];
        for i in 40..60 {
            for j in 70..90 {
                map[i * 128 + j] = Entity::LV.code();
            }
        }
        let f = ViewFeatures::from_class_map(&map, &geom, &FeatureConfig::default()).unwrap();
        let (priors, _) = priors_and_view_at_means();
        let c = RewardConfig::default();
        assert_eq!(f.n_visible_in(), 1);
        assert_eq!(f.alpha(Entity::LV), 1.0);
        let t = reward(&f, &priors, &c);
        // RV/LA/RA ratios are 0: r_in = sum w_c g(0) / sum w_c
        let want_r_in =
            (0.2 * gauss(0.8, 0.1).g(0.0) + 0.5 * gauss(0.55, 0.1).g(0.0) + 0.5 * gauss(0.6, 0.1).g(0.0)) / 1.2;
        assert!((t.r_in - want_r_in).abs() < 1e-15);
        assert_eq!(t.s_position, 0.0);
        assert!((t.phi_term - f.entity(Entity::LV).theta_rad).abs() < 1e-15);
        assert!(t.phi_term > 0.2);
        assert_eq!(
            c.deviation_level(&f),
            DeviationLevel::Moderate,
            "|phi| ~0.3 <= 0.5 with 1 visible"
        );
        assert_eq!(deviation_level(&f, 0.1), DeviationLevel::Severe);
    }

    #[test]
    fn success_and_deviation_levels() {
        let (_, mut f) = priors_and_view_at_means();
        let c = RewardConfig::default();
        f.phi_all_rad = 0.2;
        assert!(c.is_success(&f));
        assert_eq!(c.deviation_level(&f), DeviationLevel::Mild);
        f.phi_all_rad = -0.21;
        assert!(!c.is_success(&f));
        assert!(is_success(&f, 0.25));
        f.phi_all_rad = 0.6;
        assert_eq!(c.deviation_level(&f), DeviationLevel::Moderate);
        f.entities[Entity::RA.class_id()].visible = false;
        assert_eq!(c.deviation_level(&f), DeviationLevel::Moderate, "3 visible");
        f.entities[Entity::LA.class_id()].visible = false;
        assert_eq!(c.deviation_level(&f), DeviationLevel::Severe);
        f.phi_all_rad = 0.5;
        assert_eq!(c.deviation_level(&f), DeviationLevel::Moderate);
        assert_eq!(serde_json::to_string(&DeviationLevel::Severe).unwrap(), "\"severe\"");
    }

    #[test]
    fn config_validation() {
        assert!(RewardConfig::default().validate().is_ok());
        let bad = RewardConfig {
            w3: -1.0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("w3"));
        let bad = RewardConfig {
            w_in: RatioTable {
                RV: 0.0,
                LA: 0.0,
                RA: 0.0,
            },
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("w_in"));
        let bad = RewardConfig {
            w_pair: PairTable::from_array([1.0, f64::NAN, 1.0, 1.0]),
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("w_pair.LA-RA"));
        let bad = RewardConfig {
            w_ex: ExWeights { AO: 0.0 },
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        let bad = RewardConfig {
            success_phi_max_rad: 0.0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
    }
}
