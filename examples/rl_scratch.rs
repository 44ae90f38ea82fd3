//! scratch: explore the MDP (to be removed)
use std::sync::Arc;
use usview::anatomy::{a4c, Priors};
use usview::sim::env::*;
use usview::volume::phantom::PhantomConfig;
use usview::volume::reference::ReferenceConfig;

fn main() -> anyhow::Result<()> {
    let train: Vec<u64> = (1..=12).collect();
    let vols = phantom_volumes(&train, &PhantomConfig::default(), &ReferenceConfig::default())?;
    let priors = Priors::load(std::path::Path::new("configs/priors-a4c.toml"))?;
    let vols: Arc<[EnvVolume]> = vols.into();
    let priors = Arc::new(priors);
    let cfg = EnvConfig::default();
    let mut env = ProbeEnv::new(vols.clone(), priors.clone(), &cfg, EpisodeMode::Acquire, InitMode::Apex, usview::util::rng(1, 0))?;
    let n = 1200;
    let mut rng = usview::util::rng(7, 0);
    let mut missing = std::collections::BTreeMap::new();
    let mut phi_hist = std::collections::BTreeMap::new();
    for i in 0..n {
        let ini = env.draw_initial(i % vols.len(), InitMode::Apex, &mut rng)?;
        env.reset_to(ini);
        let f = env.features();
        let miss: Vec<&str> = a4c::C_IN.iter().filter(|e| !f.is_visible(**e)).map(|e| e.name()).collect();
        *missing.entry(miss.join("+")).or_insert(0) += 1;
        let b = ((f.phi_all_rad.abs() / 0.1).floor() as i64).min(9);
        *phi_hist.entry(b).or_insert(0) += 1;
    }
    eprintln!("missing at start: {missing:?}");
    eprintln!("|phi| deciles at start: {phi_hist:?}");
    Ok(())
}
