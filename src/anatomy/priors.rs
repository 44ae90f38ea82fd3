//! Gaussian anatomical priors of the standard view (spec §4, paper Sec. II-B): fitting from
//! the features of standard views, and the TOML file with provenance.
//!
//! File layout (angles in radians, radii as fractions of the depth, unknown keys rejected except
//! inside the free-form `[provenance]` table):
//!
//! ```toml
//! [provenance]
//! sources = ["phantom seeds 1..12, reference A4C + 20 perturbations within 3 deg"]
//! n_views = 240
//! [dtheta.LV-RV]
//! mu = 0.31
//! sigma = 0.05
//! n = 240
//! # ... dtheta.LA-RA, dtheta.LV-LA, dtheta.RV-RA, dr.<pair> likewise, alpha.RV, alpha.LA, alpha.RA
//! ```

use super::entities::{a4c, Entity};
use super::features::ViewFeatures;

/// Peak-normalised Gaussian `exp(-(x - mu)^2 / (2 sigma^2))`, in (0, 1], 1 at `x = mu`: the prior
/// density over its peak (spec §5). Requires `sigma > 0` (validated priors guarantee it).
#[inline]
pub(super) fn g(x: f64, mu: f64, sigma: f64) -> f64 {
    debug_assert!(sigma > 0.0, "g: sigma must be > 0, got {sigma}");
    let z = (x - mu) / sigma;
    (-0.5 * z * z).exp()
}
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Errors from fitting, reading or writing priors.
#[derive(Debug, thiserror::Error)]
pub enum PriorsError {
    #[error("feature {feature}: {n} sample(s) in {n_views} view(s), need at least 2")]
    TooFewSamples { feature: String, n: usize, n_views: usize },
    #[error("feature {feature}: non-finite sample {value} in view {view}")]
    NonFinite { feature: String, value: f64, view: usize },
    #[error("sigma_min must be finite and > 0, got {0}")]
    SigmaMin(f64),
    #[error("{feature}: {message}")]
    Invalid { feature: String, message: String },
    /// Reading the file or parsing its TOML (`path:line:column: message`).
    #[error(transparent)]
    File(#[from] crate::util::TomlFileError),
    #[error("serialising priors")]
    Serialize(#[from] toml::ser::Error),
    #[error("writing {}", .path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// One fitted Gaussian `N(mu, sigma^2)` and its sample count.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gaussian {
    pub mu: f64,
    /// Population standard deviation (divide by n), floored at the fit's `sigma_min`.
    pub sigma: f64,
    /// Number of samples the Gaussian was fitted on.
    pub n: u64,
}

impl Gaussian {
    /// Peak-normalised density `g(x) = exp(-(x - mu)^2 / (2 sigma^2))` (see `g`).
    pub fn g(&self, x: f64) -> f64 {
        g(x, self.mu, self.sigma)
    }
    fn validate(&self, feature: &str) -> Result<(), PriorsError> {
        if !self.mu.is_finite() {
            return Err(PriorsError::Invalid {
                feature: feature.into(),
                message: format!("mu = {} is not finite", self.mu),
            });
        }
        if !(self.sigma.is_finite() && self.sigma > 0.0) {
            return Err(PriorsError::Invalid {
                feature: feature.into(),
                message: format!("sigma = {} must be finite and > 0", self.sigma),
            });
        }
        Ok(())
    }
}

/// One value per target pair of [`a4c::P_TAR`], keyed `LV-RV`, `LA-RA`, `LV-LA`, `RV-RA` in files
/// (used for the pair priors and the pair weights of the reward).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairTable<T> {
    #[serde(rename = "LV-RV")]
    pub lv_rv: T,
    #[serde(rename = "LA-RA")]
    pub la_ra: T,
    #[serde(rename = "LV-LA")]
    pub lv_la: T,
    #[serde(rename = "RV-RA")]
    pub rv_ra: T,
}

impl<T> PairTable<T> {
    /// The four values in [`a4c::P_TAR`] order.
    pub fn as_array(&self) -> [&T; 4] {
        [&self.lv_rv, &self.la_ra, &self.lv_la, &self.rv_ra]
    }
    /// Build from values in [`a4c::P_TAR`] order.
    pub fn from_array([lv_rv, la_ra, lv_la, rv_ra]: [T; 4]) -> Self {
        Self {
            lv_rv,
            la_ra,
            lv_la,
            rv_ra,
        }
    }
    /// Value of a pair of `P_tar` (ordered as in `P_tar`), if it is one.
    pub fn get(&self, pair: (Entity, Entity)) -> Option<&T> {
        a4c::P_TAR.iter().position(|&p| p == pair).map(|k| self.as_array()[k])
    }
}

/// Entities with an area-ratio prior and weight (LV is left out: its ratio is 1 by definition).
pub(super) const RATIO_ENTITIES: [Entity; 3] = [Entity::RV, Entity::LA, Entity::RA];

/// One value per area ratio of `RATIO_ENTITIES`, keyed `RV`, `LA`, `RA` in files.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
pub struct RatioTable<T> {
    pub RV: T,
    pub LA: T,
    pub RA: T,
}

impl<T> RatioTable<T> {
    /// The three values in `RATIO_ENTITIES` order.
    pub fn as_array(&self) -> [&T; 3] {
        [&self.RV, &self.LA, &self.RA]
    }
    /// Build from values in `RATIO_ENTITIES` order.
    pub fn from_array([rv, la, ra]: [T; 3]) -> Self {
        Self { RV: rv, LA: la, RA: ra }
    }
    pub fn get(&self, e: Entity) -> Option<&T> {
        RATIO_ENTITIES.iter().position(|&x| x == e).map(|k| self.as_array()[k])
    }
}

/// Gaussian priors of the four pair offsets.
pub(super) type PairPriors = PairTable<Gaussian>;
/// Gaussian priors of the three area ratios.
pub(super) type AlphaPriors = RatioTable<Gaussian>;

/// Where the priors come from. The named fields are optional; any other key is kept verbatim
/// (spec §4: the table is free-form).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Data sources (datasets, phantom seeds, view generation settings).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sources: Vec<String>,
    /// Number of views the priors were fitted on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_views: Option<u64>,
    /// Volumes (file names or phantom seeds) the views came from.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub volumes: Vec<String>,
    /// Creation time, RFC 3339 UTC.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created: Option<String>,
    /// `usview` version that fitted the priors.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool_version: Option<String>,
    /// `sigma_min` of the fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_min: Option<f64>,
    /// Any other key.
    #[serde(flatten)]
    pub extra: BTreeMap<String, toml::Value>,
}

impl Provenance {
    /// Set `created` to the current UTC time.
    pub fn stamp_created_now(&mut self) {
        self.created = Some(utc_now_rfc3339());
    }
}

/// The anatomical priors of one standard view (A4C), exactly the TOML layout of spec §4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Priors {
    #[serde(default)]
    pub provenance: Provenance,
    /// Angular offsets `dtheta_ij` (rad).
    pub dtheta: PairPriors,
    /// Radial offsets `dr_ij` (fraction of the depth).
    pub dr: PairPriors,
    /// Area ratios `alpha_c = S_c / S_LV`.
    pub alpha: AlphaPriors,
}

/// Options of [`Priors::fit`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitOptions {
    /// Floor of every sigma (spec §4, default 1e-3), in the feature's own unit.
    pub sigma_min: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self { sigma_min: 1e-3 }
    }
}

/// Fit of one feature.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureFit {
    /// Feature name as in the file: `dtheta.LV-RV`, `dr.LA-RA`, `alpha.RV`, ...
    pub name: String,
    pub n: usize,
    pub mu: f64,
    /// Population standard deviation before the floor.
    pub sigma_raw: f64,
    /// Standard deviation saved (after the floor).
    pub sigma: f64,
    pub floored: bool,
}

/// What [`Priors::fit`] did: per-feature statistics and the features whose sigma hit the floor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    pub n_views: usize,
    pub sigma_min: f64,
    /// All features, in file order.
    pub features: Vec<FeatureFit>,
    /// Names of the features whose sigma was raised to `sigma_min`.
    pub floored: Vec<String>,
}

impl std::fmt::Display for FitReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "priors fitted on {} views (sigma_min {})",
            self.n_views, self.sigma_min
        )?;
        for x in &self.features {
            writeln!(
                f,
                "  {:<14} n {:>5}  mu {:>+10.5}  sigma {:>9.5}{}",
                x.name,
                x.n,
                x.mu,
                x.sigma,
                if x.floored { "  (floored)" } else { "" }
            )?;
        }
        if !self.floored.is_empty() {
            writeln!(
                f,
                "  sigma floored at {} for: {}",
                self.sigma_min,
                self.floored.join(", ")
            )?;
        }
        Ok(())
    }
}

/// Mean and population standard deviation (divide by n) of a non-empty sample.
fn mean_and_population_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mu = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mu) * (x - mu)).sum::<f64>() / n;
    (mu, var.sqrt())
}

impl Priors {
    /// Fit every prior on the features of `views` (spec §4): `mu` = mean, `sigma` =
    /// population standard deviation, floored at `sigma_min`.
    ///
    /// Samples: `dtheta_ij`/`dr_ij` from the views where both entities are visible; `alpha_c`
    /// from the views where both LV and `c` are visible (a standard view shows all four
    /// chambers, so an invisible one is a bad sample rather than a small ratio).
    /// Fails with the feature's name when it has fewer than 2 samples or a non-finite one.
    /// `provenance` gets `n_views`, `tool_version` and `sigma_min`; the caller adds sources,
    /// volumes and `created`.
    pub fn fit(views: &[ViewFeatures], options: &FitOptions) -> Result<(Priors, FitReport), PriorsError> {
        if !(options.sigma_min.is_finite() && options.sigma_min > 0.0) {
            return Err(PriorsError::SigmaMin(options.sigma_min));
        }
        let mut report = FitReport {
            n_views: views.len(),
            sigma_min: options.sigma_min,
            features: Vec::new(),
            floored: Vec::new(),
        };
        let mut fit_one = |name: String, samples: Vec<(usize, f64)>| -> Result<Gaussian, PriorsError> {
            if let Some(&(view, value)) = samples.iter().find(|(_, x)| !x.is_finite()) {
                return Err(PriorsError::NonFinite {
                    feature: name,
                    value,
                    view,
                });
            }
            if samples.len() < 2 {
                return Err(PriorsError::TooFewSamples {
                    feature: name,
                    n: samples.len(),
                    n_views: views.len(),
                });
            }
            let xs: Vec<f64> = samples.iter().map(|s| s.1).collect();
            let (mu, sigma_raw) = mean_and_population_std(&xs);
            let floored = sigma_raw < options.sigma_min;
            let sigma = sigma_raw.max(options.sigma_min);
            if floored {
                report.floored.push(name.clone());
            }
            report.features.push(FeatureFit {
                name,
                n: xs.len(),
                mu,
                sigma_raw,
                sigma,
                floored,
            });
            Ok(Gaussian {
                mu,
                sigma,
                n: xs.len() as u64,
            })
        };
        let mut pair_priors = |what: &str, pick: fn(&ViewFeatures, usize) -> Option<f64>| {
            let mut out = [Gaussian {
                mu: 0.0,
                sigma: 1.0,
                n: 0,
            }; 4];
            for (k, &pair) in a4c::P_TAR.iter().enumerate() {
                let samples = views
                    .iter()
                    .enumerate()
                    .filter_map(|(v, f)| pick(f, k).map(|x| (v, x)))
                    .collect();
                out[k] = fit_one(format!("{what}.{}", a4c::pair_key(pair)), samples)?;
            }
            Ok::<_, PriorsError>(PairPriors::from_array(out))
        };
        let dtheta = pair_priors("dtheta", |f, k| f.pairs[k].dtheta_rad)?;
        let dr = pair_priors("dr", |f, k| f.pairs[k].dr_norm)?;
        let mut alphas = [Gaussian {
            mu: 0.0,
            sigma: 1.0,
            n: 0,
        }; 3];
        for (k, &e) in RATIO_ENTITIES.iter().enumerate() {
            let samples = views
                .iter()
                .enumerate()
                .filter(|(_, f)| f.is_visible(Entity::LV) && f.is_visible(e))
                .map(|(v, f)| (v, f.alpha(e)))
                .collect();
            alphas[k] = fit_one(format!("alpha.{}", e.name()), samples)?;
        }
        let priors = Priors {
            provenance: Provenance {
                n_views: Some(views.len() as u64),
                tool_version: Some(env!("CARGO_PKG_VERSION").to_string()),
                sigma_min: Some(options.sigma_min),
                ..Default::default()
            },
            dtheta,
            dr,
            alpha: RatioTable::from_array(alphas),
        };
        priors.validate()?;
        Ok((priors, report))
    }

    /// Every Gaussian: finite `mu`, finite `sigma > 0`.
    pub fn validate(&self) -> Result<(), PriorsError> {
        for (k, &pair) in a4c::P_TAR.iter().enumerate() {
            self.dtheta.as_array()[k].validate(&format!("dtheta.{}", a4c::pair_key(pair)))?;
            self.dr.as_array()[k].validate(&format!("dr.{}", a4c::pair_key(pair)))?;
        }
        for (k, e) in RATIO_ENTITIES.iter().enumerate() {
            self.alpha.as_array()[k].validate(&format!("alpha.{}", e.name()))?;
        }
        Ok(())
    }

    /// Parse and validate priors from TOML text; `path` only names the source in errors, which
    /// are one line: `path:line:column: message`.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Priors, PriorsError> {
        let priors: Priors = crate::util::parse_toml(text, path)?;
        priors.validate()?;
        Ok(priors)
    }

    /// TOML text in the layout of spec §4 (f64 values are written in their shortest exact
    /// form, so [`Priors::from_toml_str`] gives back the same bits).
    pub fn to_toml_string(&self) -> Result<String, PriorsError> {
        Ok(toml::to_string(self)?)
    }

    /// Read priors from a TOML file.
    pub fn load(path: &Path) -> Result<Priors, PriorsError> {
        Self::from_toml_str(&crate::util::read_text(path)?, path)
    }

    /// Validate and write atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), PriorsError> {
        self.validate()?;
        let text = self.to_toml_string()?;
        crate::util::write_atomic(path, text.as_bytes()).map_err(|e| PriorsError::Write {
            path: path.into(),
            source: e.into(),
        })
    }
}

/// Current UTC time as RFC 3339 (`2026-01-31T12:00:00Z`), from the system clock.
fn utc_now_rfc3339() -> String {
    let [y, m, d, hh, mm, ss] = crate::util::utc_now();
    format!("{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}Z")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(dtheta: f64, dr: f64, alpha: f64) -> ViewFeatures {
        let mut f = ViewFeatures::default();
        for e in f.entities.iter_mut() {
            if super::super::a4c::C_IN.contains(&e.entity) {
                e.visible = true;
                e.area_px = 100;
                e.alpha = if e.entity == Entity::LV { 1.0 } else { alpha };
            }
        }
        for p in f.pairs.iter_mut() {
            p.dtheta_rad = Some(dtheta);
            p.dr_norm = Some(dr);
        }
        f
    }

    #[test]
    fn fit_uses_mean_and_population_std() {
        let views = [view(0.1, -0.2, 0.5), view(0.3, -0.2, 0.7), view(0.2, -0.2, 0.6)];
        let (p, report) = Priors::fit(&views, &FitOptions::default()).unwrap();
        assert!((p.dtheta.lv_rv.mu - 0.2).abs() < 1e-15);
        // population std of {0.1, 0.2, 0.3} = sqrt(2/300)
        assert!((p.dtheta.rv_ra.sigma - (0.02f64 / 3.0).sqrt()).abs() < 1e-15);
        assert_eq!(p.dtheta.la_ra.n, 3);
        assert!((p.alpha.LA.mu - 0.6).abs() < 1e-15);
        // dr is constant: sigma 0, floored
        assert_eq!(p.dr.lv_la.sigma, 1e-3);
        assert_eq!(report.floored, ["dr.LV-RV", "dr.LA-RA", "dr.LV-LA", "dr.RV-RA"]);
        assert_eq!(report.features.len(), 11);
        assert_eq!(p.provenance.n_views, Some(3));
        assert!(report.to_string().contains("(floored)"));
    }

    #[test]
    fn fit_refuses_too_few_or_nan_samples() {
        let err = Priors::fit(&[view(0.1, 0.1, 0.5)], &FitOptions::default()).unwrap_err();
        assert!(err.to_string().contains("dtheta.LV-RV"), "{err}");
        let mut v = [view(0.1, 0.1, 0.5), view(0.2, 0.1, 0.5), view(0.2, 0.1, 0.5)];
        v[1].pairs[2].dr_norm = Some(f64::NAN);
        let err = Priors::fit(&v, &FitOptions::default()).unwrap_err();
        assert!(
            matches!(&err, PriorsError::NonFinite { feature, view: 1, .. } if feature == "dr.LV-LA"),
            "{err}"
        );
        // RA invisible in two of three views: alpha.RA (and its pairs) have one sample
        let mut v = [view(0.1, 0.1, 0.5), view(0.2, 0.1, 0.5), view(0.2, 0.1, 0.5)];
        for f in &mut v[..2] {
            f.entities[Entity::RA.class_id()].visible = false;
            f.pairs[1].dtheta_rad = None;
        }
        let err = Priors::fit(&v, &FitOptions::default()).unwrap_err();
        assert!(
            err.to_string().contains("dtheta.LA-RA: 1 sample(s) in 3 view(s)"),
            "{err}"
        );
        assert!(Priors::fit(&v, &FitOptions { sigma_min: 0.0 }).is_err());
    }

    #[test]
    fn rfc3339_shape() {
        let s = utc_now_rfc3339();
        assert_eq!(s.len(), 20, "{s}");
        assert!(s.starts_with("20") && s.ends_with('Z'));
    }
}
