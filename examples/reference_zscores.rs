//! Diagnostic: per seed, the A4C features at the exact reference pose in units of the priors'
//! sigma (how far each anatomy sits from the population the priors describe).
//! `cargo run --release --example reference_zscores -- configs/priors-a4c.toml 1..12`
use anyhow::Result;
use usview::anatomy::{a4c, Entity, FeatureConfig, FeatureExtractor, Priors};
use usview::sim::{SectorGeometry, Slicer};
use usview::volume::phantom::{generate, PhantomConfig};
use usview::volume::reference::{reference_a4c, ReferenceConfig};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let priors = Priors::load(std::path::Path::new(
        args.first().map(String::as_str).unwrap_or("configs/priors-a4c.toml"),
    ))?;
    let seeds = usview::util::parse_seeds(args.get(1).map(String::as_str).unwrap_or("1..12"))?;
    let g = SectorGeometry::default();
    let fx = FeatureExtractor::new(&g, &FeatureConfig::default())?;
    println!("seed  z(alpha RV, LA, RA)   z(dtheta LV-RV, LA-RA, LV-LA, RV-RA)   z(dr ...)   phi_all");
    for seed in seeds {
        let vol = generate(seed, &PhantomConfig::default());
        let r = reference_a4c(&vol, &ReferenceConfig::default())?;
        let f = fx.from_class_map(&Slicer::new(g).slice(&vol, &r.pose))?;
        let za: Vec<String> = [Entity::RV, Entity::LA, Entity::RA]
            .iter()
            .map(|&e| {
                let p = priors.alpha.get(e).unwrap();
                format!("{:+.1}", (f.alpha(e) - p.mu) / p.sigma)
            })
            .collect();
        let zt: Vec<String> = a4c::P_TAR
            .iter()
            .zip(f.pairs.iter())
            .map(|(&pair, pf)| {
                let p = priors.dtheta.get(pair).unwrap();
                pf.dtheta_rad
                    .map(|v| format!("{:+.1}", (v - p.mu) / p.sigma))
                    .unwrap_or("-".into())
            })
            .collect();
        let zr: Vec<String> = a4c::P_TAR
            .iter()
            .zip(f.pairs.iter())
            .map(|(&pair, pf)| {
                let p = priors.dr.get(pair).unwrap();
                pf.dr_norm
                    .map(|v| format!("{:+.1}", (v - p.mu) / p.sigma))
                    .unwrap_or("-".into())
            })
            .collect();
        println!(
            "{seed:>4}  {}   {}   {}   {:+.3}",
            za.join(" "),
            zt.join(" "),
            zr.join(" "),
            f.phi_all_rad
        );
    }
    Ok(())
}
