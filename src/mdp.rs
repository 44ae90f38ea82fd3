//! The probe-adjustment MDP over label slices (spec §5-6): state = the 7 anatomical values,
//! reward = spec §5, episodes from the apical window (`apex`) or a shifted window
//! (`phantom-like`), truncation at `T` (bootstrapped), the `K`-holds stop rule when acquiring,
//! the success test and the deviation level of the initial view.
//!
//! The interface is burn-rl's: [`ProbeEnv::reset`] and [`ProbeEnv::step`] returning a
//! [`StepResult`] `{ next_state, reward, terminated, truncated }`. Truncation bootstraps,
//! termination does not. In [`EpisodeMode::Train`] nothing terminates (spec: hold does not end a
//! training episode); in [`EpisodeMode::Acquire`] `K` consecutive holds terminate.
//! [`VecEnv`] steps many environments at once, on a rayon pool or in a plain loop, with the same
//! results either way (every environment owns its RNG).

use crate::anatomy::{self, DeviationLevel, FeatureConfig, FeatureExtractor, Priors, RewardConfig, ViewFeatures};
use crate::sim::{Action, ProbePose, SectorGeometry, Slicer};
use crate::util::{self, Rng};
use crate::volume::phantom::{self, PhantomConfig};
use crate::volume::reference::{reference_a4c, ReferenceA4c, ReferenceConfig};
use crate::volume::LabelVolume;
use nalgebra::UnitQuaternion;
use rand::RngExt;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Length of the environment state (spec §5).
pub const STATE_DIM: usize = anatomy::STATE_DIM;

/// The 7 anatomical values `[alpha_LV, alpha_RV, alpha_LA, alpha_RA, alpha_AO, phi_all, s_position]`.
pub type State = [f32; STATE_DIM];

/// How an episode starts (spec §6).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InitMode {
    /// Origin at the apical window, orientation = reference composed with a random rotation.
    Apex,
    /// As `apex`, with the origin also shifted in the skin tangent plane by up to
    /// `init_shift_mm` (the paper's phantom trials randomise the position).
    PhantomLike,
}

impl InitMode {
    pub fn name(self) -> &'static str {
        match self {
            InitMode::Apex => "apex",
            InitMode::PhantomLike => "phantom-like",
        }
    }
}

/// Whether `K` consecutive holds end the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EpisodeMode {
    /// Training: only the horizon `T` ends an episode (truncation).
    Train,
    /// Acquisition / evaluation: `K` consecutive holds terminate, `T` truncates.
    Acquire,
}

/// Errors from the environment's settings or volumes.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("env config: {field}: {message}")]
    Invalid { field: &'static str, message: String },
    #[error("env config: image_size")]
    Geometry(#[source] crate::sim::GeometryError),
    #[error("env config: heart_rate_bpm")]
    HeartRate(#[source] crate::volume::cycle::HeartRateError),
    #[error("env config: features")]
    Features(#[source] anatomy::FeatureError),
    #[error("env config: reward")]
    Reward(#[source] anatomy::RewardConfigError),
    #[error("env config: threads")]
    Threads(#[source] rayon::ThreadPoolBuildError),
    #[error("volume {name}")]
    Volume {
        name: String,
        #[source]
        source: crate::volume::reference::ReferenceError,
    },
    #[error("volume {name}: no initial view with {need} of LV/RV/LA/RA visible in {tries} draws")]
    NoInitialView { name: String, need: usize, tries: usize },
    #[error(
        "volume {name}: no {level} initial view in {tries} draws of rotations up to {max_deg} deg (widen the range)"
    )]
    NoStartOfLevel {
        name: String,
        level: &'static str,
        tries: usize,
        max_deg: f64,
    },
    #[error("the environment has no volumes")]
    NoVolumes,
}

/// Settings of the MDP (spec §5-6). Defaults: spec / the paper's table; 128x128 label slices.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// Label slice size H = W (pixels); depth and opening angle are spec §2's defaults.
    pub image_size: usize,
    /// Rotation per action (deg, paper: 1).
    pub delta_deg: f64,
    /// Horizon `T` (steps): episodes are truncated there.
    pub horizon: usize,
    /// Stop rule `K`: consecutive holds that end an acquisition.
    pub stop_holds: usize,
    /// Smallest initial rotation from the reference (deg).
    pub init_min_deg: f64,
    /// Largest initial rotation from the reference (deg).
    pub init_max_deg: f64,
    /// Largest shift of the origin in the skin tangent plane for `phantom-like` (mm).
    pub init_shift_mm: f64,
    /// Initial views are redrawn while fewer than this many of `c_in` are visible.
    pub init_min_visible: usize,
    /// Feature extraction (visibility threshold).
    pub features: FeatureConfig,
    /// Reward weights and success / deviation thresholds.
    pub reward: RewardConfig,
    /// Cost subtracted from the reward of every non-hold action (0 = spec §5's reward).
    /// **Deviation** when > 0: the view reward's maxima are flat (see docs/rl.md), so without a
    /// cost of moving a learned policy has no reason to settle and hold.
    pub move_cost: f64,
    /// A beating heart at this rate (bpm): one step lasts one frame of `frame_rate_hz`, and every
    /// view shows the cardiac phase of its time (the volumes need their cines). Absent: the still
    /// heart, and the config serialises exactly as before.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heart_rate_bpm: Option<f64>,
    /// The frame rate of the beating heart's clock (Hz; default `DEFAULT_FRAME_RATE_HZ`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame_rate_hz: Option<f64>,
}

/// The frame rate of a beating environment when the config gives none (Hz).
pub(crate) const DEFAULT_FRAME_RATE_HZ: f64 = 30.0;

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            image_size: 128,
            delta_deg: 1.0,
            horizon: 100,
            stop_holds: 3,
            init_min_deg: 5.0,
            init_max_deg: 30.0,
            init_shift_mm: 10.0,
            init_min_visible: 2,
            features: FeatureConfig::default(),
            reward: RewardConfig::default(),
            move_cost: 0.0,
            heart_rate_bpm: None,
            frame_rate_hz: None,
        }
    }
}

impl EnvConfig {
    pub fn validate(&self) -> Result<(), EnvError> {
        let bad = |field, message: String| Err(EnvError::Invalid { field, message });
        self.geometry().validate().map_err(EnvError::Geometry)?;
        if !(self.delta_deg.is_finite() && self.delta_deg > 0.0 && self.delta_deg <= 45.0) {
            return bad("delta_deg", format!("must be in (0, 45], got {}", self.delta_deg));
        }
        if self.horizon == 0 {
            return bad("horizon", "must be >= 1".into());
        }
        if self.stop_holds == 0 {
            return bad("stop_holds", "must be >= 1".into());
        }
        if !(self.init_min_deg >= 0.0 && self.init_min_deg <= self.init_max_deg && self.init_max_deg <= 180.0) {
            return bad(
                "init_min_deg/init_max_deg",
                format!(
                    "need 0 <= min <= max <= 180, got {} and {}",
                    self.init_min_deg, self.init_max_deg
                ),
            );
        }
        if !(self.init_shift_mm.is_finite() && self.init_shift_mm >= 0.0) {
            return bad(
                "init_shift_mm",
                format!("must be finite and >= 0, got {}", self.init_shift_mm),
            );
        }
        if let Some(b) = self.heart_rate_bpm {
            crate::volume::cycle::HeartRate::new(b).map_err(EnvError::HeartRate)?;
        }
        if let Some(f) = self.frame_rate_hz {
            if !(f.is_finite() && (1.0..=1000.0).contains(&f)) {
                return bad("frame_rate_hz", format!("must be in [1, 1000] Hz, got {f}"));
            }
        }
        if !(self.move_cost.is_finite() && self.move_cost >= 0.0) {
            return bad("move_cost", format!("must be finite and >= 0, got {}", self.move_cost));
        }
        if self.init_min_visible > anatomy::a4c::C_IN.len() {
            return bad(
                "init_min_visible",
                format!("must be <= 4, got {}", self.init_min_visible),
            );
        }
        self.features.validate().map_err(EnvError::Features)?;
        self.reward.validate().map_err(EnvError::Reward)?;
        Ok(())
    }

    /// The sector geometry of the label slices.
    pub fn geometry(&self) -> SectorGeometry {
        SectorGeometry::with_size(self.image_size, self.image_size)
    }

    pub fn delta_rad(&self) -> f64 {
        self.delta_deg.to_radians()
    }
}

/// A volume the environment scans, with its reference A4C geometry.
#[derive(Debug, Clone)]
pub struct EnvVolume {
    /// `phantom-<seed>` or a file name.
    pub name: String,
    pub phantom_seed: Option<u64>,
    /// The still volume (end-diastole of a beating heart).
    pub vol: LabelVolume,
    /// The reference A4C pose, placed on the still volume (the probe's target does not beat).
    pub reference: ReferenceA4c,
    /// The heart through its cycle, when it beats.
    pub cine: Option<Arc<crate::volume::cine::Cine>>,
}

impl EnvVolume {
    /// A volume and its reference pose.
    pub fn new(
        name: String,
        phantom_seed: Option<u64>,
        vol: LabelVolume,
        rc: &ReferenceConfig,
    ) -> Result<Self, EnvError> {
        let reference = reference_a4c(&vol, rc).map_err(|source| EnvError::Volume {
            name: name.clone(),
            source,
        })?;
        Ok(Self {
            name,
            phantom_seed,
            vol,
            reference,
            cine: None,
        })
    }

    /// With the cine of a beating heart (its phase 0 must be `vol`).
    pub fn with_cine(mut self, cine: Arc<crate::volume::cine::Cine>) -> Self {
        self.cine = Some(cine);
        self
    }

    /// The volume at resting-cycle phase `psi` (the still volume without a cine or a phase).
    pub fn at_phase(&self, psi: Option<f64>) -> &LabelVolume {
        match (&self.cine, psi) {
            (Some(c), Some(p)) => c.at(p),
            _ => &self.vol,
        }
    }

    /// The generated phantom of `seed` and its reference pose.
    pub fn phantom(seed: u64, pc: &PhantomConfig, rc: &ReferenceConfig) -> Result<Self, EnvError> {
        Self::new(format!("phantom-{seed}"), Some(seed), phantom::generate(seed, pc), rc)
    }
}

/// Generate the phantoms of `seeds` (in parallel; same order as `seeds`).
pub fn phantom_volumes(seeds: &[u64], pc: &PhantomConfig, rc: &ReferenceConfig) -> Result<Vec<EnvVolume>, EnvError> {
    seeds.par_iter().map(|&s| EnvVolume::phantom(s, pc, rc)).collect()
}

/// As [`phantom_volumes`], each with its cine of `phases` phases (a beating heart).
pub fn beating_phantom_volumes(
    seeds: &[u64],
    pc: &PhantomConfig,
    rc: &ReferenceConfig,
    phases: usize,
) -> Result<Vec<EnvVolume>, EnvError> {
    let still = phantom_volumes(seeds, pc, rc)?;
    Ok(still
        .into_iter()
        .zip(seeds)
        .map(|(v, &s)| v.with_cine(Arc::new(crate::volume::cine::Cine::of_phantom(s, pc, phases))))
        .collect())
}

/// What one step returned (burn-rl's `StepResult`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    /// State after the action.
    pub next_state: State,
    /// Reward of the view after the action (spec §5).
    pub reward: f64,
    /// The episode ended in a terminal state (stop rule): do not bootstrap.
    pub terminated: bool,
    /// The horizon was reached: the episode ends, but the value is bootstrapped.
    pub truncated: bool,
}

impl StepResult {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Summary of an episode that [`VecEnv::step`] ended (and reset).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeEnd {
    pub volume: usize,
    pub steps: usize,
    /// spec §6 success test on the last view.
    pub success: bool,
    /// Deviation level of the episode's initial view.
    pub initial_level: DeviationLevel,
    pub plane_error_deg: f64,
    pub in_plane_error_deg: f64,
    /// First state of the next episode (the environment was reset).
    pub next_initial: State,
}

/// A segmenter's blind spot, simulated on the label slice for training (docs/acquire.md,
/// "Session 20"): each chamber of `c_in` is perceived only when its area is at least a
/// threshold drawn per episode and chamber, uniformly in `[min_px, max_px]` (pixels of a 256 x 256
/// image, scaled to the slice). The measured segmenters miss the small slivers of a chamber at
/// the edge of an off-axis view that ideal perception (40 px) counts; an agent trained without
/// this learns to rely on cues the segmenter never gives it. Only the state sees it: the reward
/// stays that of the true view.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlindSpot {
    pub min_px: f64,
    pub max_px: f64,
}

impl BlindSpot {
    pub fn validate(&self) -> Result<(), BlindSpotError> {
        if !(self.min_px.is_finite() && self.min_px >= 0.0 && self.max_px.is_finite() && self.max_px >= self.min_px) {
            return Err(BlindSpotError {
                min_px: self.min_px,
                max_px: self.max_px,
            });
        }
        Ok(())
    }
}

/// A blind spot whose thresholds are not `0 <= min_px <= max_px`.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("the blind spot needs 0 <= min_px <= max_px, got [{min_px}, {max_px}]")]
pub struct BlindSpotError {
    pub min_px: f64,
    pub max_px: f64,
}

/// Initial condition of one episode: which volume, which pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Initial {
    pub volume: usize,
    pub pose: ProbePose,
}

use crate::util::random_axis;

/// Most redraws of an initial view before giving up on a volume.
const MAX_INIT_TRIES: usize = 10_000;

/// One environment: a shared set of volumes, one slicer and feature extractor, one episode.
#[derive(Debug, Clone)]
pub struct ProbeEnv {
    volumes: Arc<[EnvVolume]>,
    priors: Arc<Priors>,
    cfg: EnvConfig,
    mode: EpisodeMode,
    init: InitMode,
    slicer: Slicer,
    extractor: FeatureExtractor,
    buf: Vec<u8>,
    rng: Rng,
    /// The simulated segmenter blind spot of the state (training only), with its scratch map.
    blind_spot: Option<BlindSpot>,
    perceived_buf: Vec<u8>,
    // episode
    /// This episode's blind-spot thresholds per class (pixels of this slice; 0 = none).
    blind_px: [f64; anatomy::NUM_CLASSES],
    volume: usize,
    pose: ProbePose,
    t: usize,
    holds: usize,
    features: ViewFeatures,
    terms: anatomy::RewardTerms,
    state: State,
    initial_level: DeviationLevel,
    /// Time on the beating heart's clock (s; 0 for a still heart).
    time_s: f64,
}

/// A fraction in `[0, 1)` from a pose's bits (SplitMix64): the moment of the beat an episode
/// starts at, the same whichever policy runs it.
fn pose_fraction(volume: usize, pose: &ProbePose) -> f64 {
    let mut h: u64 = 0x9e37_79b9_7f4a_7c15 ^ volume as u64;
    for x in pose.to_array() {
        h = (h ^ x.to_bits()).wrapping_add(0x9e37_79b9_7f4a_7c15);
        h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        h ^= h >> 31;
    }
    (h >> 11) as f64 / (1u64 << 53) as f64
}

impl ProbeEnv {
    /// The beat length and frame period of a beating heart (`None`: still).
    fn beat(&self) -> Option<(f64, f64)> {
        let bpm = self.cfg.heart_rate_bpm?;
        Some((
            60.0 / bpm,
            1.0 / self.cfg.frame_rate_hz.unwrap_or(DEFAULT_FRAME_RATE_HZ),
        ))
    }

    /// The cardiac phase of the current view (resting cycle; `None`: still heart).
    pub fn cardiac_phase(&self) -> Option<f64> {
        let bpm = self.cfg.heart_rate_bpm?;
        Some(crate::volume::cycle::phase_at(self.time_s, bpm))
    }

    /// Time on the beating heart's clock (s).
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// An environment over `volumes`; `rng` drives its resets (volume choice and initial pose).
    pub fn new(
        volumes: Arc<[EnvVolume]>,
        priors: Arc<Priors>,
        cfg: &EnvConfig,
        mode: EpisodeMode,
        init: InitMode,
        rng: Rng,
    ) -> Result<Self, EnvError> {
        cfg.validate()?;
        if volumes.is_empty() {
            return Err(EnvError::NoVolumes);
        }
        let geom = cfg.geometry();
        let extractor = FeatureExtractor::new(&geom, &cfg.features).map_err(EnvError::Features)?;
        let pose = volumes[0].reference.pose;
        let mut env = Self {
            slicer: Slicer::new(geom),
            extractor,
            buf: vec![0; geom.height * geom.width],
            blind_spot: None,
            perceived_buf: Vec::new(),
            blind_px: [0.0; anatomy::NUM_CLASSES],
            priors,
            cfg: *cfg,
            mode,
            init,
            rng,
            volume: 0,
            pose,
            t: 0,
            holds: 0,
            features: ViewFeatures::default(),
            terms: anatomy::RewardTerms {
                r_in: 0.0,
                r_ex: 0.0,
                phi_term: 0.0,
                s_position: 0.0,
                total: 0.0,
            },
            state: [0.0; STATE_DIM],
            initial_level: DeviationLevel::Moderate,
            time_s: 0.0,
            volumes,
        };
        env.observe();
        Ok(env)
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// Simulate a segmenter's blind spot in the state from the next episode on (training).
    pub fn with_blind_spot(mut self, blind_spot: Option<BlindSpot>) -> Self {
        self.blind_spot = blind_spot;
        self
    }
    pub fn volumes(&self) -> &Arc<[EnvVolume]> {
        &self.volumes
    }
    pub fn priors(&self) -> &Priors {
        &self.priors
    }
    pub fn init_mode(&self) -> InitMode {
        self.init
    }
    pub fn set_init_mode(&mut self, init: InitMode) {
        self.init = init;
    }
    /// The environment's reset RNG (its word position is part of a training checkpoint).
    pub fn rng(&self) -> &Rng {
        &self.rng
    }
    pub fn rng_mut(&mut self) -> &mut Rng {
        &mut self.rng
    }

    /// Draw a new episode's volume (uniformly) and initial pose from the environment's RNG.
    pub fn reset(&mut self) -> Result<State, EnvError> {
        let volume = self.rng.random_range(0..self.volumes.len());
        let mut rng = std::mem::replace(&mut self.rng, util::rng(0, 0));
        let drawn = self.draw_initial(volume, self.init, &mut rng);
        self.rng = rng;
        let drawn = drawn?;
        if let Some(b) = self.blind_spot {
            let scale = self.cfg.geometry().area_scale();
            for e in anatomy::a4c::C_IN {
                let px = if b.max_px > b.min_px {
                    self.rng.random_range(b.min_px..=b.max_px)
                } else {
                    b.min_px
                };
                self.blind_px[e.class_id()] = px * scale;
            }
        }
        Ok(self.reset_to(drawn))
    }

    /// Draw an initial pose on `volume` (spec §6): origin at the apical window (shifted in
    /// the skin tangent plane for `phantom-like`), orientation = reference composed with a
    /// rotation about a uniform axis by an angle uniform in `[init_min_deg, init_max_deg]`;
    /// redrawn while fewer than `init_min_visible` of `c_in` are visible.
    pub fn draw_initial(&mut self, volume: usize, init: InitMode, rng: &mut Rng) -> Result<Initial, EnvError> {
        let (lo, hi) = (self.cfg.init_min_deg, self.cfg.init_max_deg);
        self.draw_initial_within(volume, init, lo, hi, rng)
    }

    /// As [`ProbeEnv::draw_initial`] with the rotation angle drawn in `[min_deg, max_deg]` instead of
    /// the config's range (wider starts for evaluation).
    pub fn draw_initial_within(
        &mut self,
        volume: usize,
        init: InitMode,
        min_deg: f64,
        max_deg: f64,
        rng: &mut Rng,
    ) -> Result<Initial, EnvError> {
        let v = &self.volumes[volume];
        let reference = v.reference.pose;
        let (lo, hi) = (min_deg.to_radians(), max_deg.to_radians());
        for _ in 0..MAX_INIT_TRIES {
            let mut iso = reference.world_from_probe;
            if init == InitMode::PhantomLike && self.cfg.init_shift_mm > 0.0 {
                // area-uniform in the disc of radius init_shift_mm, in the plane normal to z_P
                let r = self.cfg.init_shift_mm * rng.random_range(0.0f64..=1.0).sqrt();
                let a = rng.random_range(0.0..std::f64::consts::TAU);
                iso.translation.vector += reference.axis(0) * (r * a.cos()) + reference.axis(1) * (r * a.sin());
            }
            let axis = random_axis(rng);
            let angle = if hi > lo { rng.random_range(lo..=hi) } else { lo };
            iso.rotation *= UnitQuaternion::from_axis_angle(&axis, angle);
            let pose = ProbePose::new(iso);
            self.slicer.slice_into(&v.vol, &pose, &mut self.buf);
            let f = self.features_of_buf();
            if f.n_visible_in() >= self.cfg.init_min_visible {
                return Ok(Initial { volume, pose });
            }
        }
        Err(EnvError::NoInitialView {
            name: v.name.clone(),
            need: self.cfg.init_min_visible,
            tries: MAX_INIT_TRIES,
        })
    }

    /// Start an episode from a given initial condition.
    pub fn reset_to(&mut self, initial: Initial) -> State {
        self.volume = initial.volume.min(self.volumes.len() - 1);
        self.pose = initial.pose;
        self.t = 0;
        self.holds = 0;
        self.time_s = match self.beat() {
            Some((beat, _)) => pose_fraction(self.volume, &self.pose) * beat,
            None => 0.0,
        };
        self.observe();
        self.initial_level = self.deviation_level();
        self.state
    }

    /// Apply one action: rotate by `delta` (or hold), observe, reward the new view.
    pub fn step(&mut self, action: Action) -> StepResult {
        self.pose = self.pose.apply(action, self.cfg.delta_rad());
        self.t += 1;
        self.holds = if action.is_hold() { self.holds + 1 } else { 0 };
        let beating = match self.beat() {
            Some((_, frame)) => {
                self.time_s += frame;
                true
            }
            None => false,
        };
        // a still view does not change on hold; a beating one does
        if !action.is_hold() || beating {
            self.observe();
        }
        let terminated = self.mode == EpisodeMode::Acquire && self.holds >= self.cfg.stop_holds;
        let truncated = !terminated && self.t >= self.cfg.horizon;
        let cost = if action.is_hold() { 0.0 } else { self.cfg.move_cost };
        StepResult {
            next_state: self.state,
            reward: self.terms.total - cost,
            terminated,
            truncated,
        }
    }

    /// Reward the view after `action` would get (spec §5, without `move_cost`), without
    /// taking it: the greedy baseline's one-step look-ahead in the simulator.
    pub fn peek_reward(&mut self, action: Action) -> f64 {
        if action.is_hold() {
            return self.terms.total;
        }
        let pose = self.pose.apply(action, self.cfg.delta_rad());
        let v = &self.volumes[self.volume];
        self.slicer.slice_into(&v.vol, &pose, &mut self.buf);
        let f = self.features_of_buf();
        anatomy::reward(&f, &self.priors, &self.cfg.reward).total
    }

    fn features_of_buf(&self) -> ViewFeatures {
        // The buffer has the size of the geometry by construction.
        self.extractor.from_class_map(&self.buf).unwrap_or_default()
    }

    fn observe(&mut self) {
        let phase = self.cardiac_phase();
        let v = &self.volumes[self.volume];
        self.slicer.slice_into(v.at_phase(phase), &self.pose, &mut self.buf);
        self.features = self.features_of_buf();
        self.terms = anatomy::reward(&self.features, &self.priors, &self.cfg.reward);
        self.state = match self.perceived_features() {
            None => anatomy::state_with_s_position(&self.features, self.terms.s_position),
            Some(f) => {
                let s_position = anatomy::reward(&f, &self.priors, &self.cfg.reward).s_position;
                anatomy::state_with_s_position(&f, s_position)
            }
        };
    }

    /// The features of the view as the simulated blind spot perceives it: `None` when it
    /// misses nothing (or there is none).
    fn perceived_features(&mut self) -> Option<ViewFeatures> {
        self.blind_spot?;
        let missed: Vec<u8> = anatomy::a4c::C_IN
            .iter()
            .filter(|e| {
                let f = &self.features.entities[e.class_id()];
                f.area_px > 0 && (f.area_px as f64) < self.blind_px[e.class_id()]
            })
            .map(|e| e.code())
            .collect();
        if missed.is_empty() {
            return None;
        }
        self.perceived_buf.clear();
        self.perceived_buf
            .extend(self.buf.iter().map(|&c| if missed.contains(&c) { 0 } else { c }));
        Some(self.extractor.from_class_map(&self.perceived_buf).unwrap_or_default())
    }

    /// Current state.
    pub fn state(&self) -> State {
        self.state
    }
    /// Features of the current view.
    pub fn features(&self) -> &ViewFeatures {
        &self.features
    }
    /// Reward terms of the current view.
    pub fn reward_terms(&self) -> &anatomy::RewardTerms {
        &self.terms
    }
    pub fn pose(&self) -> &ProbePose {
        &self.pose
    }
    /// Index of the episode's volume.
    pub fn volume_index(&self) -> usize {
        self.volume
    }
    pub fn volume(&self) -> &EnvVolume {
        &self.volumes[self.volume]
    }
    /// Steps taken in this episode.
    pub fn steps(&self) -> usize {
        self.t
    }
    /// Consecutive holds at the end of the episode so far.
    pub fn holds(&self) -> usize {
        self.holds
    }
    /// spec §6 success test on the current view.
    pub fn is_success(&self) -> bool {
        self.cfg.reward.is_success(&self.features)
    }
    /// Deviation level of the current view.
    pub fn deviation_level(&self) -> DeviationLevel {
        self.cfg.reward.deviation_level(&self.features)
    }
    /// Deviation level of the episode's initial view.
    pub fn initial_level(&self) -> DeviationLevel {
        self.initial_level
    }
    /// Angle between the current and the reference image planes (rad).
    pub fn plane_error_rad(&self) -> f64 {
        self.pose.plane_angle_to(&self.volume().reference.pose)
    }
    /// In-plane rotation error against the reference (rad).
    pub fn in_plane_error_rad(&self) -> f64 {
        self.pose.in_plane_angle_to(&self.volume().reference.pose)
    }

    /// Restore an episode in progress (checkpoints): pose, step and hold counters, initial level.
    pub fn restore(&mut self, volume: usize, pose: ProbePose, t: usize, holds: usize, initial_level: DeviationLevel) {
        self.reset_to(Initial { volume, pose });
        self.t = t;
        self.holds = holds;
        self.initial_level = initial_level;
    }

    /// This episode's blind-spot thresholds (pixels of this slice per class; checkpoints).
    pub fn blind_px(&self) -> Option<[f64; anatomy::NUM_CLASSES]> {
        self.blind_spot.map(|_| self.blind_px)
    }

    /// Restore the blind-spot thresholds of an episode in progress (checkpoints).
    pub fn restore_blind_px(&mut self, px: [f64; anatomy::NUM_CLASSES]) {
        if self.blind_spot.is_some() {
            self.blind_px = px;
            self.observe();
        }
    }

    /// Restore the beating heart's clock of an episode in progress (checkpoints).
    pub fn restore_time(&mut self, time_s: f64) {
        if self.beat().is_some() {
            self.time_s = time_s;
            self.observe();
        }
    }
}

/// Many environments stepped together. Environment `i` only ever uses its own RNG, so the
/// results are identical whether [`VecEnv::step`] runs on a pool or in a loop.
pub struct VecEnv {
    envs: Vec<ProbeEnv>,
    pool: Option<rayon::ThreadPool>,
}

impl VecEnv {
    /// `threads <= 1` steps in a plain loop; otherwise on a private rayon pool of that size.
    pub fn new(envs: Vec<ProbeEnv>, threads: usize) -> Result<Self, EnvError> {
        if envs.is_empty() {
            return Err(EnvError::Invalid {
                field: "num_envs",
                message: "must be >= 1".into(),
            });
        }
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .map_err(EnvError::Threads)?,
            )
        } else {
            None
        };
        Ok(Self { envs, pool })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn envs(&self) -> &[ProbeEnv] {
        &self.envs
    }
    pub fn envs_mut(&mut self) -> &mut [ProbeEnv] {
        &mut self.envs
    }

    /// `f(i, env_i)` for every environment, in order, on the pool or in a loop.
    fn map<R, F>(&mut self, f: F) -> Vec<R>
    where
        R: Send,
        F: Fn(usize, &mut ProbeEnv) -> R + Sync + Send,
    {
        let envs = &mut self.envs;
        match &self.pool {
            Some(pool) => pool.install(|| envs.par_iter_mut().enumerate().map(|(i, e)| f(i, e)).collect()),
            None => envs.iter_mut().enumerate().map(|(i, e)| f(i, e)).collect(),
        }
    }

    /// Reset every environment.
    pub fn reset(&mut self) -> Result<Vec<State>, EnvError> {
        self.map(|_, e| e.reset()).into_iter().collect()
    }

    /// Step environment `i` with `actions[i]`. An environment whose episode ends is reset at
    /// once (auto-reset); the summary of the ended episode comes beside the step's result.
    pub fn step(&mut self, actions: &[Action]) -> Result<Vec<(StepResult, Option<EpisodeEnd>)>, EnvError> {
        if actions.len() != self.envs.len() {
            return Err(EnvError::Invalid {
                field: "actions",
                message: format!("{} actions for {} environments", actions.len(), self.envs.len()),
            });
        }
        self.map(|i, e| {
            let r = e.step(actions[i]);
            if !r.done() {
                return Ok((r, None));
            }
            let (volume, steps, success, initial_level) = (e.volume, e.t, e.is_success(), e.initial_level);
            let (plane_error_deg, in_plane_error_deg) =
                (e.plane_error_rad().to_degrees(), e.in_plane_error_rad().to_degrees());
            let next_initial = e.reset()?;
            let end = EpisodeEnd {
                volume,
                steps,
                success,
                initial_level,
                plane_error_deg,
                in_plane_error_deg,
                next_initial,
            };
            Ok((r, Some(end)))
        })
        .into_iter()
        .collect()
    }
}

/// Environment throughput: `steps` random actions on each of `num_envs` environments over the
/// phantom of `seed`, at `image_size`, on `threads` threads. Returns steps per second (all
/// threads together) — divide by `threads` for the per-core figure.
pub fn bench_throughput(
    seed: u64,
    image_size: usize,
    num_envs: usize,
    steps: usize,
    threads: usize,
    priors: Arc<Priors>,
) -> Result<f64, EnvError> {
    let cfg = EnvConfig {
        image_size,
        ..Default::default()
    };
    let vols: Arc<[EnvVolume]> = vec![EnvVolume::phantom(
        seed,
        &PhantomConfig::default(),
        &ReferenceConfig::default(),
    )?]
    .into();
    let envs = (0..num_envs.max(1))
        .map(|i| {
            ProbeEnv::new(
                vols.clone(),
                priors.clone(),
                &cfg,
                EpisodeMode::Train,
                InitMode::Apex,
                util::rng(seed, i as u64),
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut venv = VecEnv::new(envs, threads)?;
    venv.reset()?;
    let mut rng = util::rng(seed, 1 << 32);
    let actions: Vec<Vec<Action>> = (0..steps)
        .map(|_| (0..venv.len()).map(|_| Action(rng.random_range(0..6u8))).collect())
        .collect();
    let t0 = std::time::Instant::now();
    for a in &actions {
        venv.step(a)?;
    }
    let secs = t0.elapsed().as_secs_f64();
    Ok((steps * venv.len()) as f64 / secs.max(1e-9))
}
