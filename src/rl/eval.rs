//! Evaluation of probe-adjustment policies with the stop rule (spec §6): the trained agent
//! (greedy in its Q-values), the `random` baseline (uniform actions) and the `greedy` baseline
//! (one-step look-ahead on the reward in the simulator), all on the same initial poses.
//!
//! Episode `i` runs on volume `i mod n` from a pose drawn with `util::rng(seed, i)`, so every
//! policy — and every run with the same seed — sees the same starts. Steps count every action
//! taken, the final `K` holds included; success and plane errors are measured at the stop.

use super::obs::ObsBuilder;
use super::qnet::{argmax, QAgent};
use crate::anatomy::{DeviationLevel, Priors};
use crate::mdp::{EnvConfig, EpisodeMode, InitMode, ProbeEnv};
use crate::mdp::{EnvError, EnvVolume, Initial, State};
use crate::sim::{Action, HOLD, NUM_ACTIONS};
use crate::util::{self, Rng};
use anyhow::Result;
use rand::RngExt;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

/// A policy acting in a [`ProbeEnv`].
pub trait Policy {
    /// A new episode starts in `state`.
    fn begin(&mut self, state: State);
    /// The next action in the environment's current state (the greedy baseline looks ahead).
    fn act(&mut self, env: &mut ProbeEnv) -> Result<Action>;
    /// `action` led to `next`.
    fn observe(&mut self, _action: Action, _next: State) {}
}

/// The trained agent: argmax of its Q-values (first on ties).
pub struct DqnPolicy<'a> {
    agent: &'a QAgent,
    obs: ObsBuilder,
    buf: Vec<f32>,
}

impl<'a> DqnPolicy<'a> {
    pub fn new(agent: &'a QAgent) -> Self {
        let obs = ObsBuilder::new(agent.config.history);
        Self {
            buf: vec![0.0; obs.dim()],
            obs,
            agent,
        }
    }
    /// Q-values of the current observation.
    pub fn q_values(&mut self) -> Result<Vec<f32>> {
        self.obs.write(&mut self.buf);
        self.agent.q_values(&self.buf)
    }
}

impl Policy for DqnPolicy<'_> {
    fn begin(&mut self, state: State) {
        self.obs.reset(state);
    }
    fn act(&mut self, _env: &mut ProbeEnv) -> Result<Action> {
        let q = self.q_values()?;
        Ok(Action(argmax(&q) as u8))
    }
    fn observe(&mut self, action: Action, next: State) {
        self.obs.push(action, next);
    }
}

/// Uniformly random actions (hold included, so the stop rule can fire).
pub struct RandomPolicy {
    rng: Rng,
}

impl RandomPolicy {
    pub fn new(rng: Rng) -> Self {
        Self { rng }
    }
}

impl Policy for RandomPolicy {
    fn begin(&mut self, _state: State) {}
    fn act(&mut self, _env: &mut ProbeEnv) -> Result<Action> {
        Ok(Action(self.rng.random_range(0..NUM_ACTIONS as u8)))
    }
}

/// One-step look-ahead on the reward: the action whose next view the simulator rewards most;
/// hold unless a move is strictly better.
#[derive(Default)]
pub struct GreedyPolicy;

impl Policy for GreedyPolicy {
    fn begin(&mut self, _state: State) {}
    fn act(&mut self, env: &mut ProbeEnv) -> Result<Action> {
        let mut best = (HOLD, env.peek_reward(HOLD));
        for a in Action::all().filter(|a| !a.is_hold()) {
            let r = env.peek_reward(a);
            if r > best.1 {
                best = (a, r);
            }
        }
        Ok(best.0)
    }
}

/// What happened in one evaluation episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub volume: usize,
    /// Deviation level of the initial view.
    pub level: DeviationLevel,
    pub success: bool,
    pub steps: usize,
    /// The stop rule fired (else the horizon was reached).
    pub stopped: bool,
    pub episode_return: f64,
    pub plane_error_deg: f64,
    pub in_plane_error_deg: f64,
    pub initial_plane_error_deg: f64,
}

/// Run one episode from `initial` until the stop rule or the horizon. `env` must be in
/// [`EpisodeMode::Acquire`].
pub(super) fn run_episode(env: &mut ProbeEnv, policy: &mut dyn Policy, initial: Initial) -> Result<EpisodeOutcome> {
    let s0 = env.reset_to(initial);
    let level = env.deviation_level();
    let initial_plane_error_deg = env.plane_error_rad().to_degrees();
    policy.begin(s0);
    let mut ret = 0.0;
    let stopped = loop {
        let a = policy.act(env)?;
        let r = env.step(a);
        ret += r.reward;
        policy.observe(a, r.next_state);
        if r.done() {
            break r.terminated;
        }
    };
    Ok(EpisodeOutcome {
        volume: initial.volume,
        level,
        success: env.is_success(),
        steps: env.steps(),
        stopped,
        episode_return: ret,
        plane_error_deg: env.plane_error_rad().to_degrees(),
        in_plane_error_deg: env.in_plane_error_rad().to_degrees(),
        initial_plane_error_deg,
    })
}

/// Mean, median and 90th percentile.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: f64,
    pub median: f64,
    pub p90: f64,
}

impl Stats {
    /// Of a non-empty sample (linear interpolation between order statistics); zeros if empty.
    pub fn of(xs: &[f64]) -> Self {
        if xs.is_empty() {
            return Self {
                mean: 0.0,
                median: 0.0,
                p90: 0.0,
            };
        }
        let mut v = xs.to_vec();
        v.sort_by(f64::total_cmp);
        let q = |p: f64| {
            let x = p * (v.len() - 1) as f64;
            let (i, f) = (x.floor() as usize, x - x.floor());
            if i + 1 < v.len() {
                v[i] * (1.0 - f) + v[i + 1] * f
            } else {
                v[i]
            }
        };
        Self {
            mean: v.iter().sum::<f64>() / v.len() as f64,
            median: q(0.5),
            p90: q(0.9),
        }
    }
}

/// Results of one deviation level (`null` rates when the level has no episode).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LevelSummary {
    pub count: usize,
    pub success_rate: Option<f64>,
    pub mean_steps: Option<f64>,
}

/// Results of one policy over the evaluation episodes (the JSON fields of `eval-rl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    pub episodes: usize,
    pub success_rate: f64,
    pub mean_steps: f64,
    /// `mild`, `moderate`, `severe`.
    pub by_level: BTreeMap<String, LevelSummary>,
    /// Angle between the final and the reference image planes.
    pub plane_error_deg: Stats,
    /// In-plane rotation error at the stop.
    pub in_plane_error_deg: Stats,
    /// Fraction of episodes ended by the stop rule (the rest reached the horizon).
    pub stop_rate: f64,
    pub mean_return: f64,
}

impl EvalSummary {
    pub fn of(outcomes: &[EpisodeOutcome]) -> Self {
        let n = outcomes.len().max(1) as f64;
        let rate = |o: &[EpisodeOutcome]| o.iter().filter(|e| e.success).count() as f64 / o.len().max(1) as f64;
        let steps = |o: &[EpisodeOutcome]| o.iter().map(|e| e.steps as f64).sum::<f64>() / o.len().max(1) as f64;
        let mut by_level = BTreeMap::new();
        for level in [DeviationLevel::Mild, DeviationLevel::Moderate, DeviationLevel::Severe] {
            let o: Vec<EpisodeOutcome> = outcomes.iter().filter(|e| e.level == level).copied().collect();
            let empty = o.is_empty();
            by_level.insert(
                level.name().to_string(),
                LevelSummary {
                    count: o.len(),
                    success_rate: (!empty).then(|| rate(&o)),
                    mean_steps: (!empty).then(|| steps(&o)),
                },
            );
        }
        let pe: Vec<f64> = outcomes.iter().map(|e| e.plane_error_deg).collect();
        let ie: Vec<f64> = outcomes.iter().map(|e| e.in_plane_error_deg).collect();
        Self {
            episodes: outcomes.len(),
            success_rate: rate(outcomes),
            mean_steps: steps(outcomes),
            by_level,
            plane_error_deg: Stats::of(&pe),
            in_plane_error_deg: Stats::of(&ie),
            stop_rate: outcomes.iter().filter(|e| e.stopped).count() as f64 / n,
            mean_return: outcomes.iter().map(|e| e.episode_return).sum::<f64>() / n,
        }
    }
}

/// Draws of initial poses per episode before [`EvalSet::with_starts`] gives up on a level.
pub(super) const MAX_LEVEL_TRIES: usize = 5000;

/// How the deviation levels of an evaluation's starts are distributed (`--start-mix`).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StartMix {
    /// As the agent's initial-pose distribution draws them (spec §6): about half mild and half
    /// moderate, severe rare.
    #[default]
    Spec,
    /// The paper's 15 phantom trials: mild, moderate and severe in the proportions 2 : 7 : 6,
    /// stratified (15 episodes give exactly 2, 7 and 6; other counts in proportion).
    Paper,
}

impl StartMix {
    pub fn name(self) -> &'static str {
        match self {
            StartMix::Spec => "spec",
            StartMix::Paper => "paper",
        }
    }
}

/// The deviation levels of the paper's 15 phantom trials (2 mild, 7 moderate, 6 severe).
pub const PAPER_TRIAL_LEVELS: [(DeviationLevel, usize); 3] = [
    (DeviationLevel::Mild, 2),
    (DeviationLevel::Moderate, 7),
    (DeviationLevel::Severe, 6),
];

/// The level of each of `episodes` starts, stratified by `weights`: the counts are the
/// largest-remainder apportionment of `episodes` (exact when `episodes` is a multiple of the
/// weights' sum; ties go to the earlier level), and the levels are interleaved so that every
/// prefix of the episodes is as close to the proportions as whole episodes allow (at step `k`
/// the level furthest behind its share `count * (k + 1) / episodes` comes next).
pub fn stratified_levels(episodes: usize, weights: &[(DeviationLevel, usize)]) -> Vec<DeviationLevel> {
    let total: usize = weights.iter().map(|(_, w)| w).sum();
    if episodes == 0 || total == 0 {
        return Vec::new();
    }
    let mut counts: Vec<usize> = weights.iter().map(|(_, w)| episodes * w / total).collect();
    let mut order: Vec<usize> = (0..weights.len()).collect();
    // largest remainder first; stable, so ties keep the weights' order
    order.sort_by_key(|&i| std::cmp::Reverse((episodes * weights[i].1) % total));
    let mut left = episodes - counts.iter().sum::<usize>();
    for &i in order.iter().cycle() {
        if left == 0 {
            break;
        }
        counts[i] += 1;
        left -= 1;
    }
    let mut assigned = vec![0usize; weights.len()];
    (0..episodes)
        .map(|k| {
            let deficit = |i: usize| (counts[i] * (k + 1)) as f64 / episodes as f64 - assigned[i] as f64;
            let next = (0..weights.len())
                .filter(|&i| assigned[i] < counts[i])
                .fold(None, |best: Option<usize>, i| match best {
                    Some(b) if deficit(b) >= deficit(i) => Some(b),
                    _ => Some(i),
                })
                .expect("the counts sum to the episodes");
            assigned[next] += 1;
            weights[next].0
        })
        .collect()
}

/// With [`StartMix::Paper`] and no explicit `--init-max-deg`: the wider ranges (deg) tried in turn
/// for a volume that has no start of the wanted level in the agent's own range.
pub(super) const PAPER_WIDER_STARTS_DEG: [f64; 2] = [45.0, 60.0];

/// Which initial poses an evaluation uses beyond the agent's own `EnvConfig` (the paper's
/// phantom trials include "severe" starts, which 5-30 deg rotations at the window rarely give).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StartFilter {
    /// Largest initial rotation from the reference (deg); `None`: the config's `init_max_deg`.
    pub max_deg: Option<f64>,
    /// Keep only starts of this deviation level (redrawn until one is found).
    pub level: Option<DeviationLevel>,
    /// The levels' mix when `level` is not set: `Paper` redraws episode `i` until it has the
    /// `i`-th level of [`stratified_levels`] of [`PAPER_TRIAL_LEVELS`].
    pub mix: StartMix,
}

impl StartFilter {
    /// The wanted level of each episode (`None`: whatever the draw gives).
    pub fn levels(&self, episodes: usize) -> Vec<Option<DeviationLevel>> {
        match (self.level, self.mix) {
            (Some(l), _) => vec![Some(l); episodes],
            (None, StartMix::Paper) => stratified_levels(episodes, &PAPER_TRIAL_LEVELS)
                .into_iter()
                .map(Some)
                .collect(),
            (None, StartMix::Spec) => vec![None; episodes],
        }
    }
}

/// A set of evaluation episodes: volumes, settings and the initial conditions.
pub struct EvalSet {
    pub env: ProbeEnv,
    pub initials: Vec<Initial>,
}

impl EvalSet {
    /// `episodes` initial conditions on `volumes` (episode `i`: volume `i mod n`, pose from
    /// `util::rng(seed, i)`).
    pub fn new(
        volumes: Arc<[EnvVolume]>,
        priors: Arc<Priors>,
        cfg: &EnvConfig,
        init: InitMode,
        episodes: usize,
        seed: u64,
    ) -> Result<Self, EnvError> {
        Self::with_starts(volumes, priors, cfg, init, episodes, seed, &StartFilter::default())
    }

    /// As [`EvalSet::new`], with the initial poses widened and/or restricted by `filter`: episode
    /// `i` keeps drawing from `util::rng(seed, i)` until its initial view has its wanted level
    /// ([`StartFilter::levels`]).
    /// With the default filter this is exactly [`EvalSet::new`].
    pub fn with_starts(
        volumes: Arc<[EnvVolume]>,
        priors: Arc<Priors>,
        cfg: &EnvConfig,
        init: InitMode,
        episodes: usize,
        seed: u64,
        filter: &StartFilter,
    ) -> Result<Self, EnvError> {
        let n = volumes.len();
        let mut cfg = *cfg;
        if let Some(max) = filter.max_deg {
            cfg.init_max_deg = max;
            cfg.init_min_deg = cfg.init_min_deg.min(max);
        }
        cfg.validate()?;
        let mut env = ProbeEnv::new(
            volumes,
            priors,
            &cfg,
            EpisodeMode::Acquire,
            init,
            util::rng(seed, u64::MAX),
        )?;
        // The paper's mix widens the range for a volume that has no start of a level in it (severe
        // views need one or two chambers out of sight, which 30 deg rarely gives on some anatomies);
        // an explicit range is kept as given.
        let ranges: Vec<f64> = std::iter::once(cfg.init_max_deg)
            .chain(
                PAPER_WIDER_STARTS_DEG
                    .into_iter()
                    .filter(|&d| filter.mix == StartMix::Paper && filter.max_deg.is_none() && d > cfg.init_max_deg),
            )
            .collect();
        let mut initials = Vec::with_capacity(episodes);
        for (i, wanted) in filter.levels(episodes).into_iter().enumerate() {
            let mut rng = util::rng(seed, i as u64);
            let Some(want) = wanted else {
                initials.push(env.draw_initial(i % n, init, &mut rng)?);
                continue;
            };
            let mut found = None;
            'ranges: for &max_deg in &ranges {
                for _ in 0..MAX_LEVEL_TRIES {
                    let drawn = env.draw_initial_within(i % n, init, cfg.init_min_deg, max_deg, &mut rng)?;
                    env.reset_to(drawn);
                    if env.initial_level() == want {
                        found = Some(drawn);
                        break 'ranges;
                    }
                }
            }
            let Some(initial) = found else {
                return Err(EnvError::NoStartOfLevel {
                    name: env.volume().name.clone(),
                    level: want.name(),
                    tries: MAX_LEVEL_TRIES * ranges.len(),
                    max_deg: ranges.last().copied().unwrap_or(cfg.init_max_deg),
                });
            };
            initials.push(initial);
        }
        Ok(Self { env, initials })
    }

    /// The deviation level of every initial view, as the set classified it when drawing the
    /// starts (the agent's own label slice; what `eval-rl` reports).
    pub fn initial_levels(&mut self) -> Vec<DeviationLevel> {
        let initials = self.initials.clone();
        initials
            .into_iter()
            .map(|i| {
                self.env.reset_to(i);
                self.env.initial_level()
            })
            .collect()
    }

    /// Run `policy` on every initial condition.
    pub fn run(&mut self, policy: &mut dyn Policy) -> Result<Vec<EpisodeOutcome>> {
        let initials = self.initials.clone();
        initials
            .into_iter()
            .map(|i| run_episode(&mut self.env, policy, i))
            .collect()
    }
}
