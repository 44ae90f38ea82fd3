//! Anatomical priors fitted in code from generated phantoms (spec §4): the reference A4C view of
//! each training volume plus small random perturbations, fed to [`Priors::fit`]. Used by
//! `train-rl` when no priors file is given, and reusable by `fit-priors`.

use crate::anatomy::{FeatureConfig, FeatureExtractor, FitOptions, FitReport, Priors};
use crate::mdp::{phantom_volumes, EnvVolume};
use crate::sim::{ProbePose, SectorGeometry, Slicer};
use crate::util;
use crate::volume::phantom::PhantomConfig;
use crate::volume::reference::ReferenceConfig;
use anyhow::{bail, Context, Result};
use nalgebra::{Unit, UnitQuaternion, Vector3};
use rand::RngExt;
use serde::{Deserialize, Serialize};

/// How the standard views are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StandardViews {
    /// Views per volume: the reference view and `views_per_volume - 1` perturbed ones (spec: 20).
    pub views_per_volume: usize,
    /// Largest perturbation (deg, spec: 3): rotation about a uniform axis by an angle uniform in
    /// `[0, max_angle_deg]`, pivoting about the probe origin.
    pub max_angle_deg: f64,
    /// Label slice size H = W (pixels).
    pub image_size: usize,
    /// Seed of the perturbations (volume `k` uses stream `k`).
    pub seed: u64,
    pub features: FeatureConfig,
    pub fit: FitOptions,
}

impl Default for StandardViews {
    fn default() -> Self {
        Self {
            views_per_volume: 20,
            max_angle_deg: 3.0,
            image_size: 256,
            seed: 0,
            features: FeatureConfig::default(),
            fit: FitOptions::default(),
        }
    }
}

/// Perturbed copy of `pose`: rotation about a uniform random axis by an angle uniform in
/// `[0, max_angle_rad]`, in the probe frame.
fn perturbed(pose: &ProbePose, max_angle_rad: f64, rng: &mut util::Rng) -> ProbePose {
    let z: f64 = rng.random_range(-1.0..=1.0);
    let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let s = (1.0 - z * z).max(0.0).sqrt();
    let axis = Unit::new_normalize(Vector3::new(s * phi.cos(), s * phi.sin(), z));
    let angle = rng.random_range(0.0..=max_angle_rad.max(0.0));
    let mut iso = pose.world_from_probe;
    iso.rotation *= UnitQuaternion::from_axis_angle(&axis, angle);
    ProbePose::new(iso)
}

/// Fit priors on the standard views of `volumes` (their reference A4C views and perturbations).
pub fn priors_from_volumes(volumes: &[EnvVolume], opts: &StandardViews) -> Result<(Priors, FitReport)> {
    if volumes.is_empty() {
        bail!("priors: no volumes to draw standard views from");
    }
    if opts.views_per_volume == 0 {
        bail!("priors: views_per_volume must be >= 1");
    }
    let geom = SectorGeometry::with_size(opts.image_size, opts.image_size);
    geom.validate().context("priors: image_size")?;
    let slicer = Slicer::new(geom);
    let extractor = FeatureExtractor::new(&geom, &opts.features).context("priors: feature extractor")?;
    let mut views = Vec::with_capacity(volumes.len() * opts.views_per_volume);
    let mut buf = vec![0u8; geom.height * geom.width];
    for (k, v) in volumes.iter().enumerate() {
        let mut rng = util::rng(opts.seed, k as u64);
        for i in 0..opts.views_per_volume {
            let pose = if i == 0 {
                v.reference.pose
            } else {
                perturbed(&v.reference.pose, opts.max_angle_deg.to_radians(), &mut rng)
            };
            slicer.slice_into(&v.vol, &pose, &mut buf);
            views.push(extractor.from_class_map(&buf).context("priors: features")?);
        }
    }
    let (mut priors, report) = Priors::fit(&views, &opts.fit).context("fitting priors on phantom standard views")?;
    priors.provenance.sources = vec![format!(
        "reference A4C + {} perturbations within {} deg per volume, {}x{} label slices",
        opts.views_per_volume - 1,
        opts.max_angle_deg,
        opts.image_size,
        opts.image_size
    )];
    priors.provenance.volumes = volumes.iter().map(|v| v.name.clone()).collect();
    Ok((priors, report))
}

/// Generate the phantoms of `seeds` and fit priors on their standard views (spec §4).
pub fn priors_from_phantoms(
    seeds: &[u64],
    phantom: &PhantomConfig,
    reference: &ReferenceConfig,
    opts: &StandardViews,
) -> Result<(Priors, FitReport)> {
    let vols = phantom_volumes(seeds, phantom, reference)?;
    priors_from_volumes(&vols, opts)
}
