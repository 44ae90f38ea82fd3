//! Renderer configuration (`[render]` table of `configs/sim.toml`): physics, tissue table and the
//! "Special Case" artifacts. Every field has a unit in its name or its doc line.

use crate::sim::GeometryError;
use crate::util::TomlFileError;
use serde::{Deserialize, Deserializer, Serialize};
use std::path::{Path, PathBuf};

/// A bad renderer configuration: one line naming the file, the key and the value.
#[derive(Debug, thiserror::Error)]
pub enum RenderConfigError {
    /// Reading or parsing the sim config (`path:line:column: message`).
    #[error(transparent)]
    File(#[from] TomlFileError),
    #[error("{}: no [render] table", .0.display())]
    NoRenderTable(PathBuf),
    /// A value of the file at `path` is bad (the source names it).
    #[error("{}", .path.display())]
    InFile {
        path: PathBuf,
        #[source]
        source: Box<RenderConfigError>,
    },
    #[error("{key} must be finite, got {value}")]
    NotFinite { key: String, value: f64 },
    #[error("{key} must be > 0, got {value}")]
    NotPositive { key: String, value: f64 },
    #[error("{key} must be in [{lo}, {hi}], got {value}")]
    OutOfRange { key: String, value: f64, lo: f64, hi: f64 },
    #[error("{key} must be in {lo}..={hi}, got {value}")]
    CountOutOfRange {
        key: &'static str,
        value: usize,
        lo: usize,
        hi: usize,
    },
    #[error("{key} must be [min, max] with 0 <= min <= max <= 1, got {value:?}")]
    NotUnitRange { key: String, value: [f64; 2] },
    #[error("render.artifacts.lung_shadow.pleura_depth_mm must be [min, max] with 0 <= min <= max, got {0:?}")]
    PleuraDepth([f64; 2]),
    #[error("render.artifacts.dropout.side must be left, right, both or random, got none")]
    DropoutSideNone,
    /// The sector geometry the renderer was built for is invalid.
    #[error("sector geometry")]
    Geometry(#[from] GeometryError),
}

/// The shipped `configs/sim.toml`; [`RenderConfig::default`] equals its `[render]` table (tested).
#[cfg(test)]
pub(super) const SHIPPED_SIM_TOML: &str = include_str!("../../../configs/sim.toml");

/// Acoustic parameters of one tissue class.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TissueParams {
    /// Mean diffuse backscatter level relative to myocardium (dB; myocardium = 0).
    pub echo_db: f64,
    /// Peak depth of the coarse echogenicity modulation fixed to the anatomy (dB, 0 = uniform,
    /// at most 12).
    pub texture_db: f64,
    /// Attenuation coefficient (dB per cm per MHz, one way; applied round trip).
    pub atten_db_cm_mhz: f64,
    /// Acoustic impedance (MRayl): boundary (specular) echoes and transmission loss.
    pub impedance_mrayl: f64,
}

impl TissueParams {
    const fn new(echo_db: f64, texture_db: f64, atten_db_cm_mhz: f64, impedance_mrayl: f64) -> Self {
        Self {
            echo_db,
            texture_db,
            atten_db_cm_mhz,
            impedance_mrayl,
        }
    }
    fn validate(&self, name: &str) -> Result<(), RenderConfigError> {
        finite(&format!("render.tissue.{name}.echo_db"), self.echo_db)?;
        in_range(&format!("render.tissue.{name}.texture_db"), self.texture_db, 0.0, 12.0)?;
        in_range(
            &format!("render.tissue.{name}.atten_db_cm_mhz"),
            self.atten_db_cm_mhz,
            0.0,
            200.0,
        )?;
        positive(&format!("render.tissue.{name}.impedance_mrayl"), self.impedance_mrayl)
    }
}

/// Tissue classes of the renderer. Label codes map onto them as: RV, LV, RA, LA, AO, PA -> blood;
/// MYO -> myocardium; MV, TV -> valve; 20..=25 -> the tissue of that code; 0 and any other code ->
/// background (real MM-WHS volumes label nothing outside the heart).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TissueTable {
    pub blood: TissueParams,
    pub myocardium: TissueParams,
    pub valve: TissueParams,
    pub cardiac_wall: TissueParams,
    pub pericardium: TissueParams,
    pub chest_wall: TissueParams,
    pub lung: TissueParams,
    pub soft_tissue: TissueParams,
    pub rib: TissueParams,
    /// Unlabelled voxels (code 0) and everything outside the volume: generic soft tissue.
    pub background: TissueParams,
}

impl Default for TissueTable {
    fn default() -> Self {
        Self {
            blood: TissueParams::new(-32.0, 0.0, 0.18, 1.61),
            myocardium: TissueParams::new(0.0, 4.0, 0.6, 1.67),
            valve: TissueParams::new(2.0, 6.0, 0.6, 1.75),
            cardiac_wall: TissueParams::new(-2.0, 4.0, 0.6, 1.67),
            pericardium: TissueParams::new(12.0, 4.0, 0.6, 1.45),
            chest_wall: TissueParams::new(-6.0, 6.0, 0.8, 1.55),
            lung: TissueParams::new(6.0, 0.0, 40.0, 0.0004),
            soft_tissue: TissueParams::new(-10.0, 5.0, 0.5, 1.63),
            rib: TissueParams::new(8.0, 2.0, 20.0, 7.8),
            background: TissueParams::new(-10.0, 5.0, 0.5, 1.63),
        }
    }
}

impl TissueTable {
    /// `(name, params)` of every class, in declaration order.
    pub fn entries(&self) -> [(&'static str, &TissueParams); 10] {
        [
            ("blood", &self.blood),
            ("myocardium", &self.myocardium),
            ("valve", &self.valve),
            ("cardiac_wall", &self.cardiac_wall),
            ("pericardium", &self.pericardium),
            ("chest_wall", &self.chest_wall),
            ("lung", &self.lung),
            ("soft_tissue", &self.soft_tissue),
            ("rib", &self.rib),
            ("background", &self.background),
        ]
    }
}

/// Which sector edge(s) lose signal in the dropout artifact.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DropoutSide {
    /// No dropout (used in [`super::Artifacts`] when the artifact is off).
    #[default]
    None,
    /// Image left (RV side in A4C).
    Left,
    /// Image right (LV lateral wall in A4C).
    Right,
    Both,
    /// Config only: right 50 %, left 25 %, both 25 % of the frames.
    Random,
}

/// How often and how strongly one artifact appears: the keys every artifact table shares
/// (flattened into it, so the TOML keys stay `probability`, `special_probability`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ArtifactOdds {
    /// Per-frame probability (normal rendering).
    pub probability: f64,
    /// Per-frame probability with `special_case = true`.
    pub special_probability: f64,
    /// Strength range `[min, max]` in [0, 1] (normal rendering).
    pub strength: [f64; 2],
    /// Strength range with `special_case = true`.
    pub special_strength: [f64; 2],
}

impl ArtifactOdds {
    const fn new(probability: f64) -> Self {
        Self {
            probability,
            special_probability: 0.35,
            strength: [0.4, 0.8],
            special_strength: [0.6, 1.0],
        }
    }

    /// Check the four values; `key` is the artifact's table (`render.artifacts.gain`).
    fn validate(&self, key: &str) -> Result<(), RenderConfigError> {
        in_range(&format!("{key}.probability"), self.probability, 0.0, 1.0)?;
        in_range(
            &format!("{key}.special_probability"),
            self.special_probability,
            0.0,
            1.0,
        )?;
        unit_range(&format!("{key}.strength"), self.strength)?;
        unit_range(&format!("{key}.special_strength"), self.special_strength)
    }
}

/// An artifact config: its odds, and its default (which gives the odds keys a table leaves out).
trait Artifact: Default {
    fn odds(&self) -> ArtifactOdds;
}

/// The odds keys of an artifact table, each optional.
#[derive(Deserialize)]
struct OddsKeys {
    probability: Option<f64>,
    special_probability: Option<f64>,
    strength: Option<[f64; 2]>,
    special_strength: Option<[f64; 2]>,
}

/// Deserialises the flattened odds of artifact `A`: keys the table leaves out take `A`'s default.
fn odds_or_default<'de, A: Artifact, D: Deserializer<'de>>(d: D) -> Result<ArtifactOdds, D::Error> {
    let k = OddsKeys::deserialize(d)?;
    let def = A::default().odds();
    Ok(ArtifactOdds {
        probability: k.probability.unwrap_or(def.probability),
        special_probability: k.special_probability.unwrap_or(def.special_probability),
        strength: k.strength.unwrap_or(def.strength),
        special_strength: k.special_strength.unwrap_or(def.special_strength),
    })
}

macro_rules! artifact {
    ($t:ty) => {
        impl Artifact for $t {
            fn odds(&self) -> ArtifactOdds {
                self.odds
            }
        }
    };
}
artifact!(LungShadowConfig);
artifact!(LowContrastConfig);
artifact!(DropoutConfig);
artifact!(ClutterConfig);
artifact!(GainConfig);

/// Lung shadowing: a lung wedge from the left sector edge (the RV side of A4C), a bright pleural
/// reflection and an acoustic shadow behind it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LungShadowConfig {
    /// How often and how strongly (keys `probability`, `special_probability`, `strength`,
    /// `special_strength`).
    #[serde(flatten, deserialize_with = "odds_or_default::<LungShadowConfig, _>")]
    pub odds: ArtifactOdds,
    /// Angular width of the wedge from the left edge at strength 1 (deg).
    pub max_angle_deg: f64,
    /// Depth range `[min, max]` of the pleura at the left edge (mm).
    pub pleura_depth_mm: [f64; 2],
    /// Extra pleura depth at the inner edge of the wedge (mm): the lung edge curves away.
    pub depth_spread_mm: f64,
}

impl Default for LungShadowConfig {
    fn default() -> Self {
        Self {
            odds: ArtifactOdds::new(0.05),
            max_angle_deg: 32.0,
            pleura_depth_mm: [20.0, 40.0],
            depth_spread_mm: 10.0,
        }
    }
}

/// Low contrast between chambers: brighter blood, flatter tissue contrast, weaker boundaries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LowContrastConfig {
    /// How often and how strongly (keys `probability`, `special_probability`, `strength`,
    /// `special_strength`).
    #[serde(flatten, deserialize_with = "odds_or_default::<LowContrastConfig, _>")]
    pub odds: ArtifactOdds,
    /// Blood echo raise at strength 1 (dB).
    pub blood_raise_db: f64,
    /// Fraction by which non-blood echo levels shrink towards myocardium at strength 1 (0..1).
    pub tissue_compress: f64,
    /// Specular gain reduction at strength 1 (dB).
    pub specular_drop_db: f64,
}

impl Default for LowContrastConfig {
    fn default() -> Self {
        Self {
            odds: ArtifactOdds::new(0.05),
            blood_raise_db: 24.0,
            tissue_compress: 0.6,
            specular_drop_db: 12.0,
        }
    }
}

/// Lateral-wall dropout: beams at the sector edge(s) lose signal, in patches along depth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DropoutConfig {
    /// How often and how strongly (keys `probability`, `special_probability`, `strength`,
    /// `special_strength`).
    #[serde(flatten, deserialize_with = "odds_or_default::<DropoutConfig, _>")]
    pub odds: ArtifactOdds,
    /// Signal loss at the very edge at strength 1 (dB).
    pub max_loss_db: f64,
    /// Angular width of the affected band at strength 1 (deg): full loss over its outer 60 %,
    /// a smooth ramp over the inner 40 %; the band narrows to half at strength 0.
    pub width_deg: f64,
    /// Which edge: left, right, both or random.
    pub side: DropoutSide,
    /// Length scale of the patches along depth (mm).
    pub patch_mm: f64,
}

impl Default for DropoutConfig {
    fn default() -> Self {
        Self {
            odds: ArtifactOdds::new(0.1),
            max_loss_db: 35.0,
            width_deg: 30.0,
            side: DropoutSide::Random,
            patch_mm: 25.0,
        }
    }
}

/// Near-field clutter: reverberation haze over the first centimetres, fixed to the probe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClutterConfig {
    /// How often and how strongly (keys `probability`, `special_probability`, `strength`,
    /// `special_strength`).
    #[serde(flatten, deserialize_with = "odds_or_default::<ClutterConfig, _>")]
    pub odds: ArtifactOdds,
    /// Haze level at the probe face at strength 1, relative to myocardium (dB).
    pub level_db: f64,
    /// Exponential decay length of the haze with depth (mm).
    pub decay_mm: f64,
}

impl Default for ClutterConfig {
    fn default() -> Self {
        Self {
            odds: ArtifactOdds::new(0.1),
            level_db: -6.0,
            decay_mm: 20.0,
        }
    }
}

/// Gain changes: an overall gain offset of random sign.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GainConfig {
    /// How often and how strongly (keys `probability`, `special_probability`, `strength`,
    /// `special_strength`).
    #[serde(flatten, deserialize_with = "odds_or_default::<GainConfig, _>")]
    pub odds: ArtifactOdds,
    /// Gain offset magnitude at strength 1 (dB).
    pub max_db: f64,
}

impl Default for GainConfig {
    fn default() -> Self {
        Self {
            odds: ArtifactOdds::new(0.1),
            max_db: 12.0,
        }
    }
}

/// The "Special Case" difficulties of the paper (Fig. 2).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArtifactsConfig {
    pub lung_shadow: LungShadowConfig,
    pub low_contrast: LowContrastConfig,
    pub dropout: DropoutConfig,
    pub clutter: ClutterConfig,
    pub gain: GainConfig,
}

impl ArtifactsConfig {
    /// `(name, odds)` of the five artifacts, in [`super::ARTIFACT_TAGS`] order.
    pub fn odds(&self) -> [(&'static str, &ArtifactOdds); 5] {
        [
            ("lung_shadow", &self.lung_shadow.odds),
            ("low_contrast", &self.low_contrast.odds),
            ("dropout", &self.dropout.odds),
            ("clutter", &self.clutter.odds),
            ("gain", &self.gain.odds),
        ]
    }
}

/// B-mode renderer configuration. Missing keys take the shipped defaults; unknown keys are errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderConfig {
    /// Transmit centre frequency (MHz); scales attenuation.
    pub frequency_mhz: f64,
    /// Polar grid: beams across the sector (first and last on the sector edges).
    pub beams: usize,
    /// Polar grid: depth samples per beam over the imaging depth.
    pub samples: usize,
    /// Lattice cell of the anatomy-fixed complex scatterer field (mm).
    pub speckle_cell_mm: f64,
    /// Lattice cell of the anatomy-fixed echogenicity texture (mm).
    pub texture_cell_mm: f64,
    /// Axial point-spread standard deviation (mm).
    pub psf_axial_sigma_mm: f64,
    /// Lateral point-spread standard deviation at the probe face (mm).
    pub psf_lateral_sigma_mm: f64,
    /// Lateral widening: sigma grows by this many mm per mm of depth.
    pub psf_lateral_widening: f64,
    /// Amplitude of a perfect reflector at normal incidence relative to myocardium (dB).
    pub specular_gain_db: f64,
    /// Exponent n of the incidence factor cos^n (0 = angle independent).
    pub specular_exponent: f64,
    /// Receiver (electronic) noise before TGC relative to myocardium (dB).
    pub noise_floor_db: f64,
    /// Time-gain compensation slope (dB per cm of depth).
    pub tgc_db_per_cm: f64,
    /// Overall gain (dB).
    pub gain_db: f64,
    /// Displayed dynamic range of the log compression (dB).
    pub dynamic_range_db: f64,
    /// Level shown as white (255), relative to myocardium after TGC (dB).
    pub white_db: f64,
    pub tissue: TissueTable,
    pub artifacts: ArtifactsConfig,
    /// Special-case benchmark: use the artifacts' `special_probability` / `special_strength`
    /// and apply at least one artifact to every frame.
    pub special_case: bool,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            frequency_mhz: 2.5,
            beams: 192,
            samples: 384,
            speckle_cell_mm: 0.45,
            texture_cell_mm: 2.5,
            psf_axial_sigma_mm: 0.35,
            psf_lateral_sigma_mm: 0.5,
            psf_lateral_widening: 0.008,
            specular_gain_db: 26.0,
            specular_exponent: 4.0,
            noise_floor_db: -62.0,
            tgc_db_per_cm: 1.5,
            gain_db: 0.0,
            dynamic_range_db: 60.0,
            white_db: 24.0,
            tissue: TissueTable::default(),
            artifacts: ArtifactsConfig::default(),
            special_case: false,
        }
    }
}

fn finite(key: &str, v: f64) -> Result<(), RenderConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(RenderConfigError::NotFinite {
            key: key.into(),
            value: v,
        })
    }
}

fn positive(key: &str, v: f64) -> Result<(), RenderConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(RenderConfigError::NotPositive {
            key: key.into(),
            value: v,
        })
    }
}

fn in_range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), RenderConfigError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(RenderConfigError::OutOfRange {
            key: key.into(),
            value: v,
            lo,
            hi,
        })
    }
}

fn unit_range(key: &str, r: [f64; 2]) -> Result<(), RenderConfigError> {
    if r.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)) && r[0] <= r[1] {
        Ok(())
    } else {
        Err(RenderConfigError::NotUnitRange {
            key: key.into(),
            value: r,
        })
    }
}

impl RenderConfig {
    /// The special-case benchmark preset: the shipped defaults with `special_case = true`.
    pub fn special_case() -> Self {
        Self {
            special_case: true,
            ..Self::default()
        }
    }

    /// This configuration with the special-case switch set to `on`.
    pub fn with_special_case(mut self, on: bool) -> Self {
        self.special_case = on;
        self
    }

    /// Parse the `[render]` table of a `sim.toml` text (other top-level tables are left to their
    /// owners) and validate it.
    /// Errors name the text "sim config".
    pub fn from_toml_str(text: &str) -> Result<Self, RenderConfigError> {
        let cfg = Self::parse(text, Path::new("sim config"))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Read and parse a `sim.toml` file (see [`RenderConfig::from_toml_str`]).
    pub fn load(path: &Path) -> Result<Self, RenderConfigError> {
        let cfg = Self::parse(&crate::util::read_text(path)?, path)?;
        cfg.validate().map_err(|e| RenderConfigError::InFile {
            path: path.into(),
            source: Box::new(e),
        })?;
        Ok(cfg)
    }

    /// The `[render]` table of `text`, parsed straight from the text so errors keep their line.
    fn parse(text: &str, path: &Path) -> Result<Self, RenderConfigError> {
        /// A sim config: other top-level tables belong to their owners.
        #[derive(Deserialize)]
        struct SimFile {
            render: Option<RenderConfig>,
        }
        let file: SimFile = crate::util::parse_toml(text, path)?;
        file.render.ok_or_else(|| RenderConfigError::NoRenderTable(path.into()))
    }

    /// Check every value; the error is one line naming the key.
    pub fn validate(&self) -> Result<(), RenderConfigError> {
        in_range("render.frequency_mhz", self.frequency_mhz, 0.5, 20.0)?;
        for (key, value, lo, hi) in [
            ("render.beams", self.beams, 8, 4096),
            ("render.samples", self.samples, 16, 8192),
        ] {
            if !(lo..=hi).contains(&value) {
                return Err(RenderConfigError::CountOutOfRange { key, value, lo, hi });
            }
        }
        in_range("render.speckle_cell_mm", self.speckle_cell_mm, 0.05, 5.0)?;
        in_range("render.texture_cell_mm", self.texture_cell_mm, 0.1, 50.0)?;
        in_range("render.psf_axial_sigma_mm", self.psf_axial_sigma_mm, 0.01, 10.0)?;
        in_range("render.psf_lateral_sigma_mm", self.psf_lateral_sigma_mm, 0.01, 20.0)?;
        in_range("render.psf_lateral_widening", self.psf_lateral_widening, 0.0, 0.2)?;
        in_range("render.specular_gain_db", self.specular_gain_db, -100.0, 100.0)?;
        in_range("render.specular_exponent", self.specular_exponent, 0.0, 64.0)?;
        in_range("render.noise_floor_db", self.noise_floor_db, -200.0, 0.0)?;
        in_range("render.tgc_db_per_cm", self.tgc_db_per_cm, 0.0, 20.0)?;
        in_range("render.gain_db", self.gain_db, -60.0, 60.0)?;
        in_range("render.dynamic_range_db", self.dynamic_range_db, 1.0, 120.0)?;
        finite("render.white_db", self.white_db)?;
        for (name, t) in self.tissue.entries() {
            t.validate(name)?;
        }
        let a = &self.artifacts;
        for (name, odds) in a.odds() {
            odds.validate(&format!("render.artifacts.{name}"))?;
        }
        let l = &a.lung_shadow;
        in_range("render.artifacts.lung_shadow.max_angle_deg", l.max_angle_deg, 0.0, 90.0)?;
        let [d0, d1] = l.pleura_depth_mm;
        if !(d0.is_finite() && d1.is_finite() && 0.0 <= d0 && d0 <= d1) {
            return Err(RenderConfigError::PleuraDepth(l.pleura_depth_mm));
        }
        in_range(
            "render.artifacts.lung_shadow.depth_spread_mm",
            l.depth_spread_mm,
            0.0,
            1000.0,
        )?;
        let c = &a.low_contrast;
        in_range(
            "render.artifacts.low_contrast.blood_raise_db",
            c.blood_raise_db,
            0.0,
            60.0,
        )?;
        in_range(
            "render.artifacts.low_contrast.tissue_compress",
            c.tissue_compress,
            0.0,
            1.0,
        )?;
        in_range(
            "render.artifacts.low_contrast.specular_drop_db",
            c.specular_drop_db,
            0.0,
            100.0,
        )?;
        let d = &a.dropout;
        in_range("render.artifacts.dropout.max_loss_db", d.max_loss_db, 0.0, 100.0)?;
        in_range("render.artifacts.dropout.width_deg", d.width_deg, 0.1, 90.0)?;
        if d.side == DropoutSide::None {
            return Err(RenderConfigError::DropoutSideNone);
        }
        in_range("render.artifacts.dropout.patch_mm", d.patch_mm, 0.1, 1000.0)?;
        let k = &a.clutter;
        in_range("render.artifacts.clutter.level_db", k.level_db, -100.0, 40.0)?;
        in_range("render.artifacts.clutter.decay_mm", k.decay_mm, 0.1, 1000.0)?;
        in_range("render.artifacts.gain.max_db", a.gain.max_db, 0.0, 60.0)
    }
}
