//! Evaluation of probe-adjustment policies with the stop rule (SPEC Sec. 6): the trained agent
//! (greedy in its Q-values), the `random` baseline (uniform actions) and the `greedy` baseline
//! (one-step look-ahead on the reward in the simulator), all on the same initial poses.
//!
//! Episode `i` runs on volume `i mod n` from a pose drawn with `util::rng(seed, i)`, so every
//! policy — and every run with the same seed — sees the same starts. Steps count every action
//! taken, the final `K` holds included; success and plane errors are measured at the stop.

use super::obs::ObsBuilder;
use super::qnet::{argmax, QAgent};
use crate::anatomy::{DeviationLevel, Priors};
use crate::sim::env::{EnvError, EnvVolume, Initial, State};
use crate::sim::{Action, EnvConfig, EpisodeMode, InitMode, ProbeEnv, HOLD, NUM_ACTIONS};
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
pub fn run_episode(env: &mut ProbeEnv, policy: &mut dyn Policy, initial: Initial) -> Result<EpisodeOutcome> {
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
pub const MAX_LEVEL_TRIES: usize = 5000;

/// Which initial poses an evaluation uses beyond the agent's own `EnvConfig` (the paper's
/// phantom trials include "severe" starts, which 5-30 deg rotations at the window never give).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StartFilter {
    /// Largest initial rotation from the reference (deg); `None`: the config's `init_max_deg`.
    pub max_deg: Option<f64>,
    /// Keep only starts of this deviation level (redrawn until one is found).
    pub level: Option<DeviationLevel>,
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
    /// `i` keeps drawing from `util::rng(seed, i)` until its initial view has the wanted level.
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
        let mut initials = Vec::with_capacity(episodes);
        for i in 0..episodes {
            let mut rng = util::rng(seed, i as u64);
            let mut tries = 0;
            let initial = loop {
                let drawn = env.draw_initial(i % n, init, &mut rng)?;
                let Some(want) = filter.level else { break drawn };
                env.reset_to(drawn);
                if env.initial_level() == want {
                    break drawn;
                }
                tries += 1;
                if tries >= MAX_LEVEL_TRIES {
                    return Err(EnvError::NoStartOfLevel {
                        name: env.volume().name.clone(),
                        level: want.name(),
                        tries,
                        max_deg: cfg.init_max_deg,
                    });
                }
            };
            initials.push(initial);
        }
        Ok(Self { env, initials })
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
