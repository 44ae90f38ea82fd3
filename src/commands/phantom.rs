//! `usview phantom`: generate one procedural heart volume as NIfTI (MM-WHS label codes).
use crate::sim::{ProbePose, SectorGeometry, Slicer};
use crate::util::imaging;
use crate::volume::phantom::{generate_with_params, PhantomConfig};
use crate::volume::reference::{reference_a4c, ReferenceConfig};
use anyhow::{Context, Result};
use std::path::PathBuf;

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
    cfg.validate()
        .map_err(anyhow::Error::msg)
        .context("bad phantom settings")?;
    let (vol, params) = generate_with_params(a.seed, &cfg);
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
