//! `usview phantom`: generate one procedural heart volume as NIfTI (MM-WHS label codes).
use crate::sim::{ProbePose, SectorGeometry, Slicer};
use crate::util::imaging;
use crate::volume::cycle::{CycleParams, ES_PHASE};
use crate::volume::phantom::{chamber_volumes_ml, generate_at_phase, generate_with_params, PhantomConfig};
use crate::volume::reference::{reference_a4c, ReferenceConfig};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Generate a procedural adult heart (LV, RV, LA, RA, myocardium, aorta, pulmonary artery, derived
/// valves, plus chest wall / lungs / soft tissue codes >= 1020 used by the renderer).
///
/// Seeds 1-12 are the training anatomies, 101-120 validation and test. The same seed always gives
/// a byte-identical file.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Anatomy seed.
    #[arg(long)]
    pub seed: u64,
    /// Output NIfTI (.nii or .nii.gz), int16 MM-WHS label codes.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write a PNG preview: reference A4C, five-chamber (15 deg anterior tilt) and
    /// orthogonal (two-chamber-like) label slices.
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Voxel size in mm.
    #[arg(long, default_value_t = 1.0)]
    pub spacing_mm: f64,
    /// Cardiac phase in [0, 1) of the resting cycle: 0 = end-diastole (the still phantom), 0.35 =
    /// end-systole (docs/anatomy.md, "The beating heart").
    #[arg(long, default_value_t = 0.0, conflicts_with = "cine")]
    pub phase: f64,
    /// Write a cine of N phases over one beat instead (phases k / N): one NIfTI per phase, named
    /// `<stem>_phase<kk>.nii[.gz]` beside --out, and print the chambers' volume curves.
    #[arg(long)]
    pub cine: Option<usize>,
}

/// `heart.nii.gz` -> `heart_phase07.nii.gz`.
fn phase_path(out: &Path, k: usize) -> PathBuf {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let (stem, ext) = match name.strip_suffix(".nii.gz") {
        Some(s) => (s.to_string(), ".nii.gz"),
        None => (name.trim_end_matches(".nii").to_string(), ".nii"),
    };
    out.with_file_name(format!("{stem}_phase{k:02}{ext}"))
}

pub fn run(a: Args) -> Result<()> {
    crate::util::check_outputs(
        &[("--out", Some(a.out.as_path())), ("--preview", a.preview.as_deref())],
        &[],
    )?;
    let cfg = PhantomConfig {
        spacing_mm: a.spacing_mm,
        ..Default::default()
    };
    cfg.validate().context("bad phantom settings")?;
    if !(a.phase.is_finite() && (0.0..1.0).contains(&a.phase)) {
        bail!("--phase must be in [0, 1), got {}", a.phase);
    }
    if let Some(n) = a.cine {
        return write_cine(&a, &cfg, n);
    }
    let (vol, params) = generate_with_params(a.seed, &cfg);
    let vol = if a.phase > 0.0 {
        generate_at_phase(a.seed, &cfg, a.phase)
    } else {
        vol
    };
    crate::volume::nifti::save_label_nifti(&vol, &a.out).with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "phantom seed {}: {}x{}x{} voxels at {} mm, LV length {:.1} mm, LV diameter {:.1} mm, wall {:.1} mm -> {}",
        a.seed,
        vol.dims[0],
        vol.dims[1],
        vol.dims[2],
        cfg.spacing_mm,
        params.lv_length_mm,
        params.lv_diameter_mm,
        params.wall_mm,
        a.out.display()
    );
    if let Some(p) = &a.preview {
        let r = reference_a4c(&vol, &ReferenceConfig::default()).context("placing the reference A4C plane")?;
        let panels = preview_panels(&vol, &r.pose, r.plane_normal, r.mv_center);
        imaging::save_png(&imaging::hstack(&panels), p)?;
        println!("preview -> {}", p.display());
    }
    Ok(())
}

/// `--cine N`: the phases `k / N`, their chamber volumes, the ejection fractions, and (with
/// `--preview`) the reference A4C label slice of every phase in one strip.
fn write_cine(a: &Args, cfg: &PhantomConfig, n: usize) -> Result<()> {
    if !(2..=100).contains(&n) {
        bail!("--cine must be in 2..=100 phases, got {n}");
    }
    let f = CycleParams::of_seed(a.seed);
    let still = crate::volume::phantom::generate(a.seed, cfg);
    let reference = reference_a4c(&still, &ReferenceConfig::default()).context("placing the reference A4C plane")?;
    let g = SectorGeometry::default();
    let slicer = Slicer::new(g);
    let mut panels = Vec::new();
    println!(
        "phantom seed {}: cine of {n} phases; drawn LV EF {:.2}, RV EF {:.2}, LA emptying {:.2}, RA emptying {:.2}",
        a.seed, f.lv_ejection_fraction, f.rv_ejection_fraction, f.la_emptying_fraction, f.ra_emptying_fraction
    );
    println!("  phase    LV ml   RV ml   LA ml   RA ml   file");
    for k in 0..n {
        let psi = k as f64 / n as f64;
        let vol = generate_at_phase(a.seed, cfg, psi);
        let path = phase_path(&a.out, k);
        crate::volume::nifti::save_label_nifti(&vol, &path).with_context(|| format!("writing {}", path.display()))?;
        let v = chamber_volumes_ml(a.seed, cfg, psi);
        println!(
            "  {psi:5.3}  {:7.1} {:7.1} {:7.1} {:7.1}   {}",
            v[0],
            v[1],
            v[2],
            v[3],
            path.display()
        );
        if a.preview.is_some() {
            panels.push(imaging::colorize(
                &slicer.slice(&vol, &reference.pose),
                g.height,
                g.width,
            ));
        }
        if crate::util::interrupted() {
            bail!("interrupted after {} of {n} phases", k + 1);
        }
    }
    let (ed, es) = (
        chamber_volumes_ml(a.seed, cfg, 0.0),
        chamber_volumes_ml(a.seed, cfg, ES_PHASE),
    );
    println!(
        "  measured on the voxels: LV EF {:.3} (EDV {:.1} ml, ESV {:.1} ml), RV EF {:.3}, LA end-systole / end-diastole {:.2}",
        1.0 - es[0] / ed[0],
        ed[0],
        es[0],
        1.0 - es[1] / ed[1],
        es[2] / ed[2]
    );
    if let Some(p) = &a.preview {
        imaging::save_png(&imaging::hstack(&panels), p)?;
        println!("preview (reference A4C of each phase) -> {}", p.display());
    }
    Ok(())
}

/// Label slices for a preview: reference, anterior tilt, orthogonal.
pub fn preview_panels(
    vol: &crate::volume::LabelVolume,
    pose: &ProbePose,
    _normal: nalgebra::Vector3<f64>,
    _mv: nalgebra::Point3<f64>,
) -> Vec<image::RgbImage> {
    let g = SectorGeometry::default();
    let s = Slicer::new(g);
    let tilt = crate::volume::reference::anterior_tilt_sign(vol, pose);
    [
        *pose,
        pose.rotated(0, tilt * 15f64.to_radians()),
        pose.rotated(2, 90f64.to_radians()),
    ]
    .iter()
    .map(|p| imaging::colorize(&s.slice(vol, p), g.height, g.width))
    .collect()
}
