//! `usview fit-priors`: Gaussian anatomical priors (spec §4) from the standard views of datasets.
use crate::anatomy::{FeatureConfig, FeatureExtractor, FitOptions, Priors, ViewFeatures};
use crate::logs::{DatasetReader, ViewKind};
use crate::sim::SectorGeometry;
use anyhow::{bail, Context, Result};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Fit the Gaussian priors of the A4C features (dtheta and dr of the four target pairs, area ratios
/// of RV, LA, RA to LV) from standard views, and write them as TOML with provenance.
///
/// Views come from usview dataset MCAPs (`/us/labels` class maps; by default only frames simulated
/// as `a4c`, e.g. `usview simulate --phantom-seeds 1..12 --views a4c --count 240`), optionally merged
/// with external annotated A4C views, as the paper merges MM-WHS projections with a clinical set.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Dataset MCAP(s) with `/us/labels` (repeat the flag to merge several).
    #[arg(long, required_unless_present_any = ["yolo", "class_maps"])]
    pub data: Vec<PathBuf>,
    /// External annotated views: an Ultralytics YOLO-seg `data.yaml` (every split is used). Images
    /// are assumed to be sectors with the apex at the top centre and depth = image height unless
    /// `--geometry` says otherwise.
    #[arg(long)]
    pub yolo: Option<PathBuf>,
    /// External annotated views: a folder of PNG class maps (0 background, 1 + class id).
    #[arg(long)]
    pub class_maps: Option<PathBuf>,
    /// Sector geometry (TOML: height, width, depth_mm, half_angle_deg) of the external views.
    #[arg(long)]
    pub geometry: Option<PathBuf>,
    /// Use every frame of the MCAPs, not only the `a4c` standard views.
    #[arg(long)]
    pub all_views: bool,
    /// Floor for sigma (features below it are reported by name).
    #[arg(long, default_value_t = 1e-3)]
    pub sigma_min: f64,
    /// Output priors TOML.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    {
        let mut inputs = a.data.clone();
        inputs.extend(a.yolo.iter().chain(&a.geometry).cloned());
        crate::util::check_outputs(&[("--out", Some(a.out.as_path()))], &inputs)?;
    }
    if !(a.sigma_min.is_finite() && a.sigma_min > 0.0) {
        bail!("--sigma-min must be a positive number, got {}", a.sigma_min);
    }
    let mut views: Vec<ViewFeatures> = Vec::new();
    let mut sources = Vec::new();
    let mut volumes = BTreeSet::new();
    let fcfg = FeatureConfig::default();
    for path in &a.data {
        let before = views.len();
        let reader = DatasetReader::open(path)?;
        let geom = *reader.geometry();
        let fx = FeatureExtractor::new(&geom, &fcfg)?;
        let (mut skipped_view, mut no_labels) = (0usize, 0usize);
        for frame in reader {
            let frame = frame?;
            if !a.all_views && frame.view != Some(ViewKind::A4c) {
                skipped_view += 1;
                continue;
            }
            let Some(labels) = frame.labels.as_deref() else {
                no_labels += 1;
                continue;
            };
            views.push(fx.from_class_map(labels)?);
            if let Some(s) = frame.phantom_seed {
                volumes.insert(format!("phantom:{s}"));
            }
        }
        println!(
            "{}: {} standard views ({} frames of other views skipped, {} without labels)",
            path.display(),
            views.len() - before,
            skipped_view,
            no_labels
        );
        sources.push(format!("mcap:{}", file_name(path)));
    }
    let ext_geom = match &a.geometry {
        Some(p) => Some(load_geometry(p)?),
        None => None,
    };
    if let Some(y) = &a.yolo {
        let samples = crate::logs::yolo::read_dataset(y)?;
        let n = samples.len();
        for s in samples {
            let g = ext_geom.unwrap_or(SectorGeometry {
                height: s.height,
                width: s.width,
                ..Default::default()
            });
            check_size(&g, s.height, s.width, &s.image_path)?;
            views.push(FeatureExtractor::new(&g, &fcfg)?.from_class_map(&s.class_map)?);
        }
        println!("{}: {n} external annotated views", y.display());
        sources.push(format!("yolo:{}", file_name(y)));
    }
    if let Some(dir) = &a.class_maps {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")))
            .collect();
        files.sort();
        if files.is_empty() {
            bail!("{}: no PNG class maps", dir.display());
        }
        for f in &files {
            let img = image::open(f)
                .with_context(|| format!("reading {}", f.display()))?
                .to_luma8();
            let (w, h) = (img.width() as usize, img.height() as usize);
            let g = ext_geom.unwrap_or(SectorGeometry {
                height: h,
                width: w,
                ..Default::default()
            });
            check_size(&g, h, w, f)?;
            if let Some(bad) = img.as_raw().iter().find(|&&v| v > 7) {
                bail!(
                    "{}: pixel value {bad} is not a class map code (0 background, 1..7 = 1 + class id)",
                    f.display()
                );
            }
            views.push(FeatureExtractor::new(&g, &fcfg)?.from_class_map(img.as_raw())?);
        }
        println!("{}: {} external class maps", dir.display(), files.len());
        sources.push(format!("class-maps:{}", file_name(dir)));
    }
    if views.is_empty() {
        bail!("no standard views found (use --all-views to fit on every frame)");
    }
    let (mut priors, report) = Priors::fit(&views, &FitOptions { sigma_min: a.sigma_min })?;
    priors.provenance.sources = sources;
    priors.provenance.volumes = volumes.into_iter().collect();
    priors.provenance.stamp_created_now();
    priors.save(&a.out)?;
    println!("{report}");
    if !report.floored.is_empty() {
        println!("sigma floored at {} for: {}", a.sigma_min, report.floored.join(", "));
    }
    println!("priors from {} views -> {}", views.len(), a.out.display());
    Ok(())
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

fn load_geometry(p: &Path) -> Result<SectorGeometry> {
    let g: SectorGeometry = crate::util::load_toml(p)?;
    g.validate().with_context(|| p.display().to_string())?;
    Ok(g)
}

fn check_size(g: &SectorGeometry, h: usize, w: usize, what: &Path) -> Result<()> {
    if (g.height, g.width) != (h, w) {
        bail!(
            "{}: image is {w}x{h} but the geometry says {}x{}",
            what.display(),
            g.width,
            g.height
        );
    }
    Ok(())
}
