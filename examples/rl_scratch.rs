//! scratch: explore the MDP (to be removed)
use std::sync::Arc;
use usview::rl::*;
use usview::sim::env::*;
use usview::sim::{Action, HOLD};
use usview::volume::phantom::PhantomConfig;
use usview::volume::reference::ReferenceConfig;
use rand::RngExt;

fn main() -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    let train: Vec<u64> = (1..=12).collect();
    let vols = phantom_volumes(&train, &PhantomConfig::default(), &ReferenceConfig::default())?;
    eprintln!("volumes {:.1}s", t0.elapsed().as_secs_f64());
    let (priors, report) = priors_from_volumes(&vols, &StandardViews::default())?;
    eprintln!("{report}");
    let vols: Arc<[EnvVolume]> = vols.into();
    let priors = Arc::new(priors);
    let cfg = EnvConfig::default();
    let mut env = ProbeEnv::new(vols.clone(), priors.clone(), &cfg, EpisodeMode::Acquire, InitMode::Apex, usview::util::rng(1, 0))?;
    // reference views
    for i in 0..vols.len() {
        env.reset_to(Initial { volume: i, pose: vols[i].reference.pose });
        eprintln!("ref {} state {:?} r {:.3} succ {}", vols[i].name, env.state(), env.reward_terms().total, env.is_success());
    }
    let n = 300;
    let mut inits = vec![];
    let mut rng = usview::util::rng(7, 0);
    for i in 0..n { let v = i % vols.len(); inits.push(env.draw_initial(v, InitMode::Apex, &mut rng)?); }
    let mut lv = std::collections::BTreeMap::new();
    let mut s0 = 0;
    for ini in &inits { env.reset_to(*ini); *lv.entry(env.deviation_level()).or_insert(0) += 1; if env.is_success() { s0 += 1; } }
    eprintln!("levels {lv:?} initially successful {s0}/{n}");
    for policy in ["random", "greedy", "oracle"] {
        let (mut succ, mut steps, mut perr) = (0, 0, 0.0);
        let t = std::time::Instant::now();
        let mut prng = usview::util::rng(9, 0);
        for ini in &inits {
            env.reset_to(*ini);
            loop {
                let a = match policy {
                    "random" => Action(prng.random_range(0..7u8)),
                    "greedy" => {
                        let mut best = (HOLD, env.peek_reward(HOLD));
                        for a in Action::all() { let r = env.peek_reward(a); if r > best.1 + 1e-12 { best = (a, r); } }
                        best.0
                    }
                    _ => {
                        if env.is_success() { HOLD } else {
                        let refp = env.volume().reference.pose;
                        let mut best = (HOLD, env.pose().angle_to(&refp));
                        for a in Action::all() { let p = env.pose().apply(a, cfg.delta_rad()); let d = p.angle_to(&refp); if d < best.1 - 1e-12 { best = (a, d); } }
                        best.0 }
                    }
                };
                let r = env.step(a);
                if r.done() { break; }
            }
            if env.is_success() { succ += 1; }
            steps += env.steps();
            perr += env.plane_error_rad().to_degrees();
        }
        eprintln!("{policy}: success {:.3} mean steps {:.1} plane err {:.1} ({:.2}s)", succ as f64 / n as f64, steps as f64 / n as f64, perr / n as f64, t.elapsed().as_secs_f64());
    }
    for threads in [1, 2] {
        let sps = bench_throughput(1, 128, 16, 500, threads, priors.clone())?;
        eprintln!("throughput {threads} threads: {sps:.0} steps/s");
    }
    Ok(())
}
