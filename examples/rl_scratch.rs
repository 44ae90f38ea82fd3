//! scratch: failures of a trained agent (to be removed)
use std::sync::Arc;
use usview::anatomy::a4c;
use usview::rl::*;
use usview::sim::env::*;
use usview::sim::Action;
use usview::volume::phantom::PhantomConfig;
use usview::volume::reference::ReferenceConfig;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (agent, cfg) = load_agent(std::path::Path::new(&args[1]))?;
    let vols: Arc<[EnvVolume]> = phantom_volumes(
        &[101, 102, 103, 104, 105],
        &PhantomConfig::default(),
        &ReferenceConfig::default(),
    )?
    .into();
    let mut set = EvalSet::new(
        vols,
        Arc::new(cfg.priors.clone()),
        &cfg.env,
        usview::sim::InitMode::Apex,
        200,
        1,
    )?;
    for ini in set.initials.clone() {
        let env = &mut set.env;
        let s0 = env.reset_to(ini);
        let f0 = *env.features();
        let miss0: Vec<&str> = a4c::C_IN
            .iter()
            .filter(|e| !f0.is_visible(**e))
            .map(|e| e.name())
            .collect();
        let mut pol = DqnPolicy::new(&agent);
        pol.begin(s0);
        let mut visited = false;
        let mut acts = String::new();
        loop {
            let q = pol.q_values()?;
            let a = Action(argmax(&q) as u8);
            acts.push_str(&a.0.to_string());
            if env.is_success() {
                visited = true;
            }
            let r = env.step(a);
            pol.observe(a, r.next_state);
            if r.done() {
                break;
            }
        }
        if !env.is_success() {
            let f = env.features();
            let miss: Vec<&str> = a4c::C_IN
                .iter()
                .filter(|e| !f.is_visible(**e))
                .map(|e| e.name())
                .collect();
            eprintln!("vol {} init miss {:?} phi0 {:+.2} plane0 {:.1} -> steps {} visited {} final miss {:?} phi {:+.2} plane {:.1}  {}", ini.volume, miss0, f0.phi_all_rad, 0.0, env.steps(), visited, miss, f.phi_all_rad, env.plane_error_rad().to_degrees(), &acts[..acts.len().min(60)]);
        }
    }
    Ok(())
}
