//! `usview plot-reward`: the reward landscape around the reference A4C pose, per phantom seed.
use crate::anatomy::{reward, FeatureConfig, FeatureExtractor, Priors, RewardConfig};
use crate::sim::{SectorGeometry, Slicer};
use crate::util::plot::{save_panels, Panel, Series, PALETTE};
use crate::volume::phantom::{generate, PhantomConfig};
use crate::volume::reference::{reference_a4c, ReferenceConfig};
use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use std::path::PathBuf;

/// Plot the reward and each of its terms against rotations of the probe about x_P, y_P and z_P
/// (around the reference A4C pose) for every phantom seed; report where the reward peaks.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Priors TOML.
    #[arg(long, default_value = "configs/priors-a4c.toml")]
    pub priors: PathBuf,
    /// Reward weights TOML (a `[reward]` table); paper defaults when omitted.
    #[arg(long)]
    pub reward: Option<PathBuf>,
    /// Phantom seeds.
    #[arg(long, default_value = "1..12")]
    pub phantom_seeds: String,
    /// Rotation range (+/- deg) and step (deg).
    #[arg(long, default_value_t = 30.0)]
    pub range_deg: f64,
    #[arg(long, default_value_t = 1.0)]
    pub step_deg: f64,
    /// Label-slice size used for the features.
    #[arg(long, default_value_t = 256)]
    pub size: usize,
    /// Output folder for `reward-seed-N.png` and `peaks.json`.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    crate::util::check_outputs(
        &[("--out", Some(a.out.as_path()))],
        &std::iter::once(a.priors.clone())
            .chain(a.reward.clone())
            .collect::<Vec<_>>(),
    )?;
    if !(a.step_deg > 0.0 && a.range_deg > 0.0 && a.range_deg <= 180.0) {
        bail!("need 0 < --step-deg and 0 < --range-deg <= 180");
    }
    let priors = Priors::load(&a.priors)?;
    let rcfg = match &a.reward {
        Some(p) => RewardConfig::load(p)?,
        None => RewardConfig::default(),
    };
    let seeds = crate::util::parse_seeds(&a.phantom_seeds)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let geom = SectorGeometry::with_size(a.size, a.size);
    let n = (a.range_deg / a.step_deg).round() as i64;
    let angles: Vec<f64> = (-n..=n).map(|k| k as f64 * a.step_deg).collect();
    let results: Vec<Result<PeakRow>> = seeds
        .par_iter()
        .map(|&seed| {
            let vol = generate(seed, &PhantomConfig::default());
            let r = reference_a4c(&vol, &ReferenceConfig::default())?;
            let slicer = Slicer::new(geom);
            let fx = FeatureExtractor::new(&geom, &FeatureConfig::default())?;
            let mut buf = vec![0u8; a.size * a.size];
            let mut panels = Vec::new();
            let mut peaks = Vec::new();
            for (axis, name) in ["x_P (elevation tilt)", "y_P (in-plane)", "z_P (about the beam)"]
                .iter()
                .enumerate()
            {
                let mut terms: Vec<[f64; 5]> = Vec::new();
                for &deg in &angles {
                    slicer.slice_into(&vol, &r.pose.rotated(axis, deg.to_radians()), &mut buf);
                    let f = fx.from_class_map(&buf)?;
                    let t = reward(&f, &priors, &rcfg);
                    terms.push([
                        t.total,
                        rcfg.w1 * t.r_in,
                        rcfg.w2 * t.r_ex,
                        -rcfg.w3 * t.phi_term,
                        rcfg.w4 * t.s_position,
                    ]);
                }
                let best = terms
                    .iter()
                    .enumerate()
                    .max_by(|x, y| x.1[0].total_cmp(&y.1[0]))
                    .map(|(i, _)| angles[i])
                    .unwrap_or(0.0);
                peaks.push(best);
                let labels = ["reward", "w1 r_in", "w2 r_ex", "-w3 |phi_all|", "w4 s_position"];
                panels.push(Panel {
                    title: format!("seed {seed}: rotation about {name}, peak at {best:+.0} deg"),
                    x_label: "deg from reference".into(),
                    y_label: "reward / term".into(),
                    series: (0..5)
                        .map(|k| Series {
                            name: labels[k].into(),
                            points: angles.iter().zip(&terms).map(|(&d, t)| (d, t[k])).collect(),
                            color: PALETTE[k],
                        })
                        .collect(),
                    x_marker: Some(0.0),
                });
            }
            save_panels(&a.out.join(format!("reward-seed-{seed}.png")), &panels, 3, 520, 360)?;
            Ok(PeakRow {
                peak_deg: Peaks {
                    x: peaks[0],
                    y: peaks[1],
                    z: peaks[2],
                },
                seed,
            })
        })
        .collect();
    let mut rows = Vec::new();
    for r in results {
        rows.push(r?);
    }
    for row in &rows {
        // The line as it has always been printed: the values were JSON values, whose `Display`
        // ignores width and precision (`{:?}` of an f64 gives the same digits).
        let p = &row.peak_deg;
        println!(
            "seed {}: reward peaks at x_P {:?} deg, y_P {:?} deg, z_P {:?} deg",
            row.seed, p.x, p.y, p.z
        );
    }
    crate::util::write_json(&a.out.join("peaks.json"), &rows)?;
    println!("plots -> {}", a.out.display());
    Ok(())
}

/// One seed's line of `peaks.json`.
#[derive(serde::Serialize)]
struct PeakRow {
    /// Where the reward peaks along each rotation axis.
    peak_deg: Peaks,
    /// The phantom seed.
    seed: u64,
}

/// The rotation (deg from the reference pose) at the reward peak, per probe axis.
#[derive(serde::Serialize)]
struct Peaks {
    /// About x_P (elevation tilt).
    x: f64,
    /// About y_P (in-plane).
    y: f64,
    /// About z_P (the beam).
    z: f64,
}
