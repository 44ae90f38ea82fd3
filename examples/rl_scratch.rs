//! scratch: reward landscape (to be removed)
use std::sync::Arc;
use usview::anatomy::Priors;
use usview::rl::*;
use usview::sim::env::*;
use usview::sim::{Action, HOLD};
use usview::volume::phantom::PhantomConfig;
use usview::volume::reference::ReferenceConfig;

fn main() -> anyhow::Result<()> {
    let seeds: Vec<u64> = (1..=12).collect();
    let vols: Arc<[EnvVolume]> = phantom_volumes(&seeds, &PhantomConfig::default(), &ReferenceConfig::default())?.into();
    let priors = Arc::new(Priors::load(std::path::Path::new("configs/priors-a4c.toml"))?);
    let cfg = usview::sim::EnvConfig::default();
    let mut set = EvalSet::new(vols, priors, &cfg, usview::sim::InitMode::Apex, 240, 0)?;
    let mut gaps = vec![];
    let mut gain_after_success = vec![];
    let mut steps_after_success = vec![];
    let mut peak_succ = 0;
    for ini in set.initials.clone() {
        let env = &mut set.env;
        env.reset_to(ini);
        let mut r_at_first_success: Option<(f64, usize)> = None;
        let mut t = 0;
        loop {
            if env.is_success() && r_at_first_success.is_none() { r_at_first_success = Some((env.reward_terms().total, t)); }
            let cur = env.reward_terms().total;
            let mut best = (HOLD, cur);
            for a in Action::all().filter(|a| !a.is_hold()) { let r = env.peek_reward(a); if r > best.1 { best = (a, r); } }
            if best.0 == HOLD || t > 300 {
                let mut g = f64::MAX;
                for a in Action::all().filter(|a| !a.is_hold()) { g = g.min(cur - env.peek_reward(a)); }
                gaps.push(g);
                if env.is_success() { peak_succ += 1; }
                if let Some((r0, t0)) = r_at_first_success { gain_after_success.push(cur - r0); steps_after_success.push((t - t0) as f64); }
                break;
            }
            env.step(best.0);
            t += 1;
        }
    }
    let q = |v: &mut Vec<f64>| { v.sort_by(f64::total_cmp); [0.1, 0.25, 0.5, 0.75, 0.9].map(|p| v[((v.len() - 1) as f64 * p) as usize]) };
    eprintln!("local max success {peak_succ}/240");
    eprintln!("gap at local max (r* - best neighbour) quantiles 10/25/50/75/90: {:?}", q(&mut gaps));
    eprintln!("reward gained after first success: {:?}", q(&mut gain_after_success));
    eprintln!("greedy steps after first success: {:?}", q(&mut steps_after_success));
    Ok(())
}
