//! `usview eval-rl`: success rate, steps and plane error of a trained agent with the stop rule,
//! per deviation level, beside the `random` and `greedy` baselines on the same initial poses.
use crate::mdp::phantom_volumes;
use crate::mdp::InitMode;
use crate::rl::{self, DqnPolicy, EvalSet, EvalSummary, GreedyPolicy, RandomPolicy};
use crate::util;
use crate::volume::phantom::PhantomConfig;
use crate::volume::reference::ReferenceConfig;
use anyhow::{bail, Result};
use std::path::PathBuf;
use std::sync::Arc;

/// Evaluate an agent (spec §6): episodes start on the phantoms in turn, from initial poses
/// drawn with `--seed`; each ends after K consecutive holds or at T steps. Steps count every
/// action, the final holds included. The `random` (uniform actions) and `greedy` (one-step
/// look-ahead on the reward) baselines run on the same initial poses.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights file (config beside it: same stem, .toml or .json) or a run folder (its best).
    #[arg(long)]
    pub weights: PathBuf,
    /// Test phantoms: `A..B` (inclusive) or `A,B,C`.
    #[arg(long, default_value = "106..120")]
    pub phantom_seeds: String,
    /// Number of episodes (phantoms in turn).
    #[arg(long, default_value_t = 200)]
    pub episodes: usize,
    /// Initial pose: at the apical window, or also shifted in the skin plane.
    #[arg(long, value_enum, default_value = "apex")]
    pub init: InitMode,
    /// Seed of the initial poses and of the random baseline.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub start: super::StartArgs,
    /// Evaluate on a beating heart at this rate (bpm), whatever the agent was trained on (one step
    /// per frame of the agent's `env.frame_rate_hz`, 30 Hz by default).
    #[arg(long)]
    pub heart_rate: Option<f64>,
    /// Skip the random and greedy baselines.
    #[arg(long)]
    pub no_baselines: bool,
    #[command(flatten)]
    pub threads: super::args::Threads,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

fn line(name: &str, s: &EvalSummary) -> String {
    let lv = |k: &str| {
        s.by_level
            .get(k)
            .map(|l| match (l.success_rate, l.mean_steps) {
                (Some(r), Some(m)) => format!("{k} {:.3}/{:.1} (n={})", r, m, l.count),
                _ => format!("{k} -"),
            })
            .unwrap_or_default()
    };
    format!(
        "{name:>7}: success {:.3}  mean steps {:5.1}  plane error mean/median/p90 {:.1}/{:.1}/{:.1} deg  stopped {:.2}  | {}  {}  {}",
        s.success_rate,
        s.mean_steps,
        s.plane_error_deg.mean,
        s.plane_error_deg.median,
        s.plane_error_deg.p90,
        s.stop_rate,
        lv("mild"),
        lv("moderate"),
        lv("severe")
    )
}

pub fn run(a: Args) -> Result<()> {
    crate::util::check_outputs(
        &[("--json", a.json.as_deref())],
        &crate::util::with_sidecars(&a.weights),
    )?;
    if a.episodes == 0 {
        bail!("--episodes must be >= 1");
    }
    a.threads.apply()?;
    let (agent, mut cfg) = rl::load_agent(&a.weights)?;
    if let Some(b) = a.heart_rate {
        cfg.env.heart_rate_bpm = Some(b);
    }
    let seeds = util::parse_seeds(&a.phantom_seeds)?;
    let (pc, rc) = (PhantomConfig::default(), ReferenceConfig::default());
    let vols: Arc<[_]> = match cfg.env.heart_rate_bpm {
        Some(_) => crate::mdp::beating_phantom_volumes(&seeds, &pc, &rc, crate::volume::cine::CINE_PHASES)?,
        None => phantom_volumes(&seeds, &pc, &rc)?,
    }
    .into();
    let priors = Arc::new(cfg.priors.clone());
    let filter = a.start.filter(rl::StartMix::Spec)?;
    let mut set = EvalSet::with_starts(vols, priors, &cfg.env, a.init, a.episodes, a.seed, &filter)?;
    let dqn = EvalSummary::of(&set.run(&mut DqnPolicy::new(&agent))?);
    println!(
        "eval-rl: {} episodes on phantoms {} (init {}, seed {}), weights {}",
        a.episodes,
        a.phantom_seeds,
        a.init.name(),
        a.seed,
        a.weights.display()
    );
    println!("{}", line("dqn", &dqn));
    let setup = EvalSetup {
        heart_rate_bpm: cfg.env.heart_rate_bpm,
        horizon: cfg.env.horizon,
        init: a.init.name(),
        init_max_deg: filter.max_deg.unwrap_or(cfg.env.init_max_deg),
        phantom_seeds: &seeds,
        seed: a.seed,
        start_level: filter.level.map(|l| l.name()),
        start_mix: filter.level.is_none().then(|| filter.mix.name()),
        stop_holds: cfg.env.stop_holds,
        weights: a.weights.display().to_string(),
    };
    let (mut random, mut greedy) = (None, None);
    if !a.no_baselines {
        let r = EvalSummary::of(&set.run(&mut RandomPolicy::new(util::rng(a.seed, 0xBA5E)))?);
        let g = EvalSummary::of(&set.run(&mut GreedyPolicy)?);
        println!("{}", line("random", &r));
        println!("{}", line("greedy", &g));
        (random, greedy) = (Some(r), Some(g));
    }
    if let Some(p) = &a.json {
        let out = EvalJson {
            dqn: &dqn,
            greedy: greedy.as_ref(),
            random: random.as_ref(),
            setup,
        };
        util::write_json(p, &out)?;
    }
    Ok(())
}

/// The `--json` file of `eval-rl`: the agent's summary at the top level, the baselines beside it.
#[derive(serde::Serialize)]
struct EvalJson<'a> {
    /// The agent's (greedy Double DQN policy's) summary.
    #[serde(flatten)]
    dqn: &'a EvalSummary,
    /// The feature-greedy baseline; absent with `--no-baselines`.
    #[serde(skip_serializing_if = "Option::is_none")]
    greedy: Option<&'a EvalSummary>,
    /// The uniformly random baseline; absent with `--no-baselines`.
    #[serde(skip_serializing_if = "Option::is_none")]
    random: Option<&'a EvalSummary>,
    /// How the evaluation was set up.
    setup: EvalSetup<'a>,
}

/// The `setup` object of `eval-rl --json`.
#[derive(serde::Serialize)]
struct EvalSetup<'a> {
    /// The beating heart's rate (`null`: a still heart).
    heart_rate_bpm: Option<f64>,
    /// Episode horizon T (steps).
    horizon: usize,
    /// Initial-view mode (`--init`).
    init: &'a str,
    /// Largest initial rotation from the reference (deg).
    init_max_deg: f64,
    /// The phantom seeds evaluated on.
    phantom_seeds: &'a [u64],
    /// Seed of the initial views.
    seed: u64,
    /// The deviation level every start was drawn at (`null` with a mix).
    start_level: Option<&'a str>,
    /// The mix of start levels (`null` with one level).
    start_mix: Option<&'a str>,
    /// Stop rule K: consecutive holds that end an episode.
    stop_holds: usize,
    /// The weights file evaluated.
    weights: String,
}
